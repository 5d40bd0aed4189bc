"""The scaling policy: a pure function from what the control loop saw to +1, 0 or -1."""

from __future__ import annotations

import pytest

from orchestrator.policy import Policy, QueueView, backoff_s, decide

POLICY = Policy(min_workers=1, max_workers=3, idle_timeout_s=60, settle_s=2)


def view(**changes: object) -> QueueView:
    base = dict(workers=1, waiting=0, running=0, warm=False, idle_s=0.0, since_start_s=100.0)
    return QueueView(**{**base, **changes})  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("seen", "change"),
    [
        (view(workers=0, warm=True), +1),  # warm queues get their minimum before any call
        (view(workers=0), 0),  # a cold queue without work gets none
        (view(workers=0, waiting=1), +1),  # ... until a call arrives
        (view(workers=0, running=1), +1),  # a reclaimable call counts as work
        (view(workers=1, waiting=4), +1),  # backlog: one more
        (view(workers=1, waiting=4, since_start_s=1.0), 0),  # the last start is still settling
        (view(workers=3, waiting=9), 0),  # at the maximum
        (view(workers=1, running=1), 0),  # busy, nothing waiting
        (view(workers=2, idle_s=61), -1),  # idle past the timeout: one fewer
        (view(workers=2, idle_s=59), 0),  # not yet
        (view(workers=1, idle_s=1e6), -1),  # a cold queue goes to zero
        (view(workers=1, warm=True, idle_s=1e6), 0),  # a warm one keeps its minimum
        (view(workers=0, warm=True, backing_off=True), 0),  # failing starts wait
        (view(workers=2, waiting=1, idle_s=1e6), +1),  # work now beats a stale idle time
    ],
)
def test_decide(seen: QueueView, change: int) -> None:
    assert decide(seen, POLICY) == change


def test_backoff_grows_and_is_capped():
    assert [backoff_s(n) for n in range(4)] == [0.0, 2.0, 4.0, 8.0]
    assert backoff_s(30) == 60.0 and backoff_s(30, cap_s=5) == 5
