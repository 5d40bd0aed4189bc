"""The echo and the forward kinematics as Celery tasks over Valkey (2 prefork workers), behind a
Tornado front that turns each HTTP request into a task and waits for its result:
``celery -A celery_service worker -c 2`` and ``python celery_service.py PORT`` (the front),
with ``BRASS_PEER_REDIS`` naming the Valkey."""

from __future__ import annotations

import asyncio
import json
import os
import sys
from concurrent.futures import ThreadPoolExecutor

from celery import Celery

app = Celery("peer", broker=os.environ["BRASS_PEER_REDIS"], backend=os.environ["BRASS_PEER_REDIS"])
app.conf.update(task_serializer="json", result_serializer="json", worker_prefetch_multiplier=1)
_arm = None


@app.task(name="echo")
def echo(value):  # type: ignore[no-untyped-def]
    return {"value": value}


@app.task(name="fk")
def fk(joints):  # type: ignore[no-untyped-def]
    global _arm
    if _arm is None:
        from fk import RightArm

        _arm = RightArm()
    return {"pose": _arm.pose(joints)}


def front(port: int) -> None:
    import tornado.ioloop
    import tornado.web

    pool = ThreadPoolExecutor(64)

    class Call(tornado.web.RequestHandler):
        async def post(self, method: str) -> None:
            body = json.loads(self.request.body)
            task = (
                fk.delay(body["joints"])
                if method == "forwardKinematics"
                else echo.delay(body["value"])
            )
            result = await asyncio.get_running_loop().run_in_executor(pool, task.get, 60)
            self.set_header("Content-Type", "application/json")
            self.finish(json.dumps(result))

    tornado.web.Application([(r"/(\w+)", Call)]).listen(port, "127.0.0.1")
    print("ready", flush=True)
    tornado.ioloop.IOLoop.current().start()


if __name__ == "__main__":
    front(int(sys.argv[1]))
