"""Sentinel failover: the time from killing Valkey's primary to calls answered again.

    python bench/failover.py [--kills 5] [--down-after-ms 1000]

Starts a primary, one replica and three Sentinels (``valkey-server`` on loopback ports), a
gateway, and the orchestrator (process backend, in a thread) keeping two Echo workers, all on
the Sentinel URL. The orchestrator makes the Valkey users on every server, and again on a
server that restarted without them. Two callers run throughout: one makes
synchronous calls back to back, one asynchronous calls. Each round kills the primary
(SIGKILL), times how long until a synchronous call is answered again, then starts the killed
server again (Sentinel makes it the new primary's replica) and waits for it to catch up.

Sentinel declares a primary down after ``--down-after-ms`` without an answer (its own
default is 30 s; 1 s here, as a deployment that wants fast failover sets it), so the figure
is that plus the election and every client finding the new primary. At the end every
asynchronous call that was given an id is read back: the count that is not done is printed
and must be 0.
"""

from __future__ import annotations

import argparse
import secrets
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import redis

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from brass.settings import Settings  # noqa: E402
from orchestrator.control import Orchestrator  # noqa: E402
from orchestrator.embedded import EmbeddedSentinels  # noqa: E402
from orchestrator.local import LocalCluster  # noqa: E402
from orchestrator.process import ProcessBackend  # noqa: E402

ECHO = ROOT / "services" / "echo" / "service.py"


class Callers:
    def __init__(self, url: str, service: str) -> None:
        self.url, self.service = url, service
        self.answered: list[float] = []  # when each synchronous call was answered (200)
        self.failed = 0  # synchronous calls answered with an error (503 while Valkey is away)
        self.accepted: list[tuple[int, str]] = []
        self.stop = threading.Event()
        self.threads = [
            threading.Thread(target=self._sync),
            threading.Thread(target=self._async),
        ]
        for thread in self.threads:
            thread.start()

    def _sync(self) -> None:
        with httpx.Client(base_url=self.url, timeout=60) as client:
            while not self.stop.is_set():
                try:
                    answer = client.post(f"/services/{self.service}/echo", json={"value": 1})
                except httpx.HTTPError:
                    answer = None
                if answer is not None and answer.status_code == 200:
                    self.answered.append(time.monotonic())
                else:
                    self.failed += 1
                    time.sleep(0.01)

    def _async(self) -> None:
        with httpx.Client(base_url=self.url, timeout=60) as client:
            i = 0
            while not self.stop.is_set():
                i += 1
                try:
                    answer = client.post(
                        f"/services/{self.service}/echo", json={"value": i}, params={"async": "1"}
                    )
                    if answer.status_code == 202:
                        self.accepted.append((i, answer.json()["call_id"]))
                except httpx.HTTPError:
                    pass
                time.sleep(0.02)

    def answered_after(self, moment: float) -> float | None:
        later = [t for t in list(self.answered) if t > moment]
        return later[0] if later else None

    def close(self) -> None:
        self.stop.set()
        for thread in self.threads:
            thread.join(90)

    def lost(self) -> int:
        missing = 0
        with httpx.Client(base_url=self.url, timeout=60) as client:
            for i, call_id in self.accepted:
                deadline = time.monotonic() + 30
                while True:
                    got = client.get(f"/calls/{call_id}", params={"wait_s": 5}).json()
                    if got.get("status") == "done" and got.get("outputs") == {"value": i}:
                        break
                    if time.monotonic() > deadline:
                        missing += 1
                        print(f"  not done: {call_id} {got}")
                        break
        return missing


def in_sync(url: str, timeout_s: float = 60) -> None:
    """Wait until the server at ``url`` is a replica whose link to its primary is up."""
    client = redis.Redis.from_url(url)
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            info = client.info("replication")
            if info.get("role") == "slave" and info.get("master_link_status") == "up":
                return
            time.sleep(0.1)
        raise SystemExit(f"the restarted server did not become a replica in {timeout_s} s")
    finally:
        client.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kills", type=int, default=5)
    parser.add_argument("--down-after-ms", type=int, default=1000)
    args = parser.parse_args()
    root = Path(tempfile.mkdtemp(prefix="brass-failover-"))
    ha = EmbeddedSentinels(
        root / "valkey", password=secrets.token_hex(8), down_after_ms=args.down_after_ms
    ).start()
    cluster = LocalCluster(ha.url, root / "data", queue_wait_s=10, lease_ms=3000)
    settings = Settings.from_env({}, redis_url=ha.url, data_dir=root / "data", lease_ms=3000)
    orchestrator = Orchestrator(settings, ProcessBackend(settings))
    orchestrator.users.gateway()
    stop = threading.Event()
    loop = threading.Thread(target=orchestrator.run, args=(stop,))
    loop.start()
    callers = None
    try:
        service = cluster.load(ECHO, "bench/Echo")
        headers = {"Authorization": f"Bearer {cluster.admin_key}"}
        httpx.put(
            f"{cluster.url}/services/bench/Echo/_scaling",
            json={"min": 2, "max": 2},
            headers=headers,
        ).raise_for_status()
        while sum(w.ready for q in list(orchestrator.queues.values()) for w in q.workers) < 2:
            time.sleep(0.1)
        callers = Callers(cluster.url, service)
        time.sleep(2)
        gaps = []
        for round_ in range(args.kills):
            primary = ha.server_at(ha.primary_address()[1])
            killed_at = time.monotonic()
            primary.kill()
            deadline = killed_at + 60
            promoted = None
            while (back := callers.answered_after(killed_at + 0.05)) is None:
                if promoted is None and ha.primary_address()[1] != primary.port:
                    promoted = time.monotonic() - killed_at
                if time.monotonic() > deadline:
                    raise SystemExit("no call was answered within 60 s of the kill")
                time.sleep(0.01)
            gaps.append(back - killed_at)
            print(
                f"kill {round_ + 1}: replica promoted after {promoted or 0:.2f} s, calls "
                f"answered again after {gaps[-1]:.2f} s",
                flush=True,
            )
            primary.start()  # Sentinel makes it a replica of the new primary: wait for that
            in_sync(primary.url)
            time.sleep(1)
        callers.close()
        lost = callers.lost()
        print(
            f"failover (down-after {args.down_after_ms} ms): median "
            f"{statistics.median(gaps):.2f} s, worst {max(gaps):.2f} s over {len(gaps)} kills; "
            f"{len(callers.answered)} synchronous calls answered, {callers.failed} refused "
            f"while Valkey was away; {len(callers.accepted)} asynchronous calls accepted, "
            f"{lost} lost"
        )
    finally:
        if callers is not None:
            callers.close()
        stop.set()
        loop.join(60)
        cluster.close()
        ha.stop()


if __name__ == "__main__":
    main()
