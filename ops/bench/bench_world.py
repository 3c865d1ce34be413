"""Benchmark: world generation and scene cutting on this machine.

    python -m ops.bench.bench_world [--logs 8] [--seconds 20] [--workers 2]

Prints wall time per configuration; figures in docs/world.md come from this script.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--logs", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    from drive.logs.cutting import scenes_from_log
    from drive.world.writer import generate

    with tempfile.TemporaryDirectory() as tmp:
        for workers, views, (w, h) in ((1, 1, (128, 64)), (args.workers, 1, (128, 64)), (args.workers, 3, (256, 128))):
            out = Path(tmp) / f"w{workers}v{views}"
            t = time.perf_counter()
            m = generate(out, args.logs, args.seconds, seed=0, workers=workers, width=w, height=h, views=views)
            dt = time.perf_counter() - t
            size = sum(e["bytes"] for e in m["logs"]) / 1e6
            print(
                f"generate {args.logs} logs x {args.seconds:.0f} s, {views} view(s) {h}x{w}, "
                f"workers={workers}: {dt:.1f} s ({dt / args.logs:.2f} s/log, {size:.1f} MB)"
            )
        out = Path(tmp) / "w1v1"
        t = time.perf_counter()
        n = sum(1 for p in sorted(out.glob("*.mcap")) for _ in scenes_from_log(p))
        dt = time.perf_counter() - t
        print(f"open + cut {n} scenes from {args.logs} logs: {dt:.2f} s ({n / dt:.0f} scenes/s)")


if __name__ == "__main__":
    main()
