"""``python -m orchestrator up|run``: the whole system (``up``), or the control loop alone."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path

from brass.settings import Settings, SettingsError
from orchestrator.control import Orchestrator
from orchestrator.up import make_backend, up


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="brass")
    sub = parser.add_subparsers(dest="command", required=True)
    # The one parser of `brass up` (the `brass` command hands its arguments over unparsed).
    start = sub.add_parser(
        "up",
        prog="brass up",
        help="start Valkey, the gateway, the orchestrator, examples",
        description="Start Valkey, the gateway, the orchestrator and the examples.",
    )
    start.add_argument("--host", help="address to listen on (default 127.0.0.1)")
    start.add_argument("--port", type=int, help="port to listen on (default 8888)")
    start.add_argument(
        "--data-dir", type=Path, help="where state lives (default ~/.local/share/brass)"
    )
    start.add_argument("--no-examples", action="store_true", help="do not load the examples")
    start.add_argument(
        "--backend",
        choices=["process", "docker"],
        help="where workers run (default process; docker builds and loads the example images)",
    )
    start.add_argument(
        "--public-calls",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="whether anyone may call services without a key (default: yes on a loopback "
        "address, and a required choice on any other)",
    )
    sub.add_parser("run", help="run the control loop against BRASS_REDIS_URL")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    try:
        if args.command == "up":
            public = None if args.public_calls is None else ("yes" if args.public_calls else "no")
            settings = Settings.from_env(
                host=args.host,
                port=args.port,
                data_dir=args.data_dir,
                public_calls=public,
                backend=args.backend,
            )
            return up(settings, examples=not args.no_examples)
        settings = Settings.from_env()
    except SettingsError as exc:
        print(f"brass: {exc}", file=sys.stderr)
        return 2
    if not settings.redis_url:
        print("brass: set BRASS_REDIS_URL", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    Orchestrator(settings, make_backend(settings)).run(stop)
    return 0


if __name__ == "__main__":
    sys.exit(main())
