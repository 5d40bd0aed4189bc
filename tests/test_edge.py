"""The gateway's HTTP server (``brass_server.edge.BoundedHTTPServer``), in this process on a real
socket, with a real client."""

from __future__ import annotations

import asyncio
import socket

import tornado.web

from brass_server.edge import BoundedHTTPServer


class _Hello(tornado.web.RequestHandler):
    def post(self) -> None:
        self.write(b"hello")


def test_nagle_stays_off_between_requests():
    """Tornado turns Nagle's algorithm off for an answer's last write and on again after it;
    the gateway's connections keep it off (two system calls fewer per request)."""

    async def run() -> list[int]:
        server = BoundedHTTPServer(tornado.web.Application([("/", _Hello)]))
        listener = socket.socket()
        listener.bind(("127.0.0.1", 0))
        listener.listen()
        listener.setblocking(False)
        server.add_sockets([listener])
        reader, writer = await asyncio.open_connection(*listener.getsockname())
        seen = []
        try:
            for _ in range(2):
                writer.write(b"POST / HTTP/1.1\r\nHost: x\r\nContent-Length: 0\r\n\r\n")
                head = await reader.readuntil(b"\r\n\r\n")
                assert head.startswith(b"HTTP/1.1 200"), head
                assert await reader.readexactly(5) == b"hello"
                await asyncio.sleep(0.05)  # the answer is finished on the server's side too
                (connection,) = server._connections
                kept = connection.stream.socket.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY)
                seen.append(kept)
        finally:
            writer.close()
            server.stop()
        return seen

    assert asyncio.run(run()) == [1, 1]
