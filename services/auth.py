"""The bearer token check of mutating calls, shared by every router."""

from __future__ import annotations

import secrets
from typing import Annotated

from fastapi import Depends, HTTPException, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from gmd.services.settings import Settings, get_settings

bearer = HTTPBearer(auto_error=False)


def require_token(
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)],
    settings: Annotated[Settings, Depends(get_settings)],
) -> None:
    if settings.api.dev_mode:
        return
    given = credentials.credentials if credentials else ""
    if not secrets.compare_digest(given.encode(), (settings.api.token or "").encode()):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "a valid bearer token is required for this call",
            headers={"WWW-Authenticate": "Bearer"},
        )
