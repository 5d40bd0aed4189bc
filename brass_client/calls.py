"""Handles of submitted calls: ``method.submit(...)`` returns one.

A ``Call`` is a ``concurrent.futures.Future`` of the method's result (``result(timeout)``,
``done()``, callbacks, ``concurrent.futures.wait`` all work) that also knows its ``call_id``,
asks the server for its ``status()`` and ``progress``, and ``cancel()``s the remote call: a
queued call never starts, a running one is stopped by its worker, and ``result()`` then
raises ``CallCancelled``. ``AsyncCall`` is the same for the asyncio proxy, as coroutines.
"""

from __future__ import annotations

import time
from collections.abc import Awaitable, Callable
from concurrent.futures import Future
from typing import Any

from brass import protocol as p
from brass.errors import error_from_dict

__all__ = ["AsyncCall", "Call", "RemoteCall", "outputs_of"]

#: How long one long poll of ``GET /calls/{id}?wait_s=`` waits (the server's cap is 60 s).
LONG_POLL_S = 30.0


def outputs_of(body: dict[str, Any]) -> dict[str, Any]:
    """The outputs of a final ``GET /calls/{id}`` body, or the error it names, raised."""
    if body.get("status") == p.DONE:
        return dict(body.get("outputs") or {})
    raise error_from_dict(body.get("error") or {"type": "", "message": str(body)})


class RemoteCall(Future[dict[str, Any]]):
    """A transport's submitted call: a Future of its raw outputs, its id, and how to ask
    about it and cancel it."""

    def __init__(
        self, call_id: str, status: Callable[[], dict[str, Any]], cancel: Callable[[], str]
    ) -> None:
        super().__init__()
        self.call_id = call_id
        self._status = status
        self._cancel = cancel

    def status(self) -> dict[str, Any]:
        return self._status()

    def cancel_remote(self) -> str:
        return self._cancel()


class Call(Future[Any]):
    """A submitted call, as ``method.submit(...)`` returns it (see the module)."""

    def __init__(self, remote: RemoteCall, unpack: Callable[[dict[str, Any]], Any]) -> None:
        super().__init__()
        self._remote = remote
        self._last: dict[str, Any] = {}
        remote.add_done_callback(lambda raw: self._finish(raw, unpack))

    def _finish(self, raw: Future[dict[str, Any]], unpack: Callable[[dict[str, Any]], Any]) -> None:
        error = raw.exception()
        if error is not None:
            self.set_exception(error)
            return
        try:
            self.set_result(unpack(raw.result()))
        except Exception as exc:
            self.set_exception(exc)

    @property
    def call_id(self) -> str:
        return self._remote.call_id

    def status(self) -> dict[str, Any]:
        """The call as the server sees it now: ``status`` (queued, running, done, failed,
        cancelled), ``progress``, ``message``, times."""
        self._last = self._remote.status()
        return self._last

    @property
    def progress(self) -> float:
        """Progress the service reported (0..1), asked of the server now."""
        return float(self.status().get("progress") or 0.0)

    def cancel(self) -> bool:
        """Cancel the remote call. True if it was still queued or running (it never starts,
        or its worker stops it, and ``result()`` raises ``CallCancelled``); False if it had
        finished already."""
        if self.done():
            return False
        return self._remote.cancel_remote() in (p.CANCELLED, "cancelling")

    def __repr__(self) -> str:
        state = "done" if self.done() else "pending"
        return f"<brass call {self.call_id} {state}>"


class AsyncCall:
    """A call submitted through the asyncio proxy: ``await call.result(timeout)``,
    ``await call.status()``, ``await call.cancel()``, ``call.call_id``."""

    def __init__(
        self,
        call_id: str,
        get: Callable[[float], Awaitable[dict[str, Any]]],
        cancel: Callable[[], Awaitable[str]],
        unpack: Callable[[dict[str, Any]], Any],
    ) -> None:
        self.call_id = call_id
        self._get = get
        self._cancel = cancel
        self._unpack = unpack
        self._final: dict[str, Any] | None = None

    async def status(self) -> dict[str, Any]:
        body = await self._get(0.0)
        if body.get("status") in p.FINAL_STATUSES:
            self._final = body
        return body

    async def result(self, timeout: float | None = None) -> Any:
        """The method's result once the call is over (its error raised); ``timeout``
        seconds at most (``asyncio.TimeoutError``), or as long as the call takes."""
        until = None if timeout is None else time.monotonic() + timeout
        while self._final is None:
            left = LONG_POLL_S if until is None else min(LONG_POLL_S, until - time.monotonic())
            if left <= 0:
                raise TimeoutError(f"call {self.call_id} is not over yet")
            body = await self._get(left)
            if body.get("status") in p.FINAL_STATUSES:
                self._final = body
        return self._unpack(outputs_of(self._final))

    async def cancel(self) -> bool:
        """Cancel the remote call (see ``Call.cancel``)."""
        if self._final is not None:
            return False
        return (await self._cancel()) in (p.CANCELLED, "cancelling")

    def __repr__(self) -> str:
        return f"<brass call {self.call_id}>"


def wait_for_final(get: Callable[[float], dict[str, Any]]) -> dict[str, Any]:
    """Long-poll ``GET /calls/{id}`` until the call is final (the server ends every call by
    its deadline)."""
    while True:
        body = get(LONG_POLL_S)
        if body.get("status") in p.FINAL_STATUSES:
            return body
