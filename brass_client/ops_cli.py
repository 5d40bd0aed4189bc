"""Operators' commands of ``brass``: ``scale`` (a service's worker limits), ``status`` (a live
table of queues and workers) and ``logs`` (the recent log of a service's workers)."""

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
