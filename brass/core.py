"""The call core: what Brass knows about calls, registry entries and replies, as pure functions.

Theory of operation. Four shells do I/O: the asyncio gateway (``brass_server``), the threaded
in-cluster client (``brass_client.cluster``), the worker (``brass_worker``) and the orchestrator.
Each reads bytes from Redis and hands them here, and each asks this module what to write. Nothing
here touches a socket, a clock it is not given, or the environment, so every rule is written
once and tested without a server (``tests/test_core.py``):

- **registry entries**: a service hash (``brass:service:{name}``) decodes to a ``ServiceEntry``
  of ``ServiceRecord`` s (spec + how to launch it); a dataset hash to a ``DatasetEntry``, which
  resolves a binding (``robots/PR2`` -> ``robots/PR2@3``);
- **envelopes**: ``new_envelope`` turns a call's parts and timeout into a ``CallEnvelope``;
  ``record_ttl_s`` and ``result_ttl_s`` say how long its record and result live;
- **replies**: ``results_from_entries`` reads results off a reply stream's entries, and
  ``trim_minid`` says where to trim the stream once they are read;
- **queue registrations**: ``QueueRegistrations`` says when a caller must stamp a queue's
  registration again, so the orchestrator can prune queues nobody uses;
- **call records**: ``describe_call`` is what ``GET /calls/{id}`` shows of one;
- **scaling limits**: ``Limits`` (a queue's min, max and target calls per worker) and
  ``limits_for``, which picks a queue's own from the ``brass:scaling`` hash.
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from brass import codecs
from brass import protocol as p
from brass.errors import (
    DatasetNotFound,
    InputError,
    MalformedBody,
    ServiceNotFound,
    VersionNotFound,
)
from brass.names import is_digits

__all__ = [
    "DEADLINE_GRACE_S",
    "DatasetEntry",
    "Limits",
    "QueueRegistrations",
    "ServiceEntry",
    "ServiceRecord",
    "decode_dataset_hash",
    "decode_outputs",
    "decode_service_hash",
    "describe_call",
    "diff_manifests",
    "limits_for",
    "new_envelope",
    "now_ms",
    "record_ttl_s",
    "result_ttl_s",
    "results_from_entries",
    "trim_minid",
]

#: Past a call's deadline, how long a caller still waits for the worker's own answer (the
#: worker needs a tick to notice the deadline, kill the call and store the outcome).
DEADLINE_GRACE_S = 2.0


def now_ms() -> int:
    """Wall-clock milliseconds: the unit of every time stored in Redis."""
    return int(time.time() * 1000)


# --- the service registry ------------------------------------------------------------------


@dataclass(frozen=True)
class ServiceRecord:
    """One version of a service: its spec, and how a worker launches it (``launch``:
    ``{"kind": "module", path, module, class, digest}`` today)."""

    spec: dict[str, Any]
    launch: dict[str, Any]
    digest: str = ""
    created_ms: int = 0

    @classmethod
    def from_json(cls, raw: bytes | str) -> ServiceRecord:
        data = json.loads(raw)
        # Records written before the rename call the launch description "start".
        launch = data.get("launch", data.get("start", {}))
        return cls(data["spec"], launch, data.get("digest", ""), int(data.get("created_ms", 0)))

    def to_json(self) -> str:
        return json.dumps(
            {
                "spec": self.spec,
                "launch": self.launch,
                "digest": self.digest,
                "created_ms": self.created_ms,
            }
        )

    @property
    def data_resources(self) -> list[str]:
        return [r["name"] for r in self.spec.get("data_resources", [])]


@dataclass(frozen=True)
class ServiceEntry:
    """Every version of one service, as its registry hash holds them."""

    name: str
    latest: int
    records: Mapping[int, ServiceRecord]

    def version(self, version: int | None = None) -> int:
        """The version a reference means (``None``: the latest); raises if there is none."""
        chosen = self.latest if version is None else version
        if chosen not in self.records:
            versions = ", ".join(str(v) for v in sorted(self.records)) or "none"
            raise VersionNotFound(
                f"{self.name} has no version {chosen}; its versions are {versions}",
                service=self.name,
                version=chosen,
            )
        return chosen

    def record(self, version: int | None = None) -> ServiceRecord:
        return self.records[self.version(version)]


def decode_service_hash(name: str, raw: Mapping[bytes, bytes]) -> ServiceEntry:
    """A service hash (``latest``, ``counter`` and ``<N>`` -> record JSON) as a
    ``ServiceEntry``."""
    latest = 0
    records: dict[int, ServiceRecord] = {}
    for key, value in raw.items():
        text = key.decode() if isinstance(key, bytes) else key
        if text == "latest":
            latest = int(value)
        elif is_digits(text):
            records[int(text)] = ServiceRecord.from_json(value)
    if not records:  # never loaded, or every version removed (the counter stays)
        raise ServiceNotFound(f"no service named {name!r} is loaded", service=name)
    return ServiceEntry(name, latest, records)


# --- datasets ----------------------------------------------------------------------------


#: What call bindings read of a dataset hash: not its version summaries, which grow with
#: every version (a writable dataset makes one per call).
DATASET_HEAD_FIELDS = ("kind", "latest")


def dataset_head(name: str, values: list[Any]) -> int | None:
    """The newest version from ``HMGET <dataset> kind latest`` (None: no version yet)."""
    kind, latest = values
    if kind is None:
        raise DatasetNotFound(f"no dataset named {name!r}", dataset=name)
    return int(latest or 0) or None


def bound_version(name: str, latest: int | None, version: int | None) -> str:
    """The ``name@version`` a binding to ``version`` (``None``: the latest) means, knowing
    the newest version only: versions are numbered from 1 and never removed."""
    if version is None:
        if latest is None:
            raise DatasetNotFound(
                f"dataset {name} has no version yet; create one with "
                f"POST /datasets/{name}/versions",
                dataset=name,
            )
        return f"{name}@{latest}"
    if not 1 <= version <= (latest or 0):
        raise DatasetNotFound(f"dataset {name} has no version {version}", dataset=name)
    return f"{name}@{version}"


@dataclass(frozen=True)
class DatasetEntry:
    """A dataset as its registry hash holds it: kind, newest version and version summaries."""

    name: str
    kind: str
    latest: int | None
    versions: tuple[dict[str, Any], ...] = ()
    created_ms: int = 0
    #: ``name@version`` this dataset was forked from ("" if it was not).
    forked_from: str = ""

    @property
    def numbers(self) -> frozenset[int]:
        return frozenset(v["version"] for v in self.versions)

    def resolve(self, version: int | None) -> str:
        """The ``name@version`` a binding to ``version`` (``None``: the latest) means."""
        return bound_version(self.name, self.latest, version)

    def describe(self) -> dict[str, Any]:
        described = {
            "name": self.name,
            "kind": self.kind,
            "latest": self.latest,
            "versions": [dict(v) for v in self.versions],
        }
        if self.forked_from:
            described["forked_from"] = self.forked_from
        return described


def diff_manifests(
    old: Mapping[str, Mapping[str, Any]], new: Mapping[str, Mapping[str, Any]]
) -> dict[str, Any]:
    """What changed between two versions' file listings (path -> ``{"sha256", "bytes"}``):
    paths added, removed and changed (by content), and how many are the same."""
    changed = [
        {"path": "/" + path, "bytes": [old[path]["bytes"], new[path]["bytes"]]}
        for path in sorted(old.keys() & new.keys())
        if old[path]["sha256"] != new[path]["sha256"]
    ]
    return {
        "added": [{"path": "/" + k, "bytes": new[k]["bytes"]} for k in sorted(new.keys() - old)],
        "removed": [{"path": "/" + k, "bytes": old[k]["bytes"]} for k in sorted(old.keys() - new)],
        "changed": changed,
        "unchanged": len(old.keys() & new.keys()) - len(changed),
    }


def decode_dataset_hash(name: str, raw: Mapping[bytes, bytes]) -> DatasetEntry:
    """A dataset hash (``kind``, ``created_ms``, ``latest``, ``v<N>`` -> summary JSON)."""
    if not raw:
        raise DatasetNotFound(f"no dataset named {name!r}", dataset=name)
    fields = {
        (k.decode() if isinstance(k, bytes) else k): (v.decode() if isinstance(v, bytes) else v)
        for k, v in raw.items()
    }
    versions = sorted(
        (
            {"version": int(k[1:]), **json.loads(v)}
            for k, v in fields.items()
            if k[:1] == "v" and is_digits(k[1:])
        ),
        key=lambda v: v["version"],
    )
    return DatasetEntry(
        name=name,
        kind=fields.get("kind", "binary"),
        latest=int(fields.get("latest", 0)) or None,
        versions=tuple(versions),
        created_ms=int(fields.get("created_ms", 0)),
        forked_from=fields.get("forked_from", ""),
    )


# --- envelopes ---------------------------------------------------------------------------


def new_envelope(
    *,
    service: str,
    version: int,
    method: str,
    inputs: Mapping[str, Any],
    bindings: Mapping[str, str],
    reply: str,
    timeout_s: float,
    is_async: bool = False,
    meta: Mapping[str, Any] | None = None,
    now_s: float | None = None,
    call_id: str | None = None,
) -> p.CallEnvelope:
    """The envelope of a new call: a fresh id (unless given), inputs msgpack-encoded, a
    deadline of ``timeout_s`` from ``now_s`` (default: now)."""
    started = time.time() if now_s is None else now_s
    return p.CallEnvelope(
        id=call_id or p.new_call_id(),
        service=service,
        version=version,
        method=method,
        inputs=_encoded_inputs(inputs),
        bindings=dict(bindings),
        reply=reply,
        deadline_ms=int((started + timeout_s) * 1000),
        is_async=is_async,
        meta=dict(meta or {}),
    )


def _encoded_inputs(inputs: Mapping[str, Any]) -> bytes:
    try:
        return codecs.encode(dict(inputs), codecs.MSGPACK)
    except UnicodeEncodeError:
        where = codecs.find_path(dict(inputs), _not_unicode) or "inputs"
        field = re.split(r"[.\[]", where, maxsplit=1)[0]
        at = f" (at {where})" if where != field else ""
        raise InputError(
            field, f"a string that is not valid Unicode (a lone surrogate such as \\ud800?){at}"
        ) from None
    except (OverflowError, TypeError, ValueError) as exc:
        raise MalformedBody(f"the inputs cannot be encoded: {exc}") from None


def _not_unicode(value: Any) -> bool:
    if not isinstance(value, str):
        return False
    try:
        value.encode()
    except UnicodeEncodeError:
        return True
    return False


def result_ttl_s(is_async: bool, async_ttl_s: int, sync_ttl_s: int) -> int:
    """Results of asynchronous calls are kept for polling; synchronous ones only briefly (for
    redeliveries and late lookups)."""
    return async_ttl_s if is_async else sync_ttl_s


def record_ttl_s(envelope: p.CallEnvelope, async_ttl_s: int, sync_ttl_s: int, now_ms_: int) -> int:
    """A call record lives at least until a while after the call's deadline."""
    ttl = result_ttl_s(envelope.is_async, async_ttl_s, sync_ttl_s)
    return max(ttl, (envelope.deadline_ms - now_ms_) // 1000 + p.RECORD_TTL_PAST_DEADLINE_S)


# --- replies -----------------------------------------------------------------------------


def results_from_entries(
    entries: Iterable[tuple[Any, Mapping[bytes, bytes]]],
    unreadable: list[tuple[Any, str]] | None = None,
) -> list[p.CallResult]:
    """The results in reply-stream entries (skipping the keep-alive entries without one).
    An entry whose result cannot be read is skipped too, and added to ``unreadable`` as (entry
    id, why): any worker may write to a reply stream, and the calls read with such an entry
    must still get their results."""
    results = []
    for entry_id, fields in entries:
        packed = fields.get(p.REPLY_FIELD)
        if packed is None:
            continue
        try:
            results.append(p.CallResult.unpack(packed))
        except Exception as exc:
            if unreadable is not None:
                unreadable.append((entry_id, f"{type(exc).__name__}: {exc}"))
    return results


def trim_minid(last_entry_id: bytes | str) -> str:
    """The ``XTRIM MINID`` that drops every entry up to and including ``last_entry_id``."""
    text = last_entry_id.decode() if isinstance(last_entry_id, bytes) else last_entry_id
    millis, _, seq = text.partition("-")
    return f"{millis}-{int(seq or 0) + 1}"


def decode_outputs(result: p.CallResult) -> dict[str, Any]:
    """A successful result's outputs, decoded (``{}`` for a method without outputs)."""
    if not result.outputs:
        return {}
    decoded: dict[str, Any] = codecs.decode(result.outputs, codecs.MSGPACK)
    return decoded


# --- queue registrations -----------------------------------------------------------------


@dataclass
class QueueRegistrations:
    """When a caller stamps a queue's registration (``brass:queues``) again: on its first
    call, then at most every ``refresh_s``. The orchestrator prunes registrations not stamped
    for ``QUEUE_PRUNE_AFTER_S``, far longer, so a queue in use is never pruned."""

    refresh_s: float = p.QUEUE_REFRESH_S
    _stamped: dict[str, float] = field(default_factory=dict)

    def due(self, queue: str, now_s: float) -> bool:
        """Whether a call to ``queue`` at ``now_s`` must re-register it (and note that it will)."""
        last = self._stamped.get(queue)
        if last is not None and now_s - last < self.refresh_s:
            return False
        self._stamped[queue] = now_s
        return True

    def forget(self, queue: str) -> None:
        """The registration did not reach Redis (the write failed): stamp it next time."""
        self._stamped.pop(queue, None)


# --- call records ------------------------------------------------------------------------


def describe_call(
    call_id: str, record: Mapping[str, str], result: p.CallResult | None
) -> dict[str, Any]:
    """What ``GET /calls/{id}`` shows of a call record and, once final, its result."""
    body: dict[str, Any] = {"call_id": call_id, "status": record.get("status")}
    for key in ("service", "method", "worker", "message"):
        if record.get(key):
            body[key] = record[key]
    for key in ("created_ms", "started_ms", "finished_ms", "attempt"):
        if record.get(key):
            body[key] = int(record[key])
    if record.get("progress"):
        body["progress"] = float(record["progress"])
    else:
        body["progress"] = 1.0 if record.get("status") == p.DONE else 0.0
    if result is not None:
        if result.ok:
            body["outputs"] = decode_outputs(result)
        else:
            body["error"] = result.error
        if result.meta.get("versions"):
            body["versions"] = result.meta["versions"]
    return body


# --- scaling limits ---------------------------------------------------------------------

#: The most workers one queue may be given.
MAX_WORKERS_CAP = 256


@dataclass(frozen=True)
class Limits:
    """A queue's bounds, set per service or per version (``brass scale``)."""

    min: int = 0
    max: int = 8
    target: float = 1.0  # calls (waiting or running) per worker

    def __post_init__(self) -> None:
        if not 0 <= self.min <= MAX_WORKERS_CAP:
            raise InputError("min", f"must be a whole number in [0, {MAX_WORKERS_CAP}]")
        if not 1 <= self.max <= MAX_WORKERS_CAP:
            raise InputError("max", f"must be a whole number in [1, {MAX_WORKERS_CAP}]")
        if self.min > self.max:
            raise InputError("min", f"must not exceed max ({self.max}), not {self.min}")
        if not 0 < self.target <= 1000:
            raise InputError("target", "must be a number of calls per worker in (0, 1000]")

    def to_dict(self) -> dict[str, float]:
        return {"min": self.min, "max": self.max, "target": self.target}

    @classmethod
    def parse(cls, given: object, base: Limits | None = None) -> Limits:
        """Limits from a mapping (of a request or of the store); fields it lacks from ``base``."""
        if not isinstance(given, dict):
            raise InputError("scaling", "must be an object with min, max and/or target")
        unknown = set(given) - {"min", "max", "target"}
        if unknown:
            raise InputError(sorted(unknown)[0], "is not a scaling limit (min, max, target)")
        base = base or cls()
        values = {**base.to_dict(), **given}
        for name in ("min", "max"):
            value = values[name]
            if isinstance(value, bool) or not isinstance(value, int):
                raise InputError(name, f"must be a whole number, not {value!r}")
        target = values["target"]
        if isinstance(target, bool) or not isinstance(target, int | float):
            raise InputError("target", f"must be a number, not {target!r}")
        return cls(int(values["min"]), int(values["max"]), float(target))


def limits_for(
    raw: Mapping[bytes, bytes], service: str, version: int, default: Limits
) -> tuple[Limits, str]:
    """A queue's limits from the ``SCALING_KEY`` hash: the version's own, else its service's,
    else ``default``; and which of these they are (``version``, ``service``, ``default``)."""
    for field_, source in ((f"{service}@{version}", "version"), (service, "service")):
        stored = raw.get(field_.encode())
        if stored:
            try:
                return Limits.parse(json.loads(stored), default), source
            except (ValueError, InputError):
                continue  # written by a newer Brass, or by hand: ignore it
    return default, "default"
