"""Valkey credentials for workers: one ACL user per queue (``protocol.worker_acl_rules``),
made or refreshed by whoever starts the workers, with a password derived from the operator's
own (HMAC), so it is the same after every restart and is stored nowhere.

Users live in Valkey's memory, and Valkey does not replicate them: they are made on every
data server (a Sentinel-managed primary and its replicas, every Cluster node), and a
restarted server has none, so whoever made them makes them again (``AclUsers.restore``, from
the orchestrator's loop, when ``AclUsers.identity`` changes).

Without a password on the operator's connection there is nothing to protect (anyone on the
machine may connect as the default user), and workers get the operator's URL, with a warning.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
from typing import Any
from urllib.parse import unquote, urlsplit

from brass import protocol as p
from brass import valkey
from brass.link import VALKEY_AWAY
from brass.valkey import with_user

__all__ = ["AclUsers", "ensure_gateway_user", "ensure_worker_user", "with_user"]

log = logging.getLogger("brass.orchestrator")
_warned = False


def _on_every_node(clients: list[Any], *command: Any) -> set[str]:
    """Run ``command`` on each data server: ACL users are not replicated, and a replica may
    become the primary. A server that cannot be reached is skipped with a warning (its users
    are made when it is back: ``AclUsers.identity`` changes), unless none can. Returns the
    addresses skipped."""
    failed: list[Exception] = []
    skipped = set()
    for client in clients:
        try:
            client.execute_command(*command)
        except VALKEY_AWAY as exc:
            failed.append(exc)
            skipped.add(_where(client))
            log.warning("Valkey at %s is out of reach; its users are made later", _where(client))
    if failed and len(failed) == len(clients):
        raise failed[0]
    return skipped


def _where(client: Any) -> str:
    kwargs = getattr(client, "connection_pool", None)
    kwargs = getattr(kwargs, "connection_kwargs", {}) if kwargs is not None else {}
    return f"{kwargs.get('host', '?')}:{kwargs.get('port', '?')}"


def _ensure_user(
    clients: list[Any], admin_url: str, user: str, rules: list[str]
) -> tuple[str, set[str]]:
    """The URL ``user`` connects with, and the servers skipped making it."""
    global _warned
    secret = unquote(urlsplit(admin_url).password or "")
    if not secret:
        if not _warned:
            log.warning("Valkey has no password: gateways and workers get full access to it")
            _warned = True
        return admin_url, set()
    password = hmac.new(secret.encode(), user.encode(), hashlib.sha256).hexdigest()
    skipped = _on_every_node(clients, "ACL", "SETUSER", user, *rules, f">{password}")
    return with_user(admin_url, user, password), skipped


def _once(redis: Any, admin_url: str, user: str, rules: list[str]) -> str:
    """``_ensure_user`` with clients of every data server, made for this once."""
    if valkey.kind(admin_url) == valkey.SERVER:
        return _ensure_user([redis], admin_url, user, rules)[0]
    clients = [valkey.node_client(admin_url, a) for a in valkey.data_nodes(admin_url)]
    try:
        return _ensure_user(clients, admin_url, user, rules)[0]
    finally:
        for client in clients:
            client.close()


def ensure_worker_user(redis: Any, admin_url: str, queue: str) -> str:
    """Make (or refresh) the ACL user of ``queue``'s workers; return the URL they use."""
    user = p.worker_user(queue)
    return _once(redis, admin_url, user, p.worker_acl_rules(queue, user))


def ensure_gateway_user(redis: Any, admin_url: str) -> str:
    """Make (or refresh) the gateways' ACL user; return the URL they use."""
    return _once(redis, admin_url, p.GATEWAY_USER, p.gateway_acl_rules())


class AclUsers:
    """The users one operator connection made, to make them again on a Valkey that lost them
    (restarted, or a replica or Cluster node that was away)."""

    def __init__(self, redis: Any, admin_url: str) -> None:
        self.redis = redis
        self.admin_url = admin_url
        #: Whether there are several data servers (Sentinel, Cluster), each a client here.
        self.several = valkey.kind(admin_url) != valkey.SERVER
        self._nodes: dict[tuple[str, int], Any] = {}
        self._made: dict[str, list[str]] = {}
        self._away: set[str] = set()  # the servers the last ``identity`` found away

    def _clients(self) -> list[Any]:
        if not self.several:
            return [self.redis]
        found = valkey.data_nodes(self.admin_url)
        for address in found:
            if address not in self._nodes:
                self._nodes[address] = valkey.node_client(self.admin_url, address)
        return [self._nodes[a] for a in found]

    def identity(self) -> str:
        """Which servers hold the data, as they are now: changes when one restarts, fails
        over, joins or leaves (each server's ``run_id``; an unreachable one counts as away)."""
        if not self.several:
            return str(self.redis.info("server").get("run_id", ""))
        seen = []
        self._away = set()
        for client in self._clients():
            try:
                seen.append(f"{_where(client)}={client.info('server').get('run_id', '')}")
            except VALKEY_AWAY:
                self._away.add(_where(client))
                seen.append(f"{_where(client)}=away")
        return " ".join(sorted(seen))

    def _ensure(self, user: str, rules: list[str]) -> str:
        url, _ = _ensure_user(self._clients(), self.admin_url, user, rules)
        self._made[user] = rules
        return url

    def worker(self, queue: str) -> str:
        """The URL ``queue``'s workers connect with (their user made or refreshed)."""
        user = p.worker_user(queue)
        return self._ensure(user, p.worker_acl_rules(queue, user))

    def gateway(self) -> str:
        """The URL gateways connect with (their user made or refreshed)."""
        return self._ensure(p.GATEWAY_USER, p.gateway_acl_rules())

    def restore(self) -> bool:
        """Make every user again on every server; whether that is done, but for the servers
        the last ``identity`` found away (their return changes it again). A server skipped
        that was there (a connection dropped: Sentinel drops the clients of a server it
        turns into a replica) means: not done, try again."""
        clients = self._clients()
        skipped: set[str] = set()
        for user, rules in self._made.items():
            skipped |= _ensure_user(clients, self.admin_url, user, rules)[1]
        return skipped <= self._away

    def close(self) -> None:
        for client in self._nodes.values():
            client.close()
        self._nodes.clear()
