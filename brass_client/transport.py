"""How the proxy reaches services: over HTTP (anywhere) or straight through Redis (inside a
service process, see ``cluster``). A transport describes services and runs calls; the proxy
above it is the same for both."""

from __future__ import annotations

import atexit
import contextlib
import threading
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Protocol

import httpx

from brass import codecs
from brass.errors import BrassError, TransportError, error_from_dict
from brass_client.calls import RemoteCall, outputs_of, wait_for_final

__all__ = [
    "AsyncHTTPTransport",
    "AsyncTransport",
    "HTTPTransport",
    "Transport",
    "raise_for_body",
]

FORMAT_NAMES = {"json": codecs.JSON, "msgpack": codecs.MSGPACK, "bson": codecs.BSON}

#: Connections of the process-wide pool every synchronous proxy and dataset client shares.
SYNC_MAX_CONNECTIONS = 256
SYNC_KEEPALIVE_CONNECTIONS = 64
#: Connections of one asyncio transport (many calls in flight on one event loop).
ASYNC_MAX_CONNECTIONS = 1000
ASYNC_KEEPALIVE_CONNECTIONS = 100
#: Threads that run ``method.submit`` calls over HTTP (each waits on one call).
SUBMIT_THREADS = 32


class Transport(Protocol):
    """What a ``ServiceProxy`` needs: describe a service, call a method (blocking), and
    submit one (a future). Service names here carry their version (``ns/Name@3``)."""

    def describe(self, service: str) -> dict[str, Any]: ...

    def call(
        self,
        service: str,
        method: str,
        inputs: dict[str, Any],
        bindings: dict[str, str],
        timeout_s: float | None,
    ) -> dict[str, Any]: ...

    def submit(
        self,
        service: str,
        method: str,
        inputs: dict[str, Any],
        bindings: dict[str, str],
        timeout_s: float | None,
    ) -> RemoteCall: ...


class AsyncTransport(Protocol):
    """What an ``AsyncServiceProxy`` needs: the same as ``Transport``, as coroutines;
    ``submit`` returns the call's id, ``call_status`` long-polls it, ``cancel`` cancels it."""

    async def describe(self, service: str) -> dict[str, Any]: ...

    async def call(
        self,
        service: str,
        method: str,
        inputs: dict[str, Any],
        bindings: dict[str, str],
        timeout_s: float | None,
    ) -> dict[str, Any]: ...

    async def submit(
        self,
        service: str,
        method: str,
        inputs: dict[str, Any],
        bindings: dict[str, str],
        timeout_s: float | None,
    ) -> str: ...

    async def call_status(self, call_id: str, wait_s: float = 0.0) -> dict[str, Any]: ...

    async def cancel(self, call_id: str) -> str: ...

    async def aclose(self) -> None: ...


def raise_for_body(response: httpx.Response) -> Any:
    """Decode a response; an error response raises the ``brass.errors`` type it names."""
    mime = response.headers.get("Content-Type", "")
    try:
        fmt = codecs.format_for_content_type(mime)
        body = codecs.decode(response.content, fmt) if response.content else {}
    except BrassError:
        body = None
    if response.is_success and body is not None:
        return body
    if isinstance(body, dict) and isinstance(body.get("error"), dict):
        raise error_from_dict(body["error"], response.status_code)
    text = response.text[:200] if response.content else response.reason_phrase
    error = error_from_dict({"type": "", "message": text}, response.status_code)
    raise error


def _format(name: str) -> str:
    try:
        return FORMAT_NAMES[name.lower()]
    except KeyError:
        raise ValueError(f"format must be one of {', '.join(FORMAT_NAMES)}, not {name!r}") from None


@contextlib.contextmanager
def _reaching(base_url: str) -> Iterator[None]:
    try:
        yield
    except httpx.HTTPError as exc:
        raise TransportError(f"cannot reach {base_url}: {exc}") from None


def _call_request(
    transport: Any,
    service: str,
    method: str,
    inputs: dict[str, Any],
    bindings: dict[str, str],
    timeout_s: float | None,
) -> dict[str, Any]:
    """The HTTP request of one call, for the sync and the asyncio transport alike."""
    params = dict(bindings)
    if timeout_s is not None:
        params["timeout_s"] = str(timeout_s)
    headers = {"Content-Type": transport.format, "Accept": transport.format}
    return {
        "url": f"{transport.base_url}/services/{service}/{method}",
        "content": codecs.encode(inputs, transport.format),
        "params": params,
        "headers": {**transport.auth, **headers},
        # The server enforces the deadline; the socket waits a little longer for its answer.
        "timeout": httpx.Timeout(None if timeout_s is None else timeout_s + 10, connect=10),
    }


def _status_request(transport: Any, call_id: str, wait_s: float) -> dict[str, Any]:
    """The request of ``GET /calls/{id}[?wait_s=]``, for the sync and asyncio transports."""
    return {
        "url": f"{transport.base_url}/calls/{call_id}",
        "params": {"wait_s": f"{wait_s:.3f}"} if wait_s > 0 else {},
        "headers": {**transport.auth, "Accept": transport.format},
        "timeout": httpx.Timeout(wait_s + 30, connect=10),
    }


_shared: httpx.Client | None = None
_pool: ThreadPoolExecutor | None = None
_shared_lock = threading.Lock()


def shared_client() -> httpx.Client:
    """One connection pool for every proxy and dataset client of the process."""
    global _shared
    with _shared_lock:
        if _shared is None:
            limits = httpx.Limits(
                max_connections=SYNC_MAX_CONNECTIONS,
                max_keepalive_connections=SYNC_KEEPALIVE_CONNECTIONS,
            )
            _shared = httpx.Client(timeout=None, limits=limits)
            atexit.register(_shared.close)
        return _shared


def _submit_pool() -> ThreadPoolExecutor:
    global _pool
    with _shared_lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(SUBMIT_THREADS, thread_name_prefix="brass-call")
        return _pool


def _auth(api_key: str | None) -> dict[str, str]:
    return {"Authorization": f"Bearer {api_key}"} if api_key else {}


class HTTPTransport:
    """Calls through a Brass gateway, msgpack by default; ``api_key`` is sent with every
    request (``Authorization: Bearer``)."""

    def __init__(
        self,
        base_url: str,
        fmt: str = "msgpack",
        client: httpx.Client | None = None,
        api_key: str | None = None,
    ) -> None:
        self.base_url = base_url.rstrip("/")
        self.format = _format(fmt)
        self.client = client or shared_client()
        self.auth = _auth(api_key)

    def describe(self, service: str) -> dict[str, Any]:
        return self.get(f"/services/{service}")

    def get(self, path: str, **params: Any) -> Any:
        with _reaching(self.base_url):
            response = self.client.get(
                self.base_url + path, params=params, headers={**self.auth, "Accept": codecs.JSON}
            )
        return raise_for_body(response)

    def get_bytes(self, path: str, **params: Any) -> bytes:
        """A raw download (a dataset file); errors raise as usual."""
        with _reaching(self.base_url):
            response = self.client.get(self.base_url + path, params=params, headers=self.auth)
        if response.is_success:
            return response.content
        raise_for_body(response)
        return b""  # not reached: an error response always raises

    def request(self, method: str, path: str, **kw: Any) -> Any:
        kw["headers"] = {**self.auth, **kw.get("headers", {})}
        with _reaching(self.base_url):
            response = self.client.request(method, self.base_url + path, **kw)
        return raise_for_body(response)

    def call(
        self,
        service: str,
        method: str,
        inputs: dict[str, Any],
        bindings: dict[str, str],
        timeout_s: float | None,
    ) -> dict[str, Any]:
        with _reaching(self.base_url):
            response = self.client.post(
                **_call_request(self, service, method, inputs, bindings, timeout_s)
            )
        return raise_for_body(response)

    def submit(
        self,
        service: str,
        method: str,
        inputs: dict[str, Any],
        bindings: dict[str, str],
        timeout_s: float | None,
    ) -> RemoteCall:
        """Queue the call (``?async=1``: its id at once), then wait for its result on a
        thread of a shared pool, long-polling ``GET /calls/{id}``."""
        request = _call_request(self, service, method, inputs, bindings, timeout_s)
        request["params"]["async"] = "1"
        request["timeout"] = httpx.Timeout(60, connect=10)
        with _reaching(self.base_url):
            response = self.client.post(**request)
        call_id = str(raise_for_body(response)["call_id"])
        remote = RemoteCall(
            call_id, lambda: self.call_status(call_id), lambda: self.cancel(call_id)
        )

        def wait() -> None:
            try:
                final = wait_for_final(lambda s: self.call_status(call_id, s))
                remote.set_result(outputs_of(final))
            except BaseException as exc:
                remote.set_exception(exc)

        _submit_pool().submit(wait)
        return remote

    def call_status(self, call_id: str, wait_s: float = 0.0) -> dict[str, Any]:
        """``GET /calls/{id}``, in this transport's format (arrays stay arrays); with
        ``wait_s``, once the call is final or after that long."""
        with _reaching(self.base_url):
            response = self.client.get(**_status_request(self, call_id, wait_s))
        return raise_for_body(response)

    def cancel(self, call_id: str) -> str:
        """``DELETE /calls/{id}``: the status it answers (cancelled, cancelling, done ...)."""
        return str(self.request("DELETE", f"/calls/{call_id}")["status"])


class AsyncHTTPTransport:
    """The asyncio twin of ``HTTPTransport``."""

    def __init__(
        self,
        base_url: str,
        fmt: str = "msgpack",
        client: httpx.AsyncClient | None = None,
        api_key: str | None = None,
    ) -> None:
        self.base_url = base_url.rstrip("/")
        self.format = _format(fmt)
        self.auth = _auth(api_key)
        limits = httpx.Limits(
            max_connections=ASYNC_MAX_CONNECTIONS,
            max_keepalive_connections=ASYNC_KEEPALIVE_CONNECTIONS,
        )
        self.client = client or httpx.AsyncClient(timeout=None, limits=limits)

    async def describe(self, service: str) -> dict[str, Any]:
        with _reaching(self.base_url):
            response = await self.client.get(
                f"{self.base_url}/services/{service}", headers={**self.auth, "Accept": codecs.JSON}
            )
        return raise_for_body(response)

    async def call(
        self,
        service: str,
        method: str,
        inputs: dict[str, Any],
        bindings: dict[str, str],
        timeout_s: float | None,
    ) -> dict[str, Any]:
        with _reaching(self.base_url):
            response = await self.client.post(
                **_call_request(self, service, method, inputs, bindings, timeout_s)
            )
        return raise_for_body(response)

    async def submit(
        self,
        service: str,
        method: str,
        inputs: dict[str, Any],
        bindings: dict[str, str],
        timeout_s: float | None,
    ) -> str:
        request = _call_request(self, service, method, inputs, bindings, timeout_s)
        request["params"]["async"] = "1"
        request["timeout"] = httpx.Timeout(60, connect=10)
        with _reaching(self.base_url):
            response = await self.client.post(**request)
        return str(raise_for_body(response)["call_id"])

    async def call_status(self, call_id: str, wait_s: float = 0.0) -> dict[str, Any]:
        with _reaching(self.base_url):
            response = await self.client.get(**_status_request(self, call_id, wait_s))
        return raise_for_body(response)

    async def cancel(self, call_id: str) -> str:
        with _reaching(self.base_url):
            response = await self.client.delete(
                f"{self.base_url}/calls/{call_id}", headers={**self.auth, "Accept": codecs.JSON}
            )
        return str(raise_for_body(response)["status"])

    async def aclose(self) -> None:
        await self.client.aclose()
