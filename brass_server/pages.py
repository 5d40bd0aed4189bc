"""HTML pages of the gateway. Their errors are pages too, never JSON or a traceback."""

from __future__ import annotations

import html
from typing import Any

from brass.errors import BrassError
from brass_server.handlers import BaseHandler

__all__ = ["IndexHandler", "PageHandler"]

_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{title} · Brass</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<style>body{{font:16px/1.5 system-ui,sans-serif;max-width:50rem;margin:2rem auto;padding:0 1rem}}
code{{background:#f3f3f3;padding:0 .2em}}table{{border-collapse:collapse}}
td,th{{text-align:left;padding:.2rem 1rem .2rem 0}}</style></head>
<body><h1>{title}</h1>
{content}
</body></html>
"""


_CSP = (
    "default-src 'self'; style-src 'self' 'unsafe-inline'; script-src 'self'; "
    "frame-ancestors 'none'; base-uri 'none'; form-action 'self'"
)


class PageHandler(BaseHandler):
    """Base of HTML pages: ``render_page`` wraps content in the site's frame, and an error
    is answered as a page with its status, type and message (escaped)."""

    negotiated = False

    def set_default_headers(self) -> None:
        super().set_default_headers()
        # The pages run no script from anywhere, are framed by no one, and leak no referrer.
        self.set_header("Content-Security-Policy", _CSP)
        self.set_header("X-Frame-Options", "DENY")
        self.set_header("Referrer-Policy", "no-referrer")

    def render_page(self, title: str, content: str, status: int = 200) -> None:
        self.set_status(status)
        self.set_header("Content-Type", "text/html; charset=utf-8")
        self.finish(_PAGE.format(title=html.escape(title), content=content))

    def write_error(self, status_code: int, **kwargs: Any) -> None:
        exc = kwargs.get("exc_info", (None, None, None))[1]
        if isinstance(exc, BrassError):
            status, kind, message = exc.status, type(exc).__name__, exc.message
        else:
            status, kind, message = status_code, "Error", self._reason
        self.render_page(f"{status} {kind}", f"<p>{html.escape(message)}</p>", status)


class IndexHandler(PageHandler):
    """``GET /``: what this gateway serves, with links to the machine-readable views."""

    async def get(self) -> None:
        services = await self.gateway.registry.describe_all()
        rows = "".join(
            '<tr><td><a href="/services/{0}"><code>{0}</code></a></td><td>v{1}</td>'
            "<td>{2}</td></tr>".format(
                html.escape(s["name"]),
                s["latest"],
                html.escape(", ".join(s["methods"])),
            )
            for s in services
        )
        table = (
            f"<table><tr><th>service</th><th>latest</th><th>methods</th></tr>{rows}</table>"
            if rows
            else "<p>No service is loaded yet.</p>"
        )
        self.render_page(
            "Brass",
            f'{table}<p>Machine-readable: <a href="/services">/services</a>, '
            '<a href="/openapi.json">/openapi.json</a>, '
            '<a href="/datasets">/datasets</a>.</p>',
        )
