"""The web pages: the dashboard and the expert labelling page, static files from
``services/web/`` that read the public JSON routes and the SSE stream."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse, RedirectResponse

WEB_DIR = Path(__file__).resolve().parents[2] / "web"

router = APIRouter(include_in_schema=False)


@router.get("/")
async def home() -> RedirectResponse:
    return RedirectResponse("/dashboard")


@router.get("/dashboard")
async def dashboard() -> FileResponse:
    return FileResponse(WEB_DIR / "dashboard.html")


@router.get("/label")
async def label_page() -> FileResponse:
    return FileResponse(WEB_DIR / "label.html")
