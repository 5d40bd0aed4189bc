"""Scaling workers to queues: the policy and control loop, and the backends that run workers."""

from orchestrator.control import Orchestrator
from orchestrator.process import ProcessBackend

__all__ = ["Orchestrator", "ProcessBackend"]
