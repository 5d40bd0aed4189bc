"""A service whose @startup raises: its workers can never serve (tests of fast failure)."""

from __future__ import annotations

from typing import Any

from brass import Service, Value, input, output, startup


class Broken(Service):
    """Cannot start: its calibration file is missing."""

    @startup
    def calibrate(self) -> None:
        raise RuntimeError("calibration file /etc/arm.yaml is missing")

    @input(Value, "value")
    @output(Value, "value")
    def echo(self, value: Any) -> Any:
        return value
