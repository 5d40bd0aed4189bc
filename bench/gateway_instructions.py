"""The CPU work per call of each process on the call path, as instructions: a figure that does
not swing with the VM.

    python bench/gateway_instructions.py [--calls 300] [--of gateway|service|floor]

Runs one process under ``valgrind --tool=callgrind`` (instrumentation off until the warm-up is
done) beside a real Valkey and the rest of its stack, sends sequential JSON ``echo`` calls as
``bench/echo.py`` does, and prints the instructions that process ran per call (user space
only: the kernel's share of system calls is not counted):

- ``gateway`` (the default): Brass's gateway, with one ``example/Echo`` worker;
- ``service``: that worker's service process (the process that reads the queue, runs the
  method and stores the result), behind a gateway;
- ``floor``: ``bench/floor.py``'s HTTP floor, the same call path without Brass: its bare
  Tornado delegate, then its bare consumer, each measured in a run of its own.

Timings on our VM move by 30% from one minute to the next; these counts repeat to within 1%, so
two versions can be compared one after the other. Needs valgrind (``apt-get install valgrind``).
"""

from __future__ import annotations

import argparse
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import redis

from bench.echo import ECHO, latency
from orchestrator.embedded import EmbeddedValkey
from orchestrator.local import LocalCluster

ROOT = Path(__file__).resolve().parent.parent
#: Starting Python under valgrind takes a while: how long a process may take to come up.
STARTUP_S = 300


def _collected(out: str) -> int:
    total = 0
    for path in Path(out).parent.glob(Path(out).name + "*"):
        for line in path.read_text().splitlines():
            if line.startswith(("summary:", "totals:")):
                total = max(total, int(line.split()[1]))
    return total


def _callgrind(out: str, *, children: bool = False) -> list[str]:
    flags = ["--trace-children=yes"] if children else []
    return ["valgrind", "--tool=callgrind", "--instr-atstart=no", *flags,
            f"--callgrind-out-file={out}"]  # fmt: skip


def _counted(pid: int, out: str, calls: int, send: Callable[[int], Any]) -> int:
    """Instructions per call of process ``pid`` while ``send(calls)`` runs."""
    subprocess.run(["callgrind_control", "-i", "on", str(pid)], capture_output=True, check=True)
    send(calls)
    subprocess.run(["callgrind_control", "-i", "off", str(pid)], capture_output=True, check=True)
    subprocess.run(["callgrind_control", "-d", str(pid)], capture_output=True, check=True)
    time.sleep(1)
    return round(_collected(out) / calls)


def _brass(of: str, calls: int, scratch: Path) -> int:
    out = str(scratch / "callgrind.out")
    valkey = EmbeddedValkey(persist=False).start()
    on_gateway = of == "gateway"
    cluster = LocalCluster(
        valkey.url,
        scratch / "data",
        gateway_wrapper=_callgrind(out) if on_gateway else (),
        gateway_startup_s=STARTUP_S,
    )
    try:
        service = cluster.load(ECHO, "bench/Echo")
        if on_gateway:
            cluster.worker(service)
            pid = cluster.gateway.pid
        else:  # the supervisor forks the service process: valgrind follows it
            supervisor = cluster.worker(
                service, wrapper=_callgrind(f"{out}.%p", children=True), startup_s=STARTUP_S
            )
            found = subprocess.run(
                ["pgrep", "-P", str(supervisor.pid)], capture_output=True, text=True, check=True
            )
            pid = int(found.stdout.split()[-1])
            out = f"{out}.{pid}"
        path = f"/services/{service}/echo"
        latency(cluster.port, path, 100)  # warm-up (and 200 more inside latency())
        # latency() sends 200 warm-up calls of its own before the ones it times: all counted
        return _counted(pid, out, calls, lambda n: latency(cluster.port, path, n - 200))
    finally:
        cluster.close()
        valkey.stop()


#: The HTTP floor's two processes, run as ``python -c`` (so valgrind can run one of them).
_FRONT = (
    "import sys; sys.path.insert(0, {root!r}); from bench import floor; "
    "from bench.gateway_instructions import _Ready; floor.http_front({url!r}, {port}, _Ready())"
)
_CONSUMER = (
    "import sys; sys.path.insert(0, {root!r}); from bench import floor; floor.consumer({url!r})"
)


class _Ready:
    def set(self) -> None:
        print("ready", flush=True)


def _floor(calls: int, scratch: Path) -> tuple[int, int]:
    """The HTTP floor's delegate and consumer, each under callgrind in a run of its own."""
    from bench import floor

    counts = []
    for part in ("front", "consumer"):
        out = str(scratch / f"{part}.out")
        valkey = EmbeddedValkey(persist=False).start()
        children: list[Any] = []
        try:
            r = redis.Redis.from_url(valkey.url)
            r.xgroup_create(floor.STREAM, floor.GROUP, id="0", mkstream=True)
            r.close()
            with socket.socket() as probe:
                probe.bind(("127.0.0.1", 0))
                port = probe.getsockname()[1]
            for name, code in (("front", _FRONT), ("consumer", _CONSUMER)):
                command = [
                    sys.executable,
                    "-c",
                    code.format(root=str(ROOT), url=valkey.url, port=port),
                ]
                if name == part:
                    command = [*_callgrind(out), *command]
                child = subprocess.Popen(
                    command, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True
                )
                children.append(child)
                if name == "front":
                    assert child.stdout is not None
                    if not child.stdout.readline().startswith("ready"):
                        raise SystemExit("the HTTP floor's server did not start")
            measured = children[0 if part == "front" else 1]
            connection = floor.HttpClient(port, "/floor")
            time.sleep(1)  # the consumer, under valgrind, is reading by now
            connection.block(300)  # warm-up
            counts.append(_counted(measured.pid, out, calls, connection.block))
            connection.close()
        finally:
            for child in children:
                child.terminate()
                child.wait(30)
            valkey.stop()
    return counts[0], counts[1]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--calls", type=int, default=300)
    parser.add_argument("--of", choices=("gateway", "service", "floor"), default="gateway")
    args = parser.parse_args()
    if args.calls < 201:
        parser.error("--calls must be at least 201 (bench.echo.latency warms up with 200 of them)")
    if shutil.which("valgrind") is None or shutil.which("callgrind_control") is None:
        raise SystemExit("valgrind is not installed: apt-get install valgrind")
    scratch = Path(tempfile.mkdtemp(prefix="brass-instructions-"))
    try:
        if args.of == "floor":
            front, consumer = _floor(args.calls, scratch)
            print(f"HTTP floor instructions per call: delegate {front:,}, consumer {consumer:,}")
        else:
            count = _brass(args.of, args.calls, scratch)
            print(f"{args.of} instructions per echo call: {count:,} ({args.calls} calls)")
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
