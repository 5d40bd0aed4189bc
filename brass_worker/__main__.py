"""``python -m brass_worker SERVICE@VERSION [--bind RESOURCE=DATASET@V[=PATH]] [--burst]``"""

from __future__ import annotations

import argparse
import logging
import socket
import sys

from brass.names import parse_ref
from brass.settings import Settings, SettingsError
from brass_worker.supervisor import Supervisor


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m brass_worker", description=__doc__)
    parser.add_argument("service", help="the service and version, as example/Echo@1")
    parser.add_argument(
        "--bind",
        action="append",
        default=[],
        metavar="RESOURCE=DATASET@VERSION[=PATH]",
        help="bind a data resource to a dataset version (mounted at PATH if given)",
    )
    parser.add_argument("--burst", action="store_true", help="exit when the queue is empty")
    parser.add_argument(
        "--id",
        help="worker id (default: host-pid-random); {host} in it is the host name (a Swarm "
        "task's is its task id)",
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    try:
        settings = Settings.from_env()
        if not settings.redis_url:
            raise SettingsError("BRASS_REDIS_URL must be set for a worker")
        name, version = parse_ref(args.service, "service")
        if version is None:
            raise SettingsError("name the version to serve, as example/Echo@1")
        bindings, mounts = {}, {}
        for item in args.bind:
            resource, _, rest = item.partition("=")
            ref, _, path = rest.partition("=")
            bindings[resource] = ref
            if path:
                mounts[resource] = path
        worker_id = args.id.replace("{host}", socket.gethostname()) if args.id else None
        worker = Supervisor(
            settings, name, version, bindings, mounts, burst=args.burst, worker_id=worker_id
        )
        return worker.run()
    except Exception as exc:  # a worker that cannot start says why in one line
        print(f"brass_worker: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
