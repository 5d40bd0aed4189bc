"""The service process: one child of the worker that holds the service instance.

The worker talks to it over a pipe. Running calls in a child is what lets a deadline or a
cancellation really stop a call stuck in native code: the worker kills the child and starts a
fresh one (running ``@startup`` again). Messages are msgpack lists:

    worker -> child   ["call", call_id, method, inputs]     ["shutdown"]
    child -> worker   ["ready"]  ["startup_failed", error]  ["progress", fraction, message]
                      ["result", ok, outputs | error, status]
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import time
import traceback
from collections.abc import Callable, Mapping
from multiprocessing.connection import Connection
from typing import Any

import msgpack

from brass import codecs
from brass.context import ClusterContext, set_cluster
from brass.errors import (
    BrassError,
    CallCancelled,
    DeadlineExceeded,
    InputError,
    ServiceError,
)
from brass.lifecycle import die_with_parent
from brass.loading import load_class
from brass.service import DataResource, Service, shutdown_hooks, spec_of, startup_hooks
from brass.spec import ServiceSpec

__all__ = ["Executor", "Outcome"]

log = logging.getLogger("brass.worker")

Outcome = tuple[bool, Any, int]  # ok, outputs bytes or error dict, HTTP status
TICK_S = 0.1  # how often a running call is checked for cancellation and its lease extended


def _pack(*items: Any) -> bytes:
    packed: bytes = msgpack.packb(list(items), use_bin_type=True)
    return packed


def _error_outcome(error: BrassError) -> Outcome:
    return False, error.to_dict(), error.status


def _service_error(exc: BaseException, debug: bool) -> ServiceError:
    details: dict[str, Any] = {"exception": type(exc).__name__}
    if debug:
        details["traceback"] = traceback.format_exc()
    return ServiceError(f"{type(exc).__name__}: {exc}", **details)


class _Child:
    """Runs inside the service process."""

    def __init__(
        self,
        conn: Connection,
        start: Mapping[str, Any],
        mounts: Mapping[str, Any],
        debug: bool,
        context: Mapping[str, Any],
    ) -> None:
        self.conn = conn
        self.debug = debug
        cls = load_class(start)
        self.spec = ServiceSpec.parse(spec_of(cls))
        resources = {
            name: DataResource(name, m["path"], m.get("mode", "r"), m.get("dataset", ""))
            for name, m in mounts.items()
        }
        self.instance: Service = cls(resources)
        self.instance._progress = self._send_progress
        self.cls = cls
        if context.get("redis_url"):
            set_cluster(ClusterContext(**context))

    def _send_progress(self, fraction: float, message: str | None) -> None:
        self.conn.send_bytes(_pack("progress", fraction, message))

    def run_hooks(self, hooks: list[str]) -> None:
        for name in hooks:
            getattr(self.instance, name)()

    def call(self, method_name: str, raw_inputs: bytes) -> Outcome:
        try:
            method = self.spec.method(method_name)
            inputs = method.validate_inputs(codecs.decode(raw_inputs, codecs.MSGPACK))
        except BrassError as exc:
            return _error_outcome(exc)
        try:
            returned = getattr(self.instance, method_name)(**inputs)
        except BrassError as exc:  # a service may raise Brass errors on purpose (400, 404)
            return _error_outcome(exc)
        except Exception as exc:
            return _error_outcome(_service_error(exc, self.debug))
        try:
            outputs = method.outputs_from_return(returned)
            return True, codecs.encode(outputs, codecs.MSGPACK), 200
        except InputError as exc:
            return _error_outcome(ServiceError(f"the service returned a bad {exc.message}"))
        except Exception as exc:
            return _error_outcome(_service_error(exc, self.debug))

    def serve(self) -> None:
        while True:
            try:
                message = msgpack.unpackb(self.conn.recv_bytes(), raw=False)
            except EOFError:
                return
            if message[0] == "shutdown":
                self.run_hooks(shutdown_hooks(self.cls))
                return
            _, _call_id, method_name, raw_inputs = message
            ok, payload, status = self.call(method_name, raw_inputs)
            self.conn.send_bytes(_pack("result", ok, payload, status))


def _child_main(
    conn: Connection,
    start: Mapping[str, Any],
    mounts: Mapping[str, Any],
    debug: bool,
    context: Mapping[str, Any],
) -> None:
    # The worker handles SIGINT/SIGTERM (drain); the child only dies when told or killed.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    die_with_parent(signal.SIGKILL)  # a worker killed outright takes its call down with it
    try:
        child = _Child(conn, start, mounts, debug, context)
        child.run_hooks(startup_hooks(child.cls))
    except Exception as exc:
        conn.send_bytes(_pack("startup_failed", _service_error(exc, True).to_dict()))
        return
    conn.send_bytes(_pack("ready"))
    child.serve()


class StartupFailed(Exception):
    pass


class Executor:
    """The worker's handle on its service process."""

    def __init__(
        self,
        start: Mapping[str, Any],
        mounts: Mapping[str, Any],
        *,
        debug: bool,
        context: Mapping[str, Any],
        startup_timeout_s: float = 600.0,
    ) -> None:
        self.start_info = dict(start)
        self.mounts = dict(mounts)
        self.debug = debug
        self.context = dict(context)
        self.startup_timeout_s = startup_timeout_s
        self._ctx = multiprocessing.get_context("spawn")
        self.process: Any = None
        self.conn: Connection | None = None

    def start(self) -> None:
        parent, child = self._ctx.Pipe(duplex=True)
        self.process = self._ctx.Process(
            target=_child_main,
            args=(child, self.start_info, self.mounts, self.debug, self.context),
            name="brass-service",
            daemon=True,
        )
        began = time.monotonic()
        self.process.start()
        child.close()
        self.conn = parent
        if not parent.poll(self.startup_timeout_s):
            self.kill()
            raise StartupFailed(f"the service did not start within {self.startup_timeout_s} s")
        try:
            message = msgpack.unpackb(parent.recv_bytes(), raw=False)
        except EOFError:
            raise StartupFailed(
                f"the service process exited (code {self.process.exitcode})"
            ) from None
        if message[0] != "ready":
            self.kill()
            raise StartupFailed(message[1].get("message", "startup failed"))
        log.info("service process %s ready in %.2f s", self.process.pid, time.monotonic() - began)

    def kill(self) -> None:
        if self.process is not None and self.process.is_alive():
            os.kill(self.process.pid, signal.SIGKILL)
            self.process.join(5)
        if self.conn is not None:
            self.conn.close()
        self.process, self.conn = None, None

    def restart(self) -> None:
        self.kill()
        self.start()

    def run(
        self,
        call_id: str,
        method: str,
        inputs: bytes,
        deadline_ms: int,
        tick: Callable[[], str | None],
        on_progress: Callable[[float, str | None], None],
    ) -> Outcome:
        """Run one call. ``tick`` is polled while it runs; a non-None answer ("cancel")
        stops it, as does the deadline: the child is killed and started again."""
        assert self.conn is not None
        self.conn.send_bytes(_pack("call", call_id, method, inputs))
        next_tick = time.monotonic() + TICK_S
        while True:
            remaining_s = deadline_ms / 1000 - time.time()
            if remaining_s <= 0:
                self.restart()
                return _error_outcome(
                    DeadlineExceeded(f"{method} did not finish before its deadline", method=method)
                )
            if self.conn.poll(min(remaining_s, max(next_tick - time.monotonic(), 0.0))):
                try:
                    message = msgpack.unpackb(self.conn.recv_bytes(), raw=False)
                except EOFError:
                    return self._died(method)
                if message[0] == "result":
                    _, ok, payload, status = message
                    return ok, payload, status
                on_progress(message[1], message[2])
            elif not self.process.is_alive():
                return self._died(method)
            if time.monotonic() >= next_tick:
                # Ticks keep their pace however chatty the call is with its progress.
                next_tick = time.monotonic() + TICK_S
                if tick() == "cancel":
                    self.restart()
                    return _error_outcome(CallCancelled(f"{method} was cancelled", method=method))

    def _died(self, method: str) -> Outcome:
        code = self.process.exitcode if self.process is not None else None
        reason = f"signal {-code}" if code is not None and code < 0 else f"exit code {code}"
        self.restart()
        return _error_outcome(
            ServiceError(
                f"the service process died ({reason}) while running {method}",
                exception="ProcessDied",
            )
        )

    def shutdown(self, timeout_s: float = 30.0) -> None:
        if self.conn is None or self.process is None:
            return
        try:
            self.conn.send_bytes(_pack("shutdown"))
            self.process.join(timeout_s)
        except (BrokenPipeError, OSError):
            pass
        self.kill()
