"""Operators' commands of ``brass``: ``scale`` (a service's worker limits), ``status`` (a live
table of queues and workers), ``logs`` (the recent log of a service's workers) and ``deploy
k8s`` (Kubernetes manifests of the queues a Brass serves)."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from brass.settings import Settings

__all__ = ["add_commands"]

Runner = Callable[[argparse.Namespace], int]


def add_commands(
    sub: Any,
    client_flags: Callable[[argparse.ArgumentParser], None],
    guarded: Callable[[Runner], Runner],
    http: Callable[[argparse.Namespace], Any],
) -> None:
    """Add ``scale``, ``status`` and ``logs`` to the ``brass`` parser's subcommands."""
    scale = sub.add_parser(
        "scale", help="show or set a service's worker limits: brass scale NAME --min 0 --max 8"
    )
    scale.add_argument("name", help="the service, or NAME@VERSION for one version's own")
    scale.add_argument("--min", type=int, help="workers kept even without calls")
    scale.add_argument("--max", type=int, help="most workers at once")
    scale.add_argument("--target", type=float, help="calls (waiting or running) per worker")
    scale.add_argument("--reset", action="store_true", help="back to the defaults")
    client_flags(scale)
    scale.set_defaults(run=guarded(lambda a: cmd_scale(a, http(a))))

    status = sub.add_parser("status", help="queues and workers, live (Ctrl-C ends)")
    status.add_argument("--once", action="store_true", help="print the table once and exit")
    status.add_argument("--interval-s", type=float, default=1.0)
    client_flags(status)
    status.set_defaults(run=guarded(lambda a: cmd_status(a, http(a))))

    logs = sub.add_parser("logs", help="the recent log of a service's workers")
    logs.add_argument("name", help="the service, as example/Echo")
    logs.add_argument("--lines", type=int, default=100, help="lines per worker (default 100)")
    logs.add_argument("--data-dir", type=Path, help="brass up's data folder (process backend)")
    logs.set_defaults(run=guarded(cmd_logs))

    deploy = sub.add_parser(
        "deploy", help="Kubernetes manifests (KEDA-scaled workers) of the queues Valkey holds"
    )
    deploy.add_argument("target", choices=["k8s"])
    deploy.add_argument(
        "--redis-url", help="the Valkey to read queues from (default $BRASS_REDIS_URL)"
    )
    deploy.add_argument("--namespace", default="brass")
    deploy.add_argument(
        "--out", type=Path, help="write the manifests here (default: standard output)"
    )
    deploy.add_argument("--gateway-image", default="brass/base:latest")
    deploy.add_argument("--valkey-image", default="valkey/valkey:8")
    deploy.add_argument("--gateways", type=int, default=2, help="gateway replicas")
    deploy.add_argument("--public-calls", action="store_true", help="anyone may call services")
    deploy.add_argument("--datasets-size", default="20Gi")
    deploy.add_argument("--datasets-storage-class", help="a ReadWriteMany class (NFS, CephFS, ...)")
    deploy.add_argument(
        "--secret", help="seeds the Valkey passwords (default: random; $BRASS_K8S_SECRET)"
    )
    deploy.set_defaults(run=guarded(cmd_deploy))


def cmd_scale(args: argparse.Namespace, http: Any) -> int:
    path = f"/services/{args.name}/_scaling"
    given = {k: getattr(args, k) for k in ("min", "max", "target") if getattr(args, k) is not None}
    if args.reset:
        http.request("DELETE", path)
    elif given:
        http.request("PUT", path, json=given)
    shown = http.get(path)
    print(
        f"{shown['name']} v{shown['version']}: min {shown['min']}, max {shown['max']}, "
        f"target {shown['target']:g} calls per worker ({shown['source']} limits)"
    )
    return 0


def status_table(status: dict[str, Any]) -> Any:
    """The status of ``GET /status`` as a ``rich`` table."""
    from rich.table import Table

    title = "Brass queues" if status.get("orchestrator") else "Brass queues (no orchestrator!)"
    table = Table(title=title, title_justify="left")
    for column in ("queue", "backlog", "in flight", "desired", "ready", "starting", "draining"):
        if column == "queue":
            table.add_column(column, overflow="fold")
        else:
            table.add_column(column, justify="right")
    table.add_column("limits")
    table.add_column("state")
    for queue, q in sorted(status.get("queues", {}).items()):
        limits = q.get("limits") or {}
        broken = q.get("unavailable")
        state = f"[red]cannot start: {broken.get('reason')}[/red]" if broken else q.get("reason")
        table.add_row(
            queue,
            str(q.get("backlog", 0)),
            str(q.get("in_flight", 0)),
            str(q.get("desired", 0)),
            str(q.get("ready", 0)),
            str(q.get("starting", 0)),
            str(q.get("draining", 0)),
            f"{limits.get('min', '-')}..{limits.get('max', '-')}",
            str(state or ""),
        )
    return table


def cmd_status(args: argparse.Namespace, http: Any) -> int:
    from rich.console import Console
    from rich.live import Live

    console = Console()
    if not console.is_terminal:
        console = Console(width=200)  # piped: whole queue names, not cut to 80 columns
    if args.once or not console.is_terminal:
        console.print(status_table(http.get("/status")))
        return 0
    with Live(status_table(http.get("/status")), console=console, auto_refresh=False) as live:
        try:
            while True:
                time.sleep(args.interval_s)
                live.update(status_table(http.get("/status")), refresh=True)
        except KeyboardInterrupt:
            return 0


def cmd_logs(args: argparse.Namespace) -> int:
    """The files under ``<data-dir>/logs/<service>/`` (process workers, and the last lines
    of Docker workers that exited), then the logs of the service's running containers."""
    settings = Settings.from_env(data_dir=args.data_dir)
    shown = 0
    folder = settings.worker_log_dir(args.name)
    files = sorted(folder.glob("*.log"), key=lambda f: f.stat().st_mtime) if folder.is_dir() else []
    for file in files[-5:]:
        lines = file.read_text(errors="replace").splitlines()[-args.lines :]
        print(f"==> worker {file.stem} ({file}) <==")
        print("\n".join(lines))
        shown += 1
    shown += _docker_logs(args.name, args.lines)
    if not shown:
        print(f"no worker logs of {args.name} (looked in {folder})", file=sys.stderr)
        return 1
    return 0


def _docker_logs(service: str, lines: int) -> int:
    try:
        import docker

        client = docker.from_env()
        found = client.containers.list(filters={"label": f"io.brass.service={service}"})
    except Exception:  # no SDK, no engine: nothing to show from there
        return 0
    for container in found[:5]:
        print(f"==> container {container.name} ({container.status}) <==")
        print(container.logs(tail=lines).decode(errors="replace").rstrip())
    return len(found[:5])


def cmd_deploy(args: argparse.Namespace) -> int:
    """``brass deploy k8s``: every registered queue whose service is an image, as a KEDA-scaled
    Deployment, with Valkey, the gateways and their policies (``orchestrator/k8s.py``)."""
    import os
    import secrets

    from brass import core, valkey
    from brass import protocol as p
    from orchestrator.k8s import Plan, QueuePlan, manifests

    try:
        import yaml
    except ImportError:
        raise ImportError("brass deploy k8s needs PyYAML: pip install 'brass[k8s]'") from None
    settings = Settings.from_env()
    url = args.redis_url or settings.redis_url
    if not url:
        raise ValueError(
            "give --redis-url (or set BRASS_REDIS_URL): the Valkey whose queues to deploy"
        )
    client: Any = valkey.connect(url)
    default = core.Limits(settings.min_workers, settings.max_workers, settings.target_per_worker)
    scaling = client.hgetall(p.SCALING_KEY)
    queues, skipped = [], []
    for raw_queue, raw_info in sorted(client.hgetall(p.QUEUES_KEY).items()):
        queue = raw_queue.decode()
        info = p.QueueInfo.from_json(raw_info)
        try:
            entry = core.decode_service_hash(
                info.service, client.hgetall(p.service_key(info.service))
            )
            launch = entry.record(info.version).launch
        except Exception:  # the service or version was removed since
            skipped.append((queue, "its service version is gone"))
            continue
        if launch.get("kind") != "image" or not launch.get("image"):
            skipped.append((queue, "loaded from a host path, not an image (brass images build)"))
            continue
        limits, _ = core.limits_for(scaling, info.service, info.version, default)
        queues.append(QueuePlan(queue, str(launch["image"]), limits))
    for queue, why in skipped:
        print(f"skipped {queue}: {why}", file=sys.stderr)
    if not queues:
        raise ValueError("no queue to deploy: call each service once (a call registers its queue)")
    plan = Plan(
        tuple(queues),
        secret=args.secret or os.environ.get("BRASS_K8S_SECRET") or secrets.token_hex(32),
        namespace=args.namespace,
        gateway_image=args.gateway_image,
        valkey_image=args.valkey_image,
        gateways=args.gateways,
        public_calls=args.public_calls,
        datasets_size=args.datasets_size,
        datasets_storage_class=args.datasets_storage_class,
        worker_cpus=settings.worker_cpus,
        worker_memory_mb=settings.worker_memory_mb,
        call_timeout_s=settings.call_timeout_s,
    )
    objects = manifests(plan)
    text = yaml.safe_dump_all(objects, sort_keys=False)
    if args.out is None:
        sys.stdout.write(text)
    else:
        args.out.write_text(text)
        args.out.chmod(0o600)  # its Secrets hold the Valkey passwords
        print(f"{len(queues)} queues, {len(objects)} objects: {args.out} (0600, it holds secrets)")
    return 0
