"""The service registry: name -> versions -> (spec, how to launch it), kept in Redis.

The gateway caches parsed specs in memory and drops a name from the cache when the registry
announces a change on its pub/sub channel, so a call costs no registry round trip.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
from dataclasses import dataclass
from typing import Any

import redis.asyncio as aioredis

from brass import protocol as p
from brass.core import ServiceEntry, ServiceRecord, decode_service_hash, now_ms
from brass.errors import InputError, ServiceNotFound
from brass.names import check_name, parse_ref
from brass.spec import ServiceSpec

__all__ = ["Registry", "ServiceVersion"]

log = logging.getLogger("brass.gateway")


@dataclass(frozen=True)
class ServiceVersion:
    """One version of a service with its spec parsed (types rebuilt from the schema)."""

    spec: ServiceSpec
    record: ServiceRecord

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def version(self) -> int:
        return self.spec.version


@dataclass(frozen=True)
class _Cached:
    entry: ServiceEntry
    parsed: dict[int, ServiceVersion]


def _digest(spec: dict[str, Any], launch: dict[str, Any]) -> str:
    text = json.dumps({"spec": spec, "launch": launch}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


class Registry:
    def __init__(self, redis: aioredis.Redis) -> None:
        self.redis: Any = redis  # redis-py's reply types are unions of every shape
        self._cache: dict[str, _Cached] = {}
        self._register = redis.register_script(p.REGISTER_SCRIPT)
        self._remove = redis.register_script(p.REMOVE_SCRIPT)

    def forget(self, name: str | None = None) -> None:
        """Drop the cached versions of ``name`` (of every service if None)."""
        if name is None:
            self._cache.clear()
        else:
            self._cache.pop(name, None)

    async def _load(self, name: str) -> _Cached:
        cached = self._cache.get(name)
        if cached is not None:
            return cached
        entry = decode_service_hash(name, await self.redis.hgetall(p.service_key(name)))
        parsed = {
            version: ServiceVersion(ServiceSpec.parse(record.spec, name, version), record)
            for version, record in entry.records.items()
        }
        cached = self._cache[name] = _Cached(entry, parsed)
        return cached

    async def get(self, name: str, version: int | None = None) -> ServiceVersion:
        cached = await self._load(name)
        if version is not None and version not in cached.parsed:
            # A version loaded a moment ago may not be in the cache yet.
            self._cache.pop(name, None)
            cached = await self._load(name)
        return cached.parsed[cached.entry.version(version)]

    async def names(self) -> list[str]:
        return sorted(n.decode() for n in await self.redis.smembers(p.SERVICES_KEY))

    async def describe_all(self) -> list[dict[str, Any]]:
        described = []
        for name in await self.names():
            with contextlib.suppress(ServiceNotFound):
                cached = await self._load(name)
                latest = cached.parsed[cached.entry.version()]
                described.append(
                    {
                        "name": name,
                        "latest": latest.version,
                        "versions": sorted(cached.parsed),
                        "doc": latest.spec.doc,
                        "methods": list(latest.spec.methods),
                        "data_resources": list(latest.spec.data_resources),
                    }
                )
        return described

    async def register(
        self, name: str, spec: dict[str, Any], launch: dict[str, Any], *, if_changed: bool = False
    ) -> tuple[int, bool]:
        """Add a version of ``name``; with ``if_changed``, reuse the latest if it is the same.

        Returns the version and whether it is new.
        """
        check_name(name, "name")
        if not isinstance(spec, dict) or not isinstance(spec.get("methods"), dict):
            raise InputError("spec", "must be an object whose 'methods' maps names to methods")
        try:
            parsed = ServiceSpec.parse(spec, name, 0)
        except Exception as exc:  # untrusted input: any parse failure is the caller's
            raise InputError("spec", f"not a valid service spec: {exc!r}") from None
        for resource in parsed.data_resources:
            default = resource.get("default") if isinstance(resource, dict) else None
            if default is not None:
                if not isinstance(default, str):
                    raise InputError("spec", "a data resource's default is a dataset name")
                parse_ref(default, f"spec: data resource {resource.get('name')!r} default")
        if not isinstance(launch, dict) or "kind" not in launch:
            raise InputError("launch", "must say how to launch the service, with a 'kind'")
        digest = _digest(spec, launch)
        if if_changed:
            with contextlib.suppress(ServiceNotFound):
                latest = await self.get(name)
                if latest.record.digest == digest:
                    return latest.version, False
        record = ServiceRecord(spec, launch, digest, now_ms())
        version = int(await self._register(keys=[p.service_key(name)], args=[record.to_json()]))
        await self.redis.sadd(p.SERVICES_KEY, name)
        await self.redis.publish(p.REGISTRY_CHANNEL, p.announcement("service", name))
        self._cache.pop(name, None)
        log.info("loaded %s version %d", name, version)
        return version, True

    async def remove(self, name: str, version: int | None = None) -> list[int]:
        """Remove one version of ``name``, or all of them; returns the versions removed.
        Their numbers are never given again. The orchestrator stops their workers."""
        if version is not None:
            await self.get(name, version)  # 404 naming the versions there are
        removed = await self._remove(keys=[p.service_key(name)], args=[version or ""])
        if not removed:
            raise ServiceNotFound(f"no service named {name!r} is loaded", service=name)
        if int(await self.redis.hget(p.service_key(name), "latest") or 0) == 0:
            await self.redis.srem(p.SERVICES_KEY, name)  # no version left
        await self.redis.publish(p.REGISTRY_CHANNEL, p.announcement("service", name))
        self._cache.pop(name, None)
        log.info("removed %s versions %s", name, removed)
        return sorted(int(v) for v in removed)
