"""The one home of Redis key names, message envelopes, TTLs and call-state scripts.

Queues: one Redis Stream per (service, version, data-resource bindings), consumer group
``workers``. Every key of one queue carries the queue's name as a hash tag, and every key of
one call carries the call id as a hash tag, so each group of keys stays on one Redis Cluster
slot and each script touches one slot only.

The state of a call lives in its call record (a hash), whose ``status`` moves
``queued -> running -> done | failed | cancelled`` only through the scripts below, so a
withdrawal (no worker came), a cancellation and a worker's start never race. A fast call may
go from ``queued`` straight to ``done``: a worker marks a first delivery ``running`` only once
it has run for a tick (``brass_worker.worker``), which keeps that round trip off the fast
path. Services keep no state, so a call that was withdrawn in that window and ran anyway
did no harm; its result is not stored over the withdrawal's.
"""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

from brass import codecs

__all__ = [
    "GROUP",
    "CallEnvelope",
    "CallResult",
    "QueueInfo",
    "new_call_id",
    "queue_name",
]

PREFIX = "brass"
GROUP = "workers"
ENTRY_FIELD = b"e"
REPLY_FIELD = b"r"

# Statuses of a call record.
QUEUED, RUNNING, DONE, FAILED, CANCELLED = "queued", "running", "done", "failed", "cancelled"
FINAL_STATUSES = (DONE, FAILED, CANCELLED)

# Time constants that are protocol, not tuning.
HEARTBEAT_INTERVAL_S = 1.0
HEARTBEAT_TTL_S = 5
REPLY_STREAM_TTL_S = 3600
REPLY_STREAM_MAXLEN = 100_000
#: Pub/sub channel on which a change to a service or a dataset is announced, so gateways drop
#: what they cached about it. Messages: ``"service <name>"`` or ``"dataset <name>"``.
REGISTRY_CHANNEL = f"{PREFIX}:registry"


def announcement(kind: str, name: str) -> str:
    return f"{kind} {name}"


def parse_announcement(data: bytes | str) -> tuple[str, str]:
    text = data.decode() if isinstance(data, bytes) else data
    kind, _, name = text.partition(" ")
    return kind, name


_ID_BYTES = 12
_random_pool = bytearray()
os.register_at_fork(after_in_child=_random_pool.clear)  # a forked child must not reuse ids


def new_call_id() -> str:
    """A random call id (96 bits). Random bytes are fetched 4 KiB at a time: one system call
    per 341 ids, instead of one each."""
    if len(_random_pool) < _ID_BYTES:
        _random_pool.extend(secrets.token_bytes(4096))
    chunk = _random_pool[-_ID_BYTES:]
    del _random_pool[-_ID_BYTES:]
    return chunk.hex()


def queue_name(service: str, version: int, bindings: Mapping[str, str]) -> str:
    """Canonical queue name: ``example/Kinematics@1?robot=robots/PR2@1``."""
    base = f"{service}@{version}"
    if not bindings:
        return base
    return base + "?" + "&".join(f"{k}={bindings[k]}" for k in sorted(bindings))


def parse_queue_name(queue: str) -> tuple[str, int, dict[str, str]]:
    base, _, query = queue.partition("?")
    service, _, version = base.rpartition("@")
    bindings = dict(part.split("=", 1) for part in query.split("&")) if query else {}
    return service, int(version), bindings


# --- keys -------------------------------------------------------------------------------


def queue_stream(queue: str) -> str:
    return f"{PREFIX}:q:{{{queue}}}"


def dead_letter_stream(queue: str) -> str:
    return f"{PREFIX}:dlq:{{{queue}}}"


QUEUES_KEY = f"{PREFIX}:queues"  # hash: queue name -> QueueInfo (JSON)


def reply_stream(owner: str) -> str:
    return f"{PREFIX}:replies:{{{owner}}}"


def call_key(call_id: str) -> str:
    return f"{PREFIX}:call:{{{call_id}}}"


def result_key(call_id: str) -> str:
    return f"{PREFIX}:result:{{{call_id}}}"


def worker_key(worker_id: str) -> str:
    return f"{PREFIX}:worker:{{{worker_id}}}"


WORKER_PATTERN = f"{PREFIX}:worker:*"
SERVICES_KEY = f"{PREFIX}:services"  # set of service names


def service_key(name: str) -> str:
    """Hash: version number -> ServiceRecord JSON; field ``latest`` -> newest version."""
    return f"{PREFIX}:service:{{{name}}}"


DATASETS_KEY = f"{PREFIX}:datasets"  # set of dataset names


def dataset_key(name: str) -> str:
    """Hash: ``kind``, ``created_ms``, ``latest``, and ``v<N>`` -> version summary JSON."""
    return f"{PREFIX}:dataset:{{{name}}}"


# --- messages ---------------------------------------------------------------------------


@dataclass
class CallEnvelope:
    """One call on a queue. ``bindings`` map data resources to ``dataset@version``.

    ``inputs`` stays msgpack-encoded: the worker hands it to the service process untouched.
    """

    id: str
    service: str
    version: int
    method: str
    inputs: bytes
    bindings: dict[str, str]
    reply: str
    deadline_ms: int
    attempt: int = 1
    tracked: bool = False  # asynchronous calls: the worker records progress

    def pack(self) -> bytes:
        return codecs.encode(
            {
                "id": self.id,
                "service": self.service,
                "version": self.version,
                "method": self.method,
                "inputs": self.inputs,
                "bindings": self.bindings,
                "reply": self.reply,
                "deadline_ms": self.deadline_ms,
                "attempt": self.attempt,
                "tracked": self.tracked,
            },
            codecs.MSGPACK,
        )

    @classmethod
    def unpack(cls, data: bytes) -> CallEnvelope:
        return cls(**codecs.decode(data, codecs.MSGPACK))

    @property
    def queue(self) -> str:
        return queue_name(self.service, self.version, self.bindings)


@dataclass
class CallResult:
    """The outcome of a call. ``outputs`` stays msgpack-encoded so it can pass through."""

    id: str
    ok: bool
    outputs: bytes | None = None
    error: dict[str, Any] | None = None
    status: int = 200
    worker: str = ""
    attempt: int = 1
    elapsed_ms: float = 0.0

    def pack(self) -> bytes:
        return codecs.encode(
            {
                "id": self.id,
                "ok": self.ok,
                "outputs": self.outputs,
                "error": self.error,
                "status": self.status,
                "worker": self.worker,
                "attempt": self.attempt,
                "elapsed_ms": self.elapsed_ms,
            },
            codecs.MSGPACK,
        )

    @classmethod
    def unpack(cls, data: bytes) -> CallResult:
        return cls(**codecs.decode(data, codecs.MSGPACK))

    @classmethod
    def failure(cls, call_id: str, error: Any, **kw: Any) -> CallResult:
        return cls(call_id, False, error=error.to_dict(), status=error.status, **kw)


@dataclass
class QueueInfo:
    service: str
    version: int
    bindings: dict[str, str] = field(default_factory=dict)


def stage_submit(
    pipe: Any,
    envelope: CallEnvelope,
    record_ttl_s: int,
    now_ms: int,
    known_queues: set[str] | None = None,
) -> None:
    """Add the commands that queue a call to a pipeline (sync or asyncio): its record first,
    so it can be looked up at once, then the queue entry, then the queue's registration
    (for the orchestrator; skipped for queues in ``known_queues``, which it then joins)."""
    queue = envelope.queue
    key = call_key(envelope.id)
    pipe.hset(
        key,
        mapping={
            "status": QUEUED,
            "service": f"{envelope.service}@{envelope.version}",
            "method": envelope.method,
            "queue": queue,
            "reply": envelope.reply,
            "created_ms": now_ms,
            "deadline_ms": envelope.deadline_ms,
        },
    )
    pipe.expire(key, record_ttl_s)
    pipe.xadd(queue_stream(queue), {ENTRY_FIELD: envelope.pack()})
    if known_queues is not None and queue in known_queues:
        return
    info = QueueInfo(envelope.service, envelope.version, envelope.bindings)
    pipe.hsetnx(QUEUES_KEY, queue, json.dumps(asdict(info)))
    if known_queues is not None:
        known_queues.add(queue)


def record_ttl_s(
    envelope: CallEnvelope, result_ttl_s: int, sync_result_ttl_s: int, now_ms: int
) -> int:
    """A call record lives at least until a minute after the call's deadline."""
    ttl = result_ttl_s if envelope.tracked else sync_result_ttl_s
    return max(ttl, (envelope.deadline_ms - now_ms) // 1000 + 60)


# --- call-state scripts (each touches the keys of one call only) -------------------------

#: KEYS: call record. ARGV: worker id, attempt, now_ms.
#: Returns "run" when this worker may run the call, else the status that forbids it.
START_SCRIPT = """
local st = redis.call('HGET', KEYS[1], 'status')
if not st then
  redis.call('HSET', KEYS[1], 'status', 'running', 'worker', ARGV[1], 'attempt', ARGV[2],
             'started_ms', ARGV[3])
  return 'run'
end
if st == 'running' and redis.call('HGET', KEYS[1], 'worker') == ARGV[1] and
    redis.call('HGET', KEYS[1], 'attempt') == ARGV[2] then
  return 'run'  -- this worker started it already: starting again is harmless
end
if st == 'queued' or (st == 'running' and
    tonumber(ARGV[2]) > tonumber(redis.call('HGET', KEYS[1], 'attempt') or '0')) then
  if redis.call('HGET', KEYS[1], 'cancel') then
    return 'cancelled'
  end
  redis.call('HSET', KEYS[1], 'status', 'running', 'worker', ARGV[1], 'attempt', ARGV[2],
             'started_ms', ARGV[3])
  return 'run'
end
return st
"""

#: KEYS: call record, result key. ARGV: status, result bytes, ttl_s, now_ms.
#: Stores a final result unless the call already has one; returns 1 if stored.
FINISH_SCRIPT = """
local st = redis.call('HGET', KEYS[1], 'status')
if st == 'done' or st == 'failed' or st == 'cancelled' then
  return 0
end
redis.call('HSET', KEYS[1], 'status', ARGV[1], 'finished_ms', ARGV[4])
redis.call('EXPIRE', KEYS[1], ARGV[3])
redis.call('SET', KEYS[2], ARGV[2], 'EX', ARGV[3])
return 1
"""

#: KEYS: call record, result key. ARGV: status, result bytes, ttl_s, now_ms.
#: Gives a call that no worker has started its final result; returns 1 if it did.
WITHDRAW_SCRIPT = """
if redis.call('HGET', KEYS[1], 'status') ~= 'queued' then
  return 0
end
redis.call('HSET', KEYS[1], 'status', ARGV[1], 'finished_ms', ARGV[4])
redis.call('EXPIRE', KEYS[1], ARGV[3])
redis.call('SET', KEYS[2], ARGV[2], 'EX', ARGV[3])
return 1
"""

#: KEYS: call record. Asks a running call to stop; returns its status.
CANCEL_SCRIPT = """
local st = redis.call('HGET', KEYS[1], 'status')
if st == 'running' then
  redis.call('HSET', KEYS[1], 'cancel', '1')
end
return st
"""

# --- registry scripts ----------------------------------------------------------------------

#: KEYS: service hash. ARGV: record JSON. Adds the next version; returns its number.
REGISTER_SCRIPT = """
local v = redis.call('HINCRBY', KEYS[1], 'latest', 1)
redis.call('HSET', KEYS[1], tostring(v), ARGV[1])
return v
"""

#: KEYS: dataset hash. ARGV: summary JSON, digest. Adds a version unless the newest has
#: this digest; returns {version, created (1/0)}.
DATASET_VERSION_SCRIPT = """
local latest = tonumber(redis.call('HGET', KEYS[1], 'latest') or '0')
if latest > 0 and redis.call('HGET', KEYS[1], 'digest') == ARGV[2] then
  return {latest, 0}
end
local v = latest + 1
redis.call('HSET', KEYS[1], 'latest', v, 'digest', ARGV[2], 'v' .. v, ARGV[1])
return {v, 1}
"""
