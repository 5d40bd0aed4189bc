"""Valkey beyond one server (issue 17, item 3): a Cluster of three primaries, and a primary
killed under load with Sentinel promoting its replica. Real ``valkey-server`` processes on
loopback ports (Sentinels too), a real gateway and real workers, under the orchestrator."""

from __future__ import annotations

import asyncio
import secrets
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import redis

from brass import protocol as p
from brass import valkey
from brass.link import PooledSyncLink, _runs
from brass.settings import Settings
from orchestrator.acl import AclUsers
from orchestrator.control import Orchestrator
from orchestrator.embedded import EmbeddedCluster, EmbeddedSentinels
from orchestrator.process import ProcessBackend
from tests.conftest import ECHO, Cluster, wait_for


class _System:
    """A gateway, and the orchestrator over the process backend (in a thread), on ``ha``."""

    def __init__(self, ha: Any, root: Path) -> None:
        self.gateway = Cluster(ha, root / "data", queue_wait_s=10, call_timeout_s=30)
        self.settings = Settings.from_env(
            {}, redis_url=ha.url, data_dir=root / "data", lease_ms=1500, max_workers=2
        )
        self.orchestrator = Orchestrator(self.settings, ProcessBackend(self.settings))
        self.orchestrator.users.gateway()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.orchestrator.run, args=(self.stop,))
        self.thread.start()
        self.service = self.gateway.load(ECHO)
        self.headers = {"Authorization": f"Bearer {self.gateway.admin_key}"}
        scaled = self.gateway.http.put(
            f"/services/{self.service.split('@')[0]}/_scaling",
            json={"min": 2, "max": 2},
            headers=self.headers,
        )
        assert scaled.status_code == 200, scaled.text
        wait_for(
            lambda: len([w for s in self.orchestrator.queues.values() for w in s.workers
                         if w.ready]) >= 2,
            timeout_s=60,
            what="two ready workers",
        )  # fmt: skip

    def close(self) -> None:
        self.stop.set()
        self.thread.join(60)
        self.gateway.close()


@pytest.fixture(scope="module")
def cluster_system(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Any, _System]]:
    root = tmp_path_factory.mktemp("valkey-cluster")
    yield from _running(EmbeddedCluster(root / "valkey", primaries=3, password=_password()), root)


def _password() -> str:
    return secrets.token_hex(8)


def _running(ha: Any, root: Path) -> Iterator[tuple[Any, _System]]:
    """``ha`` started, and a system on it, both stopped after."""
    ha.start()
    try:
        system = _System(ha, root)
        try:
            yield ha, system
        finally:
            system.close()
    finally:
        ha.stop()


def test_a_cluster_of_three_primaries_serves_a_burst_of_calls(
    cluster_system: tuple[Any, _System],
):
    ha, system = cluster_system
    url = system.gateway.url

    async def burst() -> list[httpx.Response]:
        async with httpx.AsyncClient(base_url=url, timeout=60) as client:
            sync = [
                client.post(f"/services/{system.service}/echo", json={"value": i})
                for i in range(60)
            ]
            later = [
                client.post(
                    f"/services/{system.service}/echo", json={"value": -i}, params={"async": "1"}
                )
                for i in range(1, 21)
            ]
            return list(await asyncio.gather(*sync, *later))

    answers = asyncio.run(burst())
    for i, answer in enumerate(answers[:60]):
        assert answer.status_code == 200, answer.text
        assert answer.json() == {"value": i}
    for i, answer in enumerate(answers[60:], start=1):
        assert answer.status_code == 202, answer.text
        call_id = answer.json()["call_id"]
        done = system.gateway.http.get(f"/calls/{call_id}", params={"wait_s": 10}).json()
        assert done["status"] == "done" and done["outputs"] == {"value": -i}

    # The keys spread over the three primaries, and one call's keys share a node.
    nodes = [redis.Redis.from_url(s.url) for s in ha.servers]
    whole = valkey.connect(ha.url)
    try:
        assert all(node.dbsize() > 0 for node in nodes)
        keys = [p.call_key(call_id), p.result_key(call_id)]
        assert whole.exists(*keys[:1]) and whole.exists(*keys[1:])
        assert len({whole.get_node_from_key(k).name for k in keys}) == 1
        # Every node has the workers' ACL user, not only the one its commands reached first.
        for node in nodes:
            users = {u.decode() for u in node.execute_command("ACL", "USERS")}
            assert p.GATEWAY_USER in users and any(u.startswith("brass-w-") for u in users)
    finally:
        whole.close()
        for node in nodes:
            node.close()


def test_a_batch_on_a_cluster_goes_in_order_in_runs_per_node_with_raw_replies(
    cluster_system: tuple[Any, _System],
):
    ha, _ = cluster_system
    link = PooledSyncLink(ha.url)
    try:
        record, stream = p.call_key("runs-test"), p.queue_stream("tests/Runs@1")
        batch = [
            ("HSET", record, "status", "queued"),
            ("EXPIRE", record, 60),
            ("XADD", stream, "*", "e", "x"),
            ("HGET", record, "status"),
        ]
        nodes = {link.redis.get_node_from_key(k).name for k in (record, stream)}
        runs = _runs(link.redis, batch)
        assert [c for run in runs for c in run] == batch  # nothing reordered
        assert len(runs) == (3 if len(nodes) == 2 else 1)
        replies = link.execute(batch)
        assert replies[0] == 1 and replies[1] == 1 and replies[3] == b"queued"
        read = link.execute([("XREAD", "COUNT", 1, "STREAMS", stream, "0")])[0]
        assert read == [[stream.encode(), [[replies[2], [b"e", b"x"]]]]]  # as RESP2 sends it
    finally:
        link.close()


def test_a_cluster_url_that_is_wrong_is_refused_by_name():
    with pytest.raises(ValueError, match=r"BRASS_REDIS_URL: .*'b:x' is not host:port"):
        Settings(redis_url="redis+cluster://a:1,b:x")
    with pytest.raises(ValueError, match="name the primary"):
        Settings(redis_url="redis+sentinel://127.0.0.1:26379")
    with pytest.raises(ValueError, match="waiting for replicas is not supported on a Cluster"):
        Settings(redis_url="redis+cluster://a:1", replica_acks=1)
    with pytest.raises(ValueError, match="BRASS_REPLICA_ACKS=-2: must be -1"):
        Settings(replica_acks=-2)
    # Messages hide the password and the options (a Sentinel password may be one).
    with pytest.raises(ValueError, match="name the primary") as refused:
        Settings(redis_url="redis+sentinel://u:secret@a:1?sentinel_password=other")
    assert "secret" not in str(refused.value) and "other" not in str(refused.value)
    assert Settings(redis_url="redis+sentinel://a:1/m").wanted_replica_acks() == 1
    assert Settings(redis_url="redis://a:1").wanted_replica_acks() == 0
    assert valkey.with_user("redis+sentinel://x:y@a:1,b:2/m", "u", "p/q") == (
        "redis+sentinel://u:p%2Fq@a:1,b:2/m"
    )


def test_a_cluster_node_down_is_503_not_500_and_gets_its_users_back(tmp_path: Path):
    ha = EmbeddedCluster(tmp_path / "valkey", primaries=3, password=_password()).start()
    gateway = None
    try:
        gateway = Cluster(ha, tmp_path / "data")
        admin = valkey.connect(ha.url)
        users = AclUsers(admin, ha.url)
        users.gateway()
        ids = [f"{i:024x}" for i in range(12)]  # call ids whose keys spread over the nodes

        def answers() -> list[httpx.Response]:
            # At once: redis-py's Cluster client retries a node that is down for seconds.
            async def every() -> list[httpx.Response]:
                async with httpx.AsyncClient(base_url=gateway.url, timeout=60) as client:
                    return list(await asyncio.gather(*(client.get(f"/calls/{i}") for i in ids)))

            return asyncio.run(every())

        assert {a.status_code for a in answers()} == {404}
        users.identity()
        down = ha.servers[2]
        down.kill()
        # A server the last look found there, but out of reach now: restoring is not done.
        assert not users.restore()
        assert "=away" in users.identity()
        assert users.restore()  # only a server known to be away skipped: done

        # Calls on the node that is down, then (CLUSTERDOWN) on every node, are refused as
        # "Valkey is away", with a retry time: never an internal error.
        def refused() -> bool:
            seen = answers()
            for answer in seen:
                assert answer.status_code in (404, 503), answer.text
                if answer.status_code == 503:
                    assert answer.headers["Retry-After"] == "1"
                    assert answer.json()["error"]["type"], answer.text
            return all(a.status_code == 503 for a in seen)

        wait_for(refused, timeout_s=30, what="every call refused while the cluster is down")

        # Back (its node file kept its slots), without users: made again once it is seen.
        before = users.identity()
        down.start()
        wait_for(lambda: users.identity() != before, timeout_s=10, what="the node seen back")
        assert users.restore()
        node = redis.Redis.from_url(down.url)
        try:
            assert p.GATEWAY_USER.encode() in node.execute_command("ACL", "USERS")
        finally:
            node.close()
        wait_for(
            lambda: {a.status_code for a in answers()} == {404},
            timeout_s=30,
            what="the cluster serving again",
        )
        users.close()
        admin.close()
    finally:
        if gateway is not None:
            gateway.close()
        ha.stop()


@pytest.fixture(scope="module")
def sentinel_system(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Any, _System]]:
    root = tmp_path_factory.mktemp("valkey-sentinel")
    sentinels = EmbeddedSentinels(root / "valkey", replicas=1, sentinels=3, password=_password())
    yield from _running(sentinels, root)


def test_a_primary_killed_under_load_fails_over_and_no_accepted_call_is_lost(
    sentinel_system: tuple[Any, _System],
):
    ha, system = sentinel_system
    url, service = system.gateway.url, system.service
    first = ha.primary_address()
    sync: list[tuple[int, httpx.Response | Exception, float]] = []
    accepted: list[tuple[int, str]] = []
    refused: list[httpx.Response | Exception] = []
    going = threading.Event()

    def caller(offset: int) -> None:
        with httpx.Client(base_url=url, timeout=60) as client:
            i = offset
            while not going.is_set():
                i += 1000
                try:
                    if i % 2:
                        answer = client.post(
                            f"/services/{service}/echo",
                            json={"value": i},
                            params={"async": "1"},
                        )
                        if answer.status_code == 202:
                            accepted.append((i, answer.json()["call_id"]))
                        else:
                            refused.append(answer)
                    else:
                        sync.append(
                            (
                                i,
                                client.post(f"/services/{service}/echo", json={"value": i}),
                                time.monotonic(),
                            )
                        )
                except httpx.HTTPError as exc:
                    sync.append((i, exc, time.monotonic()))
                time.sleep(0.01)

    threads = [threading.Thread(target=caller, args=(n,)) for n in range(4)]
    for thread in threads:
        thread.start()
    try:
        wait_for(lambda: len(accepted) > 20, what="calls before the kill")
        killed_at = time.monotonic()
        ha.server_at(first[1]).kill()
        wait_for(lambda: ha.primary_address() != first, timeout_s=30, what="the failover")
        wait_for(
            lambda: any(
                t > killed_at and not isinstance(r, Exception) and r.status_code == 200
                for _, r, t in list(sync)
            ),
            timeout_s=30,
            what="calls answered after the failover",
        )
        time.sleep(2)
    finally:
        going.set()
        for thread in threads:
            thread.join(90)

    # Every synchronous call was answered, or failed with a clear error: none hung.
    for i, answer, _ in sync:
        assert not isinstance(answer, Exception), f"call {i}: {answer!r}"
        if answer.status_code == 200:
            assert answer.json() == {"value": i}
        else:
            assert answer.status_code in (502, 503, 504), answer.text
            assert answer.json()["error"]["type"], answer.text
    # A refusal says why: Valkey is away (503).
    for answer in refused:
        assert not isinstance(answer, Exception)
        assert answer.status_code == 503, answer.text
    # Every call a caller was given an id for is done: none is lost.
    after = [i for i, _ in accepted]
    assert len(after) > 20
    with httpx.Client(base_url=url, timeout=60) as client:
        for i, call_id in accepted:
            done = wait_for(
                lambda call_id=call_id: (
                    client.get(f"/calls/{call_id}", params={"wait_s": 5}).json()
                    if client.get(f"/calls/{call_id}").json().get("status") == "done"
                    else None
                ),
                timeout_s=30,
                what=f"call {i} ({call_id}) done",
            )
            assert done["outputs"] == {"value": i}
    assert any(t > killed_at and a.status_code == 200 for _, a, t in sync)

    # The killed server, started again with no data and no users, becomes the new primary's
    # replica, and the orchestrator makes its users again (ready for the next failover).
    back = ha.server_at(first[1]).start()
    node = redis.Redis.from_url(back.url)

    def users() -> list[bytes]:
        # Sentinel drops the normal clients of a server it makes a replica (CLIENT KILL TYPE
        # normal after REPLICAOF), this test's connection among them: ask again.
        try:
            return list(node.execute_command("ACL", "USERS"))
        except redis.ConnectionError:
            return []

    def replica_link() -> str | None:
        try:
            return node.info("replication").get("master_link_status")
        except redis.ConnectionError:
            return None

    try:
        wait_for(
            lambda: replica_link() == "up",
            timeout_s=30,
            what="the restarted server to be a replica",
        )
        wait_for(
            lambda: p.GATEWAY_USER.encode() in users(),
            timeout_s=10,
            what="its users made again",
        )
        assert any(u.startswith(b"brass-w-") for u in users())
    finally:
        node.close()


def test_container_backends_on_the_socket_refuse_several_servers_by_name():
    from orchestrator.docker_backend import DockerBackend

    sentinel = Settings(redis_url="redis+sentinel://a:1/m", valkey_socket="/tmp/valkey.sock")
    with pytest.raises(ValueError, match=r"Unix socket, one server: .*BRASS_SWARM_NETWORK"):
        DockerBackend(sentinel)
