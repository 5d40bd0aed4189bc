"""The echo and the forward kinematics on Ray Serve with 2 replicas:
``python ray_service.py PORT`` (blocks until killed)."""

from __future__ import annotations

import sys
import time

from fk import RightArm
from ray import serve
from starlette.requests import Request


@serve.deployment(num_replicas=2, max_ongoing_requests=256)
class Peer:
    def __init__(self) -> None:
        self.arm = RightArm()

    async def __call__(self, request: Request) -> dict:
        body = await request.json()
        if request.url.path.endswith("/forwardKinematics"):
            return {"pose": self.arm.pose(body["joints"])}
        return {"value": body["value"]}


if __name__ == "__main__":
    serve.start(http_options={"host": "127.0.0.1", "port": int(sys.argv[1])})
    serve.run(Peer.bind(), route_prefix="/")
    print("ready", flush=True)
    while True:
        time.sleep(3600)
