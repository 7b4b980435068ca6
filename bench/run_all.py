"""Every scale benchmark (issue 12) in one command, one after another, each under its own time budget.

    .venv/bin/python bench/run_all.py [--country] [--only scale,milvus,...] [--budget-scale 1.0]

Each benchmark runs as its own process (so one's memory never counts in the next one's) and writes its
JSON and PNG where its own docstring says, under var/bench/; its output goes to var/bench/logs/NAME.log
as it runs. A benchmark that outlasts its budget is stopped, and the run goes on to the next one. The
default run stops at 10^6 crops; --country adds the 10^7 point to the scale curve (and its budget).
Prints one table, writes var/bench/run_all.json, and exits non-zero when any benchmark failed or ran
out of time.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "var" / "bench"


@dataclass(frozen=True)
class Bench:
    name: str
    args: tuple[str, ...]
    budget_s: float
    country_args: tuple[str, ...] = ()
    country_budget_s: float = 0.0


# Budgets are a little over what each took on the 2-core machine of the README's figures. The first
# step renders and embeds the training cities and Gardens Point that the scale benchmarks share (from
# nothing, most of the run), so each later budget times its own benchmark; the distractors' includes
# rendering and embedding the suite's synthetic galleries the first time, the gateway's the demo gallery.
BENCHES = (
    Bench("inputs", ("bench/bench_scale.py", "--inputs-only"), 2400),
    Bench("store", ("bench/bench_store.py",), 600),
    Bench("distractors", ("bench/bench_distractors.py",), 1200),
    Bench("scale", ("bench/bench_scale.py",), 1200, ("--country",), 3 * 3600),
    Bench("milvus", ("bench/bench_milvus.py", "--sizes", "10000", "--milvus-index", "IVF_SQ8,FLAT"), 600),
    Bench("embedder", ("bench/bench_embedder.py", "--rounds", "1", "--skip-r1"), 600),
    Bench("gateway", ("bench/bench_gateway.py",), 1500),
)


def run(bench: Bench, country: bool, budget_scale: float) -> dict:
    """One benchmark under its budget: its status, seconds and log."""
    args = [sys.executable, *bench.args, *(bench.country_args if country else ())]
    budget = budget_scale * (bench.budget_s + (bench.country_budget_s if country else 0))
    log = OUT / "logs" / f"{bench.name}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    print(f"{bench.name}: {' '.join(args[1:])} (budget {budget:.0f} s, log {log.relative_to(ROOT)})", flush=True)
    began = time.monotonic()
    with open(log, "w") as handle:
        try:
            code = subprocess.run(args, cwd=ROOT, stdout=handle, stderr=subprocess.STDOUT, timeout=budget).returncode
            status = "ok" if code == 0 else f"failed (exit {code})"
        except subprocess.TimeoutExpired:
            status = "over budget"
    seconds = time.monotonic() - began
    print(f"{bench.name}: {status} in {seconds:.0f} s", flush=True)
    return {"name": bench.name, "args": args[1:], "status": status, "seconds": seconds, "budget_s": budget}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--country", action="store_true", help="add the 10^7 point to the scale curve")
    parser.add_argument("--only", default="", help="names to run (,): " + ",".join(b.name for b in BENCHES))
    parser.add_argument("--budget-scale", type=float, default=1.0, help="multiply every budget (a slower machine)")
    args = parser.parse_args()
    chosen = [b for b in BENCHES if not args.only or b.name in args.only.split(",")]
    unknown = set(filter(None, args.only.split(","))) - {b.name for b in BENCHES}
    if unknown:
        parser.error(f"unknown benchmark(s) {', '.join(sorted(unknown))}; known: {', '.join(b.name for b in BENCHES)}")
    began = time.monotonic()
    results = [run(bench, args.country, args.budget_scale) for bench in chosen]
    total = time.monotonic() - began
    print("\n| benchmark | status | seconds | budget s |\n|---|---|---|---|")
    for r in results:
        print(f"| {r['name']} | {r['status']} | {r['seconds']:.0f} | {r['budget_s']:.0f} |")
    print(f"| all | | {total:.0f} | {sum(r['budget_s'] for r in results):.0f} |")
    report = {"date": time.strftime("%Y-%m-%d"), "country": args.country, "seconds": total, "benches": results}
    (OUT / "run_all.json").write_text(json.dumps(report, indent=1))
    sys.exit(0 if all(r["status"] == "ok" for r in results) else 1)


if __name__ == "__main__":
    main()
