"""Autoscaling figures of the orchestrator with the process backend (issue 10):

- zero workers -> first result (a cold queue's first call), and a service that cannot start ->
  its first 502;
- a burst of 40 x ``sleep(1.0)`` into an idle queue with max 8: total time and effective
  parallelism; 200 x ``sleep(0.2)``: time to reach the maximum, total time against a fixed,
  warm pool of the same size;
- Valkey SIGKILLed (``brass up``'s restart of it): time until calls are answered again;
- ``--trace``: worker-seconds over a bursty 10-minute trace against a fixed pool (takes 10
  minutes per policy measured).

    python bench/autoscaling.py [--trace] [--trace-minutes 10]
"""

from __future__ import annotations

import argparse
import random
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from orchestrator.system import LocalSystem  # noqa: E402
from orchestrator.up import watch_children  # noqa: E402

ECHO = ROOT / "services" / "echo" / "service.py"
BROKEN = ROOT / "tests" / "services" / "broken" / "service.py"


class System(LocalSystem):
    """``LocalSystem`` with an HTTP client, and helpers for the figures."""

    def __init__(self, root: Path, persist: bool = False, **settings: Any) -> None:
        super().__init__(root, persist=persist, **settings)
        self.http = httpx.Client(base_url=self.cluster.url, timeout=120, headers=self.headers)

    def load(self, target: Path, **limits: int) -> str:
        service = self.cluster.load(target)
        if limits:
            name = service.split("@")[0]
            self.http.put(f"/services/{name}/_scaling", json=limits).raise_for_status()
        return service

    def count(self) -> int:
        """Worker processes alive now."""
        return len(self.backend.list())

    def latencies(self, service: str, n: int, seconds: float) -> list[float]:
        timed = self.burst(service, n, seconds)
        for answer, _ in timed:
            answer.raise_for_status()
        return [took for _, took in timed]

    def wait_workers(self, count: int, timeout_s: float = 600) -> None:
        deadline = time.monotonic() + timeout_s
        while self.count() != count:
            if time.monotonic() > deadline:
                raise TimeoutError(f"{self.count()} workers, not {count}")
            time.sleep(0.05)

    def close(self) -> None:
        self.http.close()
        super().close()


def cold_starts(root: Path) -> dict[str, Any]:
    s = System(root / "cold", downscale_delay_s=0.3, idle_to_zero_s=0.5)
    try:
        echo = s.load(ECHO)
        firsts = []
        for _ in range(5):
            s.wait_workers(0)
            began = time.perf_counter()
            s.http.post(f"/services/{echo}/echo", json={"value": 1}).raise_for_status()
            firsts.append(time.perf_counter() - began)
        broken = s.load(BROKEN)
        began = time.perf_counter()
        answer = s.http.post(f"/services/{broken}/echo", json={"value": 1})
        first_502 = time.perf_counter() - began
        assert answer.status_code == 502, answer.text
        known = []
        for _ in range(20):
            began = time.perf_counter()
            assert s.http.post(f"/services/{broken}/echo", json={"value": 1}).status_code == 502
            known.append(time.perf_counter() - began)
        return {
            "zero -> first result, s (5 runs)": [round(x, 2) for x in firsts],
            "cannot start: first call's 502, s": round(first_502, 2),
            "cannot start: later 502s, p50 ms": round(statistics.median(known) * 1000, 2),
        }
    finally:
        s.close()


def bursts(root: Path) -> dict[str, Any]:
    out: dict[str, Any] = {}
    s = System(root / "burst", max_workers=8, downscale_delay_s=2, idle_to_zero_s=3)
    try:
        echo = s.load(ECHO)
        began = time.perf_counter()
        s.latencies(echo, 40, 1.0)
        took = time.perf_counter() - began
        out["40 x sleep(1.0), max 8, from zero: total s"] = round(took, 2)
        out["  effective parallelism"] = round(40 / took, 1)
        s.wait_workers(0, 120)
        reached: list[float] = []
        began = time.perf_counter()

        def watch() -> None:
            while not reached and time.perf_counter() - began < 60:
                if s.count() >= 8:
                    reached.append(time.perf_counter() - began)
                time.sleep(0.01)

        watcher = threading.Thread(target=watch)
        watcher.start()
        latencies = s.latencies(echo, 200, 0.2)
        took = time.perf_counter() - began
        watcher.join()
        out["200 x sleep(0.2), from zero: time to max (8), s"] = round(reached[0], 2)
        out["  total s"] = round(took, 2)
        out["  p50 / max latency, s"] = [
            round(statistics.median(latencies), 2),
            round(max(latencies), 2),
        ]
    finally:
        s.close()
    fixed = System(root / "fixed", min_workers=8, max_workers=8)
    try:
        echo = fixed.load(ECHO)
        fixed.wait_workers(8)
        time.sleep(2)  # every worker ready
        began = time.perf_counter()
        fixed.latencies(echo, 200, 0.2)
        out["  same on a warm fixed pool of 8, total s"] = round(time.perf_counter() - began, 2)
    finally:
        fixed.close()
    return out


def valkey_restarts(root: Path) -> dict[str, Any]:
    s = System(root / "restart", persist=True, min_workers=2, max_workers=2)
    stop, hold = threading.Event(), threading.Event()

    def watch() -> None:
        watch_children(stop, s.cluster.gateway, s.valkey)
        hold.wait(600)  # the restarted Valkey dies with the thread that started it

    watcher = threading.Thread(target=watch)
    watcher.start()
    times = []
    try:
        echo = s.load(ECHO)
        s.wait_workers(2)
        time.sleep(2)
        for _ in range(3):
            assert s.valkey.process is not None
            s.valkey.process.kill()
            began = time.perf_counter()
            while True:
                try:
                    answer = s.http.post(f"/services/{echo}/echo", json={"value": 1}, timeout=5)
                    if answer.status_code == 200:
                        break
                except httpx.HTTPError:
                    pass
                time.sleep(0.02)
            times.append(round(time.perf_counter() - began, 2))
            time.sleep(2)
    finally:
        stop.set()
        s.close()
        hold.set()
        watcher.join(5)
    return {"Valkey SIGKILLed -> calls answered again, s (3 runs)": times}


def trace(root: Path, minutes: float, **policy: Any) -> dict[str, Any]:
    """A bursty trace: every 20-90 s a burst of 10-80 x sleep(0.5), nothing between."""
    s = System(root / f"trace-{len(policy)}", max_workers=8, **policy)
    rng = random.Random(7)
    samples: list[int] = []
    latencies: list[float] = []
    ending = threading.Event()

    def sample() -> None:
        while not ending.is_set():
            samples.append(s.count())
            time.sleep(0.1)

    try:
        echo = s.load(ECHO)
        sampler = threading.Thread(target=sample)
        began = time.monotonic()
        sampler.start()
        while time.monotonic() - began < minutes * 60:
            latencies += s.latencies(echo, rng.randint(10, 80), 0.5)
            time.sleep(min(rng.uniform(20, 90), max(minutes * 60 - (time.monotonic() - began), 0)))
        ending.set()
        sampler.join()
        elapsed = time.monotonic() - began
        used = sum(samples) * 0.1
        return {
            "policy": policy or "defaults",
            "trace s": round(elapsed),
            "calls": len(latencies),
            "worker-seconds": round(used),
            "fixed pool of 8, worker-seconds": round(8 * elapsed),
            "saving": f"{1 - used / (8 * elapsed):.0%}",
            "latency p50 / p95 / max, s": [
                round(statistics.median(latencies), 2),
                round(statistics.quantiles(latencies, n=20)[18], 2),
                round(max(latencies), 2),
            ],
        }
    finally:
        ending.set()
        s.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trace", action="store_true", help="also run the 10-minute traces")
    parser.add_argument("--trace-minutes", type=float, default=10.0)
    parser.add_argument("--only-trace", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        results: dict[str, Any] = {}
        if not args.only_trace:
            for part in (cold_starts, bursts, valkey_restarts):
                results.update(part(root))
                for key, value in results.items():
                    print(f"{key}: {value}", flush=True)
                results.clear()
        if args.trace or args.only_trace:
            for policy in ({}, {"idle_to_zero_s": 30.0}):
                print(trace(root, args.trace_minutes, **policy), flush=True)


if __name__ == "__main__":
    main()
