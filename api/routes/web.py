"""``/``: the web page, its script and its style sheet, served from ``api/web/``.

Only these three files are served (a fixed table, never a path from the
request). Every answer carries a strict Content-Security-Policy: scripts and
styles only from this origin and no inline script, so that text from the
server, even if it held markup, could not run.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse

router = APIRouter(include_in_schema=False)

WEB_DIR = Path(__file__).resolve().parents[1] / "web"

#: The policy of the page: nothing from elsewhere, nothing inline, no framing.
CONTENT_SECURITY_POLICY = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' blob: data:; "
    "connect-src 'self'; form-action 'none'; frame-ancestors 'none'; base-uri 'none'"
)
HEADERS = {
    "Content-Security-Policy": CONTENT_SECURITY_POLICY,
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-cache",
}


def _file(name: str, media_type: str) -> FileResponse:
    return FileResponse(WEB_DIR / name, media_type=media_type, headers=HEADERS)


@router.get("/")
def page() -> FileResponse:
    """The page (HTML)."""
    return _file("index.html", "text/html; charset=utf-8")


@router.get("/web/app.js")
def script() -> FileResponse:
    """The page's script."""
    return _file("app.js", "text/javascript; charset=utf-8")


@router.get("/web/app.css")
def style() -> FileResponse:
    """The page's style sheet."""
    return _file("app.css", "text/css; charset=utf-8")
