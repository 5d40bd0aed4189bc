"""Queue operations shared by the service process and its supervisor."""

from __future__ import annotations

import time
from typing import Any

from redis.exceptions import NoScriptError

from brass import protocol as p
from brass.settings import Settings

__all__ = ["Outcome", "finish_call", "now_ms", "skip_call"]

Outcome = tuple[bool, Any, int]  # ok, outputs (msgpack bytes) or error dict, HTTP status


def now_ms() -> int:
    return int(time.time() * 1000)


def finish_call(
    redis: Any,
    finish_script: Any,
    settings: Settings,
    stream: str,
    entry_id: str | bytes,
    call_id: str,
    reply: str,
    tracked: bool,
    attempt: int,
    outcome: Outcome,
    worker_id: str,
    elapsed_ms: float = 0.0,
    read_next: str | None = None,
) -> Any:
    """Store a call's result, send it to its caller, ack and drop its entry: one round trip.

    Result first, reply second, ack last: a worker dying in between leaves the call pending,
    and its redelivery finds the stored result instead of running it again. (A reply can be
    sent twice only in a kill race; callers keep the first.) With ``read_next`` (a consumer
    name) the same round trip also takes the next waiting call, if any.
    """
    ok, payload, status = outcome
    result = p.CallResult(
        call_id,
        ok,
        outputs=payload if ok else None,
        error=None if ok else payload,
        status=status,
        worker=worker_id,
        attempt=attempt,
        elapsed_ms=elapsed_ms,
    ).pack()
    ttl = settings.result_ttl_s if tracked else settings.sync_result_ttl_s
    final = p.DONE if ok else (p.CANCELLED if status == 409 else p.FAILED)
    keys, args = [p.call_key(call_id), p.result_key(call_id)], [final, result, ttl, now_ms()]
    pipe = redis.pipeline(transaction=False)
    # EVALSHA by hand: a Script object in a pipeline costs a SCRIPT EXISTS round trip per run.
    pipe.evalsha(finish_script.sha, len(keys), *keys, *args)
    if reply:
        pipe.xadd(reply, {p.REPLY_FIELD: result}, maxlen=p.REPLY_STREAM_MAXLEN, approximate=True)
    pipe.xack(stream, p.GROUP, entry_id)
    pipe.xdel(stream, entry_id)
    if read_next:
        pipe.xreadgroup(p.GROUP, read_next, {stream: ">"}, count=1)
    replies = pipe.execute(raise_on_error=False)
    if isinstance(replies[0], Exception):
        # The server lost its scripts (restarted, flushed): store the result again, loading
        # the script (it is idempotent), and surface any other error.
        if not isinstance(replies[0], NoScriptError):
            raise replies[0]
        finish_script(keys=keys, args=args)
    for reply_ in replies[1:]:
        if isinstance(reply_, Exception):
            raise reply_
    return replies[-1] if read_next else None


def skip_call(redis: Any, stream: str, entry_id: str | bytes, call_id: str, reply: str,
              read_next: str | None = None) -> Any:  # fmt: skip
    """Drop an entry whose call already has its final result, re-sending that result to the
    caller (its worker may have died before replying; callers keep the first reply)."""
    stored = redis.get(p.result_key(call_id))
    pipe = redis.pipeline(transaction=False)
    if stored is not None and reply:
        pipe.xadd(reply, {p.REPLY_FIELD: stored}, maxlen=p.REPLY_STREAM_MAXLEN, approximate=True)
    pipe.xack(stream, p.GROUP, entry_id)
    pipe.xdel(stream, entry_id)
    if read_next:
        pipe.xreadgroup(p.GROUP, read_next, {stream: ">"}, count=1)
    replies = pipe.execute()
    return replies[-1] if read_next else None
