"""How many workers a queue should have: a pure function of what the control loop saw.

Each worker runs one call at a time, so the load of a queue is its calls waiting plus its calls
running, and the workers it needs are ``ceil(load / target_per_worker)``, clamped to the
queue's ``[min, max]``. Around that number:

- **up at once**: from zero the moment work arrives, and above the current count as soon as
  the load per worker leaves the tolerance band (``load > current * target * (1 + tolerance)``);
- **down late**: to the highest need seen over the last ``downscale_delay_s`` (a stabilisation
  window, so a load that comes and goes inside it starts and stops nothing);
- **to zero** only after ``idle_to_zero_s`` without any work (one worker stays until then);
- a queue whose workers keep failing at startup starts nothing while it backs off.

``docs/scaling.md`` compares these rules with KEDA's and Ray Serve's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from brass.core import Limits
from brass.settings import Settings

__all__ = ["Decision", "Policy", "QueueView", "backoff_s", "decide", "need"]

#: The back-off after n failed starts in a row is 2^(n-1) s, at most this.
BACKOFF_CAP_S = 60.0


@dataclass(frozen=True)
class Policy:
    """The timing of scaling, and the limits a queue has unless it was given its own."""

    limits: Limits = field(default_factory=Limits)
    downscale_delay_s: float = 30.0
    idle_to_zero_s: float = 300.0
    tolerance: float = 0.1

    @classmethod
    def from_settings(cls, settings: Settings) -> Policy:
        return cls(
            Limits(settings.min_workers, settings.max_workers, settings.target_per_worker),
            settings.downscale_delay_s,
            settings.idle_to_zero_s,
            settings.scale_tolerance,
        )


@dataclass(frozen=True)
class QueueView:
    """One queue as the control loop saw it."""

    backlog: int  # calls no worker has taken (XLEN - XPENDING)
    in_flight: int  # calls taken and not finished
    ready: int  # workers serving the queue
    starting: int  # workers started and not yet serving
    limits: Limits
    #: The highest ``need`` over the last ``downscale_delay_s`` (this step's included).
    recent_need: int
    idle_s: float  # since the queue last had work
    #: Whether the minimum applies (the unbound queue of a service's latest version).
    keeps_minimum: bool = True
    backing_off: bool = False

    @property
    def current(self) -> int:
        """Workers that count as capacity (draining ones do not)."""
        return self.ready + self.starting


@dataclass(frozen=True)
class Decision:
    desired: int
    reason: str

    def change(self, current: int) -> int:
        return self.desired - current


def need(backlog: int, in_flight: int, limits: Limits) -> int:
    """Workers the load asks for, before clamping and timing."""
    load = backlog + in_flight
    return math.ceil(load / limits.target) if load > 0 else 0


def decide(view: QueueView, policy: Policy) -> Decision:
    """How many workers the queue should have now, and why."""
    limits = view.limits
    load = view.backlog + view.in_flight
    wanted = need(view.backlog, view.in_flight, limits)
    floor = limits.min if view.keeps_minimum else 0
    if load == 0 and view.idle_s < policy.idle_to_zero_s and view.current > 0:
        floor = max(floor, 1)  # the last worker waits out idle_to_zero_s
    current = view.current
    up_to = max(min(wanted, limits.max), floor)
    if up_to > current:
        if view.backing_off:
            return Decision(current, "backing off after failed starts")
        if current == 0:
            return Decision(up_to, f"from zero: load {load}" if load else f"minimum {floor}")
        if current < floor:
            return Decision(up_to, f"below the minimum {floor}")
        if load > current * limits.target * (1 + policy.tolerance):
            return Decision(up_to, f"load {load} over {current} workers")
        return Decision(current, f"load {load} within the tolerance band")
    down_to = max(min(max(view.recent_need, wanted), limits.max), floor)
    if down_to < current:
        why = "idle" if load == 0 and floor == 0 else f"need {down_to}"
        return Decision(down_to, f"{why} for {policy.downscale_delay_s:g} s")
    return Decision(current, "steady")


def backoff_s(failures: int, cap_s: float = BACKOFF_CAP_S) -> float:
    """How long to wait before starting again after ``failures`` failed starts in a row."""
    return min(2.0 ** (failures - 1), cap_s) if failures else 0.0
