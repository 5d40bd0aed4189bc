"""The sans-IO call core: registry decoding, envelopes that can grow, replies, registrations.
No server: these are the rules every shell (gateway, cluster client, worker, orchestrator)
shares."""

from __future__ import annotations

import json

import pytest

from brass import codecs, core
from brass import protocol as p
from brass.errors import CallCancelled, Conflict, DatasetNotFound, ServiceNotFound, VersionNotFound
from brass_worker.queue import Outcome, Verdict

SPEC = {"class": "Echo", "doc": "", "data_resources": [{"name": "robot"}], "methods": {}}


def _record(**fields: object) -> bytes:
    return json.dumps({"spec": SPEC, "digest": "d", "created_ms": 5, **fields}).encode()


def test_a_service_hash_decodes_to_its_versions_and_names_what_is_missing():
    raw = {
        b"latest": b"2",
        b"1": _record(start={"kind": "module"}),
        b"2": _record(launch={"kind": "image"}),
    }
    entry = core.decode_service_hash("ns/Echo", raw)
    assert entry.latest == 2 and sorted(entry.records) == [1, 2]
    # Records written before the rename say "start"; both read as the launch description.
    assert entry.record(1).launch == {"kind": "module"}
    assert entry.record().launch == {"kind": "image"} and entry.record().data_resources == ["robot"]
    with pytest.raises(VersionNotFound, match="its versions are 1, 2"):
        entry.record(3)
    with pytest.raises(ServiceNotFound, match="ns/Echo"):
        core.decode_service_hash("ns/Echo", {})
    written = core.ServiceRecord.from_json(entry.record(2).to_json())
    assert written == entry.record(2)


def test_a_dataset_hash_resolves_bindings_to_versions():
    raw = {
        b"kind": b"binary",
        b"latest": b"2",
        b"digest": b"x",
        b"v1": json.dumps({"files": 1}).encode(),
        b"v2": json.dumps({"files": 2}).encode(),
    }
    entry = core.decode_dataset_hash("robots/PR2", raw)
    assert entry.resolve(None) == "robots/PR2@2" and entry.resolve(1) == "robots/PR2@1"
    assert [v["files"] for v in entry.describe()["versions"]] == [1, 2]
    with pytest.raises(DatasetNotFound, match="no version 3"):
        entry.resolve(3)
    empty = core.decode_dataset_hash("robots/New", {b"kind": b"binary"})
    with pytest.raises(DatasetNotFound, match="has no version yet"):
        empty.resolve(None)
    with pytest.raises(DatasetNotFound):
        core.decode_dataset_hash("robots/None", {})
    assert "forked_from" not in entry.describe()
    forked = core.decode_dataset_hash("lab/PR2", {**raw, b"forked_from": b"robots/PR2@1"})
    assert forked.describe()["forked_from"] == "robots/PR2@1"


def test_a_diff_names_what_was_added_removed_and_changed_by_content():
    old = {
        "a": {"sha256": "1", "bytes": 1},
        "b": {"sha256": "2", "bytes": 2},
        "c": {"sha256": "3", "bytes": 3},
    }
    new = {
        "a": {"sha256": "1", "bytes": 1},
        "b": {"sha256": "9", "bytes": 5},
        "d": {"sha256": "4", "bytes": 4},
    }
    assert core.diff_manifests(old, new) == {
        "added": [{"path": "/d", "bytes": 4}],
        "removed": [{"path": "/c", "bytes": 3}],
        "changed": [{"path": "/b", "bytes": [2, 5]}],
        "unchanged": 1,
    }
    same = core.diff_manifests(old, old)
    assert same["added"] == same["removed"] == same["changed"] == [] and same["unchanged"] == 3


def test_an_envelope_from_a_newer_sender_or_an_older_one_still_unpacks():
    envelope = core.new_envelope(
        service="ns/Echo",
        version=3,
        method="echo",
        inputs={"value": 1},
        bindings={},
        reply="r",
        timeout_s=10,
        is_async=True,
        meta={"trace": "t1"},
        now_s=100.0,
    )
    assert envelope.deadline_ms == 110_000
    assert p.CallEnvelope.unpack(envelope.pack()) == envelope
    wire = codecs.decode(envelope.pack(), codecs.MSGPACK)
    # A newer sender adds a field this reader does not know: ignored, not an error.
    newer = p.CallEnvelope.unpack(codecs.encode({**wire, "priority": 9}, codecs.MSGPACK))
    assert newer == envelope
    # An older sender has no meta and calls is_async "tracked".
    older = {k: v for k, v in wire.items() if k not in ("meta", "is_async")}
    old = p.CallEnvelope.unpack(codecs.encode({**older, "tracked": True}, codecs.MSGPACK))
    assert old.is_async is True and old.meta == {}
    result = p.CallResult("id", True, outputs=b"\x80", meta={"worker_ms": 1})
    assert p.CallResult.unpack(result.pack()) == result


def test_a_call_record_lives_past_its_deadline():
    envelope = core.new_envelope(
        service="a/B", version=1, method="m", inputs={}, bindings={}, reply="",
        timeout_s=1000, now_s=0.0,
    )  # fmt: skip
    assert core.record_ttl_s(envelope, 3600, 120, 0) == 1000 + p.RECORD_TTL_PAST_DEADLINE_S
    assert core.record_ttl_s(envelope, 3600, 120, 999_000) == 120  # the result TTL is longer


def test_replies_are_read_and_trimmed_past_the_last_entry():
    ok = p.CallResult("a", True, outputs=codecs.encode({"x": 1}, codecs.MSGPACK))
    entries = [
        (b"1-0", {b"hello": b"1"}),  # keep-alive entry, no result
        (b"1-1", {p.REPLY_FIELD: ok.pack()}),
        (b"2-0", {p.REPLY_FIELD: p.CallResult("b", False, status=504).pack()}),
    ]
    results = core.results_from_entries(entries)
    assert [r.id for r in results] == ["a", "b"]
    # Entries that are no result are skipped, and said, without losing the others.
    unreadable: list = []
    mixed = [(b"0-1", {p.REPLY_FIELD: b"\xc1"}), *entries, (b"3-0", {p.REPLY_FIELD: b"\x93\x01"})]
    assert [r.id for r in core.results_from_entries(mixed, unreadable)] == ["a", "b"]
    assert [entry_id for entry_id, _ in unreadable] == [b"0-1", b"3-0"]
    assert "msgpack" in unreadable[0][1]
    assert core.decode_outputs(results[0]) == {"x": 1} and core.decode_outputs(results[1]) == {}
    assert core.trim_minid(b"1700000000000-7") == "1700000000000-8"
    assert core.trim_minid("5-0") == "5-1"


def test_a_queue_is_registered_on_first_use_then_at_most_every_refresh():
    registrations = core.QueueRegistrations(refresh_s=10)
    assert registrations.due("q", 0.0)
    assert not registrations.due("q", 9.9)
    assert registrations.due("q", 10.0)
    assert registrations.due("other", 10.0)
    registrations.forget("q")  # the write failed: the next call registers again
    assert registrations.due("q", 11.0)


def test_only_a_cancellation_makes_a_call_cancelled():
    assert Outcome.failure(CallCancelled("stop")).final == p.CANCELLED
    conflict = Outcome.failure(Conflict("exists"))  # a service's own 409
    assert conflict.final == p.FAILED and conflict.status == 409
    assert Outcome.success(b"\x80").final == p.DONE
    assert Verdict.of(b"run") is Verdict.RUN and Verdict.of("cancelled") is Verdict.CANCELLED


def test_a_call_record_is_described_with_progress_and_outputs():
    record = {"status": "done", "service": "a/B@1", "created_ms": "5", "attempt": "1"}
    result = p.CallResult("c", True, outputs=codecs.encode({"v": 2}, codecs.MSGPACK))
    body = core.describe_call("c", record, result)
    assert body == {
        "call_id": "c",
        "status": "done",
        "service": "a/B@1",
        "created_ms": 5,
        "attempt": 1,
        "progress": 1.0,
        "outputs": {"v": 2},
    }
    running = core.describe_call("c", {"status": "running", "progress": "0.25"}, None)
    assert running["progress"] == 0.25 and "outputs" not in running


def test_scaling_limits_of_a_version_win_over_its_service():
    default = core.Limits(0, 8)
    raw = {
        b"ns/S": b'{"min": 1, "max": 4, "target": 1}',
        b"ns/S@2": b'{"min": 0, "max": 2, "target": 3}',
        b"ns/T": b"not json",
    }
    assert core.limits_for(raw, "ns/S", 2, default) == (core.Limits(0, 2, 3.0), "version")
    assert core.limits_for(raw, "ns/S", 1, default) == (core.Limits(1, 4, 1.0), "service")
    assert core.limits_for(raw, "ns/T", 1, default) == (default, "default")
    assert core.limits_for({}, "ns/U", 1, default) == (default, "default")
