"""Recall@k of predictions against ground-truth positions (or an explicit positives list)."""

from __future__ import annotations

import csv
import html
import json
import subprocess
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from vpr.errors import InputError
from vpr.geo import haversine_m
from vpr.images import decode_image

RECALL_AT = (1, 5, 10, 20)


@dataclass(frozen=True)
class RecallReport:
    count: int
    radius_m: float
    recall: dict[int, float]  # k -> fraction of queries with a positive in the top k
    first_positive_rank: list[int | None]  # per query, 1-based; None when no positive in the top N

    def to_dict(self) -> dict:
        return {
            "count": self.count,
            "radius_m": self.radius_m,
            "recall": {f"R@{k}": v for k, v in self.recall.items()},
            "first_positive_rank": self.first_positive_rank,
        }


def first_positive_ranks(
    query_positions: np.ndarray, predicted_positions: list[np.ndarray], radius_m: float
) -> list[int | None]:
    """Per query, the 1-based rank of the first prediction within `radius_m` of the truth."""
    ranks: list[int | None] = []
    for (lat, lng), predicted in zip(query_positions, predicted_positions):
        predicted = np.asarray(predicted, np.float64).reshape(-1, 2)
        close = np.nonzero(haversine_m(lat, lng, predicted[:, 0], predicted[:, 1]) <= radius_m)[0]
        ranks.append(int(close[0]) + 1 if len(close) else None)
    return ranks


def recall_report(ranks: list[int | None], radius_m: float, at: tuple[int, ...] = RECALL_AT) -> RecallReport:
    count = len(ranks)
    recall = {k: (sum(1 for r in ranks if r is not None and r <= k) / count if count else 0.0) for k in at}
    return RecallReport(count=count, radius_m=radius_m, recall=recall, first_positive_rank=ranks)


# ---- explicit ground truth, ignored items, precision-recall -------------------------------------
def read_positives(csv_path: str | Path) -> dict[str, set[str]]:
    """`query_path,positive_path` CSV (one row per positive; paths relative to the CSV, or absolute)
    -> {absolute query path: {absolute positive paths}}."""
    csv_path = Path(csv_path)
    base = csv_path.parent.resolve()
    out: dict[str, set[str]] = {}
    try:
        with open(csv_path, newline="") as handle:
            reader = csv.DictReader(handle)
            if not reader.fieldnames or not {"query_path", "positive_path"} <= set(reader.fieldnames):
                raise InputError("ground truth needs the columns query_path,positive_path", source=str(csv_path))
            for line, row in enumerate(reader, start=2):
                query, positive = (row.get("query_path") or "").strip(), (row.get("positive_path") or "").strip()
                if not query or not positive:
                    raise InputError("empty query_path or positive_path", source=str(csv_path), line=line)
                out.setdefault(_absolute(query, base), set()).add(_absolute(positive, base))
    except OSError as error:
        raise InputError(f"cannot read ground truth: {error.strerror}", source=str(csv_path)) from None
    return out


def _absolute(path: str, base: Path) -> str:
    p = Path(path)
    return str(p if p.is_absolute() else (base / p).resolve())


def first_positive_ranks_by_path(
    query_paths: list[str],
    predicted_paths: list[list[str]],
    positives: dict[str, set[str]],
    ignored: dict[str, set[str]] | None = None,
) -> list[int | None]:
    """1-based rank of the first prediction whose image is a positive of the query; predictions in
    `ignored[query]` are skipped without taking a rank (the VPR tutorial's exact-frame protocol)."""
    ranks: list[int | None] = []
    for query, predicted in zip(query_paths, predicted_paths):
        good, skip = positives.get(query, set()), (ignored or {}).get(query, set())
        rank, found = 0, None
        for path in predicted:
            if path in skip and path not in good:
                continue
            rank += 1
            if path in good:
                found = rank
                break
        ranks.append(found)
    return ranks


def precision_recall(scores: np.ndarray, correct: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """PR curve over queries ranked by their top-1 score (higher = more confident); recall counts all
    queries. Returns (precision, recall, average precision = Σ precision·Δrecall)."""
    scores, correct = np.asarray(scores, np.float64), np.asarray(correct, bool)
    if not len(scores):
        return np.zeros(0), np.zeros(0), 0.0
    order = np.argsort(-scores, kind="stable")
    hits = np.cumsum(correct[order])
    precision = hits / np.arange(1, len(scores) + 1)
    recall = hits / len(scores)
    ap = float(np.sum(precision * np.diff(np.concatenate([[0.0], recall]))))
    return precision, recall, ap


def recall_curve(ranks: list[int | None], max_n: int) -> list[float]:
    """R@1..max_n."""
    count = max(len(ranks), 1)
    return [sum(1 for r in ranks if r is not None and r <= n) / count for n in range(1, max_n + 1)]


# ---- report files -------------------------------------------------------------------------------
def git_commit(path: str | Path | None = None) -> str:
    """HEAD of the repository holding this package (+ '-dirty' with local changes), or 'unknown'."""
    where = Path(path) if path else Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(
            ["git", "-C", str(where), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(where), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
        ).stdout.strip()
        return head + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def markdown_table(report: dict) -> str:
    recall = report["recall"]
    positives = report.get("positives") or f"within {report['radius_m']:g} m"
    lines = [
        f"# Evaluation: {report.get('name', 'vpr eval')}",
        "",
        f"- model: `{report.get('model_id')}`",
        f"- gallery: {', '.join(report.get('gallery_versions', []))}",
        f"- commit: `{report.get('git_commit')}`",
        f"- queries: {report['count']}, positives: {positives}",
        f"- re-ranking: {'top ' + str(report['settings']['rerank_k']) if report['settings'].get('rerank') else 'off'}",
    ]
    if report.get("unverified_queries"):
        lines.append(f"- unverified (a shard still preparing its features): {report['unverified_queries']} queries")
    lines += [
        "",
        "| " + " | ".join(list(recall) + (["AP"] if "ap" in report else [])) + " |",
        "|" + "---|" * (len(recall) + ("ap" in report)),
        "| "
        + " | ".join([f"{v:.3f}" for v in recall.values()] + ([f"{report['ap']:.3f}"] if "ap" in report else []))
        + " |",
    ]
    timing = report.get("timing_ms_per_query")
    if timing:
        lines += ["", "| per query | ms |", "|---|---|"] + [f"| {k} | {v:.1f} |" for k, v in timing.items()]
    return "\n".join(lines) + "\n"


def plot_recall(curves: dict[str, list[float]], path: str | Path, title: str = "recall@N") -> None:
    """Recall@N curves (label -> R@1..N) as a PNG, matplotlib's Agg backend (no display needed)."""
    # matplotlib (pyplot above all) is slow to import and only evaluations that write report files need it:
    # imported here, so that importing vpr.evaluation (every CLI start, through vpr.api) does not pay for it.
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after use("Agg"); kept here for the same reason  # noqa: PLC0415

    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    for label, values in curves.items():
        ax.plot(range(1, len(values) + 1), values, marker="o", markersize=3, label=label)
    ax.set_xlabel("N")
    ax.set_ylabel("recall@N")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.set_title(title)
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def failure_grid(failures: list[dict], path: str | Path, thumb: int = 200, limit: int = 60) -> int:
    """PNG grid, one row per wrong query: query | its top-1 | its true match (paths in `failures` rows:
    query, top1, truth, caption). Unreadable images are drawn grey. Returns the rows drawn."""
    rows = failures[:limit]
    th = thumb * 9 // 16
    label_h = 14
    width, height = 3 * thumb + 4 * 4, max(1, len(rows)) * (th + label_h + 4) + 20
    canvas = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    draw.text(
        (4, 4), f"{len(failures)} wrong queries (showing {len(rows)}): query | top-1 | true match", fill=(0, 0, 0)
    )
    for r, row in enumerate(rows):
        y = 20 + r * (th + label_h + 4)
        for c, key in enumerate(("query", "top1", "truth")):
            x = 4 + c * (thumb + 4)
            try:
                image = Image.fromarray(decode_image(row[key]).pixels) if row.get(key) else None
            except Exception:  # a missing image must not stop the report
                image = None
            if image is None:
                image = Image.new("RGB", (thumb, th), (180, 180, 180))
            image.thumbnail((thumb, th))
            canvas.paste(image, (x, y))
            caption = row.get(f"{key}_caption") or Path(str(row.get(key) or "-")).name
            draw.text((x, y + th + 1), caption[:34], fill=(0, 0, 0) if c != 1 else (170, 0, 0))
    canvas.save(path)
    return len(rows)


def failure_html(failures: list[dict], path: str | Path) -> None:
    """The same failures as an HTML table linking the original images."""
    cells = []
    for row in failures:
        tds = "".join(
            f'<td><img src="file://{html.escape(str(row.get(k) or ""))}" width="240"><br>'
            f"{html.escape(str(row.get(k + '_caption') or Path(str(row.get(k) or '-')).name))}</td>"
            for k in ("query", "top1", "truth")
        )
        cells.append(f"<tr>{tds}</tr>")
    Path(path).write_text(
        "<!doctype html><meta charset=utf-8><title>failures</title>"
        f"<p>{len(failures)} wrong queries</p><table border=1><tr><th>query</th><th>top-1</th>"
        f"<th>true match</th></tr>{''.join(cells)}</table>\n"
    )


def write_eval_outputs(report: dict, out_dir: str | Path, failures: list[dict]) -> dict[str, str]:
    """report.json, report.md, recall.png, failures.png and failures.html in out_dir."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {
        "json": out / "report.json",
        "markdown": out / "report.md",
        "plot": out / "recall.png",
        "failures_png": out / "failures.png",
        "failures_html": out / "failures.html",
    }
    files_s = {k: str(v) for k, v in files.items()}
    report = {**report, "files": files_s}
    files["json"].write_text(json.dumps(report, indent=2, default=str))
    files["markdown"].write_text(markdown_table(report))
    plot_recall({report.get("name", "recall"): report["recall_curve"]}, files["plot"])
    failure_grid(failures, files["failures_png"])
    failure_html(failures, files["failures_html"])
    return files_s
