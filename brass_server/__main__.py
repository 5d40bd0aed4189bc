"""``python -m brass_server``: run the gateway (settings from ``BRASS_*``): one process, or
``BRASS_GATEWAY_PROCESSES`` of them sharing the port, under a small supervisor."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
import sys
import time
from typing import Any

import redis

from brass.lifecycle import collect_less, die_with_parent, reuse_freed_memory
from brass.settings import Settings, SettingsError
from brass_server.app import serve

uvloop: Any
try:
    import uvloop  # a faster event loop, where it is available (Linux, macOS)
except ImportError:  # pragma: no cover
    uvloop = None

log = logging.getLogger("brass.gateway")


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
    if settings.gateway_processes > 1:
        if settings.port == 0:
            print("brass_server: several gateway processes need a fixed port", file=sys.stderr)
            return 2
        return supervise(settings)
    return run(settings)


def run(settings: Settings) -> int:
    """One gateway process, until SIGTERM or SIGINT."""
    reuse_freed_memory()
    collect_less()
    try:
        if uvloop is not None:
            uvloop.run(serve(settings))
        else:
            asyncio.run(serve(settings))
    except (OSError, redis.RedisError) as exc:  # the port is taken, or Redis is unreachable
        print(f"brass_server: {exc}", file=sys.stderr)
        return 1
    return 0


#: A gateway process that dies within this long of its start is started again only after a
#: pause (no tight loop of restarts).
_EARLY_EXIT_S = 5.0


def supervise(settings: Settings) -> int:
    """``gateway_processes`` forked gateways on one port (``SO_REUSEPORT``). SIGTERM/SIGINT
    are passed on (each answers its calls in flight, then exits). A process that fails to
    start (the port is taken, Valkey refuses it: exit code 1 or 2) stops them all; one that
    dies otherwise (killed, crashed) is started again."""
    stopping = False
    children: dict[int, float] = {}  # pid -> start time

    def start() -> None:
        pid = os.fork()
        if pid == 0:  # the child: a gateway, dying with the supervisor
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            signal.signal(signal.SIGINT, signal.SIG_DFL)
            die_with_parent()
            os._exit(run(settings))
        children[pid] = time.monotonic()

    def forward(sig: int, _frame: Any) -> None:
        nonlocal stopping
        stopping = True
        for pid in children:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, sig)

    signal.signal(signal.SIGTERM, forward)
    signal.signal(signal.SIGINT, forward)
    for _ in range(settings.gateway_processes):
        start()
    log.info("%d gateway processes on port %d", len(children), settings.port)
    code = 0
    while children:
        try:
            pid, status = os.wait()
        except ChildProcessError:
            break
        began = children.pop(pid, None)
        if began is None:
            continue
        exit_code = os.waitstatus_to_exitcode(status)
        if stopping:
            continue
        if exit_code in (1, 2):
            log.error("gateway process %d could not start (code %d): stopping", pid, exit_code)
            code = exit_code
            forward(signal.SIGTERM, None)
            continue
        log.warning("gateway process %d exited (code %d): starting another", pid, exit_code)
        if time.monotonic() - began < _EARLY_EXIT_S:
            time.sleep(1.0)
        if not stopping:  # a SIGTERM may have come during the pause
            start()
    return code


if __name__ == "__main__":
    sys.exit(main())
