"""Benchmark: NAVSIM conversion throughput (frames/s per core, 8 cameras each) and where
the time goes (map reading, map crop + route, frame conversion, blob reads, writing).

    python -m ops.bench.bench_navsim_import [--logs 4] [--frames 60] [--width 1920 --height 1080]

Writes a fixture in the exact NAVSIM format (tests/navsim/fixture.py: nuPlan GPKG map,
log pickles, one JPEG per camera per frame), then converts it on one process, as one
rank of `import_navsim` does.  The floor is a plain copy of the same JPEG bytes (read +
write + fsync): conversion can not beat the I/O it must do.  Prints the machine and its
load; figures depend on both.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path


def _copy_floor(sensor_root: Path, dst: Path) -> tuple[float, int]:
    """Seconds to read every blob and write it into one file, with fsync: the I/O floor."""
    t = time.perf_counter()
    n = 0
    with open(dst, "wb") as out:
        for p in sorted(sensor_root.rglob("*.jpg")):
            out.write(p.read_bytes())
            n += 1
        out.flush()
        os.fsync(out.fileno())
    return time.perf_counter() - t, n


def main() -> None:
    from drive.navsim.importer import Importer, Layout, plan_import
    from tests.navsim.fixture import write_navsim_dataset

    ap = argparse.ArgumentParser()
    ap.add_argument("--logs", type=int, default=4)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--width", type=int, default=1920)
    ap.add_argument("--height", type=int, default=1080)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-navsim-"))
    try:
        t = time.perf_counter()
        ds = write_navsim_dataset(tmp / "data", n_logs=args.logs, frames_per_log=args.frames,
                                  image_size=(args.width, args.height), with_lidar=False)
        print(f"fixture: {args.logs} logs x {args.frames} frames x 8 cameras at {args.width}x{args.height} "
              f"written in {time.perf_counter() - t:.1f} s")
        jpeg_bytes = sum(p.stat().st_size for p in ds.sensor_root.rglob("*.jpg"))
        layout = Layout(ds.root, ds.split, ds.maps_root)
        plan = plan_import(layout)
        rows = []
        for r in range(args.repeats):
            # ABAB: the copy floor and a conversion alternate so load drifts hit both alike
            floor_s, n_blobs = _copy_floor(ds.sensor_root, tmp / "floor.bin")
            out = tmp / f"out-{r}"
            importer = Importer(layout, out, 120.0)
            t = time.perf_counter()
            totals = {"read_s": 0.0, "map_s": 0.0, "convert_s": 0.0, "write_s": 0.0}
            frames = 0
            for path in plan.pickles:
                _, stats = importer.convert(path, None)
                frames += stats["frames"]
                for k in totals:
                    totals[k] += stats[k]
            wall = time.perf_counter() - t
            rows.append((wall, floor_s, frames, importer.map_read_s, totals))
            shutil.rmtree(out)
        print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}, "
              f"{platform.python_implementation()} {platform.python_version()}; JPEG bytes {jpeg_bytes / 1e6:.1f} MB")
        print(f"{'run':>3} {'frames/s':>9} {'floor f/s':>9} {'wall/floor':>10} {'map read':>8} {'crop+route':>10} "
              f"{'frames':>7} {'blob read':>9} {'write':>7} {'other':>7}")
        for r, (wall, floor_s, frames, map_read, tot) in enumerate(rows):
            other = wall - map_read - sum(tot.values())
            share = {k: v / wall for k, v in tot.items()}
            print(f"{r:>3} {frames / wall:>9.1f} {frames / floor_s:>9.1f} {wall / floor_s:>10.2f} "
                  f"{map_read / wall:>8.1%} {share['map_s']:>10.1%} {share['convert_s']:>7.1%} "
                  f"{share['read_s']:>9.1%} {share['write_s']:>7.1%} {other / wall:>7.1%}")
        best = min(rows, key=lambda row: row[0])
        print(f"best: {best[2] / best[0]:.1f} frames/s on one process (goal >= 100 frames/s per core)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
