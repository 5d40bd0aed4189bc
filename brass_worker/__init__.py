"""The worker runtime: serves one queue with one service process (``python -m brass_worker``)."""

from brass_worker.worker import Worker

__all__ = ["Worker"]
