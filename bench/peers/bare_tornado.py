"""The floor of our HTTP layer: a bare Tornado handler answering the echo itself (no queue, no
worker, no validation): ``python bare_tornado.py PORT``."""

from __future__ import annotations

import json
import sys

import tornado.ioloop
import tornado.web


class Echo(tornado.web.RequestHandler):
    def post(self, method: str) -> None:
        self.set_header("Content-Type", "application/json")
        self.finish(json.dumps({"value": json.loads(self.request.body)["value"]}))


if __name__ == "__main__":
    try:
        import uvloop

        uvloop.install()
    except ImportError:
        pass
    tornado.web.Application([(r"/(\w+)", Echo)]).listen(int(sys.argv[1]), "127.0.0.1")
    print("ready", flush=True)
    tornado.ioloop.IOLoop.current().start()
