"""How many workers a queue should have: a pure function of what the control loop saw.

Per queue: at least ``min_workers`` while it is warm (the latest version of a service without
data resources) or has work; one more whenever calls wait and the last start has had time to
reach the queue (up to ``max_workers``); one fewer after ``idle_timeout_s`` without work. A
queue whose workers keep failing to start waits out a growing back-off before the next start.
"""

from __future__ import annotations

from dataclasses import dataclass

from brass.settings import Settings

__all__ = ["Policy", "QueueView", "backoff_s", "decide"]

#: A worker just started takes a moment to reach its queue; no second start before that.
SETTLE_S = 2.0
#: The back-off after n failed starts in a row is 2^n s, at most this.
BACKOFF_CAP_S = 60.0


@dataclass(frozen=True)
class Policy:
    min_workers: int = 1
    max_workers: int = 4
    idle_timeout_s: float = 300.0
    settle_s: float = SETTLE_S

    @classmethod
    def from_settings(cls, settings: Settings) -> Policy:
        return cls(settings.min_workers, settings.max_workers, settings.idle_timeout_s)


@dataclass(frozen=True)
class QueueView:
    """One queue as the control loop saw it."""

    workers: int
    waiting: int  # calls no worker has taken
    running: int  # calls taken and not finished
    warm: bool  # kept at the minimum even without work
    idle_s: float  # since the queue last had work
    since_start_s: float  # since the last worker start
    backing_off: bool = False  # failed starts: wait before the next


def decide(view: QueueView, policy: Policy) -> int:
    """+1: start a worker; -1: stop one; 0: leave the queue as it is."""
    busy = view.waiting > 0 or view.running > 0
    floor = policy.min_workers if (view.warm or busy) else 0
    settling = view.since_start_s < policy.settle_s
    wants_more = view.waiting > 0 and not settling and view.workers < policy.max_workers
    if view.workers < floor or wants_more:
        return 0 if view.backing_off else 1
    if view.workers > floor and not busy and view.idle_s > policy.idle_timeout_s:
        return -1
    return 0


def backoff_s(failures: int, cap_s: float = BACKOFF_CAP_S) -> float:
    """How long to wait before starting again after ``failures`` failed starts in a row."""
    return min(2.0**failures, cap_s) if failures else 0.0
