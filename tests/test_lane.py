"""The call lane (``brass_server.lane``) answers as the handlers do.

Each request is sent twice to a real gateway: once as most clients send it (a
``Content-Length`` body: the lane takes it), once with a chunked body, which the lane leaves to
Tornado's handlers. Status, body and headers must match; ``/metrics`` counts which took which.
"""

from __future__ import annotations

import http.client
import json
import re

import msgpack
import pytest

from brass import codecs
from tests.conftest import ECHO, Cluster

#: Headers that differ between two answers by nature. (``Connection: close`` too: a handler
#: refusing a request before its body is read must close; the lane reads the small body first,
#: and the connection lives on.)
_OWN = {"date", "x-brass-call-id", "location", "content-length", "transfer-encoding", "connection"}


def _send(
    cluster: Cluster,
    path: str,
    body: bytes,
    headers: dict[str, str],
    chunked: bool,
) -> tuple[int, dict[str, str], bytes]:
    connection = http.client.HTTPConnection("127.0.0.1", cluster.port, timeout=30)
    try:
        if chunked:
            connection.request("POST", path, iter([body]), headers, encode_chunked=True)
        else:
            connection.request("POST", path, body, headers)
        answer = connection.getresponse()
        return answer.status, {k.lower(): v for k, v in answer.getheaders()}, answer.read()
    finally:
        connection.close()


def _lane_count(cluster: Cluster) -> float:
    text = cluster.http.get("/metrics").text
    found = re.search(r"^brass_call_lane_requests_total (\S+)$", text, re.M)
    assert found, "the lane counter is missing from /metrics"
    return float(found.group(1))


def _key(admin_key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {admin_key}"}


CASES = [
    ("echo, JSON", "echo", b'{"value": [1, 2.5, "x"]}', {"Content-Type": "application/json"}),
    (
        "echo, msgpack",
        "echo",
        msgpack.packb({"value": {"a": 1}}),
        {"Content-Type": codecs.MSGPACK, "Accept": codecs.MSGPACK},
    ),
    ("a missing input", "echo", b"{}", {"Content-Type": "application/json"}),
    ("an unknown input", "echo", b'{"value": 1, "nope": 2}', {}),
    ("malformed JSON", "echo", b'{"value": ', {"Content-Type": "application/json"}),
    ("the service raises", "fail", b'{"message": "boom"}', {}),
    ("no such method", "nosuch", b"{}", {}),
    ("an Accept we cannot meet", "echo", b'{"value": 1}', {"Accept": "text/csv"}),
    ("an unknown format", "echo", b'{"value": 1}', {"Content-Type": "text/csv"}),
]


@pytest.mark.parametrize(("what", "method", "body", "headers"), CASES, ids=[c[0] for c in CASES])
def test_the_lane_answers_as_the_handlers(cluster, echo, admin_key, what, method, body, headers):
    path = f"/services/{echo}/{method}"
    sent = {**headers, **_key(admin_key)}
    before = _lane_count(cluster)
    lane = _send(cluster, path, body, sent, chunked=False)
    assert _lane_count(cluster) == before + 1
    handled = _send(cluster, path, body, sent, chunked=True)
    assert _lane_count(cluster) == before + 1  # a chunked body is the handlers'
    assert lane[0] == handled[0], what
    assert lane[2] == handled[2] or _same_error(lane[2], handled[2]), what
    for name in set(lane[1]) | set(handled[1]):
        if name not in _OWN:
            assert lane[1].get(name) == handled[1].get(name), f"{what}: header {name}"
    if lane[0] == 200:
        assert "x-brass-call-id" in lane[1] and "x-brass-call-id" in handled[1]


def _same_error(a: bytes, b: bytes) -> bool:
    """Error bodies that differ only by a call id."""
    strip = re.compile(rb"[0-9a-f]{32}")
    return strip.sub(b"", a) == strip.sub(b"", b)


def test_the_lane_runs_the_chain(valkey, tmp_path, admin_key):
    private = Cluster(valkey, tmp_path, public_calls="no")
    try:
        service = private.load(ECHO)
        path = f"/services/{service}/echo"
        for chunked in (False, True):  # no key: the same 401 either way
            status, _, body = _send(private, path, b'{"value": 1}', {}, chunked=chunked)
            assert status == 401 and json.loads(body)["error"]["type"] == "Unauthorized"
        status, _, body = _send(
            private, path, b'{"value": 1}', {"Authorization": "Bearer nope"}, chunked=False
        )
        assert status == 401 and "malformed" in json.loads(body)["error"]["message"]
        # Another Host (DNS rebinding): refused by the same check.
        status, _, body = _send(private, path, b"{}", {"Host": "evil.example"}, chunked=False)
        assert status == 403 and json.loads(body)["error"]["host"] == "evil.example"
    finally:
        private.close()


def test_the_lane_keeps_async_calls_options_and_keep_alive(cluster, echo, admin_key):
    path = f"/services/{echo}/echo"
    # An asynchronous call: 202, where to find it, and its result there.
    status, headers, body = _send(
        cluster, f"{path}?async=1", b'{"value": 7}', _key(admin_key), chunked=False
    )
    assert status == 202 and headers["location"] == f"/calls/{json.loads(body)['call_id']}"
    done = cluster.http.get(f"{headers['location']}?wait_s=10", headers=_key(admin_key))
    assert done.json()["outputs"] == {"value": 7}
    # A bad query option names itself.
    status, _, body = _send(
        cluster, f"{path}?timeout_s=-1", b'{"value": 1}', _key(admin_key), chunked=False
    )
    assert status == 400 and json.loads(body)["error"]["field"] == "timeout_s"
    # Many calls on one kept-alive connection, lane and handlers interleaved.
    connection = http.client.HTTPConnection("127.0.0.1", cluster.port, timeout=30)
    for i in range(20):
        body = json.dumps({"value": i}).encode()
        if i % 2:
            connection.request("POST", path, iter([body]), _key(admin_key), encode_chunked=True)
        else:
            connection.request("POST", path, body, _key(admin_key))
        answer = connection.getresponse()
        assert answer.status == 200 and json.loads(answer.read()) == {"value": i}
    connection.close()


def test_a_client_gone_mid_call_and_http_1_0(cluster, echo, admin_key):
    import socket

    key = f"Authorization: Bearer {admin_key}\r\n".encode()
    body = b'{"seconds": 0.3}'
    # Sends a call and hangs up before its answer: the gateway answers the next ones.
    gone = socket.create_connection(("127.0.0.1", cluster.port))
    gone.sendall(
        f"POST /services/{echo}/sleep HTTP/1.1\r\nHost: 127.0.0.1\r\n".encode()
        + key
        + f"Content-Length: {len(body)}\r\n\r\n".encode()
        + body
    )
    gone.close()
    # HTTP/1.0, no keep-alive: answered, then closed by the gateway.
    old = socket.create_connection(("127.0.0.1", cluster.port))
    old.sendall(
        f"POST /services/{echo}/echo HTTP/1.0\r\nHost: 127.0.0.1\r\n".encode()
        + key
        + b"Content-Length: 12\r\n\r\n"
        + b'{"value": 5}'
    )
    old.settimeout(10)
    received = b""
    while chunk := old.recv(4096):
        received += chunk
    old.close()
    head, _, answer = received.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 200") and json.loads(answer) == {"value": 5}
    for i in range(3):
        assert cluster.post(echo, "echo", {"value": i}).json() == {"value": i}


def _exchange(sock, request: bytes) -> tuple[bytes, bytes]:
    """Send one request on a raw socket; the answer's header block and body."""
    sock.sendall(request)
    received = b""
    while b"\r\n\r\n" not in received:
        chunk = sock.recv(4096)
        assert chunk, "the gateway closed the connection before answering"
        received += chunk
    head, _, body = received.partition(b"\r\n\r\n")
    length = int(re.search(rb"(?im)^content-length: (\d+)", head).group(1))
    while len(body) < length:
        body += sock.recv(4096)
    return head, body


def test_the_lane_says_connection_as_tornado_would(cluster, echo, admin_key):
    """The lane writes its own header block: ``Connection: close`` to an HTTP/1.1 client
    that asked to close (and closes), ``Keep-Alive`` to an HTTP/1.0 client that asked to
    keep the connection (and keeps it), nothing to an HTTP/1.1 client that keeps it."""
    import socket

    def request(version: str, connection: str | None, value: int) -> bytes:
        body = json.dumps({"value": value}).encode()
        return (
            f"POST /services/{echo}/echo {version}\r\nHost: 127.0.0.1\r\n"
            f"Authorization: Bearer {admin_key}\r\nContent-Length: {len(body)}\r\n"
            + (f"Connection: {connection}\r\n" if connection else "")
            + "\r\n"
        ).encode() + body

    before = _lane_count(cluster)
    with socket.create_connection(("127.0.0.1", cluster.port), timeout=10) as sock:
        for i in range(2):  # HTTP/1.0 asking for keep-alive: kept
            head, body = _exchange(sock, request("HTTP/1.0", "keep-alive", i))
            assert head.startswith(b"HTTP/1.1 200 OK\r\n") and json.loads(body) == {"value": i}
            assert b"\r\nConnection: Keep-Alive" in head
        head, body = _exchange(sock, request("HTTP/1.1", None, 2))  # kept, unsaid
        assert b"connection:" not in head.lower() and json.loads(body) == {"value": 2}
        head, body = _exchange(sock, request("HTTP/1.1", "close", 3))
        assert b"\r\nConnection: close" in head and json.loads(body) == {"value": 3}
        assert sock.recv(4096) == b""  # closed by the gateway
    assert _lane_count(cluster) == before + 4
    for name in (b"Content-Length: ", b"Date: ", b"X-Brass-Call-Id: ", b"Content-Type: "):
        assert head.count(b"\r\n" + name) == 1


def test_pipelined_calls_are_answered_in_order_on_one_connection(cluster, echo, admin_key):
    """Three calls sent in one write: the lane writes each answer as soon as it is ready, and
    Tornado reads the next request only after finishing the one before, so the answers come
    in order and the connection stays open."""
    import socket

    def request(value: int) -> bytes:
        body = json.dumps({"value": value}).encode()
        return (
            f"POST /services/{echo}/echo HTTP/1.1\r\nHost: 127.0.0.1\r\n"
            f"Authorization: Bearer {admin_key}\r\nContent-Length: {len(body)}\r\n\r\n"
        ).encode() + body

    before = _lane_count(cluster)
    with socket.create_connection(("127.0.0.1", cluster.port), timeout=10) as sock:
        sock.sendall(request(0) + request(1) + request(2))
        received, values = b"", []
        while len(values) < 3:
            while b"\r\n\r\n" not in received:
                received += sock.recv(4096)
            head, _, rest = received.partition(b"\r\n\r\n")
            length = int(re.search(rb"(?im)^content-length: (\d+)", head).group(1))
            while len(rest) < length:
                rest += sock.recv(4096)
            assert head.startswith(b"HTTP/1.1 200 OK\r\n")
            values.append(json.loads(rest[:length])["value"])
            received = rest[length:]
        assert values == [0, 1, 2] and received == b""
        head, body = _exchange(sock, request(3))  # still open
        assert json.loads(body) == {"value": 3}
    assert _lane_count(cluster) == before + 4
