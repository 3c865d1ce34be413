"""Training-step figures for the three stages on this machine.

    python ops/bench/bench_training.py [--config tiny|small] [--batch 8] [--steps 20]
                                       [--threads 2] [--json]

1. Stage 3, the same model and batch: step time with both branches frozen (only CAB,
   fusion and decoder in the optimizer) versus full fine-tuning.  Goal: frozen <= 0.6 x full.
2. Samples/s of each stage (train_wam, train_vla, train_coord frozen), with batches from a
   latent cache through the training data source, and the data-wait fraction (time in
   `next_batch` / step time).  Goal: <= 5 %.

The latent cache for (2) is generated here (synthetic world, seeded random VAE) for the
tiny layout; `--config small` times (1) only, on random batches.  One process, no DDP.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path


def timed_steps(objective, optimizer, batches, steps: int, warmup: int = 3) -> dict:
    """Median step time (forward, backward, AdamW) and the data-wait fraction."""
    import torch

    gen = torch.Generator().manual_seed(0)
    times, waits = [], []
    for i in range(warmup + steps):
        t0 = time.perf_counter()
        batch = batches()
        t1 = time.perf_counter()
        optimizer.zero_grad(set_to_none=True)
        objective(batch, gen)["loss"].backward()
        optimizer.step()
        t2 = time.perf_counter()
        if i >= warmup:
            times.append(t2 - t0)
            waits.append(t1 - t0)
    return {"step_s": statistics.median(times), "data_wait_frac": sum(waits) / sum(times)}


def build(config: str, stage: str, mode: str | None = None):
    import model
    from model.freeze import trainable_parameters
    from stages.optim import AdamW, build_optimizer
    from stages.training_common import freeze_unreached, make_objective

    variant = {"wam": "wam-only", "vla": "vla-only", "fuse": "brainwam"}[stage]
    cfg = model.with_variant(model.get_config(config), variant)
    net = model.build(cfg, seed=0)
    if mode is not None:
        trainable_parameters(net, mode)
    objective = make_objective(net, stage)
    freeze_unreached(objective, cfg, stage, "cpu")
    optimizer = build_optimizer(objective, AdamW(lr=1e-4, weight_decay=0.01))
    trainable = sum(p.numel() for p in objective.parameters() if p.requires_grad)
    return cfg, objective, optimizer, trainable


def make_cache(root: Path) -> Path:
    from drive.cache.build import BuildConfig, build_cache
    from drive.cache.contract import LAYOUTS
    from drive.logs.logset import find_logs
    from drive.world.writer import generate

    generate(root / "logs", logs=4, seconds=12.0, seed=0)
    build_cache(
        find_logs(root / "logs"),
        root / "latent",
        root / "shards",
        BuildConfig(LAYOUTS["tiny"]),
        input_digest="bench",
        echo=lambda msg: None,
    )
    return root / "latent"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="tiny", choices=("tiny", "small"))
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)

    import torch

    import model
    from stages.training_common import CacheSource

    torch.set_num_threads(args.threads)
    out: dict = {
        "config": args.config,
        "batch": args.batch,
        "steps": args.steps,
        "threads": args.threads,
        "torch": torch.__version__,
    }

    # 1. frozen vs full, same model and batch (random batch held in memory).
    cfg = model.get_config(args.config)
    batch = model.random_batch(cfg, args.batch, torch.Generator().manual_seed(0))
    coord = {}
    for mode in ("frozen", "full"):
        _, objective, optimizer, trainable = build(args.config, "fuse", mode)
        coord[mode] = {**timed_steps(objective, optimizer, lambda: batch, args.steps), "trainable": trainable}
    coord["ratio"] = coord["frozen"]["step_s"] / coord["full"]["step_s"]
    out["stage3"] = coord

    # 2. every stage fed from a latent cache through the training data source.
    if args.config == "tiny":
        with tempfile.TemporaryDirectory() as tmp:
            cache = make_cache(Path(tmp))
            stages = {}
            for name, stage, mode in (
                ("train_wam", "wam", None),
                ("train_vla", "vla", None),
                ("train_coord", "fuse", "frozen"),
            ):
                _, objective, optimizer, trainable = build(args.config, stage, mode)
                source = CacheSource(cache, args.batch, seed=0, rank=0, world_size=1)
                r = timed_steps(objective, optimizer, source.next_batch, args.steps)
                stages[name] = {**r, "samples_per_s": args.batch / r["step_s"], "trainable": trainable}
            out["stages"] = stages

    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(
        f"config {args.config}, batch {args.batch}, {args.steps} timed steps, {args.threads} threads, "
        f"torch {torch.__version__}"
    )
    print("stage 3, same model and batch:")
    for mode in ("frozen", "full"):
        c = coord[mode]
        print(f"  {mode:6s}  {1000 * c['step_s']:8.1f} ms/step  trainable {c['trainable']:,}")
    print(f"  frozen / full = {coord['ratio']:.2f}  (goal <= 0.60)")
    if "stages" in out:
        print("per stage, batches from the latent cache:")
        for name, r in out["stages"].items():
            print(
                f"  {name:12s} {1000 * r['step_s']:8.1f} ms/step  {r['samples_per_s']:7.1f} samples/s  "
                f"data wait {100 * r['data_wait_frac']:5.2f} %  (goal <= 5 %)"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
