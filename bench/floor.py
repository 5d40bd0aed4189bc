"""The floor of a queued call on this machine (issue 15): a minimal asyncio client ``XADD``s a
message to a Valkey stream, a consumer process (``XREADGROUP``, blocking) ``XADD``s the answer to
the client's reply stream, and the client, blocked in ``XREAD``, takes it. Both use the leanest
clients we have (``brass.link``: hiredis packing and parsing, no pool), not redis-py's. No HTTP, no
validation, no call record: the two process wake-ups each way every queued call pays.
Prints p50/p99 of sequential round trips; Brass's echo p50 minus this is Brass's own cost.

With ``--http``, also the same queued call behind HTTP: a bare Tornado ``HTTPMessageDelegate`` in
its own process (no validation, no call record, no middleware) queues each request's body and
answers the consumer's reply, driven by the same sequential ``http.client`` loop as
``bench/echo.py``. Brass's echo p50 minus that floor is what Brass does beyond Tornado's
HTTP/1, the event loop and the queue.

    python bench/floor.py [--calls 3000] [--http]
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing
import socket
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import redis
import tornado.httpserver
import tornado.httputil

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.echo import latency
from brass.link import Link, SyncLink
from orchestrator.embedded import EmbeddedValkey

STREAM, GROUP, REPLY = "floor:queue", "workers", "floor:reply"


def consumer(url: str) -> None:
    link = SyncLink(url, timeout_s=3600)
    read = ("XREADGROUP", "GROUP", GROUP, "c1", "COUNT", 1, "BLOCK", 0, "STREAMS", STREAM, ">")
    while True:
        (got,) = link.execute([read], block_s=3600)
        for entry_id, fields in got[0][1]:
            link.execute(
                [
                    ("XADD", REPLY, "*", "r", fields[1]),
                    ("XACK", STREAM, GROUP, entry_id),
                    ("XDEL", STREAM, entry_id),
                ]
            )


async def client(url: str, calls: int) -> list[float]:
    link = Link(url)
    (last,) = await link.execute([("XADD", REPLY, "*", "hello", "1")])
    times = []
    for i in range(calls + 200):
        began = time.perf_counter()
        await link.execute([("XADD", STREAM, "*", "m", b'{"value": 42}')])
        (got,) = await link.execute([("XREAD", "COUNT", 1, "BLOCK", 0, "STREAMS", REPLY, last)])
        last = got[0][1][0][0]
        if i >= 200:
            times.append((time.perf_counter() - began) * 1000)
    await link.aclose()
    return times


class _Queued(tornado.httputil.HTTPMessageDelegate):
    """One request: its body queued as the floor's client queues it, the reply answered."""

    def __init__(self, links: _Links, request: Any) -> None:
        self.links, self.request = links, request
        self.chunks: list[bytes] = []

    def data_received(self, chunk: bytes) -> None:
        self.chunks.append(chunk)

    def finish(self) -> None:
        self.task = asyncio.ensure_future(self.answer())

    async def answer(self) -> None:
        links = self.links
        await links.submit.execute([("XADD", STREAM, "*", "m", b"".join(self.chunks))])
        read = ("XREAD", "COUNT", 1, "BLOCK", 0, "STREAMS", REPLY, links.last)
        (got,) = await links.replies.execute([read])
        links.last, fields = got[0][1][0]
        body = bytes(fields[1])
        headers = tornado.httputil.HTTPHeaders(
            {"Content-Type": "application/json", "Content-Length": str(len(body))}
        )
        self.request.write_headers(tornado.httputil.ResponseStartLine("", 200, "OK"), headers, body)
        self.request.finish()


class _Links(tornado.httputil.HTTPServerConnectionDelegate):
    def __init__(self, url: str) -> None:
        self.submit, self.replies, self.last = Link(url), Link(url), b"0-0"

    def start_request(self, server_conn: object, request_conn: Any) -> _Queued:
        return _Queued(self, request_conn)


def http_front(url: str, port: int, ready: Any) -> None:
    """The HTTP floor's server: Tornado's HTTP/1 and nothing of Brass's."""

    async def serve() -> None:
        links = _Links(url)
        (links.last,) = await links.submit.execute([("XADD", REPLY, "*", "hello", "1")])
        tornado.httpserver.HTTPServer(links).listen(port, "127.0.0.1")
        ready.set()
        await asyncio.Event().wait()

    try:
        import uvloop

        uvloop.run(serve())
    except ImportError:
        asyncio.run(serve())


def _report(name: str, times: list[float], calls: int) -> None:
    q = statistics.quantiles(times, n=100)
    print(f"{name}: p50 {statistics.median(times):.3f} ms, p99 {q[98]:.3f} ms ({calls} calls)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=3000)
    parser.add_argument("--http", action="store_true", help="also the floor behind bare HTTP")
    args = parser.parse_args()
    valkey = EmbeddedValkey(persist=False).start()
    try:
        r = redis.Redis.from_url(valkey.url)
        r.xgroup_create(STREAM, GROUP, id="0", mkstream=True)
        r.xadd(REPLY, {b"hello": b"1"})
        worker = multiprocessing.get_context("spawn").Process(
            target=consumer, args=(valkey.url,), daemon=True
        )
        worker.start()
        try:
            import uvloop

            uvloop.install()
        except ImportError:
            pass
        times = asyncio.run(client(valkey.url, args.calls))
        _report(
            "floor (asyncio client -> Valkey stream -> consumer -> reply stream)", times, args.calls
        )
        if args.http:
            with socket.socket() as probe:
                probe.bind(("127.0.0.1", 0))
                port = probe.getsockname()[1]
            context = multiprocessing.get_context("spawn")
            ready = context.Event()
            front = context.Process(target=http_front, args=(valkey.url, port, ready), daemon=True)
            front.start()
            if not ready.wait(30):
                raise SystemExit("the HTTP floor's server did not start")
            measured = latency(port, "/floor", args.calls)
            front.terminate()
            print(
                "floor over HTTP (http.client -> bare Tornado delegate -> the same queue): "
                f"p50 {measured['p50_ms']:.3f} ms, p99 {measured['p99_ms']:.3f} ms "
                f"({args.calls} calls)"
            )
        worker.terminate()
    finally:
        valkey.stop()


if __name__ == "__main__":
    main()
