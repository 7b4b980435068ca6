"""Times the synthetic renderer: the 512 x 3584 panorama band the product crops must take < 0.2 s.

Run: .venv/bin/python bench/bench_synthetic.py  (prints median of 5 after one warm-up, wall and CPU time)
"""

from __future__ import annotations

import statistics
import time

from vpr.synthetic import QueryDefaults, SyntheticCity


def timed(fn, repeats: int = 5) -> tuple[float, float]:
    fn()
    wall, cpu = [], []
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - w)
        cpu.append(time.process_time() - c)
    return statistics.median(wall), statistics.median(cpu)


def main() -> None:
    start = time.perf_counter()
    city = SyntheticCity.demo("turin")
    print(f"city construction: {time.perf_counter() - start:.3f} s")
    east, north = city.pano_positions(40)[17]
    q = QueryDefaults()
    cases = {
        "panorama band 512x3584 (day)": lambda: city.render_band(east, north, 33.0),
        "panorama band 512x3584 (night)": lambda: city.render_band(east, north, 33.0, night=True),
        "full panorama 1792x3584 (day)": lambda: city.render_panorama(east, north, 33.0),
        f"query photo {q.width}x{q.height} fov 75 (day)": lambda: city.render_perspective(
            east + 3, north, 120.0, 75.0, q.width, q.height
        ),
        f"query photo {q.width}x{q.height} fov 75 (night)": lambda: city.render_perspective(
            east + 3, north, 120.0, 75.0, q.width, q.height, night=True
        ),
    }
    for name, fn in cases.items():
        wall, cpu = timed(fn)
        print(f"{name}: median {wall:.3f} s wall, {cpu:.3f} s CPU")


if __name__ == "__main__":
    main()
