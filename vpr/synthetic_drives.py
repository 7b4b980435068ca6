"""Synthetic drives: a route along the synthetic city's streets, its panoramas in route order, and dash-cam
drives along it at other spacings, for sequence search (vpr.sequence).

The demo's panoramas (vpr.synthetic.write_city) come nearest-centre first, an order no vehicle drives;
a sequence search needs a gallery ordered along its streets and queries that follow them. Here the route
is a polyline over street centre lines (ROUTE: along one street, a turn, down another), the gallery one
panorama every PANO_SPACING_M along it with `seq` = its index, and a drive at speed s one dash-cam frame
every s × PANO_SPACING_M (s = 0.5: twice as dense as the gallery; 2: every second place), in the right
lane (LANE_M from the centre line), looking along the direction of travel. A drive starts DRIVE_START of
a spacing past the first panorama, so its frames never sit exactly on a gallery position. Each frame's
truth is the `seq` of the nearest panorama (column `place`).

vpr.synthetic is untouched: the demo's cities, seeds and files stay byte-identical.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
from PIL import Image

from vpr.errors import InputError
from vpr.geo import offset_to_lat_lng
from vpr.synthetic import DEMO_CITIES, PANO_SPACING_M, PITCH_M, SyntheticCity

# Street intersections (in pitches, east and north) the route visits in order: 8 blocks east along one
# street, a turn north for 3 blocks, then 4 blocks back west: 15 blocks, 61 panoramas 13.5 m apart, so
# that even the 2× drive (30 frames) holds a 20-frame window.
ROUTE = ((-4, -1), (4, -1), (4, 2), (0, 2))
LANE_M = 2.0  # right of the centre line: a car in its lane, not on the panorama car's path
DRIVE_START = 0.3  # of a spacing, past the route's first panorama
DASHCAM_FOV_DEG = 80.0
DASHCAM_YAW_DEG = 25.0  # the camera turned this far right of the travel direction: facades, not only road
SPEEDS = (0.5, 1.0, 2.0)


def route_points(spacing_m: float, start_m: float = 0.0, route=ROUTE) -> tuple[np.ndarray, np.ndarray]:
    """Points every `spacing_m` along the route from `start_m`: (n, 2) east/north, and each point's
    travel direction as a unit (n, 2)."""
    corners = np.array(route, np.float64) * PITCH_M
    legs = np.diff(corners, axis=0)
    lengths = np.hypot(*legs.T)
    if (lengths == 0).any() or not ((legs[:, 0] == 0) | (legs[:, 1] == 0)).all():
        raise InputError("a route runs along streets: each leg goes east-west or north-south", field="route")
    ends = np.concatenate([[0.0], np.cumsum(lengths)])
    along = np.arange(start_m, ends[-1] + 1e-9, spacing_m)
    leg = np.clip(np.searchsorted(ends, along, side="right") - 1, 0, len(legs) - 1)
    direction = legs[leg] / lengths[leg, None]
    return corners[leg] + direction * (along - ends[leg])[:, None], direction


def write_drives(
    name: str,
    out_dir,
    seed: int = 31,
    speeds=SPEEDS,
    pano_height: int = 1792,
    frame_size: tuple[int, int] = (640, 480),
    night: bool = False,
    center: tuple[float, float] | None = None,
    progress=None,
    route=ROUTE,
) -> dict:
    """Render the route's panoramas (panoramas.csv with `seq`) and one drive per speed
    (drives/<speed>x.csv: path, lat, lng, frame, heading, fov_deg, night, place) under out_dir."""
    if center is None and name not in DEMO_CITIES:
        raise InputError(f"unknown demo city {name!r}; pass center", field="city")
    city = SyntheticCity(name, *(center or DEMO_CITIES[name]), seed=seed)
    out = Path(out_dir)
    (out / "panoramas").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng([*city._key, 31])
    panos, _ = route_points(PANO_SPACING_M, route=route)
    start = DRIVE_START * PANO_SPACING_M
    jobs = len(panos) + sum(len(route_points(s * PANO_SPACING_M, start, route)[0]) for s in speeds)
    done = 0
    with open(out / "panoramas.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["pano_id", "path", "lat", "lng", "city", "heading", "seq"])
        for k, (east, north) in enumerate(panos):
            heading = round(float(rng.uniform(0, 360)), 2)  # the panorama car's heading is arbitrary
            lat, lng = offset_to_lat_lng(city.lat, city.lng, east, north)
            pano_id = f"{name}_r{k:04d}"
            image = city.render_panorama(east, north, heading, height=pano_height, width=2 * pano_height)
            Image.fromarray(image).save(out / "panoramas" / f"{pano_id}.jpg", quality=90)
            writer.writerow([pano_id, f"panoramas/{pano_id}.jpg", f"{lat:.7f}", f"{lng:.7f}", name, heading, k])
            done += 1
            if progress:
                progress(done, jobs)
    drives = {}
    for speed in speeds:
        label = f"{speed:g}x"
        points, direction = route_points(speed * PANO_SPACING_M, start, route)
        right = np.stack([direction[:, 1], -direction[:, 0]], 1)  # east/north unit to the right of travel
        points = points + LANE_M * right
        folder = out / "drives" / label
        folder.mkdir(parents=True, exist_ok=True)
        drives[label] = str(out / "drives" / f"{label}.csv")
        with open(drives[label], "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(["path", "lat", "lng", "frame", "heading", "fov_deg", "night", "place"])
            for k, ((east, north), (dx, dy)) in enumerate(zip(points, direction)):
                heading = round(float(np.degrees(np.arctan2(dx, dy)) + DASHCAM_YAW_DEG) % 360, 2)
                image = city.render_perspective(east, north, heading, DASHCAM_FOV_DEG, *frame_size, night=night)
                path = f"drives/{label}/{name}_{label}_f{k:04d}.jpg"
                Image.fromarray(image).save(out / path, quality=90)
                place = int(np.argmin(np.hypot(*(panos - (points[k] - LANE_M * right[k])).T)))
                lat, lng = offset_to_lat_lng(city.lat, city.lng, east, north)
                writer.writerow([path, f"{lat:.7f}", f"{lng:.7f}", k, heading, DASHCAM_FOV_DEG, int(night), place])
                done += 1
                if progress:
                    progress(done, jobs)
    return {"root": str(out), "panoramas_csv": str(out / "panoramas.csv"), "drives": drives}
