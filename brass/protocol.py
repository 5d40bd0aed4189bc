"""The one home of Redis key names, message envelopes, TTLs and call-state scripts.

Queues: one Redis Stream per (service, version, data-resource bindings), consumer group
``workers``. Every key of one queue carries the queue's name as a hash tag, and every key of
one call carries the call id as a hash tag, so each group of keys stays on one Redis Cluster
slot and each script touches one slot only.

The state of a call lives in its call record (a hash), whose ``status`` moves
``queued -> running -> done | failed | cancelled`` only through the scripts below. A fast call
may go from ``queued`` straight to ``done``: a worker marks a first delivery ``running`` only
once it has run for a tick (``brass_worker.supervisor``), which keeps that round trip off the
fast path. So a call is withdrawn (no worker came in time) or cancelled while queued by
removing its *entry* first (``DEQUEUE_SCRIPT``: only if no worker has taken it), and only
then given its final result: a caller told that a call is over is told so only of a call no
worker will ever start. A call already taken is cancelled by its worker (the ``cancel`` flag)
and answered ``cancelling``.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any, ClassVar, Self

import msgpack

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
#: How a writable binding ends (``brass.datasets.writable_ref``).
WRITABLE_SUFFIX = "@rw"
GROUP = "workers"
_GROUP_BYTES = GROUP.encode()
ENTRY_FIELD = b"e"
REPLY_FIELD = b"r"
#: On a queue entry re-added for a worker that died: deliveries its call already had. A
#: worker's attempt is this plus the entry's own delivery count.
PRIOR_FIELD = b"a"

# Statuses of a call record.
QUEUED, RUNNING, DONE, FAILED, CANCELLED = "queued", "running", "done", "failed", "cancelled"
FINAL_STATUSES = (DONE, FAILED, CANCELLED)

# Time and size constants that are protocol, not tuning.
HEARTBEAT_INTERVAL_S = 1.0
HEARTBEAT_TTL_S = 5
REPLY_STREAM_TTL_S = 3600
REPLY_STREAM_MAXLEN = 100_000
#: A worker extends the lease of its running call this many times per lease period.
LEASE_EXTENDS_PER_LEASE = 3
#: An idle worker looks for lapsed leases to reclaim this many times per lease period.
RECLAIM_CHECKS_PER_LEASE = 2
#: A call record outlives its call's deadline by this much (for late lookups and redeliveries).
RECORD_TTL_PAST_DEADLINE_S = 60
#: The longest deadline a caller may ask for.
MAX_CALL_TIMEOUT_S = 86_400
#: Dead letters kept per queue (approximately: the oldest are trimmed).
DEAD_LETTER_MAXLEN = 10_000
#: A caller re-stamps the registration of a queue it uses at most this often.
QUEUE_REFRESH_S = 300
#: A queue whose registration is older than this, with nothing in its stream, is pruned.
QUEUE_PRUNE_AFTER_S = 86_400
#: Pub/sub channel on which a change to a service, a dataset or an API key is announced, so
#: gateways drop what they cached about it. Messages: ``"service <name>"``, ``"dataset
#: <name>"``, ``"key <id>"``.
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


def entry_fields(flat: list[Any]) -> dict[Any, Any]:
    """A stream entry's ``[name, value, ...]`` as a dict. Most entries have one field (a call,
    a result): a third of the time of reading one, taking it apart with ``zip``, on our VM."""
    if len(flat) == 2:
        return {flat[0]: flat[1]}
    return dict(zip(flat[::2], flat[1::2], strict=True))


def queue_stream(queue: str) -> str:
    return f"{PREFIX}:q:{{{queue}}}"


def dead_letter_stream(queue: str) -> str:
    return f"{PREFIX}:dlq:{{{queue}}}"


QUEUES_KEY = f"{PREFIX}:queues"  # hash: queue name -> QueueInfo (JSON), pruned when unused


def reply_stream(owner: str) -> str:
    return f"{PREFIX}:replies:{{{owner}}}"


def call_key(call_id: str) -> str:
    return f"{PREFIX}:call:{{{call_id}}}"


def result_key(call_id: str) -> str:
    return f"{PREFIX}:result:{{{call_id}}}"


def pipeline_key(pipeline_id: str) -> str:
    """Hash: a pipeline's ``status``, ``steps`` (JSON: each step's status, call id, time),
    ``principal``, ``created_ms``, ``cancel`` (set to ask it to stop) and, once final,
    ``result`` (msgpack: ``{"outputs": ...}`` or ``{"error": ...}``); with the results' TTL."""
    return f"{PREFIX}:pipeline:{{{pipeline_id}}}"


def worker_key(worker_id: str) -> str:
    return f"{PREFIX}:worker:{{{worker_id}}}"


WORKER_PATTERN = f"{PREFIX}:worker:*"
#: A worker whose service could not start exits with this code, after writing why into its
#: heartbeat key (``startup_failed``: the error), kept for ``STARTUP_FAILURE_TTL_S``.
STARTUP_FAILED_EXIT = 3
STARTUP_FAILURE_TTL_S = 300
#: The consumer name under which the orchestrator fails the queued calls of a service that
#: cannot start (a name no worker has: worker ids are ``w-...`` or ``host-pid-...``).
ORCHESTRATOR_CONSUMER = "brass:orchestrator"
#: Hash: ``<service>`` or ``<service>@<version>`` -> scaling limits JSON (``min``, ``max``,
#: ``target``); a version's own limits win over its service's. Written by the gateway
#: (``PUT /services/{ns}/{name}/_scaling``), read by the orchestrator every step.
SCALING_KEY = f"{PREFIX}:scaling"
#: Hash: queue name -> the error (JSON) of a queue whose service cannot start; calls to it
#: fail at once (``ServiceUnavailable``). Written by the orchestrator, announced as
#: ``"unavailable <queue>"`` on ``REGISTRY_CHANNEL``, cached by gateways.
UNAVAILABLE_KEY = f"{PREFIX}:unavailable"
#: String: the orchestrator's latest view and decisions (JSON, ``STATUS_TTL_S``), which the
#: gateway serves as ``GET /status`` and exports in ``GET /metrics``.
STATUS_KEY = f"{PREFIX}:orchestrator:status"
STATUS_TTL_S = 10
SERVICES_KEY = f"{PREFIX}:services"  # set of service names


def service_key(name: str) -> str:
    """Hash: version number -> ServiceRecord JSON; field ``latest`` -> newest version."""
    return f"{PREFIX}:service:{{{name}}}"


DATASETS_KEY = f"{PREFIX}:datasets"  # set of dataset names
KEYS_KEY = f"{PREFIX}:keys"  # set of API key ids


def api_key_key(key_id: str) -> str:
    """Hash: an API key's name, secret hash, scopes, namespaces (``brass.keys.KeyRecord``)."""
    return f"{PREFIX}:key:{{{key_id}}}"


def rate_key(principal: str) -> str:
    """Hash: the token bucket of one caller (``tokens``, ``at_ms``), with a TTL."""
    return f"{PREFIX}:rate:{{{principal}}}"


def idempotency_key(owner: str, key: str) -> str:
    """String: ``<call id> <request digest>`` of the first call a caller (``owner``: its key
    id, or its address) sent with ``Idempotency-Key: key``; expires with the call's result."""
    digest = hashlib.sha256(key.encode()).hexdigest()[:32]
    return f"{PREFIX}:idem:{{{owner}:{digest}}}"


def dataset_key(name: str) -> str:
    """Hash: ``kind``, ``created_ms``, ``latest``, and ``v<N>`` -> version summary JSON."""
    return f"{PREFIX}:dataset:{{{name}}}"


# --- writable data resources (``brass_worker/writes.py``, ``brass_server/commits.py``) -----

#: Stream of changes workers ask to commit as new dataset versions; gateways apply them
#: (consumer group ``COMMITTERS``): a worker cannot write the store itself.
COMMITS_STREAM = f"{PREFIX}:commits"
COMMITTERS = "committers"
COMMITS_MAXLEN = 10_000
#: The longest a worker waits for a gateway to apply its commit (never past the call's own
#: deadline): the commit's deadline, after which no gateway applies it.
COMMIT_WAIT_S = 30.0
#: A commit read by a gateway that has not answered for this long (it died) is taken over.
COMMIT_CLAIM_IDLE_MS = 5_000
#: The writer lock's lifetime; its holder renews it every third of it.
WRITER_LOCK_MS = 15_000
#: How long a call's commit is remembered (a redelivered call commits once).
COMMITTED_TTL_S = MAX_CALL_TIMEOUT_S


def writer_lock_key(dataset: str) -> str:
    """String: the call id that may write ``dataset`` now (one writer at a time)."""
    return f"{PREFIX}:dataset:{{{dataset}}}:writer"


def committed_key(dataset: str, call_id: str) -> str:
    """String: the version a call's changes to ``dataset`` became."""
    return f"{PREFIX}:dataset:{{{dataset}}}:call:{call_id}"


def commit_reply_key(call_id: str) -> str:
    """List: the outcome of a call's commit, pushed by the gateway that applied it."""
    return f"{PREFIX}:commit:{{{call_id}}}"


def grant_key(call_id: str) -> str:
    """Hash: resource -> dataset a call may write, set by the gateway that checked the
    caller's rights (workers cannot write it, so a service cannot grant itself writes)."""
    return f"{PREFIX}:grant:{{{call_id}}}"


# --- who may touch which keys -----------------------------------------------------------


def _glob_literal(text: str) -> str:
    """``text`` as a literal in a Valkey glob pattern (queue names hold ``?``)."""
    return "".join("\\" + c if c in "*?[]\\" else c for c in text)


def worker_user(queue: str) -> str:
    """The Valkey ACL user of the workers of ``queue``."""
    return "brass-w-" + hashlib.sha256(queue.encode()).hexdigest()[:20]


def worker_acl_rules(queue: str, user: str) -> list[str]:
    """``ACL SETUSER`` rules (without the password) for the workers of ``queue``: a worker
    holds these credentials, and so does the service code it runs.

    It may read and consume its own queue; add calls to other queues (calling services) but
    not read them; read and write call records and results (ids are unguessable, and it cannot
    list keys or read others' queues, replies or heartbeats); send replies but read only its
    own reply streams (``brass:replies:{<user>-...}``); read the registry and datasets, never
    write them; stamp queue registrations. No admin or dangerous commands, no pub/sub."""
    return [
        "reset",
        "on",
        "resetchannels",
        "-@all",
        "+@connection",
        "+@read",
        "+@write",
        "+@stream",
        "+@hash",
        "+@string",
        "+@keyspace",
        "+@scripting",
        "+@transaction",
        "-@admin",
        "-@dangerous",
        "-@pubsub",
        "-keys",
        "-scan",
        *CLUSTER_MAP_COMMANDS,
        f"%RW~{_glob_literal(queue_stream(queue))}",
        f"%RW~{call_key('*')}",
        f"%RW~{result_key('*')}",
        f"%W~{reply_stream('*')}",
        f"%RW~{PREFIX}:replies:{{{user}-*",
        f"%W~{worker_key('*')}",
        f"%W~{_glob_literal(dead_letter_stream(queue))}",
        f"%R~{service_key('*')}",
        f"%R~{dataset_key('*')}",
        *_writer_rules(queue),
        f"%W~{QUEUES_KEY}",
        f"(%W~{PREFIX}:q:* +xadd)",
    ]


def _writer_rules(queue: str) -> list[str]:
    """The writer locks of the datasets ``queue`` writes, their commit stream, and commit
    outcomes (unguessable call ids, as call records)."""
    _, _, bindings = parse_queue_name(queue)
    writes = sorted(
        ref.rpartition("@")[0] for ref in bindings.values() if ref.endswith(WRITABLE_SUFFIX)
    )
    if not writes:
        return []
    return [
        *(f"%RW~{_glob_literal(writer_lock_key(d))}" for d in writes),
        f"%W~{COMMITS_STREAM}",
        f"%RW~{commit_reply_key('*')}",
    ]


GATEWAY_USER = "brass-gateway"
#: What a Cluster client asks to find the slots' nodes (harmless reads, allowed to every
#: user; without a Cluster they fail as "not enabled").
CLUSTER_MAP_COMMANDS = ("+cluster|slots", "+cluster|shards", "+cluster|nodes", "+cluster|info")


def gateway_acl_rules() -> list[str]:
    """``ACL SETUSER`` rules for gateways: every Brass key and channel, no admin or dangerous
    commands (so not ``ACL``: only the operator's connection makes users)."""
    return [
        "reset",
        "on",
        "resetchannels",
        f"~{PREFIX}:*",
        f"&{PREFIX}:*",
        "+@all",
        "-@admin",
        "-@dangerous",
        *CLUSTER_MAP_COMMANDS,
    ]


# --- messages ---------------------------------------------------------------------------


class _Message:
    """``pack``/``unpack`` generated from the dataclass fields. ``unpack`` ignores fields it
    does not know, so a newer sender never breaks an older reader during an upgrade; a field
    renamed since is read under its old name too (``_renamed``). New information that old
    readers need not understand goes in the open ``meta`` mapping."""

    _wire_fields: ClassVar[tuple[str, ...]] = ()
    _known: ClassVar[frozenset[str]] = frozenset()
    _renamed: ClassVar[Mapping[str, str]] = {}
    #: The message never holds an array (its maps are the protocol's own): unpacked without
    #: ``codecs``' hook for arrays, called for every map (a third of an envelope's unpacking).
    #: Any other message is unpacked so too when it cannot hold one (``may_hold_arrays``).
    _plain: ClassVar[bool] = False

    def __init_subclass__(cls, **kw: Any) -> None:
        super().__init_subclass__(**kw)
        # The dataclass decorator runs after this hook: the field names are read lazily.
        cls._wire_fields = ()

    @classmethod
    def _names(cls) -> tuple[str, ...]:
        if not cls._wire_fields:
            cls._wire_fields = tuple(f.name for f in fields(cls))  # type: ignore[arg-type]
            cls._known = frozenset(cls._wire_fields)
        return cls._wire_fields

    def pack(self) -> bytes:
        names = self._wire_fields or self._names()
        fields_set = self.__dict__  # the dataclass sets every field, in order
        if len(fields_set) == len(names):
            return codecs.encode(fields_set, codecs.MSGPACK)
        return codecs.encode({n: getattr(self, n) for n in names}, codecs.MSGPACK)

    @classmethod
    def unpack(cls, data: bytes) -> Self:
        decoded: dict[str, Any]
        if cls._plain or not codecs.may_hold_arrays(data):
            try:
                decoded = msgpack.unpackb(data, strict_map_key=False)
            except Exception as exc:  # as ``codecs.decode`` says it
                raise ValueError(f"invalid msgpack: {exc or type(exc).__name__}") from None
        else:
            decoded = codecs.decode(data, codecs.MSGPACK)
        if type(decoded) is not dict:
            raise ValueError(f"a {cls.__name__} is a map, not {type(decoded).__name__}")
        if not cls._wire_fields:
            cls._names()
        if not decoded.keys() <= cls._known:  # an older sender's names, or a newer sender's
            for old, new in cls._renamed.items():
                if old in decoded:
                    decoded[new] = decoded.pop(old)
            decoded = {k: v for k, v in decoded.items() if k in cls._known}  # what it knows
        try:
            return cls(**decoded)
        except TypeError:  # a field it must have is missing
            missing = [f.name for f in fields(cls) if f.name not in decoded]  # type: ignore[arg-type]
            raise ValueError(f"a {cls.__name__} without {', '.join(missing)}") from None


@dataclass
class CallEnvelope(_Message):
    """One call on a queue. ``bindings`` map data resources to ``dataset@version``.

    ``inputs`` stays msgpack-encoded: the worker hands it to the service process untouched.
    ``is_async``: the caller polls ``GET /calls/{id}`` (no reply stream); the worker records
    progress. ``meta``: open, for what later features carry (principal, trace id, ...).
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
    is_async: bool = False
    meta: dict[str, Any] = field(default_factory=dict)

    _renamed: ClassVar[Mapping[str, str]] = {"tracked": "is_async"}
    _plain = True  # its inputs stay encoded; bindings and meta are the gateway's strings

    @property
    def queue(self) -> str:
        return queue_name(self.service, self.version, self.bindings)


@dataclass
class CallResult(_Message):
    """The outcome of a call. ``outputs`` stays msgpack-encoded so it can pass through.
    ``meta["versions"]``: resource -> ``name@version`` its writes became."""

    id: str
    ok: bool
    outputs: bytes | None = None
    error: dict[str, Any] | None = None
    status: int = 200
    worker: str = ""
    attempt: int = 1
    elapsed_ms: float = 0.0
    meta: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def failure(cls, call_id: str, error: Any, **kw: Any) -> CallResult:
        return cls(call_id, False, error=error.to_dict(), status=error.status, **kw)


@dataclass
class CommitRequest(_Message):
    """A call's changes to one writable resource, on ``COMMITS_STREAM``: files to put (path ->
    bytes) and to delete, on top of version ``base`` (0: the dataset had none)."""

    call_id: str
    resource: str
    dataset: str
    base: int
    put: dict[str, bytes]
    delete: list[str]
    deadline_ms: int
    worker: str = ""
    meta: dict[str, Any] = field(default_factory=dict)


@dataclass
class CommitOutcome(_Message):
    """What became of a ``CommitRequest``: the version made, or an error body."""

    ok: bool
    version: int = 0
    error: dict[str, Any] | None = None


@dataclass
class QueueInfo:
    """A queue's entry in ``brass:queues``: what it serves and when a caller last registered
    it (``seen_ms``), so the orchestrator can prune queues nobody has used for long."""

    service: str
    version: int
    bindings: dict[str, str] = field(default_factory=dict)
    seen_ms: int = 0

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, raw: bytes | str) -> QueueInfo:
        data = json.loads(raw)
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in known})


def stage_submit(
    pipe: Any,
    envelope: CallEnvelope,
    record_ttl_s: int,
    now_ms: int,
    register: bool = True,
) -> int:
    """Add the commands that queue a call to a pipeline (sync or asyncio): its record first,
    so it can be looked up at once, then the queue entry, then (with ``register``) the
    queue's registration for the orchestrator, stamped with the time. Returns the position
    of the ``XADD`` among the pipeline's replies: the entry id, which ``DEQUEUE_SCRIPT``
    needs to withdraw the call."""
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
            "principal": envelope.meta.get("principal", ""),
        },
    )
    pipe.expire(key, record_ttl_s)
    position = len(pipe)
    pipe.xadd(queue_stream(queue), {ENTRY_FIELD: envelope.pack()})
    if register:
        stage_registration(pipe, envelope, now_ms)
    return position


def stage_registration(pipe: Any, envelope: CallEnvelope, now_ms: int) -> None:
    """Add the queue's registration for the orchestrator, stamped with the time."""
    info = QueueInfo(envelope.service, envelope.version, envelope.bindings, now_ms)
    pipe.hset(QUEUES_KEY, envelope.queue, info.to_json())


#: One argument of a command in RESP (a "bulk string"): its length, then its bytes.
_BULK = b"$%d\r\n%b\r\n"
#: ``stage_submit``'s commands (without the registration) in RESP, each argument's length and
#: bytes to fill in (``$%d``, ``%b``): a gateway's submission packed in one step (hiredis took
#: 5.6 µs for it on our VM, this 1.5 µs; ``tests/test_protocol.py`` checks both give the same
#: bytes). The lengths are filled in by hand, as in ``_FINISH_RESP``.
_SUBMIT_RESP = (
    b"*18\r\n$4\r\nHSET\r\n" + _BULK
    + b"$6\r\nstatus\r\n$6\r\nqueued\r\n$7\r\nservice\r\n" + _BULK + b"$6\r\nmethod\r\n" + _BULK
    + b"$5\r\nqueue\r\n" + _BULK + b"$5\r\nreply\r\n" + _BULK + b"$10\r\ncreated_ms\r\n" + _BULK
    + b"$11\r\ndeadline_ms\r\n" + _BULK + b"$9\r\nprincipal\r\n" + _BULK
    + b"*3\r\n$6\r\nEXPIRE\r\n" + _BULK + _BULK
    + b"*5\r\n$4\r\nXADD\r\n" + _BULK + b"$1\r\n*\r\n$1\r\ne\r\n" + _BULK
)  # fmt: skip
#: The replies of a packed submission, and where among them the entry id is.
SUBMIT_REPLIES, SUBMIT_ENTRY_REPLY = 3, 2


def pack_submit(envelope: CallEnvelope, record_ttl_s: int, now_ms: int) -> bytes:
    """``stage_submit``'s commands (record, its TTL, the queue entry; no registration),
    packed (RESP) for a gateway's own connection."""
    record = call_key(envelope.id).encode()
    service = f"{envelope.service}@{envelope.version}".encode()
    method, queue = envelope.method.encode(), envelope.queue
    stream, queue_bytes = queue_stream(queue).encode(), queue.encode()
    reply, principal = envelope.reply.encode(), envelope.meta.get("principal", "").encode()
    created, deadline, ttl = b"%d" % now_ms, b"%d" % envelope.deadline_ms, b"%d" % record_ttl_s
    entry = envelope.pack()
    return _SUBMIT_RESP % (
        len(record), record, len(service), service, len(method), method,
        len(queue_bytes), queue_bytes, len(reply), reply, len(created), created,
        len(deadline), deadline, len(principal), principal,
        len(record), record, len(ttl), ttl,
        len(stream), stream, len(entry), entry,
    )  # fmt: skip


def stage_grant(pipe: Any, envelope: CallEnvelope, record_ttl_s: int) -> None:
    """Add the grant of a call's writable bindings to a pipeline (gateways only)."""
    writes = {
        resource: ref.rpartition("@")[0]
        for resource, ref in envelope.bindings.items()
        if ref.endswith(WRITABLE_SUFFIX)
    }
    if writes:
        pipe.hset(grant_key(envelope.id), mapping=writes)
        pipe.expire(grant_key(envelope.id), record_ttl_s)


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

#: KEYS: call record, result key, its queue stream. ARGV: as ``FINISH_SCRIPT``, then the
#: group and the call's entry id. ``FINISH_SCRIPT`` and the entry's ack and removal at once:
#: an entry goes only with its result stored (a script that fails, say under ``maxmemory``,
#: leaves the entry pending, to be delivered again). Not on a Cluster: the stream is on
#: another slot (there the ack follows in the same batch).
FINISH_ACK_SCRIPT = """
local st = redis.call('HGET', KEYS[1], 'status')
local stored = 0
if st ~= 'done' and st ~= 'failed' and st ~= 'cancelled' then
  redis.call('HSET', KEYS[1], 'status', ARGV[1], 'finished_ms', ARGV[4])
  redis.call('EXPIRE', KEYS[1], ARGV[3])
  redis.call('SET', KEYS[2], ARGV[2], 'EX', ARGV[3])
  stored = 1
end
redis.call('XACK', KEYS[3], ARGV[5], ARGV[6])
redis.call('XDEL', KEYS[3], ARGV[6])
return stored
"""


def finish_transaction(
    call_id: str, final: str, result: bytes, ttl_s: int, now_ms: int, stream: str, entry_id: str
) -> list[tuple[Any, ...]]:
    """``FINISH_ACK_SCRIPT``'s work as one ``MULTI``/``EXEC`` of plain commands, for a worker
    on one server (a script costs Valkey about three times as much per call). The result is
    stored unless the call has one already (``NX``): the first final result stays, as with
    the script. The record's ``status`` is written either way: where two finishes race (a
    late worker, a kill at the deadline) it may name the second, and the stored result is
    what counts (``final_status``). A command refused when queued (``maxmemory``) aborts the
    whole transaction, so the entry is never acked without its result."""
    key = call_key(call_id)
    return [
        ("MULTI",),
        ("SET", result_key(call_id), result, "NX", "EX", ttl_s),
        ("HSET", key, "status", final, "finished_ms", now_ms),
        ("EXPIRE", key, ttl_s),
        ("XACK", stream, GROUP, entry_id),
        ("XDEL", stream, entry_id),
        ("EXEC",),
    ]


#: ``finish_transaction``'s commands in RESP, as ``_SUBMIT_RESP``: each argument's length and
#: bytes filled in apart (``$%d``, ``%b``); a helper encoding each argument, called twelve
#: times, had cost the service process 10k instructions per call, 4% of them (checked against
#: hiredis's bytes, as ``_SUBMIT_RESP`` is).
_FINISH_RESP = (
    b"*1\r\n$5\r\nMULTI\r\n"
    b"*6\r\n$3\r\nSET\r\n" + _BULK + _BULK + b"$2\r\nNX\r\n$2\r\nEX\r\n" + _BULK
    + b"*6\r\n$4\r\nHSET\r\n" + _BULK + b"$6\r\nstatus\r\n" + _BULK
    + b"$11\r\nfinished_ms\r\n" + _BULK
    + b"*3\r\n$6\r\nEXPIRE\r\n" + _BULK + _BULK
    + b"*4\r\n$4\r\nXACK\r\n" + _BULK + _BULK + _BULK
    + b"*3\r\n$4\r\nXDEL\r\n" + _BULK + _BULK
    + b"*1\r\n$4\r\nEXEC\r\n"
)  # fmt: skip
#: The replies ``finish_transaction`` gets: ``OK``, five ``QUEUED``, then ``EXEC``'s.
FINISH_TRANSACTION_REPLIES = 7


def pack_finish_transaction(
    call_id: str, final: str, result: bytes, ttl_s: int, now_ms: int, stream: str, entry_id: str
) -> bytes:
    """``finish_transaction``'s commands, packed (RESP), for a worker's own connection."""
    record, stored = call_key(call_id).encode(), result_key(call_id).encode()
    ttl, now, status = b"%d" % ttl_s, b"%d" % now_ms, final.encode()
    queue, entry, group = stream.encode(), entry_id.encode(), _GROUP_BYTES
    return _FINISH_RESP % (
        len(stored), stored, len(result), result, len(ttl), ttl,
        len(record), record, len(status), status, len(now), now,
        len(record), record, len(ttl), ttl,
        len(queue), queue, len(group), group, len(entry), entry,
        len(queue), queue, len(entry), entry,
    )  # fmt: skip


def reply_command(reply: str, result: bytes) -> tuple[Any, ...]:
    """A call's result, added to its caller's reply stream (only if the stream exists: a
    gateway that is gone has none, and nobody would read it)."""
    return (
        "XADD",
        reply,
        "NOMKSTREAM",
        "MAXLEN",
        "~",
        REPLY_STREAM_MAXLEN,
        "*",
        REPLY_FIELD,
        result,
    )


_MAXLEN = b"%d" % REPLY_STREAM_MAXLEN
#: ``reply_command`` in RESP, the stream and the result left to fill in (as ``_SUBMIT_RESP``).
_REPLY_RESP = (
    b"*9\r\n$4\r\nXADD\r\n" + _BULK + b"$10\r\nNOMKSTREAM\r\n$6\r\nMAXLEN\r\n$1\r\n~\r\n"
    + b"$%d\r\n%b\r\n" % (len(_MAXLEN), _MAXLEN) + b"$1\r\n*\r\n$1\r\nr\r\n" + _BULK
)  # fmt: skip


def pack_reply(reply: str, result: bytes) -> bytes:
    """``reply_command``, packed (RESP) in one step."""
    stream = reply.encode()
    return _REPLY_RESP % (len(stream), stream, len(result), result)


def final_status(result: CallResult) -> str:
    """The final status a stored result stands for (what a call record's ``status`` says,
    but for a lost race, see ``finish_transaction``)."""
    if result.ok:
        return DONE
    return CANCELLED if (result.error or {}).get("type") == "CallCancelled" else FAILED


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

#: KEYS: a queue stream. ARGV: the group, then entry ids (one, or many calls whose deadline
#: passes together). Removes each entry no worker has taken (not pending in the group): 1, and
#: then no worker ever will, so its call may be given its final result (``WITHDRAW_SCRIPT``)
#: and is never started; 0 if a worker holds it or it is gone (finished). Returns {1|0 ...}.
DEQUEUE_SCRIPT = """
local out = {}
for i = 2, #ARGV do
  local ok, pending = pcall(redis.call, 'XPENDING', KEYS[1], ARGV[1], ARGV[i], ARGV[i], 1)
  if ok and #pending > 0 then
    out[i - 1] = 0
  else
    out[i - 1] = redis.call('XDEL', KEYS[1], ARGV[i])
  end
end
return out
"""

#: KEYS: a queue stream. ARGV: the group, a consumer that is gone, how many at most.
#: Re-adds every entry pending for that consumer as a new entry (with the deliveries so far in
#: ``PRIOR_FIELD``) and drops the old one, atomically: an idle worker takes it at once instead
#: of after the lease. Entries another worker has reclaimed meanwhile are not that
#: consumer's any more, and are left alone. Returns how many were re-added.
REQUEUE_SCRIPT = """
local pending = redis.call('XPENDING', KEYS[1], ARGV[1], '-', '+', tonumber(ARGV[3]), ARGV[2])
local moved = 0
for _, item in ipairs(pending) do
  local id, deliveries = item[1], tonumber(item[4])
  local found = redis.call('XRANGE', KEYS[1], id, id)
  redis.call('XACK', KEYS[1], ARGV[1], id)
  redis.call('XDEL', KEYS[1], id)
  if #found > 0 then
    local fields, entry, prior = found[1][2], nil, 0
    for i = 1, #fields, 2 do
      if fields[i] == 'e' then entry = fields[i + 1] end
      if fields[i] == 'a' then prior = tonumber(fields[i + 1]) or 0 end
    end
    if entry then
      redis.call('XADD', KEYS[1], '*', 'e', entry, 'a', tostring(prior + deliveries))
      moved = moved + 1
    end
  end
end
return moved
"""

#: KEYS: queue registrations hash. ARGV: queue name, cutoff ms. Removes the queue's
#: registration if nobody stamped it since the cutoff (atomically: a caller re-registering it
#: at the same moment wins); returns 1 if removed.
PRUNE_QUEUE_SCRIPT = """
local raw = redis.call('HGET', KEYS[1], ARGV[1])
if not raw then
  return 0
end
local ok, info = pcall(cjson.decode, raw)
local seen = ok and tonumber(info['seen_ms']) or 0
if seen >= tonumber(ARGV[2]) then
  return 0
end
redis.call('HDEL', KEYS[1], ARGV[1])
return 1
"""

#: KEYS: a caller's bucket. ARGV: rate per s, burst, now_ms. Takes one token if there is one;
#: returns 0 if taken, else the milliseconds until one is there.
TOKEN_BUCKET_SCRIPT = """
local rate = tonumber(ARGV[1])
local burst = tonumber(ARGV[2])
local now = tonumber(ARGV[3])
local tokens = tonumber(redis.call('HGET', KEYS[1], 'tokens') or burst)
local at = tonumber(redis.call('HGET', KEYS[1], 'at_ms') or now)
tokens = math.min(burst, tokens + math.max(0, now - at) * rate / 1000)
local wait = 0
if tokens >= 1 then
  tokens = tokens - 1
else
  wait = math.ceil((1 - tokens) * 1000 / rate)
end
redis.call('HSET', KEYS[1], 'tokens', tostring(tokens), 'at_ms', now)
redis.call('PEXPIRE', KEYS[1], math.ceil(burst * 1000 / rate) + 1000)
return wait
"""

#: KEYS: call record. Asks a call a worker holds (running, or taken and not yet marked) to
#: stop; returns its status.
CANCEL_SCRIPT = """
local st = redis.call('HGET', KEYS[1], 'status')
if st == 'running' or st == 'queued' then
  redis.call('HSET', KEYS[1], 'cancel', '1')
end
return st
"""

# --- registry scripts ----------------------------------------------------------------------

#: KEYS: service hash. ARGV: record JSON. Adds the next version; returns its number.
#: ``counter`` is the highest version ever given (removed versions' numbers are not reused);
#: ``latest`` the newest one still there.
REGISTER_SCRIPT = """
local v = math.max(tonumber(redis.call('HGET', KEYS[1], 'counter') or '0'),
                   tonumber(redis.call('HGET', KEYS[1], 'latest') or '0')) + 1
redis.call('HSET', KEYS[1], tostring(v), ARGV[1], 'counter', v, 'latest', v)
return v
"""

#: KEYS: service hash. ARGV: a version, or '' for every version. Removes them and points
#: ``latest`` at the newest left (0 if none: the hash stays, keeping ``counter``); returns
#: {removed versions...}.
REMOVE_SCRIPT = """
local counter = math.max(tonumber(redis.call('HGET', KEYS[1], 'counter') or '0'),
                         tonumber(redis.call('HGET', KEYS[1], 'latest') or '0'))
local removed = {}
local newest = 0
for _, f in ipairs(redis.call('HKEYS', KEYS[1])) do
  local v = tonumber(f)
  if v and string.match(f, '^%d+$') then
    if ARGV[1] == '' or f == ARGV[1] then
      redis.call('HDEL', KEYS[1], f)
      table.insert(removed, v)
    elseif v > newest then
      newest = v
    end
  end
end
redis.call('HSET', KEYS[1], 'counter', counter, 'latest', newest)
return removed
"""

#: KEYS: writer lock. ARGV: call id, ms. Takes the lock if free or already this call's (a
#: redelivery); returns 1 if held now. (Workers may read dataset hashes, not pass them to a
#: script: a script's keys count as written.)
TAKE_WRITER_SCRIPT = """
local holder = redis.call('GET', KEYS[1])
if holder and holder ~= ARGV[1] then
  return 0
end
redis.call('SET', KEYS[1], ARGV[1], 'PX', ARGV[2])
return 1
"""

#: KEYS: writer lock. ARGV: call id, ms (0: release). Renews or releases the lock if this
#: call holds it; returns 1 if it did.
KEEP_WRITER_SCRIPT = """
if redis.call('GET', KEYS[1]) ~= ARGV[1] then
  return 0
end
if tonumber(ARGV[2]) > 0 then
  redis.call('PEXPIRE', KEYS[1], ARGV[2])
else
  redis.call('DEL', KEYS[1])
end
return 1
"""

#: KEYS: dataset hash, writer lock, the call's committed key. ARGV: call id, base version,
#: summary JSON, digest, ttl_s. Adds the call's version atomically: only while the call holds
#: the writer lock and the newest version is still its base; once per call (a redelivered
#: call gets the version it made). The lock stays: it is released (``KEEP_WRITER_SCRIPT``)
#: once the version's files are in place, so the next writer finds them. Returns {version,
#: created (1/0)}, or {0, 'lock'} / {0, 'moved'}.
DATASET_COMMIT_SCRIPT = """
local done = redis.call('GET', KEYS[3])
if done then
  return {tonumber(done), 0}
end
if redis.call('GET', KEYS[2]) ~= ARGV[1] then
  return {0, 'lock'}
end
local latest = tonumber(redis.call('HGET', KEYS[1], 'latest') or '0')
if latest ~= tonumber(ARGV[2]) then
  return {0, 'moved'}
end
local v = latest + 1
redis.call('HSET', KEYS[1], 'latest', v, 'digest', ARGV[4], 'v' .. v, ARGV[3])
redis.call('SET', KEYS[3], v, 'EX', ARGV[5])
return {v, 1}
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
