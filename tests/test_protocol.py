"""Key names, envelopes and the call-state scripts, against a real Valkey."""

from __future__ import annotations

import re

import numpy as np
import pytest
import redis

from brass import codecs
from brass import protocol as p
from brass.errors import BrassError
from brass.settings import Settings, SettingsError
from brass_worker.queue import QueueOps


def _tag(key: str) -> str:
    return re.search(r"\{([^}]*)\}", key).group(1)  # type: ignore[union-attr]


def test_queue_names_are_canonical_and_keys_share_a_hash_tag():
    name = p.queue_name("example/Kinematics", 2, {"scene": "s/A@1", "robot": "robots/PR2@3"})
    assert name == "example/Kinematics@2?robot=robots/PR2@3&scene=s/A@1"
    assert p.parse_queue_name(name) == (
        "example/Kinematics",
        2,
        {"robot": "robots/PR2@3", "scene": "s/A@1"},
    )
    assert _tag(p.queue_stream(name)) == _tag(p.dead_letter_stream(name)) == name
    call = p.new_call_id()
    assert _tag(p.call_key(call)) == _tag(p.result_key(call)) == call


def test_envelopes_round_trip():
    envelope = p.CallEnvelope(
        "abc",
        "example/Echo",
        1,
        "echo",
        b"\x81\xa1x\x01",
        {"r": "d/x@1"},
        "brass:replies:{gw}",
        123,
        is_async=True,
    )
    assert p.CallEnvelope.unpack(envelope.pack()) == envelope
    result = p.CallResult("abc", True, outputs=b"\x80", worker="w", attempt=2)
    assert p.CallResult.unpack(result.pack()) == result
    for garbage in (b"\x2a", b"\x93\x01\x02\x03", b"\x81\x01\x02", b"\xc1", b"\x81\xa1x"):
        for message in (p.CallEnvelope, p.CallResult):  # a number, a list, a map keyed
            with pytest.raises((ValueError, BrassError)):  # by a number, junk, half a map
                message.unpack(garbage)


def test_a_result_is_unpacked_plain_unless_it_holds_an_array():
    # Most results hold no array's marker: unpacked without the hook, to the same values.
    plain = p.CallResult("a", True, outputs=codecs.encode({"x": np.arange(3.0)}, codecs.MSGPACK))
    plain.meta = {"versions": {"r": "d/x@2"}, "counts": {1: 2}}  # keys as the hook allows
    assert p.CallResult.unpack(plain.pack()) == plain
    # An error whose details hold an array: the array comes back as one.
    failed = p.CallResult("b", False, error={"type": "E", "seen": np.arange(4)}, status=400)
    seen = p.CallResult.unpack(failed.pack()).error["seen"]
    assert isinstance(seen, np.ndarray) and seen.tolist() == [0, 1, 2, 3]
    # What is not msgpack says so.
    with pytest.raises(ValueError, match="invalid msgpack"):
        p.CallResult.unpack(b"\xc1")


def test_entry_fields():
    assert p.entry_fields([b"e", b"1"]) == {b"e": b"1"}
    assert p.entry_fields([b"e", b"1", b"a", b"2"]) == {b"e": b"1", b"a": b"2"}
    with pytest.raises(ValueError):
        p.entry_fields([b"e", b"1", b"a"])


def test_call_state_scripts(r: redis.Redis):
    start = r.register_script(p.START_SCRIPT)
    finish = r.register_script(p.FINISH_SCRIPT)
    withdraw = r.register_script(p.WITHDRAW_SCRIPT)
    cancel = r.register_script(p.CANCEL_SCRIPT)
    key, result = p.call_key("s1"), p.result_key("s1")
    r.hset(key, "status", p.QUEUED)
    assert start(keys=[key], args=["w1", 1, 0]) == b"run"
    assert withdraw(keys=[key, result], args=[p.FAILED, b"503", 60, 0]) == 0  # it is running
    assert start(keys=[key], args=["w2", 1, 0]) == b"running"  # nor taken twice
    assert start(keys=[key], args=["w2", 2, 0]) == b"run"  # but a redelivery takes over
    assert start(keys=[key], args=["w2", 2, 0]) == b"run"  # and may mark itself again
    assert cancel(keys=[key]) == b"running" and r.hget(key, "cancel") == b"1"
    assert finish(keys=[key, result], args=[p.DONE, b"result", 60, 0]) == 1
    assert finish(keys=[key, result], args=[p.FAILED, b"other", 60, 0]) == 0  # first one wins
    assert r.get(result) == b"result" and 0 < r.ttl(key) <= 60
    assert start(keys=[key], args=["w3", 3, 0]) == b"done"

    queued, queued_result = p.call_key("s2"), p.result_key("s2")
    r.hset(queued, "status", p.QUEUED)
    assert withdraw(keys=[queued, queued_result], args=[p.FAILED, b"503", 60, 0]) == 1
    assert r.get(queued_result) == b"503"
    assert start(keys=[queued], args=["w1", 1, 0]) == b"failed"  # withdrawn: not to be run
    assert finish(keys=[queued, queued_result], args=[p.DONE, b"late", 60, 0]) == 0


def test_settings_reject_unknown_variables_and_bad_values():
    settings = Settings.from_env({"BRASS_PORT": "9000", "BRASS_DEBUG": "yes", "HOME": "/x"})
    assert settings.port == 9000 and settings.debug is True
    with pytest.raises(SettingsError, match="BRASS_PROT"):
        Settings.from_env({"BRASS_PROT": "9000"})
    with pytest.raises(SettingsError, match="not a valid int"):
        Settings.from_env({"BRASS_PORT": "many"})
    round_trip = Settings.from_env(settings.to_env())
    assert round_trip == settings


def test_clients_find_a_local_brass_up_and_give_its_key_to_it_only(tmp_path):
    settings = Settings(data_dir=tmp_path)
    (tmp_path / "admin.key").write_text("brass_admin\n")
    assert settings.client_url() == "http://127.0.0.1:8888"  # nothing recorded
    assert settings.client_key("http://127.0.0.1:8888") == "brass_admin"  # compose: loopback
    assert settings.client_key("http://192.0.2.7:8888") is None  # never off this machine
    (tmp_path / "url").write_text("http://127.0.0.1:8891\n")  # a brass up runs here
    assert settings.client_url() == "http://127.0.0.1:8891"
    assert settings.client_key("http://127.0.0.1:8891") == "brass_admin"
    assert settings.client_key("http://127.0.0.1:8888") is None  # another local listener
    given = settings.replace(url="http://127.0.0.1:9999", api_key="brass_given")
    assert given.client_url() == "http://127.0.0.1:9999"
    assert given.client_key("http://127.0.0.1:8888") == "brass_given"


def test_dead_letters_are_capped(r: redis.Redis, monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setattr(p, "DEAD_LETTER_MAXLEN", 100)
    ops = QueueOps(r, Settings.from_env({}), "tests/Capped@1", "w1")
    for i in range(1000):
        ops.dead_letter(b"entry %d" % i, "died")
    kept = r.xlen(p.dead_letter_stream("tests/Capped@1"))
    assert 100 <= kept < 300  # trimmed approximately, by whole nodes of the stream
    assert r.xrevrange(p.dead_letter_stream("tests/Capped@1"), count=1)[0][1][b"e"] == b"entry 999"


def test_a_queue_registration_is_pruned_only_if_nobody_stamped_it_since(r: redis.Redis):
    prune = r.register_script(p.PRUNE_QUEUE_SCRIPT)
    r.hset(p.QUEUES_KEY, "t/Old@1", p.QueueInfo("t/Old", 1, {}, seen_ms=1_000).to_json())
    r.hset(p.QUEUES_KEY, "t/New@1", p.QueueInfo("t/New", 1, {}, seen_ms=9_000).to_json())
    assert prune(keys=[p.QUEUES_KEY], args=["t/New@1", 5_000]) == 0
    assert prune(keys=[p.QUEUES_KEY], args=["t/Old@1", 5_000]) == 1
    assert prune(keys=[p.QUEUES_KEY], args=["t/Gone@1", 5_000]) == 0
    assert r.hexists(p.QUEUES_KEY, "t/New@1") and not r.hexists(p.QUEUES_KEY, "t/Old@1")
    r.hdel(p.QUEUES_KEY, "t/New@1")


def test_an_entry_goes_only_with_its_result_stored():
    """A result Valkey refuses to store (here: out of memory) leaves its queue entry pending,
    to be delivered again, instead of acking it and losing the call."""
    from brass_worker.queue import CallRef, Outcome
    from orchestrator.embedded import EmbeddedValkey

    valkey = EmbeddedValkey(persist=False).start()
    try:
        r = redis.Redis.from_url(valkey.url)
        ops = QueueOps(r, Settings.from_env({}, redis_url=valkey.url), "t/Oom@1", "w1")
        ops.ensure_group()
        call = p.CallEnvelope("c-oom", "t/Oom", 1, "m", b"", {}, "", 0)
        r.hset(p.call_key("c-oom"), "status", p.RUNNING)
        r.xadd(ops.stream, {p.ENTRY_FIELD: call.pack()})
        ((entry_id, _),) = ops.read(">")
        r.config_set("maxmemory", 1)
        with pytest.raises(redis.ResponseError, match="OOM"):
            ops.finish(CallRef.of(entry_id, call), Outcome(ok=True, outputs=b"\x80"))
        r.config_set("maxmemory", 0)
        assert r.xpending(ops.stream, p.GROUP)["pending"] == 1
        assert r.xlen(ops.stream) == 1
        # Stored once Valkey takes it: then the entry goes.
        ops.finish(CallRef.of(entry_id, call), Outcome(ok=True, outputs=b"\x80"))
        assert r.hget(p.call_key("c-oom"), "status") == p.DONE.encode()
        assert r.xlen(ops.stream) == 0 and r.xpending(ops.stream, p.GROUP)["pending"] == 0
        ops.close()
        r.close()
    finally:
        valkey.stop()


def test_the_first_final_result_stays_when_two_finishes_race(valkey, r: redis.Redis):
    """A worker's result and a kill's failure for one call (or a stalled worker's and its
    redelivery's): the first result stored stays, the entry goes, and the gateway reports the
    status of the result it keeps, whatever the record's ``status`` says last."""
    import asyncio

    import redis.asyncio as aioredis

    from brass.errors import CallCancelled, DeadlineExceeded
    from brass_server.calls import CallBroker
    from brass_worker.queue import CallRef, Outcome

    settings = Settings.from_env({}, redis_url=valkey.url)
    ops = QueueOps(r, settings, "t/Race@1", "w1")
    ops.ensure_group()
    call = p.CallEnvelope("c-race", "t/Race", 1, "m", b"", {}, "", 0)
    r.hset(p.call_key("c-race"), "status", p.RUNNING)
    r.xadd(ops.stream, {p.ENTRY_FIELD: call.pack()})
    ((entry_id, _),) = ops.read(">")
    ref = CallRef.of(entry_id, call)
    ops.finish(ref, Outcome.success(b"\x81\xa1x\x01"))
    ops.fail(ref, DeadlineExceeded("too late"))  # the loser of the race
    stored = p.CallResult.unpack(r.get(p.result_key("c-race")))
    assert stored.ok and stored.outputs == b"\x81\xa1x\x01"
    assert p.final_status(stored) == p.DONE
    assert r.xlen(ops.stream) == 0 and r.xpending(ops.stream, p.GROUP)["pending"] == 0

    async def status() -> tuple[dict[str, str], p.CallResult | None]:
        client = aioredis.Redis.from_url(valkey.url)
        try:
            return await CallBroker(client, settings).status("c-race")
        finally:
            await client.aclose()

    record, result = asyncio.run(status())
    assert record["status"] == p.DONE and result == stored
    failed = p.CallResult.failure("x", DeadlineExceeded("late"))
    assert p.final_status(failed) == p.FAILED
    cancelled = p.CallResult.failure("x", CallCancelled("cancelled"))
    assert p.final_status(cancelled) == p.CANCELLED
    ops.close()


@pytest.mark.parametrize(
    "args",
    [
        ("0123456789abcdef01234567", p.DONE, b"\x81\xa1x\x01", 60, 1_734_567_890_123),
        ("c-2", p.CANCELLED, b"", 86_400, 0),
        ("ü-3", p.FAILED, bytes(range(256)) * 40, 1, 2**63 - 1),
    ],
)
def test_the_finish_transaction_packed_in_one_step_is_what_hiredis_packs(args):
    import hiredis

    stream, entry = p.queue_stream("ns/Sérvice@1?r=d/x@2"), "1734567890123-17"
    commands = p.finish_transaction(*args, stream, entry)
    assert p.pack_finish_transaction(*args, stream, entry) == b"".join(
        hiredis.pack_command(command) for command in commands
    )
    assert len(commands) == p.FINISH_TRANSACTION_REPLIES
    reply = p.reply_stream(f"gw-{args[0]}")
    assert p.pack_reply(reply, args[2]) == hiredis.pack_command(p.reply_command(reply, args[2]))


@pytest.mark.parametrize(
    ("bindings", "meta", "reply"),
    [
        ({}, {}, "brass:replies:{gw-1-abcd}"),
        ({"robot": "robots/PR2@3", "scene": "s/Ü@1"}, {"principal": "k-12"}, ""),
    ],
)
def test_a_submission_packed_in_one_step_is_what_hiredis_packs(bindings, meta, reply):
    import hiredis

    from brass.link import Batch

    envelope = p.CallEnvelope(
        p.new_call_id(), "ns/Echo", 7, "echo", b"\x81\xa1x\x01" * 300, bindings, reply, 12345
    )
    envelope.meta = meta
    batch = Batch()
    position = p.stage_submit(batch, envelope, 90, 1_734_567_890_123, register=False)
    assert position == p.SUBMIT_ENTRY_REPLY and len(batch) == p.SUBMIT_REPLIES
    assert p.pack_submit(envelope, 90, 1_734_567_890_123) == b"".join(
        hiredis.pack_command(command) for command in batch.commands
    )
