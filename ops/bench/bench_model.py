"""Benchmark the BrainWAM model on CPU: one training step per variant and stage, and
sampling latency for 0..3 video steps (async) against the joint schedule, with and
without feature caching.

    python ops/bench/bench_model.py --config small [--batch 2] [--repeats 3] [--threads N] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

import torch

from model import build, get_config, random_batch

VARIANTS = ("brainwam", "cab-only", "cif-only", "wam-only", "vla-only", "tri-mot")


def _timed_ms(fn, repeats: int) -> tuple[float, float]:
    """(median, best) wall time in ms; the best is the figure least disturbed by other load."""
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000.0)
    return statistics.median(times), min(times)


def bench_training(config: str, batch: dict, repeats: int) -> list[dict]:
    rows = []
    for variant in VARIANTS:
        model = build(config, variant=variant, seed=0)
        model.train()
        opt = torch.optim.AdamW(model.parameters(), lr=5e-5, weight_decay=0.01)
        for stage in model.stages:
            gen = torch.Generator().manual_seed(0)

            def step(opt=opt, model=model, stage=stage, gen=gen):
                opt.zero_grad(set_to_none=True)
                model.loss(stage, batch, gen)["loss"].backward()
                opt.step()

            med, best = _timed_ms(step, repeats)
            rows.append({"variant": variant, "stage": stage, "ms": med, "best_ms": best})
    return rows


def bench_sampling(config: str, batch: dict, repeats: int, action_steps: int, joint_steps: int) -> list[dict]:
    model = build(config, seed=0).eval()
    rows = []
    for cache in (True, False):
        for k in range(0, 4):
            ms, best = _timed_ms(lambda k=k, cache=cache: model.plan(batch, video_steps=k, action_steps=action_steps, cache=cache,
                                               generator=torch.Generator().manual_seed(0)), repeats)
            model.counter.reset()
            model.plan(batch, video_steps=k, action_steps=action_steps, cache=cache)
            rows.append({"schedule": "async", "video_steps": k, "action_steps": action_steps, "cache": cache,
                         "ms": ms, "best_ms": best, "video_layers": model.counter["video_layer"],
                         "vlm_layers": model.counter["vlm_layer"]})
        ms, best = _timed_ms(lambda cache=cache: model.joint(batch, steps=joint_steps, cache=cache,
                                            generator=torch.Generator().manual_seed(0)), repeats)
        model.counter.reset()
        model.joint(batch, steps=joint_steps, cache=cache)
        rows.append({"schedule": "joint", "video_steps": joint_steps, "action_steps": joint_steps, "cache": cache,
                     "ms": ms, "best_ms": best, "video_layers": model.counter["video_layer"],
                     "vlm_layers": model.counter["vlm_layer"]})
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="small", choices=["tiny", "small"])
    ap.add_argument("--batch", type=int, default=2, help="training batch size")
    ap.add_argument("--plan-batch", type=int, default=1, help="samples per sampling call")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--action-steps", type=int, default=3)
    ap.add_argument("--joint-steps", type=int, default=10)
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = get_config(args.config)
    train_batch = random_batch(cfg, args.batch, torch.Generator().manual_seed(0))
    plan_batch = random_batch(cfg, args.plan_batch, torch.Generator().manual_seed(1), with_target=False)
    env = {"config": args.config, "torch": torch.__version__, "threads": torch.get_num_threads(),
           "cpus": os.cpu_count(), "machine": platform.machine(),
           "load_avg_1min": round(os.getloadavg()[0], 2), "train_batch": args.batch, "plan_batch": args.plan_batch,
           "repeats": args.repeats}
    training = bench_training(args.config, train_batch, args.repeats)
    sampling = bench_sampling(args.config, plan_batch, args.repeats, args.action_steps, args.joint_steps)
    if args.json:
        print(json.dumps({"env": env, "training": training, "sampling": sampling}, indent=2))
        return 0
    print("env: " + ", ".join(f"{k}={v}" for k, v in env.items()))
    print(f"\ntraining step (forward + backward + AdamW), batch {args.batch}, median of {args.repeats}:")
    print(f"  {'variant':<10} {'stage':<6} {'median ms':>9} {'best ms':>9}")
    for r in training:
        print(f"  {r['variant']:<10} {r['stage']:<6} {r['ms']:>9.1f} {r['best_ms']:>9.1f}")
    print(f"\nsampling latency, {args.plan_batch} sample(s), median of {args.repeats}:")
    print(f"  {'schedule':<8} {'video':>5} {'action':>6} {'cache':>5} {'median ms':>9} {'best ms':>9} "
          f"{'video layers':>12} {'vlm layers':>10}")
    for r in sampling:
        print(f"  {r['schedule']:<8} {r['video_steps']:>5} {r['action_steps']:>6} {str(r['cache']):>5} "
              f"{r['ms']:>9.1f} {r['best_ms']:>9.1f} {r['video_layers']:>12} {r['vlm_layers']:>10}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
