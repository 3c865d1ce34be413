"""Benchmark: latent-caching throughput and the training loader's batches/s.

    python ops/bench/bench_cache.py [--logs 4] [--seconds 20] [--model tiny] [--batches 200]

Part 1 generates logs with the synthetic world, then builds a latent cache from them on
one process and prints frames/s (clip frames + VLM views decoded and encoded) with the
split of time between reading + decoding, VAE encoding and writing.  Part 2 writes a
cache of random samples (no VAE) and prints the loader's batches/s for a few batch sizes
and worker modes.  Figures depend on the machine; the script prints what it ran on.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def _machine() -> str:
    return f"{os.cpu_count()} CPU cores, torch {torch.__version__}, {platform.python_implementation()} {platform.python_version()}"


def bench_build(root: Path, logs: int, seconds: float, model: str, encode_batch: int, threads: int) -> dict:
    from base.sample import sample_contract
    from drive.cache.build import BuildConfig, build_cache
    from drive.cache.frames import configure_threads
    from drive.logs.logset import find_logs
    from drive.world import generate

    configure_threads()
    layout = sample_contract(model)
    t = time.perf_counter()
    generate(
        root / "logs", logs, seconds, 0, 1, width=layout.frame_hw[1], height=layout.frame_hw[0], views=len(layout.views)
    )
    gen_s = time.perf_counter() - t
    found = find_logs(root / "logs")
    config = BuildConfig(layout, encode_batch=encode_batch, cpu_threads=threads)
    t = time.perf_counter()
    summary = build_cache(found, root / "cache", root / "shards", config, input_digest="bench", echo=lambda m: None)
    wall = time.perf_counter() - t
    busy = summary["decode_s"] + summary["encode_s"] + summary["write_s"]
    return {
        "logs": len(found),
        "log_seconds": seconds,
        "generate_s": gen_s,
        "samples": summary["samples"],
        "frames": summary["frames"],
        "wall_s": wall,
        "frames_per_s": summary["frames_per_s"],
        "frames_per_s_wall": summary["frames"] / wall,
        "decode_s": summary["decode_s"],
        "encode_s": summary["encode_s"],
        "write_s": summary["write_s"],
        "merge_s": summary["merge_s"],
        "split_pct": {k: 100.0 * summary[f"{k}_s"] / busy for k in ("decode", "encode", "write")},
    }


def write_random_cache(root: Path, rows: int, model: str) -> Path:
    from base.sample import sample_contract
    from drive.cache.shards import LogSamples, ShardWriter
    from drive.cache.store import merge_shards

    layout = sample_contract(model)
    rng = np.random.default_rng(0)
    arrays = {}
    for key, (shape, dtype) in layout.shapes().items():
        np_dtype = np.dtype(str(dtype).removeprefix("torch."))
        if np_dtype.kind == "f":
            arrays[key] = rng.standard_normal((rows, *shape), dtype=np.float32) * 0.1
        else:
            arrays[key] = rng.integers(0, 255, (rows, *shape), dtype=np.uint8)
    arrays["ego_status"][:, 4:] = (0, 1, 0, 0)
    writer = ShardWriter(root / "rshards", 0, layout, "bench", ["random"])
    writer.add(LogSamples("random", arrays, [f"t{i}" for i in range(rows)], ["train"] * rows, list(range(rows))))
    writer.commit()
    meta = json.loads((root / "rshards" / "shard-00000" / "shard.json").read_text())
    merge_shards(root / "rshards", [meta], root / "rcache", layout, {})
    return root / "rcache"


def bench_loader(cache_path: Path, batch_sizes: list[int], batches: int) -> list[dict]:
    from drive.cache.loader import CacheLoader
    from drive.cache.store import LatentCache

    cache = LatentCache.open(cache_path)
    for value in cache.arrays.values():  # map every page once: figures are warm-cache copies
        if isinstance(value, torch.Tensor):
            value.as_subclass(torch.Tensor).sum()
    rows = []
    for bs in batch_sizes:
        for workers, mode in ((0, "thread"), (1, "thread"), (2, "process")):
            loader = CacheLoader(cache, bs, seed=0, split="train", workers=workers, worker_mode=mode, prefetch=4)
            it = loader.forever()
            next(it)  # worker start-up and first page faults excluded
            loader.reset_meter()
            t = time.perf_counter()
            for _ in range(batches):
                next(it)
            dt = time.perf_counter() - t
            it.close()
            loader.close()
            mb = sum(v.element_size() * v[0].numel() for v in cache.arrays.values()) * bs / 2**20
            rows.append(
                {
                    "batch": bs,
                    "workers": workers,
                    "mode": mode if workers else "inline",
                    "batches_per_s": batches / dt,
                    "MB_per_batch": mb,
                    "MB_per_s": mb * batches / dt,
                }
            )
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--model", default="tiny")
    ap.add_argument("--encode-batch", type=int, default=4)
    ap.add_argument("--threads", type=int, default=1, help="intra-op threads for CPU encoding")
    ap.add_argument("--rows", type=int, default=2048, help="samples in the loader benchmark's cache")
    ap.add_argument("--batches", type=int, default=200)
    ap.add_argument("--batch-sizes", default="8,32")
    ap.add_argument("--skip-build", action="store_true")
    args = ap.parse_args(argv)
    import logging

    logging.getLogger("torchrl").setLevel(logging.WARNING)
    print(f"machine: {_machine()}")
    root = Path(tempfile.mkdtemp(prefix="bench-cache-"))
    try:
        if not args.skip_build:
            b = bench_build(root, args.logs, args.seconds, args.model, args.encode_batch, args.threads)
            print(
                f"latent caching ({args.model}, {b['logs']} logs x {b['log_seconds']:.0f} s, "
                f"{b['samples']} samples, {b['frames']} frames, encode batch {args.encode_batch}, "
                f"{args.threads} encode thread(s)):"
            )
            print(
                f"  {b['frames_per_s']:.1f} frames/s busy, {b['frames_per_s_wall']:.1f} frames/s wall "
                f"({b['wall_s']:.2f} s incl. VAE build + merge {b['merge_s']:.3f} s)"
            )
            print(
                f"  read+decode {b['decode_s']:.2f} s ({b['split_pct']['decode']:.0f}%), "
                f"encode {b['encode_s']:.2f} s ({b['split_pct']['encode']:.0f}%), "
                f"write {b['write_s']:.3f} s ({b['split_pct']['write']:.1f}%)"
            )
        cache = write_random_cache(root, args.rows, args.model)
        sizes = [int(s) for s in args.batch_sizes.split(",")]
        print(f"loader ({args.model} samples, {args.rows}-sample cache, {args.batches} batches after warm-up):")
        for r in bench_loader(cache, sizes, args.batches):
            print(
                f"  batch {r['batch']:>3} {r['mode']:>7} workers={r['workers']}: {r['batches_per_s']:8.1f} batches/s "
                f"({r['MB_per_batch']:.2f} MB/batch, {r['MB_per_s']:.0f} MB/s)"
            )
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
