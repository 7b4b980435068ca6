"""The suite's summary table: tests record rows (load held, faults survived) or tally outcomes (bad inputs
tried), and tests/conftest.py prints them at the end of the run (pytest_terminal_summary), so a CI log
shows what the proof covered next to the pass count."""

from __future__ import annotations

ROWS: dict[str, list[dict]] = {}


def record(section: str, row: dict) -> None:
    ROWS.setdefault(section, []).append(row)


def tally(section: str, name: str, outcome: str) -> None:
    """Count one test's outcome into the row `name` of `section` (cases tried, passed, failed)."""
    rows = ROWS.setdefault(section, [])
    row = next((r for r in rows if r["suite"] == name), None)
    if row is None:
        row = {"suite": name, "tried": 0, "passed": 0, "failed": 0}
        rows.append(row)
    row["tried"] += 1
    if outcome in ("passed", "failed"):
        row[outcome] += 1


def tables() -> list[str]:
    """One plain-text table per section, columns as the rows name them."""
    out = []
    for section, rows in ROWS.items():
        columns = list(dict.fromkeys(key for row in rows for key in row))
        cells = [[str(row.get(c, "")) for c in columns] for row in rows]
        widths = [max(len(c), *(len(r[i]) for r in cells)) for i, c in enumerate(columns)]
        lines = [f"{section}:", "  " + "  ".join(c.ljust(w) for c, w in zip(columns, widths))]
        lines += ["  " + "  ".join(v.ljust(w) for v, w in zip(r, widths)) for r in cells]
        out.append("\n".join(lines))
    return out
