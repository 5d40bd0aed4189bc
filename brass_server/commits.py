"""Committing what calls wrote: every gateway process applies the commits workers send.

Workers put a call's changes to a writable resource on ``protocol.COMMITS_STREAM``
(``brass_worker/writes.py``); gateways read it in one consumer group, so each commit is
applied by one of them, through ``DatasetStore.commit_call``, and its outcome is pushed to the
call's ``commit_reply_key``. A commit is applied only for a call a gateway granted the write
(``protocol.grant_key``: the caller's rights were checked when it was made), and not past its
deadline, when its worker has stopped waiting. One whose gateway died before answering is
taken over by another after ``COMMIT_CLAIM_IDLE_MS``: applying it twice is harmless (the
commit script remembers each call's version).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
from typing import Any

import redis.asyncio as aioredis

from brass import core
from brass import protocol as p
from brass.errors import BrassError, DeadlineExceeded, Forbidden, ServiceError
from brass_server.datasets import DatasetStore

__all__ = ["Committer"]

log = logging.getLogger("brass.gateway")

_BATCH = 16
_BLOCK_MS = 1000
#: How long an outcome waits in its list for the worker to pop it.
_OUTCOME_TTL_S = 120
#: How often stalled commits (their gateway died) are looked for.
_CLAIM_EVERY_S = 2.0


class Committer:
    def __init__(self, redis: aioredis.Redis, store: DatasetStore) -> None:
        self.redis: Any = redis
        self.store = store
        self.consumer = f"gw-{os.getpid()}-{os.urandom(4).hex()}"
        self._task: asyncio.Task[None] | None = None
        #: Commits applied and refused by this process (``/metrics``).
        self.applied = 0
        self.refused = 0

    async def start(self) -> None:
        await self._ensure_group()
        self._task = asyncio.create_task(self._run())

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        with contextlib.suppress(aioredis.RedisError, OSError):
            await self.redis.xgroup_delconsumer(p.COMMITS_STREAM, p.COMMITTERS, self.consumer)

    async def _ensure_group(self) -> None:
        try:
            await self.redis.xgroup_create(p.COMMITS_STREAM, p.COMMITTERS, id="0", mkstream=True)
        except aioredis.ResponseError as exc:
            if "BUSYGROUP" not in str(exc):
                raise

    async def _run(self) -> None:
        claimed_at = 0.0
        loop = asyncio.get_running_loop()
        while True:
            try:
                entries: list[Any] = []
                if loop.time() - claimed_at > _CLAIM_EVERY_S:
                    claimed_at = loop.time()
                    reply = await self.redis.xautoclaim(
                        p.COMMITS_STREAM,
                        p.COMMITTERS,
                        self.consumer,
                        min_idle_time=p.COMMIT_CLAIM_IDLE_MS,
                        count=_BATCH,
                    )
                    entries = list(reply[1])
                if not entries:
                    read = await self.redis.xreadgroup(
                        p.COMMITTERS,
                        self.consumer,
                        {p.COMMITS_STREAM: ">"},
                        count=_BATCH,
                        block=_BLOCK_MS,
                    )
                    entries = read[0][1] if read else []
                for entry_id, fields in entries:
                    await self._apply(entry_id, fields)
            except aioredis.ResponseError as exc:
                if "NOGROUP" not in str(exc):  # the stream was deleted (a flush): make it again
                    log.exception("reading commits")
                    await asyncio.sleep(1.0)
                with contextlib.suppress(aioredis.RedisError):
                    await self._ensure_group()
            except (aioredis.ConnectionError, OSError):
                await asyncio.sleep(0.5)
            except Exception:  # the committer outlives any one commit
                log.exception("applying commits")
                await asyncio.sleep(0.5)

    async def _apply(self, entry_id: Any, fields: Any) -> None:
        try:
            request = p.CommitRequest.unpack(fields[p.ENTRY_FIELD])
        except Exception as exc:  # trimmed away (its worker gave up long ago), or not ours
            if fields:
                log.warning("dropping commit entry %r: %s", entry_id, exc)
            await self.redis.xack(p.COMMITS_STREAM, p.COMMITTERS, entry_id)
            await self.redis.xdel(p.COMMITS_STREAM, entry_id)
            return
        try:
            await self._check(request)
            version, created = await self.store.commit_call(request)
            outcome = p.CommitOutcome(True, version=version)
            self.applied += created
            if created:
                log.info("%s: version %d from call %s", request.dataset, version, request.call_id)
        except BrassError as exc:
            self.refused += 1
            outcome = p.CommitOutcome(False, error=exc.to_dict())
        except Exception as exc:  # a bug, or the disk: the call fails, the gateway goes on
            log.exception("committing call %s to %s", request.call_id, request.dataset)
            self.refused += 1
            # Not the exception's text: it may hold the store's paths.
            failure = ServiceError(
                f"the commit to {request.dataset} failed ({type(exc).__name__}; the gateway's "
                "log says more)",
                dataset=request.dataset,
            )
            outcome = p.CommitOutcome(False, error=failure.to_dict())
        reply = p.commit_reply_key(request.call_id)
        pipe = self.redis.pipeline(transaction=False)
        pipe.rpush(reply, outcome.pack())
        pipe.expire(reply, _OUTCOME_TTL_S)
        pipe.xack(p.COMMITS_STREAM, p.COMMITTERS, entry_id)
        pipe.xdel(p.COMMITS_STREAM, entry_id)
        await pipe.execute()

    async def _check(self, request: p.CommitRequest) -> None:
        if core.now_ms() > request.deadline_ms:
            raise DeadlineExceeded(
                f"the commit to {request.dataset} came after its worker stopped waiting",
                dataset=request.dataset,
            )
        granted = await self.redis.hget(p.grant_key(request.call_id), request.resource)
        if granted is None or granted.decode() != request.dataset:
            raise Forbidden(
                f"call {request.call_id} may not write {request.dataset}: only a call made "
                "through a gateway, by a caller who may write the dataset, commits changes",
                dataset=request.dataset,
            )
