"""One prepared check of a CUDA device, printed as one table: `bash ops/bench/gpu_check.sh`.

Sections, each timed and reported even when another fails:

1. smoke: the `smoke` spec end to end on this device (NCCL, world size 1, bf16 autocast).
2. tiny: `tiny` BrainWAM training steps (the `fuse` stage) under bf16 autocast.
3. paper slice: the paper's widths (Wan2.2-TI2V-5B and Qwen3-VL-4B layers, paper action
   experts, CAB, CIF) with a few layers of each backbone, random weights: step time,
   peak memory and model FLOP utilisation against the device's bf16 dense peak.
4. planning: async planning latency at the slice's widths for k = 0..3 video steps,
   paired and interleaved (base/timing.py), with latency / floor, where the floor is
   (k + 1) WAM backbone passes + the VLM prefix + N action-expert steps, each timed alone.

`--dry-run` runs every section on the CPU at tiny sizes with one or two repeats: it proves
the script executes, and its figures mean nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

# Dense bf16 tensor-core peaks (no sparsity), from the vendors' data sheets.
BF16_PEAK_TFLOPS = {
    "H100 80GB HBM3": 989.0,
    "H100 SXM": 989.0,
    "H100 PCIe": 756.0,
    "H200": 989.0,
    "A100": 312.0,
    "L40S": 362.0,
}


def bf16_peak(name: str) -> float | None:
    for key, tflops in BF16_PEAK_TFLOPS.items():
        if key in name:
            return tflops * 1e12
    return None


def section(rows: list[dict], name: str, fn) -> None:
    t0 = time.perf_counter()
    try:
        figures = fn()
        rows.append({"section": name, "ok": True, "seconds": round(time.perf_counter() - t0, 1), **figures})
    except Exception as exc:  # report and go on to the next
        traceback.print_exc(file=sys.stderr)
        last = (str(exc).strip().splitlines() or [type(exc).__name__])[-1]
        rows.append({"section": name, "ok": False, "seconds": round(time.perf_counter() - t0, 1), "error": last})


def smoke(dry: bool) -> dict:
    store = Path(tempfile.mkdtemp(prefix="gpu-check-smoke-"))
    argv = [
        sys.executable,
        "-m",
        "pipeline.cli",
        "run",
        "smoke",
        "--store",
        str(store),
        "--json",
        "--quiet",
        "--set",
        "train.resources.nproc_per_node=1",
        "--set",
        f"train.bf16={'false' if dry else 'true'}",
    ]
    if dry:
        argv += ["--set", "train.steps=4", "--set", "train.save_every=2"]
    out = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=420)
    if out.returncode != 0:
        raise RuntimeError(f"smoke exited {out.returncode}: {(out.stderr.strip().splitlines() or [''])[-1]}")
    stages = json.loads(out.stdout)["stages"]
    return {"stages": {k: v["status"] for k, v in stages.items()}}


def train_steps(net, device, batch, steps: int, bf16: bool) -> tuple[float, float | None]:
    """Median ms per optimizer step of the `fuse` stage and its peak memory in GiB."""
    import torch

    opt = torch.optim.AdamW([p for p in net.parameters() if p.requires_grad], lr=1e-5)
    gen = torch.Generator().manual_seed(0)
    times = []
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    for _ in range(steps + 2):  # two warm-up steps
        t0 = time.perf_counter()
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            loss = net.loss("fuse", batch, gen)["loss"]
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        times.append(time.perf_counter() - t0)
    peak = torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else None
    times = sorted(times[2:])
    return 1e3 * times[len(times) // 2], peak


def tiny(device, dry: bool) -> dict:
    import torch

    from model import build, random_batch

    net = build("tiny", seed=0).to(device).train()
    batch = {k: v.to(device) for k, v in random_batch(net.cfg, 8, torch.Generator().manual_seed(0)).items()}
    ms, peak = train_steps(net, device, batch, 2 if dry else 20, bf16=not dry or device.type == "cuda")
    return {"ms_per_step": round(ms, 2), "peak_gib": None if peak is None else round(peak, 2)}


def paper_slice_config(layers: int, dry: bool):
    from model import get_config

    cfg = get_config("tiny" if dry else "paper")
    video = dataclasses.replace(cfg.video, num_layers=layers)
    vlm = dataclasses.replace(cfg.vlm, num_layers=layers)
    return dataclasses.replace(
        cfg, name=f"{cfg.name}-slice{layers}", video=video, vlm=vlm, cab_layers=tuple(i for i in (0,) if i < layers)
    )


def step_flops(net, batch) -> float:
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter:
        net.loss("fuse", batch, torch.Generator().manual_seed(0))["loss"].backward()
    net.zero_grad(set_to_none=True)
    return float(counter.get_total_flops())


def paper_slice(device, dry: bool) -> dict:
    import torch

    from model import build, random_batch

    cfg = paper_slice_config(1 if dry else 4, dry)
    net = build(cfg, seed=0).to(device).train()
    batch = {k: v.to(device) for k, v in random_batch(cfg, 1 if dry else 2, torch.Generator().manual_seed(0)).items()}
    flops = step_flops(net, batch)
    ms, peak = train_steps(net, device, batch, 1 if dry else 10, bf16=True)
    achieved = flops / (ms / 1e3)
    peak_flops = bf16_peak(torch.cuda.get_device_name(device)) if device.type == "cuda" else None
    return {
        "layers": cfg.video.num_layers,
        "params_m": round(sum(p.numel() for p in net.parameters()) / 1e6, 1),
        "ms_per_step": round(ms, 1),
        "peak_gib": None if peak is None else round(peak, 2),
        "tflops": round(achieved / 1e12, 2),
        "mfu": round(achieved / peak_flops, 3) if peak_flops else None,
        "note": "FlopCounterMode totals; attention kernels it has no formula for are not counted",
    }


def planning(device, dry: bool) -> dict:
    """bench_latency's measurement (model/latency.benchmark) on the slice: every
    async k cached and recomputed, the floor pieces (model.sampler.plan_pieces) and a
    matmul, paired and interleaved; per k the cached plan's latency against its floor."""
    from model import build
    from model.latency import GOAL_FLOOR, BenchConfig, benchmark

    cfg = paper_slice_config(1 if dry else 4, dry)
    net = build(cfg, seed=0).to(device).eval()
    bench = BenchConfig(
        video_steps=(0, 1, 2, 3),
        action_steps=cfg.action_steps,
        joint=False,
        warmup=1 if dry else 3,
        repeats=2 if dry else 30,
        dtype="float32" if dry else "bfloat16",  # bf16 autocast on a CPU only adds casts
    )
    record = benchmark(net, bench, device)
    per_k = {}
    for row in record["rows"]:
        if row["cache"]:
            per_k[f"k={row['video_steps']}"] = {
                "ms": round(row["p50_ms"], 2),
                "floor_ms": round(row["floor_ms"], 2),
                "latency/floor": round(row["latency_over_floor"]["median"], 3),
                "latency/floor IQR": [
                    round(row["latency_over_floor"]["q1"], 3),
                    round(row["latency_over_floor"]["q3"], 3),
                ],
                "cached/recomputed": round(row["vs_other_cache"]["median"], 3),
            }
    return {
        "dtype": bench.dtype,
        "action_steps": bench.action_steps,
        "pairs": bench.repeats,
        "per_k": per_k,
        "goal": f"latency/floor <= {GOAL_FLOOR}",
        "met": all(v["latency/floor"] <= GOAL_FLOOR for v in per_k.values()),
        "load": f"{record['load_avg_1min'] or float('nan'):.2f} on {record['cores']} cores",
    }


def floor_table(row: dict) -> list[str]:
    """The planning section's latency / floor per k, one line each."""
    if not row.get("ok") or "per_k" not in row:
        return []
    lines = [f"  planning at {row['dtype']}, {row['action_steps']} action steps, {row['pairs']} paired rounds:"]
    lines.append(f"    {'k':<4} {'ms':>9} {'floor ms':>9} {'latency/floor':>14} {'IQR':>13} {'cached/recomp':>14}")
    for k, v in row["per_k"].items():
        q1, q3 = v["latency/floor IQR"]
        lines.append(
            f"    {k[2:]:<4} {v['ms']:>9.2f} {v['floor_ms']:>9.2f} {v['latency/floor']:>14.3f} "
            f"{f'{q1:.3f}-{q3:.3f}':>13} {v['cached/recomputed']:>14.3f}"
        )
    lines.append(f"    goal {row['goal']}: {'met' if row['met'] else 'NOT met'}")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dry-run", action="store_true", help="CPU, tiny sizes: proves the script runs")
    ap.add_argument("--json", type=Path, help="also write the rows here")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    if not args.dry_run and not torch.cuda.is_available():
        sys.exit("gpu_check: no CUDA device (use --dry-run to exercise the script on the CPU)")
    device = torch.device("cpu" if args.dry_run else "cuda", 0) if not args.dry_run else torch.device("cpu")
    name = "cpu (dry run)" if args.dry_run else torch.cuda.get_device_name(device)
    rows: list[dict] = []
    section(rows, "smoke", lambda: smoke(args.dry_run))
    section(rows, "tiny bf16 steps", lambda: tiny(device, args.dry_run))
    section(rows, "paper-width slice", lambda: paper_slice(device, args.dry_run))
    section(rows, "planning k=0..3", lambda: planning(device, args.dry_run))
    print(
        f"gpu_check on {name}, torch {torch.__version__}" + (" (dry run: figures mean nothing)" if args.dry_run else "")
    )
    for row in rows:
        status = "ok" if row["ok"] else "FAILED"
        rest = {k: v for k, v in row.items() if k not in ("section", "ok", "seconds", "per_k")}
        print(f"  {row['section']:<20} {status:<7} {row['seconds']:>6.1f} s  {json.dumps(rest)}")
    for row in rows:
        for line in floor_table(row):
            print(line)
    if args.json:
        args.json.write_text(json.dumps({"device": name, "rows": rows}, indent=2))
    sys.exit(0 if all(r["ok"] for r in rows) else 1)


if __name__ == "__main__":
    main()
