"""``example/Echo``: a service for tests and benchmarks."""

from __future__ import annotations

import ctypes
import time
from typing import Any

from brass import Float, Service, String, Value, input, output


class Echo(Service):
    """Echoes its input, sleeps, or fails: the framework's own test service."""

    @input(Value, "value", doc="any value: numbers, strings, lists, objects, arrays")
    @output(Value, "value")
    def echo(self, value: Any) -> Any:
        """Return ``value`` unchanged."""
        return value

    @input(Float, "seconds", doc="how long to sleep")
    @output(Float, "slept")
    def sleep(self, seconds: float) -> float:
        """Sleep in Python, reporting progress, then return how long it slept."""
        began = time.monotonic()
        steps = max(1, int(seconds / 0.05))
        for i in range(steps):
            time.sleep(seconds / steps)
            self.progress((i + 1) / steps)
        return time.monotonic() - began

    @input(Float, "seconds", doc="how long to spin in native code")
    @output(Float, "slept")
    def block(self, seconds: float) -> float:
        """Block inside native code, where no Python-level interrupt can reach it."""
        libc = ctypes.CDLL(None)
        libc.usleep(int(seconds * 1e6))
        return seconds

    @input(String, "message")
    def fail(self, message: str) -> None:
        """Raise ``RuntimeError(message)``."""
        raise RuntimeError(message)
