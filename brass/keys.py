"""API keys: who may do what (sans-IO: formats, hashing, records; the shells store them).

A key is shown once, as ``brass_<id>_<secret>``; Redis keeps only its id, the SHA-256 of the
secret (a 256-bit random secret needs no slow hash), its scopes and the namespaces it owns, in
``brass:key:{<id>}``. Scopes:

- ``call``: call services (anonymous callers may too, where the operator allows public calls);
- ``datasets:write``: create datasets, upload into drafts, publish versions, in owned namespaces;
- ``services:load``: load and remove services in owned namespaces (as images; code from a host
  path is an admin's development convenience);
- ``admin``: everything, in every namespace, and managing keys.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import re
import secrets
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from brass import protocol as p
from brass.errors import InputError

__all__ = [
    "ANONYMOUS",
    "SCOPES",
    "KeyRecord",
    "Principal",
    "new_key",
    "parse_token",
    "stage_store",
]

SCOPES = ("call", "datasets:write", "services:load", "admin")
TOKEN_PREFIX = "brass_"
_ID = re.compile(r"^[0-9a-f]{16}$")
_SECRET = re.compile(r"^[0-9a-f]{64}$")
_NAMESPACE = re.compile(r"^(\*|[A-Za-z0-9][A-Za-z0-9_.-]{0,99})$")


@dataclass(frozen=True)
class Principal:
    """Who a request comes from: a key's id, name, scopes and namespaces, or anonymous."""

    key_id: str
    name: str
    scopes: frozenset[str] = frozenset()
    namespaces: frozenset[str] = frozenset()
    #: Calls per second this key may make (0: the gateway's default).
    rate_per_s: float = 0.0

    @property
    def anonymous(self) -> bool:
        return not self.key_id

    @property
    def admin(self) -> bool:
        return "admin" in self.scopes

    def can(self, scope: str) -> bool:
        return self.admin or scope in self.scopes

    def owns(self, namespace: str) -> bool:
        return self.admin or "*" in self.namespaces or namespace in self.namespaces


ANONYMOUS = Principal("", "anonymous")


@dataclass(frozen=True)
class KeyRecord:
    """A key as Redis stores it: never the secret, only its hash."""

    key_id: str
    name: str
    secret_sha256: str
    scopes: tuple[str, ...]
    namespaces: tuple[str, ...] = ()
    created_ms: int = 0
    rate_per_s: float = 0.0

    def matches(self, secret: str) -> bool:
        return hmac.compare_digest(self.secret_sha256, _sha256(secret))

    def principal(self) -> Principal:
        return Principal(
            self.key_id,
            self.name,
            frozenset(self.scopes),
            frozenset(self.namespaces),
            self.rate_per_s,
        )

    def to_mapping(self) -> dict[str, str]:
        return {
            "name": self.name,
            "sha256": self.secret_sha256,
            "scopes": json.dumps(list(self.scopes)),
            "namespaces": json.dumps(list(self.namespaces)),
            "created_ms": str(self.created_ms),
            "rate_per_s": repr(self.rate_per_s),
        }

    @classmethod
    def from_mapping(cls, key_id: str, raw: Mapping[Any, Any]) -> KeyRecord:
        text = {
            (k.decode() if isinstance(k, bytes) else k): (v.decode() if isinstance(v, bytes) else v)
            for k, v in raw.items()
        }
        return cls(
            key_id=key_id,
            name=text.get("name", ""),
            secret_sha256=text["sha256"],
            scopes=tuple(json.loads(text.get("scopes", "[]"))),
            namespaces=tuple(json.loads(text.get("namespaces", "[]"))),
            created_ms=int(text.get("created_ms", 0)),
            rate_per_s=float(text.get("rate_per_s", 0)),
        )

    def describe(self) -> dict[str, Any]:
        """What ``GET /keys`` shows of a key (never its hash)."""
        return {
            "id": self.key_id,
            "name": self.name,
            "scopes": list(self.scopes),
            "namespaces": list(self.namespaces),
            "created_ms": self.created_ms,
            "rate_per_s": self.rate_per_s,
        }


def stage_store(pipe: Any, record: KeyRecord) -> None:
    """Add the commands that store a key to a pipeline (sync or asyncio). Not a
    transaction (its two keys are on different Cluster slots): the record goes first, so a
    key that is listed always has one."""
    pipe.hset(p.api_key_key(record.key_id), mapping=record.to_mapping())
    pipe.sadd(p.KEYS_KEY, record.key_id)


def _sha256(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


def check_scopes(scopes: Iterable[Any]) -> tuple[str, ...]:
    chosen = tuple(dict.fromkeys(scopes))
    if not chosen:
        raise InputError("scopes", f"give at least one of {', '.join(SCOPES)}")
    for scope in chosen:
        if scope not in SCOPES:
            raise InputError("scopes", f"{scope!r} is not a scope; scopes are {', '.join(SCOPES)}")
    return chosen


def check_namespaces(namespaces: Iterable[Any]) -> tuple[str, ...]:
    chosen = tuple(dict.fromkeys(namespaces))
    for namespace in chosen:
        if not isinstance(namespace, str) or not _NAMESPACE.match(namespace):
            raise InputError(
                "namespaces",
                f"{namespace!r} is not a namespace: letters, digits, '_', '.', '-' (or '*')",
            )
    return chosen


def new_key(
    name: str,
    scopes: Iterable[Any],
    namespaces: Iterable[Any] = (),
    *,
    created_ms: int = 0,
    rate_per_s: float = 0.0,
    secret: str | None = None,
    key_id: str | None = None,
) -> tuple[str, KeyRecord]:
    """A new key: the token to show once, and the record to store."""
    if not isinstance(name, str) or not name.strip() or len(name) > 200:
        raise InputError("name", "a key needs a name of 1 to 200 characters")
    if not isinstance(rate_per_s, int | float) or rate_per_s < 0:
        raise InputError("rate_per_s", "must be a number of calls per second, 0 or more")
    key_id = key_id or secrets.token_hex(8)
    secret = secret or secrets.token_hex(32)
    record = KeyRecord(
        key_id,
        name.strip(),
        _sha256(secret),
        check_scopes(scopes),
        check_namespaces(namespaces),
        created_ms,
        float(rate_per_s),
    )
    return f"{TOKEN_PREFIX}{key_id}_{secret}", record


def parse_token(token: str) -> tuple[str, str] | None:
    """``brass_<id>_<secret>`` -> (id, secret); None if it is not shaped like a key."""
    if not token.startswith(TOKEN_PREFIX):
        return None
    key_id, _, secret = token[len(TOKEN_PREFIX) :].partition("_")
    if not _ID.match(key_id) or not _SECRET.match(secret):
        return None
    return key_id, secret
