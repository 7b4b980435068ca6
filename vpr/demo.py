"""The built-in demo: synthetic cities → galleries → a check that search beats chance by far."""

from __future__ import annotations

import sys
from pathlib import Path

from vpr.api import VPR
from vpr.datasets import read_manifest
from vpr.errors import VPRError
from vpr.synthetic import DEMO_CITIES, write_city

DEMO_RADIUS_M = 25.0


def demo_cities() -> dict[str, tuple[float, float]]:
    return DEMO_CITIES


def build_demo(
    api: VPR, data: Path, panoramas: int = 100, queries: int = 60, cities: dict[str, tuple[float, float]] | None = None
) -> list[str]:
    """Generate what is missing and build the galleries that are missing or of another size."""
    cities = cities or demo_cities()
    built = []
    for seed, city in enumerate(cities):
        folder = data / city
        if not (folder / "queries.csv").exists() or len(read_manifest(folder / "panoramas.csv", city)) != panoramas:
            print(f"generating synthetic {city}: {panoramas} panoramas, {queries} queries", file=sys.stderr)
            write_city(city, folder, n_panoramas=panoramas, n_queries=queries, seed=seed)
        current = api.store.current_version(city)
        if current is None or api.store.open(city).manifest["count"] != panoramas * 7:
            api.build(city, panoramas=folder / "panoramas.csv", pois=folder / "pois.csv")
            built.append(city)
    return built


def check_demo(api: VPR, data: Path, cities: list[str] | None = None) -> dict:
    """Top-1 within 25 m over every demo query, against the same rate for a random prediction."""
    cities = cities or list(demo_cities())
    records = [r for city in cities for r in read_manifest(data / city / "queries.csv", city)]
    report = api.evaluate(records, radius_m=DEMO_RADIUS_M, k=1)
    top1 = report["recall"]["R@1"]
    chance = api.chance_rate(records, DEMO_RADIUS_M, cities=cities)
    night = [i for i, r in enumerate(records) if str(r.extra.get("night", "")).lower() in ("1", "true")]
    night_rate = (sum(1 for i in night if report["first_positive_rank"][i] == 1) / len(night)) if night else 0.0
    summary = (
        f"demo check over {len(records)} queries ({len(night)} at night): top-1 within {DEMO_RADIUS_M:g} m "
        f"{top1:.3f} (night {night_rate:.3f}); random prediction {chance:.3f}"
    )
    return {"count": len(records), "top1": top1, "chance": chance, "night_top1": night_rate, "summary": summary}


def serve_prompt(api: VPR, data: Path) -> None:
    """Answer searches typed at the terminal until EOF; a placeholder for the cluster launch."""
    if not sys.stdin.isatty():
        return
    example = next(iter(sorted((data / next(iter(demo_cities())) / "queries").glob("*.jpg"))), None)
    print(f"type an image path to search (e.g. {example}), Ctrl-D to quit")
    for line in sys.stdin:
        path = line.strip()
        if not path:
            continue
        try:
            [predictions] = api.search([path], k=5)
        except VPRError as error:
            print(f"error: {error.describe()}")
            continue
        for p in predictions:
            print(f"  {p.rank}. {p.city} {p.lat:.6f},{p.lng:.6f}  conf {p.confidence}  {p.metro}")
