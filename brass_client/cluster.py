"""Calling services from inside a service, straight through Redis (no HTTP hop).

``brass.connect('example/Echo')`` in a service method uses this transport: it reads the
registry, resolves dataset bindings, puts envelopes on the target queues and waits on a
reply stream of its own, read by one background thread that resolves every call's future.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import logging
import os
import threading
import time
from concurrent.futures import Future
from typing import Any

import redis

from brass import core, valkey
from brass import protocol as p
from brass.errors import DeadlineExceeded, error_from_dict
from brass.names import parse_ref
from brass_client.calls import RemoteCall

__all__ = ["ClusterTransport"]

log = logging.getLogger("brass.cluster")

#: Entries read off the reply stream at once, and how long one read blocks.
_REPLY_BATCH = 1000
_REPLY_BLOCK_MS = 1000
#: Pause before reading again after Redis went away.
_RETRY_S = 0.5


class ClusterTransport:
    def __init__(
        self,
        redis_url: str,
        call_timeout_s: float = 300.0,
        result_ttl_s: int = 120,
        reply_prefix: str = "svc",
    ) -> None:
        # Typed Any: redis-py's reply types are unions of every possible shape.
        self.redis: Any = valkey.connect(redis_url)
        self.reader_redis: Any = valkey.connect(redis_url)
        self.call_timeout_s = call_timeout_s
        self.result_ttl_s = result_ttl_s
        self.reply = p.reply_stream(f"{reply_prefix}-{os.getpid()}-{os.urandom(4).hex()}")
        self._waiters: dict[str, Future[dict[str, Any]]] = {}
        self._lock = threading.Lock()
        self._reader: threading.Thread | None = None
        self._registrations = core.QueueRegistrations()
        self._touched_at = float("-inf")

    def describe(self, service: str) -> dict[str, Any]:
        name, version = parse_ref(service, "service")
        entry = core.decode_service_hash(name, self.redis.hgetall(p.service_key(name)))
        chosen = entry.version(version)
        spec = entry.records[chosen].spec
        return {"name": name, "version": chosen, "latest": entry.latest, **spec}

    def _resolve(self, resource: str, ref: str) -> str:
        name, version = parse_ref(ref, resource)
        values = self.redis.hmget(p.dataset_key(name), core.DATASET_HEAD_FIELDS)
        return core.bound_version(name, core.dataset_head(name, values), version)

    def submit(
        self,
        service: str,
        method: str,
        inputs: dict[str, Any],
        bindings: dict[str, str],
        timeout_s: float | None,
    ) -> RemoteCall:
        name, _, version = service.rpartition("@")
        envelope = core.new_envelope(
            service=name,
            version=int(version),
            method=method,
            inputs=inputs,
            bindings={k: self._resolve(k, v) for k, v in bindings.items()},
            reply=self.reply,
            timeout_s=timeout_s or self.call_timeout_s,
        )
        future = RemoteCall(
            envelope.id,
            lambda: self._status(envelope.id),
            lambda: self._request_cancel(envelope.id),
        )
        with self._lock:
            self._waiters[envelope.id] = future
            if self._reader is None:
                self._reader = threading.Thread(
                    target=self._read, daemon=True, name="brass-replies"
                )
                self._reader.start()
        now = core.now_ms()
        ttl = core.record_ttl_s(envelope, self.result_ttl_s, self.result_ttl_s, now)
        register = self._registrations.due(envelope.queue, now / 1000)
        pipe = self.redis.pipeline(transaction=False)
        if time.monotonic() - self._touched_at > p.REPLY_STREAM_TTL_S / 4:
            # The reply stream exists before any reply (workers never create one), and
            # expires once this process is gone.
            pipe.xadd(self.reply, {b"hello": b"1"})
            pipe.expire(self.reply, p.REPLY_STREAM_TTL_S)
            self._touched_at = time.monotonic()
        p.stage_submit(pipe, envelope, ttl, now, register)
        try:
            pipe.execute()
        except BaseException:
            with self._lock:
                self._waiters.pop(envelope.id, None)
            self._registrations.forget(envelope.queue)
            raise
        return future

    def _status(self, call_id: str) -> dict[str, Any]:
        raw = self.redis.hgetall(p.call_key(call_id))
        record = {k.decode(): v.decode() for k, v in raw.items()}
        if record.get("status") in p.FINAL_STATUSES:
            stored = self.redis.get(p.result_key(call_id))
            if stored:  # the first result stays (``p.finish_transaction``): its status
                record["status"] = p.final_status(p.CallResult.unpack(stored))
        return core.describe_call(call_id, record, None)

    def _request_cancel(self, call_id: str) -> str:
        """Flag the call cancelled: a worker that has not started it never will, and one
        running it stops it (the result, ``CallCancelled``, comes as any other)."""
        self.redis.hset(p.call_key(call_id), "cancel", "1")
        return "cancelling"

    def call(
        self,
        service: str,
        method: str,
        inputs: dict[str, Any],
        bindings: dict[str, str],
        timeout_s: float | None,
    ) -> dict[str, Any]:
        future = self.submit(service, method, inputs, bindings, timeout_s)
        wait_s = (timeout_s or self.call_timeout_s) + core.DEADLINE_GRACE_S
        try:
            return future.result(timeout=wait_s)
        except concurrent.futures.TimeoutError:
            raise DeadlineExceeded(
                f"{service}.{method} gave no result within {wait_s:.0f} s"
            ) from None

    def _read(self) -> None:
        last_id = "0-0"
        while True:
            try:
                replies = self.reader_redis.xread(
                    {self.reply: last_id}, count=_REPLY_BATCH, block=_REPLY_BLOCK_MS
                )
            except redis.RedisError:  # the server restarts: the calls wait, with deadlines
                time.sleep(_RETRY_S)
                continue
            if not replies:
                continue
            entries = replies[0][1]
            unreadable: list[tuple[Any, str]] = []
            for result in core.results_from_entries(entries, unreadable):
                with self._lock:
                    future = self._waiters.pop(result.id, None)
                if future is None:
                    continue
                try:
                    if result.ok:
                        future.set_result(core.decode_outputs(result))
                    else:
                        future.set_exception(error_from_dict(result.error or {}, result.status))
                except Exception as exc:  # outputs that cannot be decoded: this call's error
                    future.set_exception(exc)
            for entry_id, why in unreadable:
                log.warning("skipped reply entry %s, not a call result: %s", entry_id, why)
            last_id = entries[-1][0].decode()
            with contextlib.suppress(redis.RedisError):
                self.reader_redis.xtrim(self.reply, minid=core.trim_minid(last_id))
                self.reader_redis.expire(self.reply, p.REPLY_STREAM_TTL_S)
