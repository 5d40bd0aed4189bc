"""The web pages the gateway serves: a landing page, the two demo apps of chapter 5 (kinematics
and planning, grasping), the service catalogue, and the API explorer.

The apps are static files in ``brass_server/web/`` (HTML, vanilla JavaScript modules, CSS: no
build step, nothing fetched from another origin) that call services as any HTTP client would
(``web/brass.js``). The explorer is Swagger UI, whose assets the ``swagger-ui-py`` package
vendors, over ``/openapi.json``. The catalogue is ``GET /services`` asked for HTML.
"""

from __future__ import annotations

import html
import json
from pathlib import Path
from typing import Any
from urllib.parse import quote

import tornado.web

from brass.spec import ServiceSpec
from brass_server import handlers
from brass_server.pages import CSP, PageHandler

__all__ = [
    "WEB_DIR",
    "AssetHandler",
    "CatalogueHandler",
    "WebPageHandler",
    "catalogue",
    "swagger_dir",
]

WEB_DIR = Path(__file__).parent / "web"


def swagger_dir() -> Path:
    """Swagger UI's assets, from the swagger-ui-py package."""
    from swagger_ui.utils import SWAGGER_UI_PY_ROOT

    return Path(SWAGGER_UI_PY_ROOT) / "static"


class WebPageHandler(PageHandler):
    """One of the static pages (``page``: its file in ``web/``), with the pages' headers."""

    def initialize(self, page: str, **kwargs: Any) -> None:  # type: ignore[override]
        super().initialize(**kwargs)
        self.page = page

    async def get(self) -> None:
        self.set_header("Content-Type", "text/html; charset=utf-8")
        self.set_header("Cache-Control", "no-cache")
        self.finish((WEB_DIR / self.page).read_bytes())


class CatalogueHandler(PageHandler, handlers.ServicesHandler):
    """``GET /services``: JSON (msgpack, BSON) for clients as before, and the catalogue page
    for a browser (an ``Accept`` naming ``text/html``)."""

    def wants_html(self) -> bool:
        return "text/html" in self.request.headers.get("Accept", "")

    async def prepare(self) -> None:
        self.negotiated = not self.wants_html()
        await super().prepare()

    def write_error(self, status_code: int, **kwargs: Any) -> None:
        if self.wants_html():
            PageHandler.write_error(self, status_code, **kwargs)
        else:
            handlers.BaseHandler.write_error(self, status_code, **kwargs)

    async def get(self) -> None:
        if not self.wants_html():
            await handlers.ServicesHandler.get(self)
            return
        described = await self.gateway.registry.describe_all()
        specs = [(await self.gateway.registry.get(s["name"])).spec for s in described]
        versions = {s["name"]: s["versions"] for s in described}
        self.set_header("Vary", "Accept")
        base = f"{self.request.protocol}://{self.request.host}"
        self.render_page("Services", catalogue(specs, versions, base))


class AssetHandler(tornado.web.StaticFileHandler):
    """Scripts, styles and Swagger UI's files, with the pages' security headers."""

    def set_default_headers(self) -> None:
        self.clear_header("Server")  # as BaseHandler
        self.set_header("Content-Security-Policy", CSP)
        self.set_header("X-Content-Type-Options", "nosniff")
        self.set_header("X-Frame-Options", "DENY")
        self.set_header("Referrer-Policy", "no-referrer")

    def set_extra_headers(self, path: str) -> None:
        self.set_header("Cache-Control", "no-cache")  # revalidated (ETag): edits show at once


def _example(spec: ServiceSpec, method: str) -> dict[str, Any]:
    """An inputs object naming every required input (its default where it has one)."""
    body: dict[str, Any] = {}
    for i in spec.method(method).inputs:
        if i.required:
            body[i.name] = f"<{i.type.expected()}>"
    return body


def _method_html(spec: ServiceSpec, name: str, base_url: str) -> str:
    method = spec.method(name)
    e = html.escape
    rows = "".join(
        f"<tr><td><code>{e(i.name)}</code></td><td>{e(i.type.expected())}</td>"
        f"<td>{'required' if i.required else e('default ' + json.dumps(i.default))}</td>"
        f"<td>{e(i.doc)}</td></tr>"
        for i in method.inputs
    )
    outs = "".join(
        f"<tr><td><code>{e(o.name)}</code></td><td>{e(o.type.expected())}</td>"
        f"<td></td><td>{e(o.doc)}</td></tr>"
        for o in method.outputs
    )
    bindings = "".join(
        f"&{r['name']}={r.get('default') or 'namespace/dataset'}" for r in spec.data_resources
    )
    query = f"?{bindings[1:]}" if bindings else ""
    url = f"{base_url}/services/{spec.name}/{name}{query}"
    body = json.dumps(_example(spec, name))
    curl = f"curl -s '{url}' -H 'Content-Type: application/json' -d '{body}'"
    args = ", ".join(f"{i.name}=..." for i in method.inputs if i.required)
    binds = "".join(
        f", {r['name']}={r.get('default') or 'ns/dataset'!r}" for r in spec.data_resources
    )
    python = (
        f'service = brass.connect("{base_url}/services/{spec.name}"{binds})\nservice.{name}({args})'
    )
    operation = f"{spec.name.replace('/', '_')}_{name}"
    return (
        f'<h3 id="{e(spec.name)}.{e(name)}"><code>{e(name)}</code></h3>'
        f"<p>{e(method.doc)}</p>"
        "<table><tr><th>input / output</th><th>type</th><th></th><th></th></tr>"
        f"{rows}{outs}</table>"
        f"<pre>{e(curl)}</pre><pre>{e(python)}</pre>"
        f'<p><a href="/docs#/{quote(spec.name, safe="")}/{e(operation)}">Try it</a></p>'
    )


def catalogue(specs: list[ServiceSpec], versions: dict[str, list[int]], base_url: str) -> str:
    """The catalogue page's content: every service, its versions, methods and snippets."""
    e = html.escape
    if not specs:
        return "<p>No service is loaded yet (<code>brass load FOLDER</code>).</p>"
    index = "".join(f'<li><a href="#{e(s.name)}">{e(s.name)}</a></li>' for s in specs)
    parts = [f"<ul>{index}</ul>"]
    for spec in specs:
        resources = ", ".join(
            f"<code>{e(r['name'])}</code>"
            + (f" (default <code>{e(r['default'])}</code>)" if r.get("default") else "")
            for r in spec.data_resources
        )
        listed = ", ".join(f"v{v}" for v in versions.get(spec.name, []))
        parts.append(
            f'<h2 id="{e(spec.name)}">{e(spec.name)} <small>v{spec.version}</small></h2>'
            f"<p>{e(spec.doc)}</p><p>Versions: {listed}."
            + (f" Data resources: {resources}." if resources else "")
            + "</p>"
            + "".join(_method_html(spec, m, base_url) for m in spec.methods)
        )
    return "".join(parts)
