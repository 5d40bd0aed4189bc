"""Who may do what: API keys checked against each route's declared scope and namespace, and
per-caller call rates. The gateway's I/O shell over ``brass.keys``.

``Authenticate`` runs for every request: a request with ``Authorization: Bearer <key>`` gets
that key's ``Principal`` (401 if the key is unknown or revoked), one without gets
``ANONYMOUS``; then the route's scope for the method is checked (401 without a key where one
is needed, 403 for a key without the scope), and, where the route names a namespace, that the
key owns it (403). Anonymous callers may call services when ``Settings.calls_are_public``.

Verified keys are cached for ``KEY_CACHE_S``; a revocation is announced on the registry
channel and drops the key from every gateway's cache at once, the TTL bounding it otherwise.
"""

from __future__ import annotations

import time
from collections.abc import Awaitable
from typing import TYPE_CHECKING, Any

import redis.asyncio as aioredis

from brass import core
from brass import protocol as p
from brass.errors import Forbidden, NotFound, TooManyRequests, Unauthorized
from brass.keys import ANONYMOUS, KeyRecord, Principal, new_key, parse_token, stage_store
from brass_server.middleware import Middleware

if TYPE_CHECKING:
    from brass_server.middleware import Exchange

__all__ = ["Authenticate", "KeyStore", "RateLimit"]

#: How long a verified key is trusted without asking Redis again.
KEY_CACHE_S = 1.0


class KeyStore:
    def __init__(self, redis: aioredis.Redis) -> None:
        self.redis: Any = redis
        self._cache: dict[str, tuple[Principal, float]] = {}
        #: Each caller's call-rate bucket (``take_call_token``).
        self.bucket = redis.register_script(p.TOKEN_BUCKET_SCRIPT)

    def forget(self, key_id: str | None = None) -> None:
        if key_id is None:
            self._cache.clear()
        else:
            for token in [t for t, (pr, _) in self._cache.items() if pr.key_id == key_id]:
                self._cache.pop(token, None)

    async def principal(self, token: str) -> Principal:
        """The principal a bearer token stands for; 401 if it is not a valid key."""
        now = time.monotonic()
        cached = self._cache.get(token)
        if cached is not None and cached[1] > now:
            return cached[0]
        parsed = parse_token(token)
        if parsed is None:
            raise Unauthorized("the API key is malformed: keys look like brass_<id>_<secret>")
        key_id, secret = parsed
        raw = await self.redis.hgetall(p.api_key_key(key_id))
        if not raw or not KeyRecord.from_mapping(key_id, raw).matches(secret):
            self._cache.pop(token, None)
            raise Unauthorized("the API key is not valid (unknown, mistyped or revoked)")
        principal = KeyRecord.from_mapping(key_id, raw).principal()
        self._cache[token] = (principal, now + KEY_CACHE_S)
        return principal

    async def create(
        self, name: str, scopes: Any, namespaces: Any, rate_per_s: float = 0.0
    ) -> tuple[str, KeyRecord]:
        token, record = new_key(
            name, scopes, namespaces, created_ms=core.now_ms(), rate_per_s=rate_per_s
        )
        pipe = self.redis.pipeline(transaction=False)
        stage_store(pipe, record)
        await pipe.execute()
        return token, record

    async def records(self) -> list[KeyRecord]:
        found = []
        for raw_id in sorted(await self.redis.smembers(p.KEYS_KEY)):
            key_id = raw_id.decode()
            raw = await self.redis.hgetall(p.api_key_key(key_id))
            if raw:
                found.append(KeyRecord.from_mapping(key_id, raw))
        return found

    async def revoke(self, key_id: str) -> None:
        pipe = self.redis.pipeline(transaction=False)
        pipe.delete(p.api_key_key(key_id))
        pipe.srem(p.KEYS_KEY, key_id)
        deleted, _ = await pipe.execute()
        if not deleted:
            raise NotFound(f"no API key {key_id!r}", key=key_id)
        self.forget(key_id)
        await self.redis.publish(p.REGISTRY_CHANNEL, p.announcement("key", key_id))


class Authenticate(Middleware):
    def before_request(self, handler: Exchange) -> Awaitable[None] | None:
        token = _bearer(handler.request.headers.get("Authorization"))
        if token is not None:  # a key to look up (cached, or in Valkey): a coroutine
            return self._with_key(handler, token)
        self._check(handler, ANONYMOUS)
        return None

    async def _with_key(self, handler: Exchange, token: str) -> None:
        self._check(handler, await handler.gateway.keys.principal(token))

    @staticmethod
    def _check(handler: Exchange, principal: Principal) -> None:
        gateway = handler.gateway
        handler.principal = principal
        scope = handler.route.scope(handler.request.method or "")
        if scope is None:
            return
        if scope == "call" and gateway.settings.calls_are_public:
            return
        if principal.anonymous:
            raise Unauthorized(
                f"{handler.request.method} {handler.request.path} needs an API key with the "
                f"scope {scope!r}: send 'Authorization: Bearer <key>'",
                scope=scope,
            )
        if not principal.can(scope):
            raise Forbidden(f"the key {principal.name!r} lacks the scope {scope!r}", scope=scope)
        namespace = handler.route.namespace_of(handler.path_args, handler.path_kwargs)
        if namespace is not None and not principal.owns(namespace):
            raise Forbidden(
                f"the key {principal.name!r} does not own the namespace {namespace!r}",
                namespace=namespace,
            )


class RateLimit(Middleware):
    """A token bucket in Redis per key (per address for anonymous callers), on calls only;
    over it, 429 with ``Retry-After``. Off (no round trip) where no rate applies. A pipeline
    takes a token for itself here, and one for each of its steps' calls (``take_call_token``)."""

    def before_request(self, handler: Exchange) -> Awaitable[None] | None:
        if handler.route.scope(handler.request.method or "") != "call":
            return None
        if call_rate(handler.gateway, handler.principal) <= 0:
            return None  # no rate applies: no round trip, no coroutine
        return take_call_token(handler.gateway, handler.principal, handler.request.remote_ip)


def call_rate(gateway: Any, principal: Principal) -> float:
    """The calls per second ``principal`` may make (its key's rate, else the gateway's); 0:
    unlimited."""
    rate: float = principal.rate_per_s or gateway.settings.call_rate_per_s
    return rate


async def take_call_token(gateway: Any, principal: Principal, remote_ip: str | None) -> None:
    """One call's token from the caller's bucket, or ``TooManyRequests``."""
    rate = call_rate(gateway, principal)
    if rate <= 0:
        return
    who = principal.key_id or f"ip:{remote_ip}"
    burst = max(1.0, 2 * rate)
    wait_ms = int(
        await gateway.keys.bucket(keys=[p.rate_key(who)], args=[rate, burst, core.now_ms()])
    )
    if wait_ms > 0:
        retry_s = max(1, -(-wait_ms // 1000))
        raise TooManyRequests(
            f"over the call rate of {rate:g}/s for {principal.name}; retry in {retry_s} s",
            retry_after_s=retry_s,
        )


def _bearer(header: str | None) -> str | None:
    if header is None:
        return None
    scheme, _, token = header.strip().partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        raise Unauthorized("the Authorization header must be 'Bearer <key>'")
    return token.strip()
