"""The call path's lean Valkey connections (``brass.link``) against a real server."""

from __future__ import annotations

import asyncio
import secrets
import time

import pytest
import redis.exceptions

from brass.link import (
    Batch,
    Link,
    Packed,
    PooledLink,
    PooledSyncLink,
    SyncLink,
    open_link,
    open_sync_link,
)
from orchestrator.acl import with_user
from orchestrator.embedded import EmbeddedValkey


def run(coro):  # type: ignore[no-untyped-def]
    return asyncio.run(coro)


def test_concurrent_batches_get_their_own_replies_in_order(valkey):
    async def main() -> None:
        link = Link(valkey.url)
        key = f"test:link:{secrets.token_hex(4)}"

        async def one(i: int) -> list[object]:
            return await link.execute([("SET", f"{key}:{i}", i), ("GET", f"{key}:{i}")])

        answers = await asyncio.gather(*(one(i) for i in range(500)))
        assert answers == [[b"OK", str(i).encode()] for i in range(500)]
        await link.execute([("DEL", *(f"{key}:{i}" for i in range(500)))])
        await link.aclose()

    run(main())


def test_error_replies_are_raised_or_returned_in_place(valkey):
    async def main() -> None:
        link = Link(valkey.url)
        with pytest.raises(redis.exceptions.ResponseError, match="unknown command"):
            await link.execute([("PING",), ("NOSUCHCOMMAND",)])
        replies = await link.execute([("NOSUCHCOMMAND",), ("PING",)], raise_on_error=False)
        assert isinstance(replies[0], redis.exceptions.ResponseError)
        assert replies[1] == b"PONG"  # the connection is still in step
        await link.aclose()

    run(main())


def test_a_caller_that_gives_up_does_not_shift_the_replies_of_others(valkey):
    async def main() -> None:
        link = Link(valkey.url)
        key = f"test:link:{secrets.token_hex(4)}"
        await link.execute([("PING",)])
        slow = asyncio.ensure_future(link.execute([("BLPOP", key, 0.3)]))
        await asyncio.sleep(0.05)
        slow.cancel()
        # The next batch on the same connection waits behind BLPOP and gets its own reply.
        assert await link.execute([("ECHO", "mine")]) == [b"mine"]
        await link.aclose()

    run(main())


def test_on_replies_runs_in_the_turn_the_replies_are_read(valkey):
    """``on_replies`` sees a batch's replies before its caller resumes (for ``Link``, from
    the protocol's own ``data_received``); what it raises, ``execute`` raises, and the
    connection stays in step. The pooled twin calls it too, before ``execute`` returns."""

    async def main(link: Link | PooledLink) -> None:
        seen: list[object] = []
        resumed: list[bool] = []

        def on_replies(replies: list[object]) -> None:
            seen.append((replies, bool(resumed)))

        async def other() -> None:  # woken by on_replies: runs before the caller resumes
            await woken
            resumed.append(True)

        woken = asyncio.get_running_loop().create_future()
        task = asyncio.ensure_future(other())

        def wake(replies: list[object]) -> None:
            on_replies(replies)
            woken.set_result(None)

        replies = await link.execute([("PING",), ("ECHO", "x")], on_replies=wake)
        assert replies == [b"PONG", b"x"] and seen == [([b"PONG", b"x"], False)]
        assert resumed == [True]  # the task it woke ran before the caller resumed
        await task

        def refuse(replies: list[object]) -> None:
            raise ValueError("not these")

        with pytest.raises(ValueError, match="not these"):
            await link.execute([("PING",)], on_replies=refuse)
        assert await link.execute([("ECHO", "still in step")]) == [b"still in step"]
        await link.aclose()

    run(main(Link(valkey.url)))
    run(main(PooledLink(valkey.url, 2)))


def test_a_packed_command_is_sent_as_the_command_by_every_link(valkey):
    """``Packed`` carries its RESP bytes, which the lean links send; the redis-py twins send
    the command it still is. Either way, the same replies."""
    key = f"test:link:{secrets.token_hex(4)}"
    packed = Packed(("RPUSH", key, b"\x00bytes", "text", 7))
    assert packed == ("RPUSH", key, b"\x00bytes", "text", 7)
    assert packed.resp == b"*5\r\n$5\r\nRPUSH\r\n" + f"${len(key)}\r\n{key}\r\n".encode() + (
        b"$6\r\n\x00bytes\r\n$4\r\ntext\r\n$1\r\n7\r\n"
    )

    async def lean(link: Link | PooledLink) -> list[object]:
        replies = await link.execute([packed, ("LLEN", key)])
        await link.aclose()
        return replies

    answers = [run(lean(Link(valkey.url))), run(lean(PooledLink(valkey.url, 2)))]
    for sync in (SyncLink(valkey.url), PooledSyncLink(valkey.url)):
        answers.append(sync.execute([packed, ("LLEN", key)]))
        sync.close()
    assert answers == [[3 * i, 3 * i] for i in range(1, 5)]
    check = PooledSyncLink(valkey.url)
    listed = check.execute([("LRANGE", key, 0, 2), ("DEL", key)])
    assert listed == [[b"\x00bytes", b"text", b"7"], 1]
    check.close()


def test_credentials_and_a_refusal(valkey):
    async def main() -> None:
        link = Link(valkey.url)  # the session's server needs a password
        assert await link.execute([("PING",)]) == [b"PONG"]
        await link.aclose()
        wrong = Link(with_user(valkey.url, "default", "not-the-password"))
        with pytest.raises(redis.exceptions.AuthenticationError, match="refused"):
            await wrong.execute([("PING",)])
        await wrong.aclose()

    run(main())


def test_a_lost_server_fails_the_batches_in_flight_then_connects_again(tmp_path):
    server = EmbeddedValkey(persist=False).start()

    async def main() -> None:
        link = Link(server.url)
        assert await link.execute([("SET", "k", "1")]) == [b"OK"]
        blocked = asyncio.ensure_future(link.execute([("BLPOP", "nothing", 0)]))
        await asyncio.sleep(0.05)
        server.stop()
        with pytest.raises(redis.exceptions.ConnectionError):
            await blocked
        with pytest.raises(redis.exceptions.ConnectionError, match="cannot connect"):
            await link.execute([("PING",)])
        server.start()
        assert await link.execute([("PING",)]) == [b"PONG"]
        await link.aclose()
        with pytest.raises(redis.exceptions.ConnectionError, match="closed"):
            await link.execute([("PING",)])

    try:
        run(main())
    finally:
        server.stop()


def test_batch_and_pooled_twin_give_the_same_raw_replies(valkey):
    batch = Batch()
    key = f"test:link:{secrets.token_hex(4)}"
    batch.hset(key, mapping={"a": 1, "b": "x"})
    batch.hset(key, "c", b"\x00")
    batch.expire(key, 60)
    batch.xadd(f"{key}:s", {b"f": b"v"})
    assert len(batch) == 4

    async def main(link: Link | PooledLink) -> list[object]:
        replies = await link.execute(
            [*batch.commands, ("HGETALL", key), ("XLEN", f"{key}:s"), ("DEL", key, f"{key}:s")]
        )
        await link.aclose()
        return replies

    lean = run(main(Link(valkey.url)))
    pooled = run(main(PooledLink(valkey.url, 2)))
    assert lean[0] == pooled[0] == 2 and lean[1] == pooled[1] == 1
    assert lean[4] == pooled[4] == [b"a", b"1", b"b", b"x", b"c", b"\x00"]
    assert lean[5] == pooled[5] == 1
    assert isinstance(lean[3], bytes) and isinstance(pooled[3], bytes)
    assert isinstance(open_link(valkey.url), Link)
    assert isinstance(open_link(valkey.url.replace("redis://", "rediss://")), PooledLink)


def test_sync_link_round_trips_blocks_and_connects_again(tmp_path):
    server = EmbeddedValkey(persist=False, password=secrets.token_hex(8)).start()
    try:
        link = SyncLink(server.url, timeout_s=2)
        assert link.execute([("SET", "k", "v"), ("GET", "k")]) == [b"OK", b"v"]
        began = time.monotonic()
        # Blocking past the link's own timeout is fine when the command says it blocks.
        assert link.execute([("BLPOP", "nothing", 2.5)], block_s=2.5) == [None]
        assert time.monotonic() - began >= 2.4
        with pytest.raises(redis.exceptions.ResponseError):
            link.execute([("NOSUCHCOMMAND",)])
        assert link.execute([("PING",)]) == [b"PONG"]
        server.stop()
        with pytest.raises(redis.exceptions.ConnectionError):
            link.execute([("PING",)])
        server.start()
        assert link.execute([("GET", "k")]) == [None]  # a fresh server (no persistence)
        wrong = SyncLink(with_user(server.url, "default", "wrong"))
        with pytest.raises(redis.exceptions.AuthenticationError, match="refused"):
            wrong.execute([("PING",)])
        link.close()
    finally:
        server.stop()


def test_sync_link_sends_now_and_receives_the_blocking_reply_later(valkey):
    link = SyncLink(valkey.url, timeout_s=2)
    key = f"later-{secrets.token_hex(4)}"
    link.send([("SET", key, "v"), ("BLPOP", f"{key}:list", 0.5)], block_s=0.5)
    assert link.receive(1) == [b"OK"]  # the write's reply, while the read still waits
    with pytest.raises(RuntimeError, match="not received"):
        link.execute([("PING",)])  # a reply is owed: sending more would shift them
    began = time.monotonic()
    assert link.receive(1) == [None]
    assert time.monotonic() - began >= 0.3
    with pytest.raises(RuntimeError, match="owed"):
        link.receive(1)
    assert link.execute([("GET", key)]) == [b"v"]
    link.send([("BLPOP", f"{key}:list", 5)], block_s=5)
    link.close()  # what was owed goes with the connection
    assert link.execute([("PING",)]) == [b"PONG"]
    link.close()


def test_sync_link_silence_is_a_connection_error():
    import socket as socket_module

    listener = socket_module.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(1)
    port = listener.getsockname()[1]
    try:
        link = SyncLink(f"redis://127.0.0.1:{port}/0", timeout_s=0.3)
        with pytest.raises(redis.exceptions.ConnectionError, match="did not answer"):
            link.execute([("PING",)])  # accepted by the kernel, never answered
    finally:
        listener.close()
    assert isinstance(open_sync_link("rediss://127.0.0.1:1/0"), PooledSyncLink)


def test_a_silent_server_drops_the_link_after_its_timeout_not_before():
    import os
    import signal

    server = EmbeddedValkey(persist=False).start()

    async def main() -> None:
        link = Link(server.url, timeout_s=1.0)
        # Blocking longer than the timeout is fine when the command says it blocks.
        assert await link.execute([("BLPOP", "nothing", 1.5)], block_s=1.5) == [None]
        assert server.process is not None
        os.kill(server.process.pid, signal.SIGSTOP)
        try:
            began = time.monotonic()
            with pytest.raises(redis.exceptions.ConnectionError, match="did not answer"):
                await link.execute([("PING",)])
            assert 1.0 <= time.monotonic() - began < 3.5
        finally:
            os.kill(server.process.pid, signal.SIGCONT)
        assert await link.execute([("PING",)]) == [b"PONG"]  # connected again
        await link.aclose()

    try:
        run(main())
    finally:
        server.stop()
