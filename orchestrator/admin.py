"""The operator's admin key: made on the first ``brass up``, kept in ``<data-dir>/admin.key``
(mode 0600), and put back into Redis whenever Redis has lost it (a server without
persistence), so the file always works. The command-line tools find it there when they talk
to a gateway on this machine."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from brass import core
from brass import protocol as p
from brass.keys import KeyRecord, new_key, parse_token, stage_store

__all__ = ["ensure_admin_key", "store_key"]


def store_key(redis: Any, record: KeyRecord) -> None:
    pipe = redis.pipeline(transaction=False)
    stage_store(pipe, record)
    pipe.execute()


def ensure_admin_key(redis: Any, path: Path) -> str:
    """The admin key kept in ``path`` (made if missing), present in Redis."""
    token = path.read_text().strip() if path.is_file() else ""
    parsed = parse_token(token) if token else None
    if parsed is None:
        token, record = new_key("admin", ["admin"], ["*"], created_ms=core.now_ms())
        # Valkey first, then the file, whole (a rename): whoever sees the file can use it.
        store_key(redis, record)
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(f".{path.name}.{os.getpid()}")
        fd = os.open(partial, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(token + "\n")
        os.replace(partial, path)
        return token
    key_id, secret = parsed
    raw = redis.hgetall(p.api_key_key(key_id))
    if not raw or not KeyRecord.from_mapping(key_id, raw).matches(secret):
        _, record = new_key(
            "admin", ["admin"], ["*"], created_ms=core.now_ms(), secret=secret, key_id=key_id
        )
        store_key(redis, record)
    return token
