"""The shards a router knows: from a static file and/or Redis registrations, each with its last Info.

Membership (city → addresses) and knowledge (bbox, model id, version from Info) refresh on
their own intervals. Replicas of a city are handed out round-robin, healthy ones first, so a
failover goes to the next replica.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import grpc

from services.router.config import RouterSettings
from vpr.cluster.clients import ShardClient
from vpr.cluster.discovery import RateLimitedLog, connect_redis, read_registrations
from vpr.errors import InputError
from vpr.gallery.store import check_city
from vpr.v1 import shard_pb2

log = logging.getLogger(__name__)
INFO_TIMEOUT_S = 1.0
CONFIRM_TIMEOUT_S = 0.25  # a cache hit's version check: slower than that, searching is the better bet


def read_shards_file(path: Path) -> list[tuple[str, str]]:
    """`{"shards": [{"city": "turin", "addresses": ["host:port", ...]}, ...]}` → [(city, address)]."""
    try:
        document = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise InputError("shards file not found", source=str(path)) from None
    except (ValueError, UnicodeDecodeError) as error:
        raise InputError(f"not valid JSON ({error})", source=str(path)) from None
    entries = document.get("shards") if isinstance(document, dict) else None
    if not isinstance(entries, list):
        raise InputError('expected {"shards": [{"city": ..., "addresses": [...]}]}', source=str(path), field="shards")
    pairs = []
    for number, entry in enumerate(entries):
        where = f"shards[{number}]"
        if not isinstance(entry, dict) or not isinstance(entry.get("addresses"), list) or not entry["addresses"]:
            raise InputError("needs a city and a non-empty list of addresses", source=str(path), field=where)
        city = check_city(str(entry.get("city", "")))
        pairs += [(city, str(address)) for address in entry["addresses"]]
    return pairs


@dataclass(eq=False)
class ShardEndpoint:
    city: str
    address: str
    client: ShardClient
    info: shard_pb2.ShardInfo | None = None  # None until the shard first answered Info
    healthy: bool = False
    last_error: str = ""

    @property
    def name(self) -> str:
        return f"{self.city}@{self.address}"

    @property
    def gallery_version(self) -> str | None:
        return self.info.gallery_version if self.info is not None else None

    def answered_other_version(self, version: str) -> bool:
        """A search answer names the version searched; True when Info said otherwise (a refresh is due).

        Only Info updates what the router believes: a late answer from before a swap must not
        turn the router's view back to the old version.
        """
        return self.info is not None and self.info.gallery_version != version


@dataclass
class _City:
    endpoints: list[ShardEndpoint] = field(default_factory=list)
    turn: itertools.count = field(default_factory=itertools.count)


class ShardRegistry:
    def __init__(self, settings: RouterSettings):
        self.settings = settings
        self._cities: dict[str, _City] = {}
        self._static = read_shards_file(settings.shards_file) if settings.shards_file else []
        self._redis = connect_redis(settings.registry_redis_url) if settings.registry_redis_url else None
        self._from_redis: list[tuple[str, str]] = []
        self._warn = RateLimitedLog(log)
        self._pending_refresh: dict[ShardEndpoint, asyncio.Task] = {}

    # ---- membership ----

    async def refresh_membership(self) -> None:
        if self._redis is not None:
            try:
                self._from_redis = await read_registrations(self._redis, self.settings.registry_prefix)
            except Exception as error:  # noqa: BLE001 - keep the last known registrations while Redis is away
                self._warn.warning("registry", "cannot read shard registrations from Redis: %s", error)
        wanted = set(self._static) | set(self._from_redis)
        current = {(e.city, e.address): e for e in self.endpoints()}
        for key in wanted - set(current):
            city, address = key
            client = ShardClient(
                address,
                timeout_s=self.settings.shard_deadline_s,
                max_message_bytes=self.settings.max_message_bytes,
                max_reconnect_backoff_s=self.settings.reconnect_backoff_max_s,
            )
            self._cities.setdefault(city, _City()).endpoints.append(ShardEndpoint(city, address, client))
            log.info("shard %s@%s joined", city, address)
        for key in set(current) - wanted:
            endpoint = current[key]
            self._cities[endpoint.city].endpoints.remove(endpoint)
            if not self._cities[endpoint.city].endpoints:
                del self._cities[endpoint.city]
            await endpoint.client.close(self.settings.shard_deadline_s)  # let searches in flight finish
            log.info("shard %s left", endpoint.name)

    # ---- knowledge ----

    async def refresh_endpoint(self, endpoint: ShardEndpoint) -> None:
        try:
            endpoint.info = await endpoint.client.info(timeout_s=INFO_TIMEOUT_S)
            endpoint.healthy, endpoint.last_error = True, ""
        except grpc.aio.AioRpcError as error:
            self.mark_failed(endpoint, f"{error.code().name}: {error.details()}")

    async def confirm_info(self, endpoint: ShardEndpoint) -> shard_pb2.ShardInfo | None:
        """`endpoint`'s Info now (which also refreshes what we know of it), or None when it does not answer
        within CONFIRM_TIMEOUT_S. A slow answer here is no verdict on the shard's health: the search that
        follows finds out."""
        try:
            endpoint.info = await endpoint.client.info(timeout_s=CONFIRM_TIMEOUT_S)
        except grpc.aio.AioRpcError:
            return None
        return endpoint.info

    async def refresh_info(self) -> None:
        await asyncio.gather(*(self.refresh_endpoint(e) for e in self.endpoints()))

    def refresh_soon(self, endpoint: ShardEndpoint) -> None:
        """Re-read one shard's Info in the background (its version changed: its bbox may have too)."""
        if endpoint in self._pending_refresh:
            return
        task = asyncio.create_task(self.refresh_endpoint(endpoint))
        self._pending_refresh[endpoint] = task
        task.add_done_callback(lambda _: self._pending_refresh.pop(endpoint, None))

    def mark_failed(self, endpoint: ShardEndpoint, reason: str) -> None:
        if endpoint.healthy:
            log.warning("shard %s unhealthy: %s", endpoint.name, reason)
        endpoint.healthy, endpoint.last_error = False, reason

    # ---- lookups ----

    def endpoints(self) -> list[ShardEndpoint]:
        return [e for city in self._cities.values() for e in city.endpoints]

    def cities(self) -> list[str]:
        return sorted(self._cities)

    def endpoints_of(self, city: str) -> list[ShardEndpoint]:
        return list(self._cities[city].endpoints) if city in self._cities else []

    def replicas(self, city: str) -> list[ShardEndpoint]:
        """The city's replicas in the order to try them: round-robin, healthy before unhealthy."""
        entry = self._cities[city]
        count = len(entry.endpoints)
        start = next(entry.turn) % count
        rotated = entry.endpoints[start:] + entry.endpoints[:start]
        return [e for e in rotated if e.healthy] + [e for e in rotated if not e.healthy]

    def model_ids(self) -> dict[str, list[str]]:
        """model id → the shards reporting it (only shards that answered Info)."""
        found: dict[str, list[str]] = {}
        for endpoint in self.endpoints():
            if endpoint.info is not None:
                found.setdefault(endpoint.info.model_id, []).append(endpoint.name)
        return found

    async def close(self) -> None:
        for task in list(self._pending_refresh.values()):
            task.cancel()
        for endpoint in self.endpoints():
            await endpoint.client.close()
        if self._redis is not None:
            await self._redis.aclose()
