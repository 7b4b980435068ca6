"""HTTP panorama ingest against a real, deliberately flaky HTTP server on 127.0.0.1 (no HTTP mocks)."""

from __future__ import annotations

import csv
import io
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tests.support.panorama_server import FAILURE_MODES, FlakyServer
from vpr.ingest.http_source import CSV_HEADER, _RateLimiter, fetch_http_panoramas

REPO = Path(__file__).resolve().parents[2]


def make_panos(n: int, seed: int = 0) -> dict[str, tuple[dict, bytes]]:
    """n distinct small JPEGs with metadata; every third has no city, every fourth no heading."""
    rng = np.random.default_rng(seed)
    panos = {}
    for i in range(n):
        buf = io.BytesIO()
        Image.fromarray(rng.integers(0, 256, (16, 32, 3), dtype=np.uint8)).save(buf, "JPEG", quality=90)
        meta = {"pano_id": f"p{i:03d}", "lat": 48.85 + i * 1e-4, "lng": 2.35 - i * 1e-4, "date": "2021-06"}
        if i % 3:
            meta["city"] = "paris"
        if i % 4:
            meta["heading"] = float(i * 7 % 360)
        panos[meta["pano_id"]] = (meta, buf.getvalue())
    return panos


def read_rows(out: Path) -> list[dict]:
    with open(out / "panoramas.csv", newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        assert reader.fieldnames == CSV_HEADER
        return list(reader)


def assert_complete(out: Path, panos, expect_ids=None):
    """Every expected id exactly once in the CSV, images byte-identical, metadata carried over, no temp files."""
    expect_ids = sorted(panos if expect_ids is None else expect_ids)
    rows = read_rows(out)
    assert sorted(r["pano_id"] for r in rows) == expect_ids  # sorted list, so a duplicate fails too
    for row in rows:
        meta, image = panos[row["pano_id"]]
        assert (out / row["path"]).read_bytes() == image
        assert float(row["lat"]) == meta["lat"] and float(row["lng"]) == meta["lng"]
        assert row["date"] == meta["date"]
        assert float(row["heading"]) == meta.get("heading", 0.0)
    assert sorted(p.name for p in (out / "panoramas").iterdir()) == [f"{i}.jpg" for i in expect_ids]
    return rows


def urls(server):
    return f"{server.base}/meta/{{pano_id}}.json", f"{server.base}/pano/{{pano_id}}.jpg"


def test_flaky_server_every_panorama_exactly_once(tmp_path):
    panos = make_panos(40)
    with FlakyServer(panos, fail_rate=0.4, seed=1) as server:
        summary = fetch_http_panoramas(
            list(panos),
            *urls(server),
            tmp_path,
            city="fallback-city",
            workers=4,
            max_requests_per_s=500,
            timeout_s=0.5,
            progress=True,
        )
    assert summary.failed == {} and summary.fetched == 40 and summary.skipped_already_done == 0
    assert set(server.injected) == set(FAILURE_MODES), server.injected  # every failure kind really happened
    rows = assert_complete(tmp_path, panos)
    for row in rows:
        assert row["city"] == panos[row["pano_id"]][0].get("city", "fallback-city")


def test_sigkill_then_resume(tmp_path):
    panos = make_panos(40, seed=2)
    ids_file = tmp_path / "ids.txt"
    ids_file.write_text("# ids\n" + "\n".join(panos) + "\n")
    out = tmp_path / "out"
    with FlakyServer(panos, fail_rate=0.2, seed=2) as server:
        meta_url, image_url = urls(server)

        def cli(rate):
            cmd = [
                sys.executable,
                "-m",
                "vpr.ingest.http_source",
                "--ids-file",
                str(ids_file),
                "--metadata-url",
                meta_url,
                "--image-url",
                image_url,
                "--out",
                str(out),
                "--rate",
                str(rate),
                "--timeout",
                "0.5",
            ]
            env = {**os.environ, "PYTHONPATH": str(REPO)}
            return subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)

        proc = cli(rate=40)  # ~90 requests at 40/s: a few seconds, so there is a middle to kill it in
        csv_path, deadline, done_rows = out / "panoramas.csv", time.monotonic() + 15, 0
        while time.monotonic() < deadline and proc.poll() is None:
            done_rows = csv_path.read_bytes().count(b"\n") - 1 if csv_path.exists() else 0
            if done_rows >= 5:
                break
            time.sleep(0.01)
        assert proc.poll() is None, f"ingest ended before it could be killed: {proc.communicate()}"
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        data = csv_path.read_bytes()  # only complete lines count: the kill may have torn the last one
        killed_rows = data[: data.rfind(b"\n") + 1].count(b"\n") - 1
        assert 5 <= killed_rows < 40

        proc = cli(rate=500)
        stdout, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 0, stderr.decode()
    assert f"already done {killed_rows}" in stdout.decode()  # rows present at the kill were not refetched
    assert_complete(out, panos)


def test_partial_trailing_csv_line_is_repaired(tmp_path):
    panos = make_panos(5, seed=3)
    (tmp_path / "panoramas").mkdir()
    lines = [",".join(CSV_HEADER)]
    for pid in ("p000", "p001"):
        meta, image = panos[pid]
        (tmp_path / "panoramas" / f"{pid}.jpg").write_bytes(image)
        lines.append(f"{pid},panoramas/{pid}.jpg,{meta['lat']!r},{meta['lng']!r},2021-06,,{meta.get('heading', 0.0)}")
    (tmp_path / "panoramas.csv").write_text("\n".join(lines) + "\np002,panoramas/p0")  # killed mid-append
    (tmp_path / "panoramas" / ".p003.k9x2.tmp").write_bytes(b"half an image")  # killed mid-image-write
    with FlakyServer(panos) as server:
        summary = fetch_http_panoramas(list(panos), *urls(server), tmp_path, max_requests_per_s=200)
    assert (summary.fetched, summary.skipped_already_done, summary.failed) == (3, 2, {})
    assert server.hits["/meta/p000.json"] == server.hits["/pano/p001.jpg"] == 0
    assert_complete(tmp_path, panos)
    assert (tmp_path / "panoramas.csv").read_text().endswith("\n")


def test_bad_metadata_is_reported_and_the_rest_ingested(tmp_path):
    panos = make_panos(5, seed=4)
    bad_meta, bad_image = make_panos(1, seed=5)["p000"]
    panos["bad"] = ({**bad_meta, "pano_id": "bad", "lat": 200}, bad_image)
    with FlakyServer(panos) as server:
        summary = fetch_http_panoramas(list(panos), *urls(server), tmp_path, max_requests_per_s=200)
    assert list(summary.failed) == ["bad"] and summary.fetched == 5
    assert "pano bad" in summary.failed["bad"] and "field 'lat'" in summary.failed["bad"]
    assert server.hits["/pano/bad.jpg"] == 0  # metadata is checked before the image is downloaded
    assert_complete(tmp_path, panos, expect_ids=[p for p in panos if p != "bad"])


def test_404_is_permanent_and_bad_or_duplicate_ids_are_handled(tmp_path):
    panos = make_panos(3, seed=6)
    ids = ["p000", "gone", "p001", "p000", "../escape", "p002"]
    with FlakyServer(panos) as server:
        summary = fetch_http_panoramas(ids, *urls(server), tmp_path, max_attempts=6, max_requests_per_s=200)
    assert sorted(summary.failed) == ["../escape", "gone"] and summary.fetched == 3
    assert "404" in summary.failed["gone"] and "pano_id" in summary.failed["../escape"]
    assert server.hits["/meta/gone.json"] == 1  # not retried
    assert_complete(tmp_path, panos)


def test_retry_after_is_honoured(tmp_path):
    panos = make_panos(1, seed=7)

    class RetryAfterOne(FlakyServer):  # first hit on each path: 429 with Retry-After: 1
        def _handler(self):
            server, base = self, super()._handler()

            class Handler(base):
                def do_GET(self):
                    with server.lock:
                        first = server.hits[self.path] == 0
                        server.hits[self.path] += 1
                    if first:
                        return self.send(429, b"later", [("Retry-After", "1")])
                    self.send(200, server.body(self.path))

            return Handler

    with RetryAfterOne(panos) as server:
        start = time.monotonic()
        summary = fetch_http_panoramas(list(panos), *urls(server), tmp_path, max_requests_per_s=200)
        elapsed = time.monotonic() - start
    assert summary.fetched == 1 and elapsed >= 2.0  # two paths, each waited out its Retry-After


def test_rate_limit_is_shared_across_threads():
    limiter = _RateLimiter(50.0)
    start = time.monotonic()
    threads = [threading.Thread(target=lambda: [limiter.wait() for _ in range(10)]) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert time.monotonic() - start >= 29 / 50 - 0.01  # 30 starts spaced 20 ms apart, whatever the threads


def test_templates_and_settings_are_checked(tmp_path):
    from vpr.errors import InputError

    with pytest.raises(InputError, match="placeholder"):
        fetch_http_panoramas(["a"], "http://127.0.0.1:1/meta.json", "http://127.0.0.1:1/{pano_id}", tmp_path)
    with pytest.raises(InputError, match="workers"):
        fetch_http_panoramas(["a"], "http://127.0.0.1:1/{pano_id}", "http://127.0.0.1:1/{pano_id}", tmp_path, workers=0)


def test_a_second_concurrent_run_into_the_same_folder_is_refused(tmp_path):
    fcntl = pytest.importorskip("fcntl")
    from vpr.errors import InputError

    with open(tmp_path / "panoramas.csv", "a") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        with pytest.raises(InputError, match="another ingest"):
            fetch_http_panoramas(["a"], "http://127.0.0.1:1/{pano_id}", "http://127.0.0.1:1/{pano_id}", tmp_path)
