"""Where Valkey is, named by one URL (``BRASS_REDIS_URL``), and redis-py clients for it.

- ``redis://[user:password@]host[:port][/db]``, ``rediss://...``, ``unix:///path``: one server.
- ``redis+sentinel://[user:password@]host:port[,host:port...]/<primary>[/db]``: the Sentinels
  that watch the primary named ``<primary>``. Clients ask them where the primary is, and ask
  again after a failover. The credentials are the data servers' (workers get their own user,
  as with one server); Sentinels with a password of their own take
  ``?sentinel_password=...`` (and ``sentinel_username=...``).
- ``redis+cluster://[user:password@]host:port[,host:port...]``: any nodes of a Valkey Cluster;
  the rest are discovered. Every key of one call, and of one script, shares a hash tag
  (``protocol``), so each lands on one slot.

One module for this so that every process (gateway, worker, orchestrator, command-line tools)
reads the URL the same way. ``brass.link``'s lean connections serve ``redis://`` and
``unix://``; for the other forms they fall back to the clients made here. ``parse`` needs
no redis-py (the settings check ``BRASS_REDIS_URL`` with it): the clients import it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any
from urllib.parse import parse_qs, quote, unquote, urlsplit, urlunsplit

__all__ = [
    "CLUSTER",
    "SENTINEL",
    "SERVER",
    "Where",
    "connect",
    "connect_async",
    "data_nodes",
    "kind",
    "node_client",
    "parse",
    "with_user",
]

SERVER, SENTINEL, CLUSTER = "server", "sentinel", "cluster"
_SCHEMES = {
    "redis": SERVER,
    "rediss": SERVER,
    "unix": SERVER,
    "redis+sentinel": SENTINEL,
    "redis+cluster": CLUSTER,
}
#: How long a client waits to reach a Sentinel or a Cluster node, and for its replies.
_SOCKET_TIMEOUT_S = 5.0


@dataclass(frozen=True)
class Where:
    """A parsed ``BRASS_REDIS_URL``."""

    kind: str
    url: str
    #: The Sentinels, or the Cluster's seed nodes (empty for one server: redis-py reads ``url``).
    nodes: tuple[tuple[str, int], ...] = ()
    username: str | None = None
    password: str | None = None
    db: int = 0
    #: Sentinel: the name of the primary the Sentinels watch.
    primary: str = ""
    sentinel_auth: dict[str, str] = field(default_factory=dict)

    @property
    def credentials(self) -> dict[str, Any]:
        return {"username": self.username, "password": self.password}


def _hosts(netloc: str, url: str) -> tuple[tuple[str, int], ...]:
    found = []
    for part in netloc.split(","):
        host, colon, port = part.strip().rpartition(":")
        if not colon:
            host, port = part.strip(), ""
        host = host.strip("[]")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ValueError(f"{_safe(url)}: {part.strip()!r} is not host:port")
        found.append((host, int(port)))
    return tuple(found)


def _safe(url: str) -> str:
    """``url`` with its password and options (``sentinel_password``) hidden, for messages."""
    scheme, _, rest = url.partition("://")
    rest, question, _ = rest.partition("?")
    userinfo, at, hosts = rest.rpartition("@")
    user = userinfo.partition(":")[0]
    return f"{scheme}://" + (f"{user}:***@" if at else "") + hosts + ("?***" if question else "")


def parse(url: str) -> Where:
    """Read ``url``; ``ValueError`` saying what is wrong with it."""
    scheme = url.partition("://")[0].lower() if "://" in url else ""
    kind = _SCHEMES.get(scheme)
    if kind is None:
        raise ValueError(
            f"{_safe(url)!r}: the scheme must be one of " + ", ".join(f"{s}://" for s in _SCHEMES)
        )
    if kind == SERVER:
        return Where(SERVER, url)
    parts = urlsplit(url)
    userinfo, _, netloc = parts.netloc.rpartition("@")
    user, colon, password = userinfo.partition(":")
    query = {k: v[-1] for k, v in parse_qs(parts.query).items()}
    unknown = set(query) - {"sentinel_username", "sentinel_password"}
    if unknown or (kind == CLUSTER and query):
        raise ValueError(f"{_safe(url)}: unknown option(s) {sorted(set(query))}")
    path = [p for p in parts.path.split("/") if p]
    primary, db = "", 0
    if kind == SENTINEL:
        if not path:
            raise ValueError(f"{_safe(url)}: name the primary the Sentinels watch (.../mymaster)")
        primary = unquote(path[0])
        path = path[1:]
    if path:
        if kind == CLUSTER or len(path) > 1 or not path[0].isdigit():
            raise ValueError(
                f"{_safe(url)}: a {kind} URL's path is "
                + ("empty (a Cluster has one database)" if kind == CLUSTER else "/<primary>[/db]")
            )
        db = int(path[0])
    auth = {k.removeprefix("sentinel_"): v for k, v in query.items()}
    return Where(
        kind,
        url,
        nodes=_hosts(netloc, url),
        username=unquote(user) or None,
        password=unquote(password) if colon else None,
        db=db,
        primary=primary,
        sentinel_auth=auth,
    )


def kind(url: str) -> str:
    """``SERVER``, ``SENTINEL`` or ``CLUSTER``, from ``url``'s scheme alone (``SERVER`` for
    an empty or unknown one: ``parse`` says what is wrong with those)."""
    return _SCHEMES.get(url.partition("://")[0].lower(), SERVER)


def with_user(url: str, user: str, password: str) -> str:
    """``url`` with its credentials replaced by ``user``'s (any form above)."""
    parts = urlsplit(url)
    hosts = parts.netloc.rpartition("@")[2]
    netloc = f"{quote(user, safe='')}:{quote(password, safe='')}@{hosts}"
    return urlunsplit((parts.scheme, netloc, parts.path, parts.query, parts.fragment))


def _sentinel_kwargs(where: Where) -> dict[str, Any]:
    return {"socket_timeout": _SOCKET_TIMEOUT_S, **where.sentinel_auth}


def connect(url: str, **options: Any) -> Any:
    """A blocking redis-py client for ``url``'s Valkey (``options`` go to its connections)."""
    import redis.cluster
    import redis.sentinel

    where = parse(url)
    if where.kind == SERVER:
        return redis.Redis.from_url(url, **options)
    if where.kind == SENTINEL:
        sentinel = redis.sentinel.Sentinel(
            list(where.nodes), sentinel_kwargs=_sentinel_kwargs(where)
        )
        return sentinel.master_for(where.primary, db=where.db, **where.credentials, **options)
    nodes = [redis.cluster.ClusterNode(host, port) for host, port in where.nodes]
    return redis.cluster.RedisCluster(startup_nodes=nodes, **where.credentials, **options)


def connect_async(
    url: str, max_connections: int = 32, timeout_s: float = 30.0, **options: Any
) -> Any:
    """An asyncio redis-py client for ``url``'s Valkey, with at most ``max_connections``
    connections (per node of a Cluster). On one server or Sentinel's primary a burst waits
    up to ``timeout_s`` for a free one instead of opening more."""
    import redis.asyncio as aioredis
    import redis.asyncio.cluster
    import redis.asyncio.sentinel

    where = parse(url)
    if where.kind == SERVER:
        pool = aioredis.BlockingConnectionPool.from_url(
            url, max_connections=max_connections, timeout=timeout_s, **options
        )
        return aioredis.Redis.from_pool(pool)  # owns the pool: closing it closes them
    if where.kind == SENTINEL:
        sentinel = redis.asyncio.sentinel.Sentinel(
            list(where.nodes), sentinel_kwargs=_sentinel_kwargs(where)
        )
        return sentinel.master_for(
            where.primary,
            db=where.db,
            max_connections=max_connections,
            **where.credentials,
            **options,
        )
    nodes = [redis.asyncio.cluster.ClusterNode(host, port) for host, port in where.nodes]
    return redis.asyncio.cluster.RedisCluster(
        startup_nodes=nodes, max_connections=max_connections, **where.credentials, **options
    )


def data_nodes(url: str) -> list[tuple[str, int]]:
    """Every server that holds (or may come to hold) the data, as ``(host, port)``: the one
    server (empty: use ``url`` itself), the primary and its replicas, or every Cluster node.
    What Valkey does not replicate (ACL users) must be made on each."""
    import redis.sentinel

    where = parse(url)
    if where.kind == SERVER:
        return []
    if where.kind == SENTINEL:
        sentinel = redis.sentinel.Sentinel(
            list(where.nodes), sentinel_kwargs=_sentinel_kwargs(where)
        )
        primary = sentinel.discover_master(where.primary)
        replicas = sentinel.discover_slaves(where.primary)
        for client in sentinel.sentinels:
            client.close()
        return [primary, *((str(host), int(port)) for host, port in replicas)]
    client = connect(url, socket_timeout=_SOCKET_TIMEOUT_S)
    try:
        return [(node.host, node.port) for node in client.get_nodes()]
    finally:
        client.close()


def node_client(url: str, address: tuple[str, int]) -> Any:
    """A client of one data server at ``address``, with ``url``'s credentials."""
    import redis

    where = parse(url)
    return redis.Redis(
        host=address[0],
        port=address[1],
        socket_timeout=_SOCKET_TIMEOUT_S,
        socket_connect_timeout=_SOCKET_TIMEOUT_S,
        **where.credentials,
    )
