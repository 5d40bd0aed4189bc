"""The gateway's CPU work per call, as instructions: a figure that does not swing with the VM.

    python bench/gateway_instructions.py [--calls 300]

Runs a gateway under ``valgrind --tool=callgrind`` (instrumentation off until the warm-up is
done), a real Valkey and one ``example/Echo`` worker, sends sequential JSON ``echo`` calls as
``bench/echo.py`` does, and prints the instructions the gateway process ran per call (user
space only: the kernel's share of system calls is not counted). Timings on our VM move by 30%
from one minute to the next; this count repeats to within 1%, so two versions of the gateway
can be compared one after the other. Needs valgrind (``apt-get install valgrind``).
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.echo import ECHO, latency
from orchestrator.embedded import EmbeddedValkey
from orchestrator.local import LocalCluster

#: Starting Python under valgrind takes a while: how long the gateway may take to answer.
STARTUP_S = 300


def _collected(out: str) -> int:
    total = 0
    for path in Path(out).parent.glob(Path(out).name + "*"):
        for line in path.read_text().splitlines():
            if line.startswith(("summary:", "totals:")):
                total = max(total, int(line.split()[1]))
    return total


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--calls", type=int, default=300)
    args = parser.parse_args()
    if shutil.which("valgrind") is None or shutil.which("callgrind_control") is None:
        raise SystemExit("valgrind is not installed: apt-get install valgrind")
    scratch = Path(tempfile.mkdtemp(prefix="brass-instructions-"))
    out = str(scratch / "callgrind.out")
    valkey = EmbeddedValkey(persist=False).start()
    cluster = LocalCluster(
        valkey.url,
        scratch / "data",
        # instrumentation off until the warm-up is done
        gateway_wrapper=["valgrind", "--tool=callgrind", "--instr-atstart=no",
                         f"--callgrind-out-file={out}"],
        gateway_startup_s=STARTUP_S,
    )  # fmt: skip
    try:
        service = cluster.load(ECHO, "bench/Echo")
        cluster.worker(service)
        path, pid = f"/services/{service}/echo", str(cluster.gateway.pid)
        latency(cluster.port, path, 100)  # warm-up (and 200 more inside latency())
        subprocess.run(["callgrind_control", "-i", "on", pid], capture_output=True, check=True)
        measured = latency(cluster.port, path, max(args.calls - 200, 1))
        subprocess.run(["callgrind_control", "-i", "off", pid], capture_output=True, check=True)
        subprocess.run(["callgrind_control", "-d", pid], capture_output=True, check=True)
        time.sleep(1)
        calls = max(args.calls - 200, 1) + 200
        total = _collected(out)
    finally:
        cluster.close()
        valkey.stop()
        shutil.rmtree(scratch, ignore_errors=True)
    print(
        f"gateway instructions per echo call: {total / calls:,.0f} "
        f"({calls} calls; p50 under valgrind {measured['p50_ms']:.1f} ms)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
