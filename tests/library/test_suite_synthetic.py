"""bench/suite_synthetic.py's datasets: what conditions() writes and hands to other benches, and its cache."""

import csv
import importlib.util
import sys
from pathlib import Path

import pytest

from vpr.gallery.store import check_city

BENCH = Path(__file__).resolve().parents[2] / "bench" / "suite_synthetic.py"


@pytest.fixture(scope="module")
def suite():
    spec = importlib.util.spec_from_file_location("suite_synthetic", BENCH)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    yield module
    del sys.modules[spec.name]


def test_conditions_share_galleries_and_cache(suite, tmp_path):
    logged = []
    conditions = suite.conditions(tmp_path, n_panoramas=2, n_queries=2, log=logged.append)
    assert [c.name for c in conditions] == [
        "synthetic-day",
        "synthetic-night",
        "synthetic-viewpoint",
        "repetitive-day",
        "repetitive-night",
    ]
    by_name = {c.name: c for c in conditions}
    # One gallery per world, its query sets beside it; the two worlds are two cities with valid names.
    assert len({c.database_csv for c in conditions[:3]}) == 1 and len({c.database_csv for c in conditions[3:]}) == 1
    assert by_name["synthetic-day"].city != by_name["repetitive-day"].city
    assert all(check_city(c.city) and c.radius_m == 25.0 for c in conditions)
    for c in conditions:
        with open(c.queries_csv) as f:
            rows = list(csv.DictReader(f))
        assert len(rows) == 2 and all((c.queries_csv.parent / r["path"]).exists() for r in rows)
        assert {r["night"] for r in rows} == ({"1"} if c.name.endswith("night") else {"0"})
    with open(by_name["synthetic-viewpoint"].queries_csv) as f:
        assert all(10.0 <= float(r["offset_m"]) <= 25.0 for r in csv.DictReader(f))
    # A second call renders nothing and names the same cities (a store keeps their descriptors).
    stamps = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*.jpg")}
    logged.clear()
    again = suite.conditions(tmp_path, n_panoramas=2, n_queries=2, log=logged.append)
    assert logged == [] and again == conditions
    assert {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*.jpg")} == stamps
    # Another gallery size is another city: the store keys items by pano_id, never by pixels.
    [bigger] = suite.conditions(tmp_path, n_panoramas=3, n_queries=2, names=["synthetic-day"], log=logged.append)
    assert bigger.city != by_name["synthetic-day"].city
    with pytest.raises(ValueError, match="unknown condition"):
        suite.conditions(tmp_path, names=["synthetic-noon"])
