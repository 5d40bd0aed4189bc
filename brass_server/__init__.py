"""The Brass gateway: HTTP in, Redis Streams out; it never runs service code."""

from brass_server.app import make_app, serve
from brass_server.gateway import Gateway

__all__ = ["Gateway", "make_app", "serve"]
