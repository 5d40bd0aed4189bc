"""Several gateway processes on one port (BRASS_GATEWAY_PROCESSES, SO_REUSEPORT): connections
spread over them, a process that dies is started again, SIGTERM stops them all."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from brass.settings import Settings, SettingsError
from tests.conftest import ECHO, Cluster, wait_for


def _children(pid: int) -> set[int]:
    found = set()
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                found.add(int(entry.name))
    return found


def _answering_pid(url: str) -> int:
    with httpx.Client() as client:  # a fresh connection each time
        text = client.get(f"{url}/metrics").text
    match = re.search(r'brass_gateway_info\{pid="(\d+)"\}', text)
    assert match, text[:500]
    return int(match.group(1))


def _echo(url: str, service: str, value: int) -> int:
    with httpx.Client() as client:  # a fresh connection each time
        response = client.post(f"{url}/services/{service}/echo", json={"value": value})
    assert response.status_code == 200, response.text
    return int(response.json()["value"])


def test_gateway_processes_share_the_port_and_are_supervised(valkey, tmp_path):
    cluster = Cluster(valkey, tmp_path / "data", gateway_processes=2)
    try:
        service = cluster.load(ECHO)
        cluster.worker(service)
        children = _children(cluster.gateway.pid)
        assert len(children) == 2
        seen = {_answering_pid(cluster.url) for _ in range(40)}
        assert seen == children  # the kernel spreads fresh connections over both
        for i in range(20):
            assert _echo(cluster.url, service, i) == i
        # One dies (its own connections with it): the supervisor starts another, and new
        # connections are answered all along.
        victim = min(children)
        os.kill(victim, signal.SIGKILL)
        for i in range(10):
            assert _echo(cluster.url, service, i) == i
        wait_for(lambda: len(_children(cluster.gateway.pid) - {victim}) == 2, what="a new one")
        assert len({_answering_pid(cluster.url) for _ in range(40)}) == 2
    finally:
        before = _children(cluster.gateway.pid)
        cluster.close()  # SIGTERM to the supervisor
    wait_for(lambda: not any(Path(f"/proc/{pid}").exists() for pid in before), what="exit")


def test_bad_process_counts_are_refused_by_name(valkey):
    with pytest.raises(SettingsError, match="BRASS_GATEWAY_PROCESSES"):
        Settings(gateway_processes=0)
    env = {k: v for k, v in os.environ.items() if not k.startswith("BRASS_")} | {
        "BRASS_REDIS_URL": valkey.url,
        "BRASS_PORT": "0",
        "BRASS_GATEWAY_PROCESSES": "2",
    }
    done = subprocess.run(
        [sys.executable, "-m", "brass_server"], env=env, capture_output=True, timeout=60
    )
    assert done.returncode == 2 and b"fixed port" in done.stderr


def test_a_call_slot_is_read_whole_and_a_new_writer_goes_on_from_the_last():
    """The service process writes its call to shared memory, the supervisor reads it; a
    service process started after another goes on from its sequence number (a reader that
    saw the old number mid-write must not take a torn text for a whole one)."""
    import multiprocessing

    from brass_worker.queue import CallRef
    from brass_worker.slot import CallSlot

    ctx = multiprocessing.get_context("fork")
    slot = CallSlot(ctx)
    call = CallRef("1-0", "abc", "echo", "brass:r", 2, False)

    def serve() -> None:  # 50 calls, then one left running
        for _ in range(50):
            slot.begin(call, 99)
            slot.end()
        slot.begin(call, 123)

    for _ in range(2):  # one service process, then the next
        process = ctx.Process(target=serve)
        process.start()
        process.join(30)
        assert process.exitcode == 0
    running = slot.read()
    assert running is not None
    assert (running.call_id, running.entry_id, running.deadline_ms) == ("abc", "1-0", 123)
    assert running.attempt == 2 and not running.is_async
    assert slot._seq.value == 2 * (50 * 4 + 2)  # each begin and each end adds 2
