"""The API's dependencies: settings, the job store, the bearer token and path hygiene.

Routes take them as annotated parameters (``SettingsDep``, ``StoreDep``) or list them in
``dependencies=[Depends(require_token)]``. Every one is ``async``: none blocks, and FastAPI
runs a plain ``def`` dependency in its thread pool, a round trip per dependency and request
that cost more than the request itself (BENCHMARKS.md, API latency).
"""

from __future__ import annotations

import secrets
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from gmd.services.settings import Settings
from gmd.services.store import JobStore

bearer = HTTPBearer(auto_error=False)


async def app_settings(request: Request) -> Settings:
    """The settings the app was created with (``create_app``)."""
    return request.app.state.settings


SettingsDep = Annotated[Settings, Depends(app_settings)]


async def job_store(request: Request) -> JobStore:
    """The store the app opened in its lifespan."""
    return request.app.state.store


StoreDep = Annotated[JobStore, Depends(job_store)]


async def require_token(
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)],
    settings: SettingsDep,
) -> None:
    """401 unless the request carries the configured bearer token (dev mode needs none)."""
    if settings.api.dev_mode:
        return
    given = credentials.credentials if credentials else ""
    expected = settings.api.token or ""
    # An unset token never matches, not even an empty one.
    if not expected or not secrets.compare_digest(given.encode(), expected.encode()):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "a valid bearer token is required for this call",
            headers={"WWW-Authenticate": "Bearer"},
        )


async def reject_nul(request: Request) -> None:
    """Path and query values become file names and database keys: no NUL characters."""
    values = [*request.path_params.values(), *request.query_params.values()]
    if any("\x00" in str(value) for value in values):
        raise HTTPException(400, "path and query values must not contain a NUL character")
