"""A test service that records its lifecycle in the folder named by ``$LIFECYCLE_MARKERS``."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

from brass import Float, Service, input, output, shutdown, startup


class Lifecycle(Service):
    def _mark(self, event: str) -> None:
        folder = Path(os.environ["LIFECYCLE_MARKERS"])
        with (folder / "events").open("a") as f:
            f.write(f"{event} {os.getpid()}\n")

    @startup
    def started(self) -> None:
        self._mark("startup")

    @shutdown
    def stopped(self) -> None:
        self._mark("shutdown")

    @input(Float, "seconds")
    @output(Float, "slept")
    def sleep(self, seconds: float) -> float:
        self._mark("run")
        time.sleep(seconds)
        return seconds

    @output(Float, "never")
    def crash(self) -> float:
        """Die the way native code does: a segmentation fault."""
        self._mark("run")
        os.kill(os.getpid(), signal.SIGSEGV)
        return 0.0
