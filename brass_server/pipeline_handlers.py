"""HTTP routes of pipelines (``brass_server/pipelines.py``)."""

from __future__ import annotations

import time
from typing import Any

from brass import protocol as p
from brass.errors import Forbidden, error_from_dict
from brass_server.auth import take_call_token
from brass_server.gateway import Gateway
from brass_server.handlers import BaseHandler, seconds_argument
from brass_server.middleware import Route
from brass_server.pipelines import Run


class PipelinesHandler(BaseHandler):
    async def post(self) -> None:
        """Check a pipeline against every step's spec, then run it: the outputs (or the
        failed step's error) at once, or with ``?async=1`` a ``202`` and its id."""
        runner = self.gateway.pipelines
        planned = await runner.plan(self.decode_body(self.body), self.principal)
        timeout_s = seconds_argument(
            self, "timeout_s", self.gateway.settings.call_timeout_s, p.MAX_CALL_TIMEOUT_S
        )
        principal = self.principal.key_id or ""
        pipeline_id = await runner.open(planned, principal)
        self.set_header("Location", f"/pipelines/{pipeline_id}")
        caller, address = self.principal, self.request.remote_ip

        async def charge() -> None:
            await take_call_token(self.gateway, caller, address)

        run = Run(pipeline_id, planned, principal, time.time() + timeout_s, charge)
        if self.get_query_argument("async", "0") not in ("0", "false", ""):
            runner.start(run)
            self.send({"pipeline_id": pipeline_id, "status": p.QUEUED}, 202)
            return
        outcome = await runner.run(run)
        body = runner.describe(pipeline_id, await runner.record(pipeline_id))
        status = 200
        if "error" in outcome:
            cause = outcome["error"].get("cause") or {}
            status = int(cause.get("status") or 0) or error_from_dict(outcome["error"]).status
        self.send(body, status)


class PipelineHandler(BaseHandler):
    async def get(self, pipeline_id: str) -> None:
        """Status, each step's status and call ids, and the outputs or error once final."""
        record = await self._owned(pipeline_id)
        self.send(self.gateway.pipelines.describe(pipeline_id, record))

    async def delete(self, pipeline_id: str) -> None:
        """Cancel: the running step's call is cancelled and the steps after it skipped."""
        await self._owned(pipeline_id)
        status = await self.gateway.pipelines.cancel(pipeline_id)
        self.send(
            {"pipeline_id": pipeline_id, "status": status}, 202 if status == "cancelling" else 200
        )

    async def _owned(self, pipeline_id: str) -> dict[str, Any]:
        record = await self.gateway.pipelines.record(pipeline_id)
        owner = record.get("principal", b"").decode()
        if owner and owner != self.principal.key_id and not self.principal.admin:
            raise Forbidden(f"the pipeline {pipeline_id} was made with another key")
        return record


def routes(gateway: Gateway) -> list[Any]:
    def kw(name: str, **needs: Any) -> dict[str, Any]:
        return {"gateway": gateway, "route": Route(name, **needs)}

    call = {"POST": "call", "GET": "call", "DELETE": "call"}
    return [
        (r"/pipelines/?", PipelinesHandler, kw("pipelines", scopes=call)),
        (r"/pipelines/([0-9a-f]+)", PipelineHandler, kw("pipeline", scopes=call)),
    ]
