"""A real HTTP panorama source on 127.0.0.1 for the ingest and refresh tests (no HTTP mocks)."""

from __future__ import annotations

import contextlib
import io
import json
import random
import re
import threading
import time
from collections import Counter
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
from PIL import Image

from tests.support.factories import textured_image
from vpr.geo import offset_to_lat_lng
from vpr.refresh import GallerySource

FAILURE_MODES = ("500", "503", "429", "drop", "truncate", "slow", "stall")


class FlakyServer:
    """Serves /meta/<id>.json, /pano/<id>.jpg and /ids.txt (the listing a gallery refresh reads: one
    "pano_id,date" line per panorama, from `panos`, which a test may change while serving). The first
    `max_failures` hits on a path fail with probability `fail_rate`, the mode picked by an RNG seeded with
    (seed, path, hit number), so which requests fail does not depend on thread timing. "stall" outlasts the
    client's timeout, "slow" doesn't. `image_delay_s` slows every image, so a test can kill a run midway."""

    def __init__(
        self, panos, *, fail_rate=0.0, max_failures=3, seed=0, stall_s=1.0, modes=FAILURE_MODES, image_delay_s=0.0
    ):
        self.panos, self.fail_rate, self.max_failures, self.seed = panos, fail_rate, max_failures, seed
        self.stall_s, self.modes, self.image_delay_s = stall_s, modes, image_delay_s
        self.hits, self.injected, self.lock = Counter(), Counter(), threading.Lock()
        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), self._handler())
        self.httpd.daemon_threads = True
        self.httpd.handle_error = lambda request, address: None  # clients hanging up on stalls is expected
        self.thread = threading.Thread(target=self.httpd.serve_forever, args=(0.05,), daemon=True)
        self.base = f"http://127.0.0.1:{self.httpd.server_address[1]}"

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()

    def body(self, path: str) -> bytes | None:
        if path == "/ids.txt":
            return "".join(f"{pano_id},{meta.get('date', '')}\n" for pano_id, (meta, _) in self.panos.items()).encode()
        m = re.fullmatch(r"/(meta|pano)/([^/]+)\.(json|jpg)", path)
        if not m or m[2] not in self.panos:
            return None
        meta, image = self.panos[m[2]]
        return json.dumps(meta).encode() if m[1] == "meta" else image

    def _handler(self):
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"  # keep-alive, so dropped connections hit a pooled client too

            def log_message(self, *args):
                pass

            def send(self, status, body, headers=()):
                self.send_response(status)
                for name, value in headers:
                    self.send_header(name, value)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def do_GET(self):
                with server.lock:
                    hit = server.hits[self.path]
                    server.hits[self.path] += 1
                rng = random.Random(f"{server.seed}:{self.path}:{hit}")
                mode = None
                if hit < server.max_failures and rng.random() < server.fail_rate:
                    mode = rng.choice(server.modes)
                    with server.lock:
                        server.injected[mode] += 1
                body = server.body(self.path)
                if mode in ("500", "503"):
                    return self.send(int(mode), b"oops")
                if mode == "429":
                    return self.send(429, b"slow down", [("Retry-After", "0")])
                if mode == "drop":  # close without a status line
                    self.close_connection = True
                    return
                if self.path.startswith("/pano/") and server.image_delay_s:
                    time.sleep(server.image_delay_s)
                if mode in ("slow", "stall"):
                    time.sleep(0.05 if mode == "slow" else server.stall_s)
                if body is None:
                    return self.send(404, b"no such pano")
                if mode == "truncate":  # promise the whole body, send half, hang up
                    self.send_response(200)
                    self.send_header("Content-Length", str(len(body)))
                    self.end_headers()
                    self.wfile.write(body[: len(body) // 2])
                    self.close_connection = True
                    return
                self.send(200, body)

        return Handler


def panorama(seed: int, date: str, east_m: float, north_m: float = 0.0) -> tuple[dict, bytes]:
    """A 2:1 panorama's metadata and JPEG, `east_m`/`north_m` from the city's origin."""
    lat, lng = offset_to_lat_lng(45.07, 7.68, north_m, east_m)
    image = np.concatenate([textured_image(seed, 128, 128), textured_image(seed + 1000, 128, 128)], axis=1)
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, "JPEG", quality=90)
    meta = {"pano_id": f"p{seed}", "lat": float(lat), "lng": float(lng), "date": date, "heading": 0.0}
    return meta, buffer.getvalue()


def add(catalogue: dict, seed: int, date: str, east_m: float, north_m: float = 0.0, pano_id: str | None = None):
    meta, image = panorama(seed, date, east_m, north_m)
    if pano_id:
        meta["pano_id"] = pano_id
    catalogue[meta["pano_id"]] = (meta, image)


def source_at(base: str, ids: str | None = None) -> GallerySource:
    return GallerySource(ids or f"{base}/ids.txt", f"{base}/meta/{{pano_id}}.json", f"{base}/pano/{{pano_id}}.jpg")


@contextlib.contextmanager
def served_city(folder, embedder, city: str, count: int = 3):
    """A source of `count` panoramas 100 m apart, ingested and built into a gallery of `city` under `folder`
    that knows its source: yields (the VPR over that store, the running FlakyServer, its catalogue)."""
    from vpr.api import VPR
    from vpr.ingest.http_source import fetch_http_panoramas
    from vpr.refresh import write_source

    catalogue: dict = {}
    for seed in range(count):
        add(catalogue, seed, "2020-05", 100.0 * seed)
    with FlakyServer(catalogue) as server:
        api = VPR(folder / "store", progress=False, embedder=embedder)
        source = source_at(server.base)
        fetch_http_panoramas(list(catalogue), source.metadata_url, source.image_url, folder / "ingested", city=city)
        api.build(city, panoramas=folder / "ingested" / "panoramas.csv")
        write_source(api.store, city, source)
        yield api, server, catalogue
