"""A test service that calls other services from inside its methods."""

from __future__ import annotations

from typing import Any

import brass
from brass import Int, List, Service, String, Value, input, output


class Caller(Service):
    @input(String, "service", doc="the name of an Echo service, as tests/Echo_x@1")
    @input(Value, "value")
    @output(Value, "value")
    def relay(self, service: str, value: Any) -> Any:
        """Echo ``value`` through another service, over the cluster (no HTTP)."""
        return brass.connect(service).echo(value)

    @input(String, "service")
    @input(Int, "count")
    @output(List[Int], "values")
    def fanout(self, service: str, count: int) -> list[int]:
        """``count`` calls in flight at once, merged in order."""
        echo = brass.connect(service)
        futures = [echo.echo.submit(i) for i in range(count)]
        return [int(f.result()) for f in futures]
