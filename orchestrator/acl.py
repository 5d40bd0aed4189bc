"""Valkey credentials for workers: one ACL user per queue (``protocol.worker_acl_rules``),
made or refreshed by whoever starts the workers, with a password derived from the operator's
own (HMAC), so it is the same after every restart and is stored nowhere.

Users live in Valkey's memory: a restarted Valkey has none, so whoever made them makes them
again (``AclUsers.restore``, from the orchestrator's loop).

Without a password on the operator's connection there is nothing to protect (anyone on the
machine may connect as the default user), and workers get the operator's URL, with a warning.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
from typing import Any
from urllib.parse import quote, unquote, urlsplit, urlunsplit

from brass import protocol as p

__all__ = ["AclUsers", "ensure_gateway_user", "ensure_worker_user", "with_user"]

log = logging.getLogger("brass.orchestrator")
_warned = False


def with_user(url: str, user: str, password: str) -> str:
    """``url`` with its credentials replaced by ``user``'s."""
    parts = urlsplit(url)
    host = parts.hostname or ""
    if ":" in host:
        host = f"[{host}]"
    netloc = f"{quote(user, safe='')}:{quote(password, safe='')}@{host}"
    if parts.port:
        netloc += f":{parts.port}"
    return urlunsplit((parts.scheme, netloc, parts.path, parts.query, parts.fragment))


def _ensure_user(redis: Any, admin_url: str, user: str, rules: list[str]) -> str:
    global _warned
    secret = unquote(urlsplit(admin_url).password or "")
    if not secret:
        if not _warned:
            log.warning("Valkey has no password: gateways and workers get full access to it")
            _warned = True
        return admin_url
    password = hmac.new(secret.encode(), user.encode(), hashlib.sha256).hexdigest()
    redis.execute_command("ACL", "SETUSER", user, *rules, f">{password}")
    return with_user(admin_url, user, password)


def ensure_worker_user(redis: Any, admin_url: str, queue: str) -> str:
    """Make (or refresh) the ACL user of ``queue``'s workers; return the URL they use."""
    user = p.worker_user(queue)
    return _ensure_user(redis, admin_url, user, p.worker_acl_rules(queue, user))


def ensure_gateway_user(redis: Any, admin_url: str) -> str:
    """Make (or refresh) the gateways' ACL user; return the URL they use."""
    return _ensure_user(redis, admin_url, p.GATEWAY_USER, p.gateway_acl_rules())


class AclUsers:
    """The users one operator connection made, to make them again after a Valkey restart."""

    def __init__(self, redis: Any, admin_url: str) -> None:
        self.redis = redis
        self.admin_url = admin_url
        self._made: dict[str, list[str]] = {}

    def _ensure(self, user: str, rules: list[str]) -> str:
        url = _ensure_user(self.redis, self.admin_url, user, rules)
        self._made[user] = rules
        return url

    def worker(self, queue: str) -> str:
        """The URL ``queue``'s workers connect with (their user made or refreshed)."""
        user = p.worker_user(queue)
        return self._ensure(user, p.worker_acl_rules(queue, user))

    def gateway(self) -> str:
        """The URL gateways connect with (their user made or refreshed)."""
        return self._ensure(p.GATEWAY_USER, p.gateway_acl_rules())

    def restore(self) -> None:
        for user, rules in self._made.items():
            _ensure_user(self.redis, self.admin_url, user, rules)
