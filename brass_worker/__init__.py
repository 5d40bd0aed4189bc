"""The worker runtime: a supervisor and the service process it watches, serving one queue
(``python -m brass_worker``)."""

from brass_worker.supervisor import Supervisor

__all__ = ["Supervisor"]
