"""Stage `bench_latency`: end-to-end planning latency per sample, joined with eval scores.

Timed: the async schedule for each video-step count (default 0..3) and the joint schedule
(video and actions denoised together at every one of `joint_steps` steps), each with
feature caching and with every backbone recomputed at every step; beside them, in the
same run, the pieces no schedule can avoid, each alone (one WAM backbone pass, the VLM
prefix, one action step against cached features: `model.sampler.plan_pieces`) and a
1024^3 matmul (the peak the hardware gives at this thread count and dtype).

Every call is timed paired and interleaved (`base/timing.py`): `warmup` untimed rounds,
then `repeats` rounds that each run every call once, the order rotating, so a ratio
is the median of per-round ratios with its spread, and a machine that gets busy halfway
disturbs every setting alike. Per setting: p50 / p90 / mean / min per sample; the paired
ratio cached / recomputed; the floor (video passes x WAM pass + VLM passes x prefix +
action steps x expert step, with the passes its layer counter reports) and latency /
floor, per round; FLOPs (`FlopCounterMode` with the CPU attention kernel counted,
`model.counters.count_flops`), GFLOP/s and the fraction of the matmul peak, per round.
Goals printed beside them: latency / floor <= 1.05 for each cached k; planning >= 30 %
of the peak on `small` at batch >= 8, where that goal is set (`model.latency.peak_goal`;
elsewhere the fraction is printed without a verdict). Also recorded: device, dtype,
thread count, peak memory, the load average before and after the rounds (a warning when
it exceeds the usable cores) and each setting's backbone passes. On a GPU the clock is read after `torch.cuda.synchronize`.

Only rank 0 measures (a latency is one process's figure). Artifact: latency.json,
latency.md (the paper's "video steps / latency / PDMS / EPDMS" table when an eval report
is given), latency_vs_score.png.  The same measurement on a random-weight model, outside
a pipeline run, is the benchmark script ops/bench/bench_latency.py.
"""

from __future__ import annotations

from model.latency import BenchConfig, benchmark, setting_name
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
        "warmup": Param(int, 3, "untimed interleaved rounds before the timed ones"),
        "repeats": Param(
            int,
            30,
            "timed interleaved rounds (pairs): each runs every setting once; >= 30 for a ratio worth publishing",
        ),
        "device": Param(str, "auto", "auto (GPU if any), cpu or cuda", choices=("auto", "cpu", "cuda")),
        "dtype": Param(str, "float32", "autocast dtype", choices=("float32", "bfloat16")),
        "threads": Param(int, 0, "torch intra-op threads on the CPU; 0: leave torch's default"),
    },
    doc="Planning latency for 0..3 video steps (async) and the joint schedule, cached vs recomputed.",
)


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

    from base.device import pick_device
    from drive.report.summary import json_safe, read_report
    from model.persist import load_model

    if not ctx.is_rank0:
        return {}
    p = ctx.params
    cfg = BenchConfig(
        tuple(p["video_steps"]),
        p["action_steps"],
        p["joint"],
        p["joint_steps"],
        p["batch_size"],
        p["warmup"],
        p["repeats"],
        p["dtype"],
        ctx.seed,
    )
    cfg.check()
    if p["threads"] < 0:
        from base.errors import UserError

        raise UserError(f"bench_latency.threads: must be >= 0, got {p['threads']}")
    if p["threads"]:
        torch.set_num_threads(p["threads"])
    device = pick_device(p["device"], ctx.local_rank, "bench_latency.device")
    report = read_report(ctx.inputs["report"].path) if "report" in ctx.inputs else None
    net = load_model(ctx.inputs["model"].path, device=device)
    ctx.progress(0, 1, "benchmark")  # start-up ends here: the timings run as the work does
    bench = benchmark(net, cfg, device)
    ctx.progress(1, 1, "benchmark")
    bench["inputs"] = {
        k: {"id": a.id, "stage": a.stage, "kind": a.kind, "version": a.version} for k, a in ctx.inputs.items()
    }
    if report is not None:
        used = report.get("inputs", {}).get("model", {}).get("id")
        bench["report_model_matches"] = used == ctx.inputs["model"].id
    md = write_outputs(ctx.out_dir, bench, report)
    print(md, flush=True)
    summary = {}
    for row in bench["rows"]:
        tag = setting_name(row["schedule"], row["video_steps"], row["cache"])
        summary[f"{tag}/p50_ms"] = row["p50_ms"]
        summary[f"{tag}/latency_over_floor"] = row["latency_over_floor"]["median"]
        if row["cache"]:
            summary[f"{tag}/over_recomputed"] = row["vs_other_cache"]["median"]
    return json_safe(summary)
