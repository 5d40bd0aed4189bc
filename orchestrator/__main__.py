"""``python -m orchestrator up|run``: the whole system (``up``), or the control loop alone."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path
from urllib.parse import unquote, urlsplit

from brass.settings import Settings, SettingsError
from brass.valkey import connect as connect_valkey
from orchestrator.admin import ensure_admin_key
from orchestrator.control import Orchestrator
from orchestrator.embedded import EmbeddedValkey
from orchestrator.up import make_backend, up


def run_valkey(settings: Settings, port: int) -> int:
    """Valkey for compose: on all addresses of its container (the compose network), with the
    password of ``BRASS_REDIS_URL``, persisting under the data folder, and on the Unix socket
    ``BRASS_VALKEY_SOCKET`` for worker containers."""
    password = unquote(urlsplit(settings.redis_url).password or "")
    if not password:
        print("brass: BRASS_REDIS_URL must carry a password", file=sys.stderr)
        return 2
    socket = Path(settings.valkey_socket) if settings.valkey_socket else None
    valkey = EmbeddedValkey(
        settings.data_dir / "valkey", port=port, password=password, unix_socket=socket,
        bind="0.0.0.0", fsync=settings.valkey_fsync,
    ).start()  # fmt: skip
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    while not stop.is_set() and valkey.process is not None and valkey.process.poll() is None:
        stop.wait(1)
    valkey.stop()
    return 0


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
        "--services",
        type=Path,
        action="append",
        default=[],
        metavar="DIR",
        help="load the service folders in DIR too (each with a service.toml; repeatable)",
    )
    start.add_argument(
        "--backend",
        choices=["process", "docker", "swarm"],
        help="where workers run (default process; docker and swarm build and load the "
        "example images; swarm needs this engine to be a Swarm manager)",
    )
    start.add_argument(
        "--public-calls",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="whether anyone may call services without a key (default: yes on a loopback "
        "address, and a required choice on any other)",
    )
    sub.add_parser("run", help="run the control loop against BRASS_REDIS_URL")
    valkey = sub.add_parser(
        "valkey", help="run Valkey in the foreground (compose): password from BRASS_REDIS_URL"
    )
    valkey.add_argument("--port", type=int, default=6379)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)  # a line per request is noise here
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
            return up(settings, examples=not args.no_examples, service_dirs=tuple(args.services))
        settings = Settings.from_env()
    except SettingsError as exc:
        print(f"brass: {exc}", file=sys.stderr)
        return 2
    if not settings.redis_url:
        print("brass: set BRASS_REDIS_URL", file=sys.stderr)
        return 2
    if args.command == "valkey":
        return run_valkey(settings, args.port)
    # The operator's admin key, kept in the data folder (made on first start).
    ensure_admin_key(connect_valkey(settings.redis_url), settings.admin_key_file)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        backend = make_backend(settings)
    except (RuntimeError, ValueError) as exc:  # an engine that is not there, a setting missing
        print(f"brass: {exc}", file=sys.stderr)
        return 2
    Orchestrator(settings, backend).run(stop)
    return 0


if __name__ == "__main__":
    sys.exit(main())
