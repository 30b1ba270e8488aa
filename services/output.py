"""What a command prints: its result alone on stdout, everything else on stderr."""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator
from typing import TextIO


@contextlib.contextmanager
def result_stream() -> Iterator[TextIO]:
    """The real stdout, for the command's JSON result, while everything else printed meanwhile
    goes to stderr. Ray's driver prints its cluster's error messages (a worker that died and
    whose task was retried, say) to stdout whatever ``log_to_driver`` says, and a caller that
    parses the result would read them first."""
    result = sys.stdout
    with contextlib.redirect_stdout(sys.stderr):
        yield result
