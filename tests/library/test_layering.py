"""The layering contracts (import-linter, in pyproject.toml) hold, and catch a planted violation."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")


def scratch_copy(tmp_path: Path) -> Path:
    copy = tmp_path / "project"
    copy.mkdir()
    for name in ("vpr", "services"):
        shutil.copytree(ROOT / name, copy / name, ignore=shutil.ignore_patterns("__pycache__", "static"))
    shutil.copy(ROOT / "pyproject.toml", copy)
    return copy


def lint(folder: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(LINT_IMPORTS), "--no-cache"],
        cwd=folder,
        capture_output=True,
        text=True,
        env={"PYTHONPATH": str(folder), "PATH": "/usr/bin:/bin"},
        timeout=300,
    )


def test_the_contracts_hold_and_catch_a_library_that_imports_a_service(tmp_path):
    copy = scratch_copy(tmp_path)
    clean = lint(copy)
    assert clean.returncode == 0, clean.stdout + clean.stderr
    geo = copy / "vpr" / "geo.py"
    geo.write_text(geo.read_text() + "\nimport services  # planted\n")
    broken = lint(copy)
    assert broken.returncode != 0
    assert "the library never imports the services BROKEN" in " ".join(broken.stdout.split())
    assert "vpr.geo -> services" in broken.stdout


def test_a_tier_importing_another_breaks_the_independence_contract(tmp_path):
    copy = scratch_copy(tmp_path)
    router = copy / "services" / "router" / "selection.py"
    router.write_text(router.read_text() + "\nimport services.shard.config  # planted\n")
    broken = lint(copy)
    assert broken.returncode != 0
    assert "no tier imports another" in broken.stdout and "BROKEN" in broken.stdout
