"""The service registry: name -> versions -> (spec, how to start it), kept in Redis.

The gateway caches parsed specs in memory and drops a name from the cache when the registry
announces a change on its pub/sub channel, so a call costs no registry round trip.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import time
from dataclasses import dataclass
from typing import Any

import redis.asyncio as aioredis

from brass import protocol as p
from brass.errors import InputError, ServiceNotFound, VersionNotFound
from brass.names import check_name
from brass.spec import ServiceSpec

__all__ = ["Registry", "ServiceVersion"]

log = logging.getLogger("brass.gateway")


@dataclass(frozen=True)
class ServiceVersion:
    spec: ServiceSpec
    record: dict[str, Any]

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def version(self) -> int:
        return self.spec.version


def _digest(spec: dict[str, Any], start: dict[str, Any]) -> str:
    text = json.dumps({"spec": spec, "start": start}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


class Registry:
    def __init__(self, redis: aioredis.Redis) -> None:
        self.redis: Any = redis  # redis-py's reply types are unions of every shape
        self._cache: dict[str, dict[str, Any]] = {}
        self._register = redis.register_script(p.REGISTER_SCRIPT)

    def forget(self, name: str | None = None) -> None:
        """Drop the cached versions of ``name`` (of every service if None)."""
        if name is None:
            self._cache.clear()
        else:
            self._cache.pop(name, None)

    async def _load(self, name: str) -> dict[str, Any]:
        cached = self._cache.get(name)
        if cached is not None:
            return cached
        raw = await self.redis.hgetall(p.service_key(name))
        if not raw:
            raise ServiceNotFound(f"no service named {name!r} is loaded", service=name)
        entry: dict[str, Any] = {"latest": int(raw.pop(b"latest", 0)), "versions": {}}
        for version, record_json in raw.items():
            record = json.loads(record_json)
            spec = ServiceSpec.parse(record["spec"], name, int(version))
            entry["versions"][int(version)] = ServiceVersion(spec, record)
        self._cache[name] = entry
        return entry

    async def get(self, name: str, version: int | None = None) -> ServiceVersion:
        entry = await self._load(name)
        if version is None:
            version = entry["latest"]
        found = entry["versions"].get(version)
        if found is None:
            # A version loaded a moment ago may not be in the cache yet.
            self._cache.pop(name, None)
            entry = await self._load(name)
            found = entry["versions"].get(version)
        if found is None:
            versions = ", ".join(str(v) for v in sorted(entry["versions"]))
            raise VersionNotFound(
                f"{name} has no version {version}; its versions are {versions}",
                service=name,
                version=version,
            )
        return found

    async def names(self) -> list[str]:
        return sorted(n.decode() for n in await self.redis.smembers(p.SERVICES_KEY))

    async def describe_all(self) -> list[dict[str, Any]]:
        described = []
        for name in await self.names():
            with contextlib.suppress(ServiceNotFound):
                entry = await self._load(name)
                latest: ServiceVersion = entry["versions"][entry["latest"]]
                described.append(
                    {
                        "name": name,
                        "latest": entry["latest"],
                        "versions": sorted(entry["versions"]),
                        "doc": latest.spec.doc,
                        "methods": list(latest.spec.methods),
                        "data_resources": list(latest.spec.data_resources),
                    }
                )
        return described

    async def register(
        self, name: str, spec: dict[str, Any], start: dict[str, Any], *, if_changed: bool = False
    ) -> tuple[int, bool]:
        """Add a version of ``name``; with ``if_changed``, reuse the latest if it is the same.

        Returns the version and whether it is new.
        """
        check_name(name, "name")
        try:
            ServiceSpec.parse(spec, name, 0)
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError("spec", f"not a valid service spec: {exc}") from None
        if not isinstance(start, dict) or "kind" not in start:
            raise InputError("start", "must say how to start the service, with a 'kind'")
        digest = _digest(spec, start)
        if if_changed:
            with contextlib.suppress(ServiceNotFound):
                latest = await self.get(name)
                if latest.record.get("digest") == digest:
                    return latest.version, False
        record = {"spec": spec, "start": start, "digest": digest, "created_ms": _now_ms()}
        version = int(await self._register(keys=[p.service_key(name)], args=[json.dumps(record)]))
        await self.redis.sadd(p.SERVICES_KEY, name)
        await self.redis.publish(p.REGISTRY_CHANNEL, p.announcement("service", name))
        self._cache.pop(name, None)
        log.info("loaded %s version %d", name, version)
        return version, True


def _now_ms() -> int:
    return int(time.time() * 1000)
