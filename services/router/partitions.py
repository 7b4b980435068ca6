"""What a search asks of each selected city: the whole city of its replicas, or every partition of a split one.

A city split into partitions (vpr.gallery.partitions) is answered only by all of its partitions at one
version, so that a query never sees two versions of one city. Shards swap on their own clocks; a
partition's shard keeps its previous version after a swap (services.shard.config says for how long),
so the router asks every partition for the newest version all of them hold, and moves to the new one
once the last partition has loaded it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from services.router.registry import ShardEndpoint
from vpr.v1 import shard_pb2


@dataclass
class Part:
    """One target of a fan-out: a whole city (partition None) or one partition of a split city."""

    city: str
    replicas: list[ShardEndpoint]
    partition: int | None = None
    partitions: int = 1
    version: str = ""  # asked of every partition of a split city; empty: the version each replica serves

    @property
    def name(self) -> str:
        return self.city if self.partition is None else f"{self.city} partition {self.partition}/{self.partitions}"


@dataclass
class CityPlan:
    city: str
    parts: list[Part] = field(default_factory=list)
    refusal: str = ""  # why the city cannot be asked now (a partition without shards, no common version)


def held(info: shard_pb2.ShardInfo) -> set[str]:
    return set(info.held_versions) or {info.gallery_version}


def split_of(replicas: list[ShardEndpoint]) -> int:
    """Into how many partitions the replicas' Info says the city is split (1 before any answered)."""
    return max((e.info.partitions for e in replicas if e.info is not None), default=1) or 1


def common_version(groups: list[list[shard_pb2.ShardInfo]]) -> str | None:
    """The version to ask every partition for: held by some replica of each, preferring one that some
    replica serves as its newest; None when no version is held by all partitions."""
    holdings = [set().union(*(held(info) for info in infos)) for infos in groups]
    common = set.intersection(*holdings) if holdings else set()
    if not common:
        return None
    served = {info.gallery_version for infos in groups for info in infos}
    return max(common & served or common)


def plan_city(city: str, replicas: list[ShardEndpoint]) -> CityPlan:
    """`replicas` in the order to try them (ShardRegistry.replicas) → what to ask."""
    partitions = split_of(replicas)
    if partitions == 1:
        return CityPlan(city, [Part(city, replicas)])
    groups = [
        [e for e in replicas if e.info is not None and e.info.partitions == partitions and e.info.partition == p]
        for p in range(partitions)
    ]
    missing = [p for p, group in enumerate(groups) if not group]
    if missing:
        silent = sum(e.info is None for e in replicas)
        unknown = f" ({silent} of its shards have not described themselves yet)" if silent else ""
        return CityPlan(city, refusal=f"no shard serves partition {missing[0]} of the {partitions} of {city}{unknown}")
    version = common_version([[e.info for e in group] for group in groups])
    if version is None:
        holdings = "; ".join(
            f"partition {p}: {', '.join(sorted(set().union(*(held(e.info) for e in group))))}"
            for p, group in enumerate(groups)
        )
        return CityPlan(city, refusal=f"the partitions of {city} hold no common version yet ({holdings})")
    parts = [
        # replicas holding the version first: the others would answer NOT_FOUND
        Part(city, sorted(group, key=lambda e: version not in held(e.info)), p, partitions, version)
        for p, group in enumerate(groups)
    ]
    return CityPlan(city, parts)


def confirmed_version(infos: list[shard_pb2.ShardInfo | None]) -> str | None:
    """The version a city would be asked for, from fresh Info of one replica of each of its parts."""
    if any(info is None for info in infos):
        return None
    if len(infos) == 1:
        return infos[0].gallery_version
    return common_version([[info] for info in infos])
