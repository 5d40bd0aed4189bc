"""The call a service process is running, in shared memory its supervisor reads.

The service process writes it at the start and end of every call (no system call, a few
microseconds); the supervisor reads it on its own timer. A sequence number, odd while a write
is in progress, lets the reader see a consistent snapshot without locks.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

from brass_worker.queue import CallRef

__all__ = ["CallSlot", "RunningCall"]

_SIZE = 1024
_SEP = "\t"


@dataclass(frozen=True)
class RunningCall:
    call_id: str
    entry_id: str
    method: str
    reply: str
    attempt: int
    is_async: bool
    deadline_ms: int
    started: float  # time.monotonic() in the service process (the clock is system-wide)

    @property
    def ref(self) -> CallRef:
        return CallRef(
            self.entry_id, self.call_id, self.method, self.reply, self.attempt, self.is_async
        )


class CallSlot:
    def __init__(self, ctx: Any) -> None:
        self._seq = ctx.RawValue("Q", 0)
        self._text = ctx.RawArray("c", _SIZE)
        self._started = ctx.RawValue("d", 0.0)
        self._stopping = ctx.RawValue("b", 0)
        #: The sequence number as this writer last set it (only the service process writes
        #: it): each write of the shared value is one ``ctypes`` call, not a read and a write.
        #: None until it first writes: a new service process goes on from its predecessor's.
        self._written: int | None = None

    # --- written by the service process -----------------------------------------------------

    def begin(self, call: CallRef, deadline_ms: int) -> None:
        fields = (
            call.call_id,
            call.entry_id,
            call.method,
            call.reply,
            str(call.attempt),
            "1" if call.is_async else "",
            str(deadline_ms),
        )
        self._write(_SEP.join(fields).encode()[: _SIZE - 1], time.monotonic())

    def end(self) -> None:
        self._write(b"", None)

    def _write(self, text: bytes, started: float | None) -> None:
        seq, written = self._seq, self._written
        if written is None:
            written = seq.value
        seq.value = written + 1  # odd: a write in progress
        self._text.value = text
        if started is not None:
            self._started.value = started
        seq.value = self._written = written + 2

    @property
    def stopping(self) -> bool:
        return bool(self._stopping.value)

    # --- read by the supervisor -------------------------------------------------------------

    def request_stop(self) -> None:
        self._stopping.value = 1

    def read(self) -> RunningCall | None:
        while True:
            before = self._seq.value
            if before % 2:
                continue
            text = self._text.value.decode()
            started = self._started.value
            if self._seq.value == before:
                break
        if not text:
            return None
        call_id, entry_id, method, reply, attempt, is_async, deadline_ms = text.split(_SEP)
        return RunningCall(
            call_id,
            entry_id,
            method,
            reply,
            int(attempt),
            bool(is_async),
            int(deadline_ms),
            started,
        )
