"""Benchmark: checkpoint save/load cost and trainer-loop overhead on one rank.

    python -m tests.trainer.bench_checkpoint [--quick]

Prints, per model size, the DCP save time (write + fsync + commit), the load time
(into a fresh model and AdamW), the on-disk size, and the smoke_train loop rate with
and without a checkpoint every step.  Not a test: figures depend on the machine.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path


def build(width: int, depth: int = 4):
    import torch

    layers = []
    for _ in range(depth):
        layers += [torch.nn.Linear(width, width), torch.nn.Tanh()]
    model = torch.nn.Sequential(*layers)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    model(torch.randn(2, width)).sum().backward()
    opt.step()
    return model, opt


def bench_save_load(root: Path, width: int, repeats: int) -> dict:
    import torch

    from artifacts.checkpoint import CheckpointManager

    model, opt = build(width)
    params = sum(p.numel() for p in model.parameters())
    mgr = CheckpointManager(root / f"w{width}", save_every=1, keep_last=2)
    saves, loads = [], []
    for i in range(1, repeats + 1):
        t0 = time.perf_counter()
        folder = mgr.save(i, model=model, optimizer=opt, rank_state={"rng": torch.get_rng_state()})
        saves.append(time.perf_counter() - t0)
        fresh, fresh_opt = build(width)
        t0 = time.perf_counter()
        mgr.load(i, model=fresh, optimizer=fresh_opt, rank_state={"rng": torch.get_rng_state()})
        loads.append(time.perf_counter() - t0)
    size = sum(p.stat().st_size for p in folder.iterdir())
    return {"params": params, "bytes": size, "save_s": min(saves), "load_s": min(loads)}


def bench_loop(root: Path, steps: int, save_every: int) -> float:
    from pipeline.program import StageContext
    from stages import smoke_train

    work = root / f"loop-{save_every}"
    params = smoke_train.PROGRAM.resolve_params(
        {"steps": steps, "save_every": save_every, "hidden": 64, "batch_size": 32}, "bench"
    )
    ctx = StageContext("bench", "smoke_train", params, 0, {}, work, work / "out", work / "ckpt")
    t0 = time.perf_counter()
    smoke_train.main(ctx)
    return steps / (time.perf_counter() - t0)


def main() -> None:
    import torch

    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="smaller sizes, fewer repeats")
    args = parser.parse_args()
    widths = [256, 1024] if args.quick else [256, 1024, 2048]
    repeats = 2 if args.quick else 3
    root = Path(tempfile.mkdtemp(prefix="bench-ckpt-"))
    try:
        print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
        print(f"{'params':>10} {'MB on disk':>11} {'save s':>8} {'load s':>8} {'save MB/s':>10}")
        for width in widths:
            r = bench_save_load(root, width, repeats)
            mb = r["bytes"] / 1e6
            print(f"{r['params']:>10} {mb:>11.1f} {r['save_s']:>8.3f} {r['load_s']:>8.3f} {mb / r['save_s']:>10.1f}")
        steps = 60 if args.quick else 200
        plain = bench_loop(root, steps, save_every=10**6)
        every = bench_loop(root, steps, save_every=1)
        print(
            f"smoke_train loop, {steps} steps: {plain:.1f} it/s without checkpoints, "
            f"{every:.1f} it/s with a checkpoint every step"
        )
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
