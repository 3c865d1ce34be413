"""Benchmark the BrainWAM model on CPU: one training step per variant and stage, and
sampling latency for 0..3 video steps (async) against the joint schedule, with and
without feature caching.

    python ops/bench/bench_model.py --config small [--batch 2] [--repeats 10] [--threads N] [--json]

Both parts are timed paired and interleaved (`base/timing.py`): the training steps of
every variant and stage take turns round by round; the sampling part is
`model.latency.benchmark` itself (settings, floor pieces and the matmul peak in
one run), so the two benchmarks cannot drift apart.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys

import torch

from base.timing import LoadNote, load_note, paired, usable_cores
from model import build, get_config, random_batch
from model.latency import BenchConfig, benchmark

VARIANTS = ("brainwam", "cab-only", "cif-only", "wam-only", "vla-only", "tri-mot")


def bench_training(config: str, batch: dict, repeats: int, warmup: int = 1) -> list[dict]:
    """One training step (forward, backward, AdamW) per variant and stage, interleaved."""
    steps = {}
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

            steps[(variant, stage)] = step
    res = paired({f"{v}/{s}": fn for (v, s), fn in steps.items()}, pairs=repeats, warmup=warmup)
    return [
        {"variant": v, "stage": s, "ms": res.median(f"{v}/{s}") * 1e3, "best_ms": res.min(f"{v}/{s}") * 1e3}
        for v, s in steps
    ]


def bench_sampling(
    config: str, batch_size: int, repeats: int, action_steps: int, joint_steps: int, warmup: int = 1
) -> tuple[list[dict], dict]:
    """`model.latency.benchmark` on a random-weight model: its rows, and its record."""
    model = build(config, seed=0).eval()
    cfg = BenchConfig(
        video_steps=(0, 1, 2, 3),
        action_steps=action_steps,
        joint=True,
        joint_steps=joint_steps,
        batch_size=batch_size,
        warmup=warmup,
        repeats=repeats,
    )
    record = benchmark(model, cfg, torch.device("cpu"))
    rows = [
        {
            "schedule": r["schedule"],
            "video_steps": r["video_steps"],
            "action_steps": r["action_steps"],
            "cache": r["cache"],
            "ms": r["p50_ms"],
            "best_ms": r["min_ms"],
            "video_layers": r["layer_counts"].get("video_layer", 0),
            "vlm_layers": r["layer_counts"].get("vlm_layer", 0),
            "latency_over_floor": r["latency_over_floor"]["median"],
            "over_other_cache": r["vs_other_cache"]["median"],
        }
        for r in record["rows"]
    ]
    return rows, record


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="small", choices=["tiny", "small"])
    ap.add_argument("--batch", type=int, default=2, help="training batch size")
    ap.add_argument("--plan-batch", type=int, default=1, help="samples per sampling call")
    ap.add_argument("--repeats", type=int, default=10, help="timed interleaved rounds (>= 30 for a published ratio)")
    ap.add_argument("--warmup", type=int, default=1, help="untimed interleaved rounds")
    ap.add_argument("--action-steps", type=int, default=3)
    ap.add_argument("--joint-steps", type=int, default=10)
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = get_config(args.config)
    train_batch = random_batch(cfg, args.batch, torch.Generator().manual_seed(0))
    before = load_note()
    training = bench_training(args.config, train_batch, args.repeats, args.warmup)
    sampling, record = bench_sampling(
        args.config, args.plan_batch, args.repeats, args.action_steps, args.joint_steps, args.warmup
    )
    loads = [x for x in (before.load_1min, record["load_avg_1min"], load_note().load_1min) if x is not None]
    load = LoadNote(max(loads) if loads else None, usable_cores())  # the highest reading of the run
    env = {
        "config": args.config,
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "cpus": usable_cores(),
        "machine": platform.machine(),
        "load_avg_1min": None if load.load_1min is None else round(load.load_1min, 2),
        "load_overloaded": load.overloaded,
        "train_batch": args.batch,
        "plan_batch": args.plan_batch,
        "repeats": args.repeats,
        "warmup": args.warmup,
    }
    if args.json:
        print(json.dumps({"env": env, "training": training, "sampling": sampling}, indent=2))
        return 0
    print("env: " + ", ".join(f"{k}={v}" for k, v in env.items()))
    print(load.text())
    print(f"\ntraining step (forward + backward + AdamW), batch {args.batch}, {args.repeats} interleaved rounds:")
    print(f"  {'variant':<10} {'stage':<6} {'median ms':>9} {'best ms':>9}")
    for r in training:
        print(f"  {r['variant']:<10} {r['stage']:<6} {r['ms']:>9.1f} {r['best_ms']:>9.1f}")
    print(
        f"\nsampling latency, {args.plan_batch} sample(s), {args.repeats} interleaved rounds "
        "(stages.bench_latency: paired with its floor pieces):"
    )
    print(
        f"  {'schedule':<8} {'video':>5} {'action':>6} {'cache':>5} {'median ms':>9} {'best ms':>9} "
        f"{'video layers':>12} {'vlm layers':>10} {'lat/floor':>9} {'vs other cache':>14}"
    )
    for r in sampling:
        print(
            f"  {r['schedule']:<8} {r['video_steps']:>5} {r['action_steps']:>6} {str(r['cache']):>5} "
            f"{r['ms']:>9.1f} {r['best_ms']:>9.1f} {r['video_layers']:>12} {r['vlm_layers']:>10} "
            f"{r['latency_over_floor']:>9.2f} {r['over_other_cache']:>14.2f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
