"""``/keys``: API keys, for admins (``brass keys create|list|revoke``)."""

from __future__ import annotations

from typing import Any

from brass.errors import MalformedBody
from brass_server.gateway import Gateway
from brass_server.handlers import BaseHandler
from brass_server.middleware import Route


class KeysHandler(BaseHandler):
    async def get(self) -> None:
        records = await self.gateway.keys.records()
        self.send({"keys": [r.describe() for r in records]})

    async def post(self) -> None:
        """Create a key: ``{"name", "scopes": [...], "namespaces": [...], "rate_per_s"}``.
        The answer holds the key itself, shown this once."""
        body = self.decode_body(self.body)
        if not isinstance(body, dict):
            raise MalformedBody("the body must be an object with 'name' and 'scopes'")
        token, record = await self.gateway.keys.create(
            body.get("name", ""),
            _list(body.get("scopes", []), "scopes"),
            _list(body.get("namespaces", []), "namespaces"),
            body.get("rate_per_s", 0.0),
        )
        self.send({**record.describe(), "key": token}, 201)


class KeyHandler(BaseHandler):
    async def delete(self, key_id: str) -> None:
        await self.gateway.keys.revoke(key_id)
        self.send({"id": key_id, "revoked": True})


def _list(value: Any, field: str) -> list[Any]:
    if not isinstance(value, list):
        raise MalformedBody(f"{field} must be a list")
    return value


def routes(gateway: Gateway) -> list[Any]:
    admin = {"GET": "admin", "POST": "admin", "DELETE": "admin"}

    def kw(name: str) -> dict[str, Any]:
        return {"gateway": gateway, "route": Route(name, scopes=admin)}

    return [
        (r"/keys/?", KeysHandler, kw("keys")),
        (r"/keys/([0-9a-f]+)", KeyHandler, kw("key")),
    ]
