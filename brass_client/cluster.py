"""Calling services from inside a service, straight through Redis (no HTTP hop).

``brass.connect('example/Echo')`` in a service method uses this transport: it reads the
registry, resolves dataset bindings, puts envelopes on the target queues and waits on a
reply stream of its own, read by one background thread that resolves every call's future.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import json
import os
import threading
import time
from concurrent.futures import Future
from typing import Any

import redis

from brass import codecs
from brass import protocol as p
from brass.errors import (
    DatasetNotFound,
    DeadlineExceeded,
    ServiceNotFound,
    VersionNotFound,
    error_from_dict,
)
from brass.names import parse_ref

__all__ = ["ClusterTransport"]

_GRACE_S = 5.0  # past a call's deadline, how long to wait for the worker's own answer


class ClusterTransport:
    def __init__(
        self, redis_url: str, call_timeout_s: float = 300.0, result_ttl_s: int = 120
    ) -> None:
        # Typed Any: redis-py's reply types are unions of every possible shape.
        self.redis: Any = redis.Redis.from_url(redis_url)
        self.reader_redis: Any = redis.Redis.from_url(redis_url)
        self.call_timeout_s = call_timeout_s
        self.result_ttl_s = result_ttl_s
        self.reply = p.reply_stream(f"svc-{os.getpid()}-{os.urandom(4).hex()}")
        self._waiters: dict[str, Future[dict[str, Any]]] = {}
        self._lock = threading.Lock()
        self._reader: threading.Thread | None = None

    def describe(self, service: str) -> dict[str, Any]:
        name, version = parse_ref(service, "service")
        raw = self.redis.hgetall(p.service_key(name))
        if not raw:
            raise ServiceNotFound(f"no service named {name!r} is loaded", service=name)
        latest = int(raw.pop(b"latest"))
        version = version or latest
        record = raw.get(str(version).encode())
        if record is None:
            raise VersionNotFound(f"{name} has no version {version}", service=name)
        return {"name": name, "version": version, "latest": latest, **json.loads(record)["spec"]}

    def _resolve(self, resource: str, ref: str) -> str:
        name, version = parse_ref(ref, resource)
        key = p.dataset_key(name)
        if version is None:
            latest = self.redis.hget(key, "latest")
            if latest is None:
                raise DatasetNotFound(f"dataset {name} does not exist or has no version")
            version = int(latest)
        elif not self.redis.hexists(key, f"v{version}"):
            raise DatasetNotFound(f"dataset {name} has no version {version}")
        return f"{name}@{version}"

    def submit(
        self,
        service: str,
        method: str,
        inputs: dict[str, Any],
        bindings: dict[str, str],
        timeout_s: float | None,
    ) -> Future[dict[str, Any]]:
        name, _, version = service.rpartition("@")
        envelope = p.CallEnvelope(
            id=p.new_call_id(),
            service=name,
            version=int(version),
            method=method,
            inputs=codecs.encode(inputs, codecs.MSGPACK),
            bindings={k: self._resolve(k, v) for k, v in bindings.items()},
            reply=self.reply,
            deadline_ms=int((time.time() + (timeout_s or self.call_timeout_s)) * 1000),
        )
        future: Future[dict[str, Any]] = Future()
        with self._lock:
            self._waiters[envelope.id] = future
            if self._reader is None:
                self._reader = threading.Thread(
                    target=self._read, daemon=True, name="brass-replies"
                )
                self._reader.start()
        now = int(time.time() * 1000)
        pipe = self.redis.pipeline(transaction=False)
        p.stage_submit(
            pipe, envelope, p.record_ttl_s(envelope, self.result_ttl_s, self.result_ttl_s, now), now
        )
        pipe.execute()
        return future

    def call(
        self,
        service: str,
        method: str,
        inputs: dict[str, Any],
        bindings: dict[str, str],
        timeout_s: float | None,
    ) -> dict[str, Any]:
        future = self.submit(service, method, inputs, bindings, timeout_s)
        wait_s = (timeout_s or self.call_timeout_s) + _GRACE_S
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
                replies = self.reader_redis.xread({self.reply: last_id}, count=1000, block=1000)
            except redis.RedisError:  # the server restarts: the calls wait, with deadlines
                time.sleep(0.5)
                continue
            if not replies:
                continue
            entries = replies[0][1]
            for _, fields in entries:
                result = p.CallResult.unpack(fields[p.REPLY_FIELD])
                with self._lock:
                    future = self._waiters.pop(result.id, None)
                if future is None:
                    continue
                if result.ok:
                    outputs = (
                        codecs.decode(result.outputs, codecs.MSGPACK) if result.outputs else {}
                    )
                    future.set_result(outputs)
                else:
                    future.set_exception(error_from_dict(result.error or {}, result.status))
            last_id = entries[-1][0].decode()
            millis, _, seq = last_id.partition("-")
            with contextlib.suppress(redis.RedisError):
                self.reader_redis.xtrim(self.reply, minid=f"{millis}-{int(seq) + 1}")
                self.reader_redis.expire(self.reply, p.REPLY_STREAM_TTL_S)
