"""Benchmark: planning latency with and without a warm start (model/warm_start.py).

    python -m ops.bench.bench_warm_start [--config tiny] [--video-steps 2] [--action-steps 3] [--pairs 40]

A warm start runs w of the N action steps from the previous frame's plan; the video
steps and the recording pass are the same.  Cold and each warm setting alternate
(ABC ABC ...) on one batch of the config's shapes, one intra-op thread, after a
warm-up; the table gives median and min per setting and the median of the per-round
ratios to cold.  Weights do not change the work, so a seeded random model stands in.
Prints the machine and its load; figures depend on both.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time


def main() -> None:
    import torch

    from model import build, random_batch
    from model.warm_start import WarmStart

    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="tiny")
    ap.add_argument("--video-steps", type=int, default=2)
    ap.add_argument("--action-steps", type=int, default=3)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--pairs", type=int, default=40)
    args = ap.parse_args()
    torch.set_num_threads(1)
    net = build(args.config, seed=0).eval()
    batch = random_batch(net.cfg, args.batch, torch.Generator().manual_seed(0), with_target=False)
    n, k = args.action_steps, args.video_steps
    previous = net.plan(batch, video_steps=k, action_steps=n)["trajectory"]
    rows = torch.ones(args.batch, dtype=torch.bool)
    settings = {"cold": None, **{f"warm w={w}": WarmStart(previous, rows, w) for w in range(1, n)}}
    times: dict[str, list[float]] = {name: [] for name in settings}

    def once(start) -> float:
        gen = torch.Generator().manual_seed(1)
        t = time.perf_counter()
        with torch.no_grad():
            net.plan(batch, video_steps=k, action_steps=n, generator=gen, warm_start=start)
        return (time.perf_counter() - t) * 1e3

    for _ in range(3):
        for start in settings.values():
            once(start)
    loads = []
    for _ in range(args.pairs):
        for name, start in settings.items():
            times[name].append(once(start))
        loads.append(os.getloadavg()[0])
    cores = os.cpu_count() or 1
    print(
        f"machine: {cores} cores, {platform.processor() or platform.machine()}, torch {torch.__version__}, "
        f"1 thread; load average up to {max(loads):.2f}"
        + ("  WARNING: load above the core count" if max(loads) > cores else "")
    )
    print(f"{args.config}, batch {args.batch}, {k} video steps, {n} action steps, {args.pairs} interleaved rounds")
    print(f"{'setting':<12} {'action steps':>12} {'median ms':>10} {'min ms':>8} {'ratio to cold':>22}")
    cold = times["cold"]
    for name, values in times.items():
        steps = n if settings[name] is None else settings[name].steps
        ratios = sorted(v / c for v, c in zip(values, cold))
        spread = f"{statistics.median(ratios):.2f} ({ratios[0]:.2f}-{ratios[-1]:.2f})"
        print(f"{name:<12} {steps:>12} {statistics.median(values):>10.2f} {min(values):>8.2f} {spread:>22}")


if __name__ == "__main__":
    main()
