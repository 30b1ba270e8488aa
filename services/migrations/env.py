"""Alembic environment for the job store; the URL comes from the caller's configuration."""

from alembic import context
from sqlalchemy import create_engine

from gmd.services.store import Base

url = context.config.get_main_option("sqlalchemy.url")
connectable = context.config.attributes.get("connection")


def _run(connection) -> None:
    # SQLite cannot alter tables in place: batch mode copies them.
    context.configure(
        connection=connection,
        target_metadata=Base.metadata,
        render_as_batch=connection.dialect.name == "sqlite",
    )
    with context.begin_transaction():
        context.run_migrations()


if connectable is not None:
    _run(connectable)
else:
    with create_engine(url).connect() as connection:
        _run(connection)
