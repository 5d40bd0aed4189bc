"""The floor of a queued call on this machine (issue 15): a minimal asyncio client ``XADD``s a
message to a Valkey stream, a consumer process (``XREADGROUP``, blocking) ``XADD``s the answer to
the client's reply stream, and the client, blocked in ``XREAD``, takes it: the message and
the read that waits for its answer go in one write, one round trip. Both use the leanest
clients we have (``brass.link``: hiredis packing and parsing, no pool), not redis-py's. No HTTP, no
validation, no call record: the two process wake-ups each way every queued call pays.
Prints p50/p99 of sequential round trips; Brass's echo p50 minus this is Brass's own cost.

With ``--http``, also the same queued call behind HTTP: a bare Tornado ``HTTPMessageDelegate`` in
its own process (no validation, no call record, no middleware) queues each request's body and
answers the consumer's reply, driven by the same sequential ``http.client`` loop as
``bench/echo.py``. Brass's echo p50 minus that floor is what Brass does beyond Tornado's
HTTP/1, the event loop and the queue.

With ``--brass``, also Brass's own JSON echo (``bench/echo.py``'s latency loop against a
gateway and ``--workers`` Echo workers), and the goal's figure: Brass's p50 over the floor's.
Every stack runs at once and the calls go in blocks, each stack's block in turn, so a VM whose
speed moves within minutes moves all alike: what is printed per block is Brass's median minus
the floor's in the same round. The machine's speed is printed before and after
(``sum(range(10**6))``, best of five: 16 ms on the project's Intel VM at full speed, 11-13 ms
on its AMD one; a VM in a slow phase shows 25-30 ms), and on a KVM guest how long its idle
vCPUs poll before they halt.

    python bench/floor.py [--calls 3000] [--http] [--brass [--workers 2]] [--block 200]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import http.client
import multiprocessing
import socket
import statistics
import sys
import time
import timeit
from pathlib import Path
from typing import Any

import redis
import tornado.httpserver
import tornado.httputil

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.echo import ECHO, ECHO_BODY, timed_posts
from brass.link import Link, SyncLink
from orchestrator.embedded import EmbeddedValkey
from orchestrator.local import scratch_cluster

#: The queue, its group, and each client's reply stream (the message names it, as a call
#: names its gateway's: the floor's client and the HTTP floor run interleaved).
STREAM, GROUP, REPLY, HTTP_REPLY = "floor:queue", "workers", "floor:reply", "floor:reply:http"


def consumer(url: str) -> None:
    link = SyncLink(url, timeout_s=3600)
    read = ("XREADGROUP", "GROUP", GROUP, "c1", "COUNT", 1, "BLOCK", 0, "STREAMS", STREAM, ">")
    while True:
        (got,) = link.execute([read], block_s=3600)
        for entry_id, fields in got[0][1]:
            link.execute(
                [
                    ("XADD", fields[3], "*", "r", fields[1]),
                    ("XACK", STREAM, GROUP, entry_id),
                    ("XDEL", STREAM, entry_id),
                ]
            )


def _new_loop() -> asyncio.AbstractEventLoop:
    """uvloop's event loop where it is installed (as the gateway's), else asyncio's."""
    try:
        import uvloop
    except ImportError:
        return asyncio.new_event_loop()
    return uvloop.new_event_loop()


class FloorClient:
    """The floor's client: one ``Link`` on an event loop of its own, kept across blocks."""

    def __init__(self, url: str) -> None:
        self.loop = _new_loop()
        self.link = Link(url)
        (self.last,) = self.loop.run_until_complete(
            self.link.execute([("XADD", REPLY, "*", "hello", "1")])
        )

    def block(self, calls: int) -> list[float]:
        """``calls`` sequential round trips; each one's time in ms."""
        return self.loop.run_until_complete(self._calls(calls))

    async def _calls(self, calls: int) -> list[float]:
        link, times = self.link, []
        for _ in range(calls):
            began = time.perf_counter()
            read = ("XREAD", "COUNT", 1, "BLOCK", 0, "STREAMS", REPLY, self.last)
            _, got = await link.execute([("XADD", STREAM, "*", "m", ECHO_BODY, "to", REPLY), read])
            self.last = got[0][1][0][0]
            times.append((time.perf_counter() - began) * 1000)
        return times

    def close(self) -> None:
        self.loop.run_until_complete(self.link.aclose())
        self.loop.close()


class HttpClient:
    """``bench/echo.py``'s sequential ``http.client`` loop, one kept-alive connection."""

    def __init__(self, port: int, path: str) -> None:
        self.connection = http.client.HTTPConnection("127.0.0.1", port)
        self.path = path

    def block(self, calls: int) -> list[float]:
        return timed_posts(self.connection, self.path, calls)

    def close(self) -> None:
        self.connection.close()


class _Queued(tornado.httputil.HTTPMessageDelegate):
    """One request: its body queued as the floor's client queues it, the reply answered."""

    def __init__(self, front: _Front, request: Any) -> None:
        self.front, self.request = front, request
        self.chunks: list[bytes] = []

    def data_received(self, chunk: bytes) -> None:
        self.chunks.append(chunk)

    def finish(self) -> None:
        self.task = asyncio.ensure_future(self.answer())

    async def answer(self) -> None:
        front = self.front
        body = b"".join(self.chunks)
        read = ("XREAD", "COUNT", 1, "BLOCK", 0, "STREAMS", HTTP_REPLY, front.last)
        queued = ("XADD", STREAM, "*", "m", body, "to", HTTP_REPLY)
        _, got = await front.link.execute([queued, read])
        front.last, fields = got[0][1][0]
        body = bytes(fields[1])
        headers = tornado.httputil.HTTPHeaders(
            {"Content-Type": "application/json", "Content-Length": str(len(body))}
        )
        self.request.write_headers(tornado.httputil.ResponseStartLine("", 200, "OK"), headers, body)
        self.request.finish()


class _Front(tornado.httputil.HTTPServerConnectionDelegate):
    def __init__(self, url: str) -> None:
        self.link, self.last = Link(url), b"0-0"

    def start_request(self, server_conn: object, request_conn: Any) -> _Queued:
        return _Queued(self, request_conn)


def http_front(url: str, port: int, ready: Any) -> None:
    """The HTTP floor's server: Tornado's HTTP/1 and nothing of Brass's."""

    async def serve() -> None:
        front = _Front(url)
        (front.last,) = await front.link.execute([("XADD", HTTP_REPLY, "*", "hello", "1")])
        tornado.httpserver.HTTPServer(front).listen(port, "127.0.0.1")
        ready.set()
        await asyncio.Event().wait()

    _new_loop().run_until_complete(serve())


def machine_speed_ms() -> float:
    """``sum(range(10**6))``, best of 5, in ms (lower is faster)."""
    return min(timeit.repeat("sum(range(10**6))", number=10, repeat=5)) / 10 * 1000


def idle_poll_ns() -> int | None:
    """The guest's ``haltpoll`` setting, where it has one: at 0 an idle vCPU halts at once and
    each wake-up on it costs a VM exit, a third of a call's time on our VM (RESULTS.md)."""
    try:
        return int(Path("/sys/module/haltpoll/parameters/guest_halt_poll_ns").read_text())
    except (OSError, ValueError):
        return None


def _report(name: str, times: list[float]) -> None:
    q = statistics.quantiles(times, n=100)
    print(f"{name}: p50 {statistics.median(times):.3f} ms, p99 {q[98]:.3f} ms ({len(times)} calls)")


NAMES = {
    "floor": "floor (asyncio client -> Valkey stream -> consumer -> reply stream)",
    "http": "floor over HTTP (http.client -> bare Tornado delegate -> the same queue)",
    "brass": "Brass (http.client -> gateway -> queue -> Echo worker, JSON echo)",
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=3000, help="per stack, after warm-up")
    parser.add_argument("--http", action="store_true", help="also the floor behind bare HTTP")
    parser.add_argument("--brass", action="store_true", help="also Brass's echo, interleaved")
    parser.add_argument("--workers", type=int, default=2, help="Brass's Echo workers")
    parser.add_argument("--block", type=int, default=200, help="calls per stack per turn")
    args = parser.parse_args()
    if args.calls < 1 or args.block < 1 or args.workers < 1:
        parser.error("--calls, --block and --workers must be at least 1")
    speed_before = machine_speed_ms()
    valkey = EmbeddedValkey(persist=False).start()
    context = multiprocessing.get_context("spawn")
    children: list[Any] = []
    clients: dict[str, Any] = {}
    brass_stack = contextlib.ExitStack()
    try:
        r = redis.Redis.from_url(valkey.url)
        r.xgroup_create(STREAM, GROUP, id="0", mkstream=True)
        r.close()
        worker = context.Process(target=consumer, args=(valkey.url,), daemon=True)
        worker.start()
        children.append(worker)
        clients["floor"] = FloorClient(valkey.url)
        if args.http:
            with socket.socket() as probe:
                probe.bind(("127.0.0.1", 0))
                port = probe.getsockname()[1]
            ready = context.Event()
            front = context.Process(target=http_front, args=(valkey.url, port, ready), daemon=True)
            front.start()
            children.append(front)
            if not ready.wait(30):
                raise SystemExit("the HTTP floor's server did not start")
            clients["http"] = HttpClient(port, "/floor")
        if args.brass:
            _, cluster = brass_stack.enter_context(scratch_cluster())
            service = cluster.load(ECHO, "bench/Echo")
            for _ in range(args.workers):
                cluster.worker(service)
            clients["brass"] = HttpClient(cluster.port, f"/services/{service}/echo")
        for client in clients.values():
            client.block(200)  # warm-up
        times: dict[str, list[list[float]]] = {name: [] for name in clients}
        order = list(clients)
        done = 0
        while done < args.calls:
            n = min(args.block, args.calls - done)
            for name in order:
                times[name].append(clients[name].block(n))
            order.reverse()
            done += n
        speed_after = machine_speed_ms()
    finally:
        for client in clients.values():
            client.close()
        brass_stack.close()
        for child in children:
            child.terminate()
        valkey.stop()
    for name, blocks in times.items():
        _report(NAMES[name], [t for block in blocks for t in block])
    if "brass" in times:
        brass = [statistics.median(block) for block in times["brass"]]
        for name in ("floor", "http"):
            if name in times:
                over = [b - statistics.median(f) for b, f in zip(brass, times[name], strict=True)]
                print(
                    f"Brass over the {'HTTP ' if name == 'http' else ''}floor, per block: "
                    f"median {statistics.median(over):+.3f} ms "
                    f"(blocks from {min(over):+.3f} to {max(over):+.3f} ms)"
                )
    print(
        f"machine speed: sum(range(10**6)) {speed_before:.1f} ms before, {speed_after:.1f} ms "
        "after (lower is faster)"
    )
    poll = idle_poll_ns()
    if poll is not None:  # a KVM guest's: how long an idle vCPU polls before it halts
        print(f"idle vCPUs poll {poll} ns before halting (haltpoll's guest_halt_poll_ns)")


if __name__ == "__main__":
    main()
