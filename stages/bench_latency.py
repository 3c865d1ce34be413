"""Stage `bench_latency`: end-to-end planning latency per sample, joined with eval scores.

Timed: the async schedule for each video-step count (default 0..3) and the joint schedule
(video and actions denoised together at every one of `joint_steps` steps), each with
feature caching and with every backbone recomputed at every step. Each setting gets
warm-up runs, then N timed runs: p50 / p90 / mean per sample. On a GPU the runs are timed with CUDA events between
synchronisations, on the CPU with the wall clock. Also recorded: device, dtype, thread
count, peak memory, and how many backbone passes each setting ran (from the model's
layer counter), so the table can show that a cached video step costs one WAM backbone
pass and an action-only step only the action experts.

Only rank 0 measures (a latency is one process's figure). Artifact: latency.json,
latency.md (the paper's "video steps / latency / PDMS / EPDMS" table when an eval report
is given), latency_vs_score.png.

Also a benchmark script: `python -m stages.bench_latency --config small` builds a
random-weight model and prints the table.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import dataclass

from pipeline.program import Input, Param, Program, StageContext

PROGRAM = Program(
    name="bench_latency",
    show=("latency.md",),
    output_kind="benchmark",
    inputs={
        "model": Input(("checkpoint", "model"), "a model artifact: model.json + model.safetensors"),
        "report": Input("report", "an eval_async report whose scores join the table", optional=True),
    },
    params={
        "video_steps": Param(list, [0, 1, 2, 3], "async video-step counts to time (each 0..action_steps)"),
        "action_steps": Param(int, 3, "action denoising steps"),
        "joint": Param(bool, True, "also time the joint schedule"),
        "joint_steps": Param(int, 10, "steps of the joint schedule (video and actions denoised together)"),
        "batch_size": Param(int, 1, "samples per planning call (latency is reported per sample)"),
        "warmup": Param(int, 2, "untimed runs before each setting"),
        "repeats": Param(int, 10, "timed runs per setting"),
        "device": Param(str, "auto", "auto (GPU if any), cpu or cuda", choices=("auto", "cpu", "cuda")),
        "dtype": Param(str, "float32", "autocast dtype", choices=("float32", "bfloat16")),
        "threads": Param(int, 0, "torch intra-op threads on the CPU; 0: leave torch's default"),
    },
    doc="Planning latency for 0..3 video steps (async) and the joint schedule, cached vs recomputed.",
)


@dataclass(frozen=True)
class BenchConfig:
    video_steps: tuple[int, ...] = (0, 1, 2, 3)
    action_steps: int = 3
    joint: bool = True
    joint_steps: int = 10
    batch_size: int = 1
    warmup: int = 2
    repeats: int = 10
    dtype: str = "float32"
    seed: int = 0

    def check(self) -> None:
        from base.errors import UserError

        if self.action_steps < 1:
            raise UserError(f"bench_latency.action_steps: must be >= 1, got {self.action_steps}")
        for name in ("batch_size", "repeats", "joint_steps"):
            if getattr(self, name) < 1:
                raise UserError(f"bench_latency.{name}: must be >= 1, got {getattr(self, name)}")
        if self.warmup < 0:
            raise UserError(f"bench_latency.warmup: must be >= 0, got {self.warmup}")
        if not self.video_steps:
            raise UserError("bench_latency.video_steps: empty list")
        for k in self.video_steps:
            if isinstance(k, bool) or not isinstance(k, int) or not 0 <= k <= self.action_steps:
                raise UserError(f"bench_latency.video_steps: {k!r} is not an integer in 0..{self.action_steps}")


def percentile(values: list[float], q: float) -> float:
    """Linear-interpolated percentile of a non-empty list."""
    s = sorted(values)
    pos = (len(s) - 1) * q / 100.0
    lo = int(pos)
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (pos - lo)


def time_call(fn, device) -> float:
    """Milliseconds of one call: CUDA events between synchronisations on a GPU, wall clock otherwise."""
    import time

    import torch

    if device.type == "cuda":
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        torch.cuda.synchronize(device)
        start.record()
        fn()
        end.record()
        torch.cuda.synchronize(device)
        return float(start.elapsed_time(end))
    t0 = time.perf_counter()
    fn()
    return (time.perf_counter() - t0) * 1000.0


def peak_memory_mb(device) -> tuple[str, float]:
    import resource

    import torch

    if device.type == "cuda":
        return "cuda_max_allocated", torch.cuda.max_memory_allocated(device) / 2**20
    # ru_maxrss is in KiB on Linux: the process's peak, which never goes down.
    return "process_peak_rss", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def settings(cfg: BenchConfig) -> list[tuple[str, int, bool]]:
    out = [("async", k, cache) for k in cfg.video_steps for cache in (True, False)]
    if cfg.joint:
        out += [("joint", cfg.joint_steps, cache) for cache in (True, False)]
    return out


def benchmark(net, cfg: BenchConfig, device) -> dict:
    """Time every setting on one random batch of the model's shapes; returns the latency record."""
    import platform

    import torch

    from model import random_batch
    from stages.model_io import autocast

    cfg.check()
    batch = random_batch(net.cfg, cfg.batch_size, torch.Generator().manual_seed(cfg.seed), with_target=False)
    batch = {k: v.to(device) for k, v in batch.items()}
    net.eval()
    rows = []
    for schedule, k, cache in settings(cfg):
        def run(schedule=schedule, k=k, cache=cache):
            gen = torch.Generator().manual_seed(cfg.seed)
            with torch.no_grad(), autocast(device, cfg.dtype):
                if schedule == "joint":
                    return net.joint(batch, steps=cfg.joint_steps, cache=cache, generator=gen)
                return net.plan(batch, video_steps=k, action_steps=cfg.action_steps, cache=cache, generator=gen)

        for _ in range(cfg.warmup):
            run()
        net.counter.reset()
        run()
        counts = dict(net.counter)
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        times = [time_call(run, device) / cfg.batch_size for _ in range(cfg.repeats)]
        mem_kind, mem = peak_memory_mb(device)
        vcfg, qcfg = net.cfg.video, net.cfg.vlm
        rows.append({
            "schedule": schedule, "video_steps": k, "action_steps": k if schedule == "joint" else cfg.action_steps,
            "cache": cache,
            "p50_ms": percentile(times, 50), "p90_ms": percentile(times, 90), "mean_ms": sum(times) / len(times),
            "min_ms": min(times), "times_ms": times,
            "video_backbone_passes": counts.get("video_layer", 0) / vcfg.num_layers,
            "vlm_backbone_passes": counts.get("vlm_layer", 0) / qcfg.num_layers,
            "layer_counts": counts, "peak_memory_mb": mem, "peak_memory_kind": mem_kind,
        })
    return {
        "format": "brainwam-latency", "version": 1,
        "config": net.cfg.name, "variant": net.variant,
        "device": str(device),
        "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU ({platform.processor() or platform.machine()})",
        "dtype": cfg.dtype, "threads": torch.get_num_threads(), "torch": torch.__version__,
        # Other processes on the machine disturb CPU timings: the 1-minute load says how much.
        "load_avg_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "batch_size": cfg.batch_size, "warmup": cfg.warmup, "repeats": cfg.repeats,
        "action_steps": cfg.action_steps, "timer": "cuda_events" if device.type == "cuda" else "wall_clock",
        "rows": rows,
    }


def write_outputs(out_dir, bench: dict, report: dict | None) -> str:
    from artifacts.atomic import write_json, write_text
    from drive.report.latency import latency_markdown, table_lines, write_latency_plot
    from drive.report.summary import json_safe

    bench = dict(bench, table=table_lines(bench, report))
    md = latency_markdown(bench, report)
    write_json(out_dir / "latency.json", json_safe(bench))
    write_text(out_dir / "latency.md", md)
    write_latency_plot(out_dir / "latency_vs_score.png", bench, report)
    return md


def main(ctx: StageContext) -> dict:
    import torch

    from drive.report.summary import json_safe, read_report
    from stages.model_io import load_model, pick_device

    if not ctx.is_rank0:
        return {}
    p = ctx.params
    cfg = BenchConfig(tuple(p["video_steps"]), p["action_steps"], p["joint"], p["joint_steps"], p["batch_size"],
                      p["warmup"], p["repeats"], p["dtype"], ctx.seed)
    cfg.check()
    if p["threads"] < 0:
        from base.errors import UserError

        raise UserError(f"bench_latency.threads: must be >= 0, got {p['threads']}")
    if p["threads"]:
        torch.set_num_threads(p["threads"])
    device = pick_device(p["device"], ctx.local_rank, "bench_latency.device")
    report = read_report(ctx.inputs["report"].path) if "report" in ctx.inputs else None
    net = load_model(ctx.inputs["model"].path, device=device)
    bench = benchmark(net, cfg, device)
    bench["inputs"] = {k: {"id": a.id, "stage": a.stage, "kind": a.kind, "version": a.version}
                       for k, a in ctx.inputs.items()}
    if report is not None:
        used = report.get("inputs", {}).get("model", {}).get("id")
        bench["report_model_matches"] = used == ctx.inputs["model"].id
    md = write_outputs(ctx.out_dir, bench, report)
    print(md, flush=True)
    summary = {}
    for row in bench["rows"]:
        tag = f"{row['schedule']}@{row['video_steps']}/{'cached' if row['cache'] else 'recomputed'}"
        summary[f"{tag}/p50_ms"] = row["p50_ms"]
    return json_safe(summary)


def cli(argv: list[str] | None = None) -> int:
    """Benchmark a random-weight model of a named config and print the table (and JSON)."""
    import tempfile
    from pathlib import Path

    import torch

    import model as model_pkg
    from stages.model_io import pick_device

    ap = argparse.ArgumentParser(prog="python -m stages.bench_latency")
    ap.add_argument("--config", default="small", choices=("tiny", "small", "paper"))
    ap.add_argument("--variant", default="brainwam")
    ap.add_argument("--video-steps", default="0,1,2,3")
    ap.add_argument("--action-steps", type=int, default=3)
    ap.add_argument("--joint-steps", type=int, default=10)
    ap.add_argument("--batch-size", type=int, default=1)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--report", help="an eval report folder or report.json to join")
    ap.add_argument("--out", help="folder for latency.json/.md/.png (default: a temporary one)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    from base.errors import UserError
    from drive.report.summary import read_report

    try:
        if args.threads:
            torch.set_num_threads(args.threads)
        device = pick_device(args.device, 0, "--device")
        ks = tuple(int(k) for k in args.video_steps.split(",") if k.strip())
        cfg = BenchConfig(ks, args.action_steps, True, args.joint_steps, args.batch_size, args.warmup, args.repeats,
                          args.dtype)
        net = model_pkg.build(args.config, variant=args.variant, seed=0, device=device)
        report = read_report(args.report) if args.report else None
        bench = benchmark(net, cfg, device)
        out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench-latency-"))
        md = write_outputs(out, bench, report)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(bench, indent=2) if args.json else md)
    print(f"written: {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(cli())
