"""The scaling policy: a pure function from what the control loop saw to a number of workers."""

from __future__ import annotations

import pytest

from brass.core import Limits
from brass.errors import InputError
from orchestrator.policy import Policy, QueueView, backoff_s, decide, need

LIMITS = Limits(min=1, max=8, target=1.0)
POLICY = Policy(LIMITS, downscale_delay_s=30, idle_to_zero_s=300, tolerance=0.25)


def view(**changes: object) -> QueueView:
    base: dict[str, object] = dict(
        backlog=0, in_flight=0, ready=1, starting=0, limits=LIMITS, recent_need=0, idle_s=0.0
    )
    merged = {**base, **changes}
    if "recent_need" not in changes:  # this step's need is in the window
        limits = merged["limits"]
        merged["recent_need"] = need(merged["backlog"], merged["in_flight"], limits)  # type: ignore[arg-type]
    return QueueView(**merged)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("seen", "desired"),
    [
        # The minimum: for the latest version's unbound queue, before any call.
        (view(ready=0), 1),
        (view(ready=0, keeps_minimum=False), 0),  # bound queues and older versions: none
        # From zero at once, to what the load asks for (not one at a time).
        (view(ready=0, backlog=5, keeps_minimum=False), 5),
        (view(ready=0, backlog=200), 8),  # clamped to max
        (view(ready=0, in_flight=1, keeps_minimum=False), 1),  # a reclaimable call is work
        # Up at once past the tolerance band; inside it, no change.
        (view(ready=2, backlog=4, in_flight=2), 6),
        (view(ready=4, backlog=1, in_flight=4), 4),  # 5 calls on 4 workers: within 25%
        (view(ready=4, backlog=2, in_flight=4), 6),  # 6 on 4: out of the band
        (view(ready=2, starting=2, backlog=6), 6),  # starting workers count as capacity
        (view(ready=8, backlog=50, in_flight=8), 8),  # at the maximum
        # Down only when the window's highest need is lower.
        (view(ready=6, in_flight=2, recent_need=6), 6),  # the load dropped a moment ago
        (view(ready=6, in_flight=2, recent_need=2), 2),  # ... and stayed down for the delay
        # Idle: one stays until idle_to_zero_s, then none (the minimum aside).
        (view(ready=3, idle_s=100), 1),
        (view(ready=1, idle_s=299, keeps_minimum=False), 1),
        (view(ready=1, idle_s=301, keeps_minimum=False), 0),
        (view(ready=1, idle_s=1e6), 1),  # kept at the minimum
        # A queue that keeps failing to start starts nothing while it backs off.
        (view(ready=0, backlog=3, backing_off=True), 0),
        # A lowered maximum applies at once.
        (view(ready=8, in_flight=8, limits=Limits(0, 4)), 4),
        # Several calls per worker (I/O-bound services).
        (view(ready=0, backlog=10, limits=Limits(0, 8, target=4.0)), 3),
    ],
)
def test_decide(seen: QueueView, desired: int) -> None:
    decision = decide(seen, POLICY)
    assert decision.desired == desired, decision.reason
    assert decision.reason


def test_an_oscillating_load_inside_the_band_starts_and_stops_nothing() -> None:
    """4 workers; the load moves between 4 and 5 calls every step for ten minutes."""
    window: list[tuple[float, int]] = []
    workers = 4
    changes = 0
    for step in range(6000):
        now = step * 0.1
        load = 4 + step % 2
        window = [(t, n) for t, n in window if t >= now - POLICY.downscale_delay_s]
        window.append((now, need(load, 0, LIMITS)))
        seen = view(ready=workers, backlog=load, recent_need=max(n for _, n in window))
        desired = decide(seen, POLICY).desired
        changes += desired != workers
        workers = desired
    assert changes == 0 and workers == 4


def test_backoff_grows_to_a_cap() -> None:
    assert [backoff_s(n) for n in range(9)] == [0, 1, 2, 4, 8, 16, 32, 60, 60]


@pytest.mark.parametrize(
    ("given", "field"),
    [
        ({"min": 3, "max": 2}, "min"),
        ({"max": 0}, "max"),
        ({"min": -1}, "min"),
        ({"min": 1.5}, "min"),
        ({"target": 0}, "target"),
        ({"max": True}, "max"),
        ({"workers": 3}, "workers"),
    ],
)
def test_bad_limits_name_the_field(given: dict[str, object], field: str) -> None:
    with pytest.raises(InputError) as raised:
        Limits.parse(given)
    assert raised.value.field == field


def test_limits_fill_in_from_a_base() -> None:
    assert Limits.parse({"max": 2}, Limits(1, 8, 2.0)) == Limits(1, 2, 2.0)
