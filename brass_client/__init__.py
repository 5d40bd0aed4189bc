"""The Brass client: proxies for remote services, and the dataset client.

    service = brass.connect('http://HOST:8888/services/example/Kinematics', robot='robots/PR2')
    pose = service.forwardKinematics('rightarm', joints)

Inside a service method, ``brass.connect('example/Echo')`` (a name, no URL) calls through the
cluster's Redis directly.
"""

from __future__ import annotations

import threading
from typing import Any

from brass import codecs
from brass.context import current_cluster
from brass.names import parse_ref
from brass.settings import Settings
from brass_client.cluster import ClusterTransport
from brass_client.datasets import DatasetClient
from brass_client.proxy import AsyncServiceProxy, ServiceProxy
from brass_client.transport import AsyncHTTPTransport, HTTPTransport, Transport

__all__ = [
    "AsyncServiceProxy",
    "DatasetClient",
    "ServiceProxy",
    "connect",
    "connect_async",
    "connect_to_dataset",
    "pipeline",
]

_cluster: ClusterTransport | None = None
_cluster_lock = threading.Lock()


def _default_url(url: str | None) -> str:
    """``url``, else ``BRASS_URL``, else the URL a local ``brass up`` recorded, else the
    local default (``Settings.client_url``)."""
    return url or Settings.from_env().client_url()


def _default_key(api_key: str | None, url: str) -> str | None:
    """``api_key``, else ``BRASS_API_KEY``, else the admin key of a local ``brass up`` for a
    gateway on this machine (``Settings.client_key``), else none (anonymous)."""
    return api_key or Settings.from_env().client_key(url)


def _split(target: str, url: str | None) -> tuple[str | None, str]:
    """``http://h:p/services/ns/name[@v]`` -> (base URL, service); a bare name -> (None, name)."""
    if target.startswith(("http://", "https://")):
        base, sep, service = target.partition("/services/")
        if not sep or not service:
            raise ValueError(f"{target!r}: expected a URL like http://HOST:PORT/services/ns/Name")
        return base, service.strip("/")
    return url, target


def _cluster_transport() -> ClusterTransport | None:
    global _cluster
    context = current_cluster()
    if context is None:
        return None
    with _cluster_lock:
        if _cluster is None:
            _cluster = ClusterTransport(
                context.redis_url,
                context.call_timeout_s,
                context.result_ttl_s,
                context.reply_prefix,
            )
    return _cluster


def connect(
    target: str,
    *,
    format: str = "msgpack",
    timeout_s: float | None = None,
    url: str | None = None,
    api_key: str | None = None,
    **bindings: str,
) -> ServiceProxy:
    """A proxy for the service at ``target`` (a URL, or a name such as ``example/Echo``).

    ``bindings`` bind data resources to datasets (``robot='robots/PR2'``); ``format`` is
    ``'msgpack'`` (default), ``'json'`` or ``'bson'``; ``timeout_s`` is the default deadline;
    ``api_key`` (default ``BRASS_API_KEY``) is needed where the gateway does not allow
    anonymous calls.
    """
    base, service = _split(target, url)
    parse_ref(service, "service")
    transport: Transport | None = _cluster_transport() if base is None else None
    if transport is None:
        url = _default_url(base)
        transport = HTTPTransport(url, format, api_key=_default_key(api_key, url))
    return ServiceProxy(transport, transport.describe(service), bindings, timeout_s)


async def connect_async(
    target: str,
    *,
    format: str = "msgpack",
    timeout_s: float | None = None,
    url: str | None = None,
    api_key: str | None = None,
    **bindings: str,
) -> AsyncServiceProxy:
    """Like ``connect``, but the proxy's methods are coroutines (many calls in flight)."""
    base, service = _split(target, url)
    parse_ref(service, "service")
    url = _default_url(base)
    transport = AsyncHTTPTransport(url, format, api_key=_default_key(api_key, url))
    return AsyncServiceProxy(transport, await transport.describe(service), bindings, timeout_s)


def connect_to_dataset(
    name: str, *, url: str | None = None, create: bool = False, api_key: str | None = None
) -> DatasetClient:
    """A client for the dataset ``name`` (``'robots/PR2'``); ``create`` makes it if missing.
    Writes need ``api_key`` (default ``BRASS_API_KEY``, or a local ``brass up``'s admin key)
    with ``datasets:write`` on the dataset's namespace."""
    base = _default_url(url)
    client = DatasetClient(name, HTTPTransport(base, api_key=_default_key(api_key, base)))
    if create:
        client.create()
    return client


def pipeline(
    steps: list[dict[str, Any]],
    inputs: dict[str, Any] | None = None,
    outputs: list[str] | None = None,
    *,
    url: str | None = None,
    api_key: str | None = None,
    wait: bool = True,
    timeout_s: float | None = None,
) -> Any:
    """Run ``steps`` server-side (``POST /pipelines``: see ``brass.pipelines`` for the shape):
    each step's outputs go on to the next in the cluster, never through this client. Returns
    the ``outputs`` asked for (``{"STEP.OUTPUT": value}``), raising the failed step's error
    (it names the step); with ``wait=False``, the pipeline's id (``GET /pipelines/{id}``)."""
    base = _default_url(url)
    transport = HTTPTransport(base, "msgpack", api_key=_default_key(api_key, base))
    body: dict[str, Any] = {"steps": steps, "inputs": inputs or {}}
    if outputs:
        body["outputs"] = outputs
    params = {} if wait else {"async": "1"}
    if timeout_s is not None:
        params["timeout_s"] = str(timeout_s)
    answer = transport.request(
        "POST",
        "/pipelines",
        content=codecs.encode(body, codecs.MSGPACK),
        headers={"Content-Type": codecs.MSGPACK, "Accept": codecs.MSGPACK},
        params=params,
    )
    return answer["outputs"] if wait else answer["pipeline_id"]
