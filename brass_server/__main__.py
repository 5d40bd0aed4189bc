"""``python -m brass_server``: run one gateway process (settings from ``BRASS_*``)."""

from __future__ import annotations

import asyncio
import logging
import sys
from typing import Any

import redis

from brass.settings import Settings, SettingsError
from brass_server.app import serve

uvloop: Any
try:
    import uvloop  # a faster event loop, where it is available (Linux, macOS)
except ImportError:  # pragma: no cover
    uvloop = None


def main() -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    try:
        settings = Settings.from_env()
    except SettingsError as exc:
        print(f"brass_server: {exc}", file=sys.stderr)
        return 2
    if not settings.redis_url:
        print("brass_server: set BRASS_REDIS_URL (or use `brass up`)", file=sys.stderr)
        return 2
    try:
        if uvloop is not None:
            uvloop.run(serve(settings))
        else:
            asyncio.run(serve(settings))
    except (OSError, redis.RedisError) as exc:  # the port is taken, or Redis is unreachable
        print(f"brass_server: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
