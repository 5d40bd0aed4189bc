"""Brass side by side with BentoML, Ray Serve and Celery (issue 15), one system at a time on
this machine, the same clients for all: the JSON echo and the PR2 right arm's forward
kinematics, each served with 2 workers (replicas), measured by one sequential ``http.client``
(p50, p99) and ``wrk -t2 -c64`` (calls/s); plus the floor of our HTTP layer (a bare Tornado
handler answering itself) and that of a queued call (``bench/floor.py``), in the same run.

    pip install -e ".[bench]"   # or into another virtualenv: --peers-python PATH
    python bench/peers/run.py [--systems brass,bentoml,ray,celery,bare] [--duration-s 10]

The peers run in ``--peers-python`` (default: this interpreter), which needs bentoml, ray[serve],
celery[redis] and pin; they read the PR2's URDF from the ``robots/PR2`` dataset Brass made.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

from echo import latency, throughput  # noqa: E402

from orchestrator.embedded import EmbeddedValkey, free_port  # noqa: E402
from orchestrator.local import LocalCluster  # noqa: E402

ECHO = ROOT / "services" / "echo" / "service.py"
KINEMATICS = ROOT / "services" / "kinematics" / "service.py"
RECIPE = ROOT / "datasets" / "robots" / "recipe.py"
JOINTS = [0.1, 0.2, -0.3, -0.5, 0.4, -0.2, 0.3]
FK_BODY = json.dumps({"manipulator": "rightarm", "joints": JOINTS}).encode()


def _wait_http(url: str, processes: list[subprocess.Popen[bytes]], timeout_s: float = 180) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for process in processes:
            if process.poll() is not None:
                raise RuntimeError(f"{process.args} exited with {process.returncode}")
        try:
            answer = httpx.post(url, content=b'{"value": 1}', timeout=5)
            if answer.status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.5)
    raise RuntimeError(f"{url} did not answer within {timeout_s} s")


@contextmanager
def _processes(*commands: list[str], env: dict[str, str]) -> Iterator[list[subprocess.Popen]]:
    started = [subprocess.Popen(c, cwd=HERE, env=env, start_new_session=True) for c in commands]
    try:
        yield started
    finally:
        for process in started:
            if process.poll() is None:
                os.killpg(process.pid, signal.SIGTERM)
        for process in started:
            try:
                process.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(process.pid, signal.SIGKILL)
                process.wait()


@contextmanager
def brass(env: dict[str, str], tmp: Path) -> Iterator[tuple[int, str, str]]:
    valkey = EmbeddedValkey(persist=False).start()
    cluster = LocalCluster(valkey.url, tmp / "brass")
    try:
        subprocess.run(
            [sys.executable, str(RECIPE), "--url", cluster.url, "--robot", "PR2"],
            env=cluster.client_env,
            check=True,
            capture_output=True,
        )
        echo = cluster.load(ECHO, "bench/Echo")
        kinematics = cluster.load(KINEMATICS, "bench/Kinematics")
        for _ in range(2):
            cluster.worker(echo)
            cluster.worker(kinematics, "robot=robots/PR2@1")
        env["BRASS_PEER_URDF"] = str(
            tmp / "brass" / "datasets" / "robots" / "PR2" / "versions" / "1" / "model"
        )
        fk = f"/services/{kinematics}/forwardKinematics?robot=robots/PR2"
        yield cluster.port, f"/services/{echo}/echo", fk
    finally:
        cluster.close()
        valkey.stop()


@contextmanager
def peer(name: str, python: str, env: dict[str, str]) -> Iterator[tuple[int, str, str]]:
    """Start one peer until the block ends: yields (port, echo path, fk path)."""
    port = free_port()
    if name == "celery":
        valkey = EmbeddedValkey(persist=False).start()
        celery_env = {**env, "BRASS_PEER_REDIS": valkey.url}
        commands = [
            [
                python,
                "-m",
                "celery",
                "-A",
                "celery_service",
                "worker",
                "-c",
                "2",
                "-l",
                "warning",
            ],
            [python, "celery_service.py", str(port)],
        ]
    else:
        valkey = None
        celery_env = env
        commands = {
            "bentoml": [
                [python, "-m", "bentoml", "serve", "bento_service:Peer", "--port", str(port)]
            ],
            "ray": [[python, "ray_service.py", str(port)]],
            # Our own interpreter (uvloop, as the gateway runs), not the peers'.
            "bare": [[sys.executable, "bare_tornado.py", str(port)]],
        }[name]
    try:
        with _processes(*commands, env=celery_env) as started:
            _wait_http(f"http://127.0.0.1:{port}/echo", started)
            yield port, "/echo", "/forwardKinematics"
    finally:
        if valkey is not None:
            valkey.stop()


def measure(port: int, echo: str, fk: str, duration_s: int, calls: int, has_fk: bool) -> dict:
    url = f"http://127.0.0.1:{port}"
    result = {"echo": latency(port, echo, calls), "echo_64": throughput(url + echo, duration_s)}
    if has_fk:
        result["fk"] = latency(port, fk, calls, FK_BODY)
        result["fk_64"] = throughput(url + fk, duration_s, FK_BODY)
    return result


def floor(calls: int) -> dict:
    """``bench/floor.py`` (a queued call with no HTTP) in this run, as a latency row."""
    out = subprocess.run(
        [sys.executable, str(HERE.parent / "floor.py"), "--calls", str(calls)],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    found = re.search(r"p50 ([0-9.]+) ms, p99 ([0-9.]+) ms", out)
    if found is None:
        raise RuntimeError(f"bench/floor.py printed no figures: {out!r}")
    return {"echo": {"p50_ms": float(found.group(1)), "p99_ms": float(found.group(2))}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--systems", default="bare,brass,floor,bentoml,celery,ray")
    parser.add_argument(
        "--peers-python", default=os.environ.get("BRASS_PEERS_PYTHON", sys.executable)
    )
    parser.add_argument("--duration-s", type=int, default=10)
    parser.add_argument("--calls", type=int, default=2000)
    args = parser.parse_args()
    systems = args.systems.split(",")
    env = {k: v for k, v in os.environ.items() if not k.startswith("BRASS_")}
    env["PYTHONPATH"] = str(HERE)
    rows = {}
    with tempfile.TemporaryDirectory(prefix="brass-peers-") as tmp:
        # Brass first: it makes the PR2 dataset whose URDF the peers load.
        with brass(env, Path(tmp)) as (port, echo, fk):
            if "brass" in systems:
                rows["Brass"] = measure(port, echo, fk, args.duration_s, args.calls, True)
        if "floor" in systems:  # next to Brass's, as the VM's speed drifts
            rows["floor (queued, no HTTP)"] = floor(args.calls)
        for name in [s for s in systems if s not in ("brass", "floor")]:
            print(f"starting {name} ...", file=sys.stderr, flush=True)
            with peer(name, args.peers_python, env) as (port, echo, fk):
                rows[name] = measure(port, echo, fk, args.duration_s, args.calls, name != "bare")
    print("| system | echo p50 | echo p99 | echo calls/s @ 64 | FK p50 | FK calls/s @ 64 |")
    print("|---|---|---|---|---|---|")
    for name, r in rows.items():
        fk_cells = (
            f"{r['fk']['p50_ms']:.2f} ms | {r['fk_64']['calls_per_s']:,.0f}"
            if "fk" in r
            else "— | —"
        )
        rate = f"{r['echo_64']['calls_per_s']:,.0f}" if "echo_64" in r else "—"
        errors = sum(r[k]["non_2xx"] for k in ("echo_64", "fk_64") if k in r)
        print(
            f"| {name} | {r['echo']['p50_ms']:.2f} ms | {r['echo']['p99_ms']:.2f} ms | "
            f"{rate} | {fk_cells} |" + (f" {errors} errors" if errors else "")
        )
    print(json.dumps(rows), file=sys.stderr)


if __name__ == "__main__":
    main()
