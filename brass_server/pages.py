"""HTML pages of the gateway. Their errors are pages too, never JSON or a traceback."""

from __future__ import annotations

import html
from typing import Any

from brass.errors import BrassError
from brass_server.handlers import BaseHandler

__all__ = ["CSP", "PageHandler", "page_html"]

_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{title} · Brass</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<link rel="icon" href="data:,"><link rel="stylesheet" href="/web/style.css"></head>
<body><header><a class="brand" href="/">Brass</a><a href="/apps/kinematics">Kinematics</a>
<a href="/apps/grasping">Grasping</a><a href="/services">Services</a><a href="/docs">API</a>
</header>
<main><h1>{title}</h1>
{content}
</main></body></html>
"""


def page_html(title: str, content: str) -> str:
    """A page of the site: ``content`` (HTML, escaped by the caller) under ``title``."""
    return _PAGE.format(title=html.escape(title), content=content)


#: The pages' Content-Security-Policy: scripts and everything else from this origin only
#: (images also as data: and blob: URLs, for Swagger UI's icons and the whisker diagrams).
CSP = (
    "default-src 'self'; style-src 'self' 'unsafe-inline'; script-src 'self'; "
    "img-src 'self' data: blob:; frame-ancestors 'none'; base-uri 'none'; form-action 'self'"
)


class PageHandler(BaseHandler):
    """Base of HTML pages: ``render_page`` wraps content in the site's frame, and an error
    is answered as a page with its status, type and message (escaped)."""

    negotiated = False

    def set_default_headers(self) -> None:
        super().set_default_headers()
        # The pages run no script from anywhere, are framed by no one, and leak no referrer.
        self.set_header("Content-Security-Policy", CSP)
        self.set_header("X-Frame-Options", "DENY")
        self.set_header("Referrer-Policy", "no-referrer")

    def render_page(self, title: str, content: str, status: int = 200) -> None:
        self.set_status(status)
        self.set_header("Content-Type", "text/html; charset=utf-8")
        self.finish(page_html(title, content))

    def write_error(self, status_code: int, **kwargs: Any) -> None:
        exc = kwargs.get("exc_info", (None, None, None))[1]
        if isinstance(exc, BrassError):
            status, kind, message = exc.status, type(exc).__name__, exc.message
        else:
            status, kind, message = status_code, "Error", self._reason
        self.render_page(f"{status} {kind}", f"<p>{html.escape(message)}</p>", status)
