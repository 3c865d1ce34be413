"""Training-step figures on this machine, every ratio measured paired (`base/timing.py`).

    python -m ops.bench.bench_training [--configs tiny,small] [--batch 8] [--pairs 30]
        [--warmup 3] [--threads 1] [--overhead-steps 5,25] [--stage-steps 10]
        [--cache DIR] [--no-cache] [--json]

1. Stage 3 on one random batch, per config: a step (forward, backward, AdamW) with both
   branches frozen (only CAB, fusion and decoder train; the frozen parts run outside
   autograd, `BrainWAM.forward_pass(frozen=True)`) and a full fine-tuning step,
   interleaved with a 1024^3 fp32 matmul in one paired run.  Per variant its median and
   min; the median of the per-round frozen / full ratios with its spread (goal <= 0.5 on
   `tiny` and `small`), and the forward floor: the loss's forward alone under inference
   mode, which every frozen step runs, so floor / full is the lowest frozen / full any
   frozen step can reach; each step's FLOP/s over the matmul's in the same round (FLOPs
   counted once under `FlopCounterMode`, attention forward and backward by
   `model.counters`; goal >= 40 % for `small`).
2. Trainer overhead (`tiny`, train_coord frozen, batches from a latent cache): our trainer
   (`training.loop.train` with the stage's own hooks: data through `CacheSource`,
   metrics.jsonl, TensorBoard and progress as the stage logs them, a checkpoint at the
   end) against a bare loop over the same batches held in memory (forward, backward, the
   same gradient clipping, AdamW), each from model build to its last step.  Runs of N1 and
   N2 steps, all four interleaved: per round, trainer / bare over the N2 - N1 extra steps
   (the per-step overhead; goal <= 1.05), and the whole N2-step runs' ratio, setup and
   the final checkpoint included.
3. Samples/s of each training stage on the cache (train_wam, train_vla, train_coord
   frozen) and the share of a step spent waiting for data (goal <= 5 %).  Not a ratio.

With one thread (the default) the process's CPU time is its work, so each ratio is also
given on the CPU-time clock: it holds while other jobs load the machine.  The latent
cache for (2) and (3) is generated here (synthetic world, seeded random VAE, about a
minute) unless `--cache` names one; `--no-cache` skips both.  One process, no DDP.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

GOAL_FROZEN = 0.5  # frozen / full stage-3 step, tiny and small
GOAL_OVERHEAD = 1.05  # trainer / bare loop, per step
GOAL_PEAK = 0.40  # a `small` training step's FLOP/s over the matmul peak
PEAK_CONFIG = "small"
GOAL_DATA_WAIT = 0.05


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
    from model.objective import freeze_unreached, make_objective
    from training.optim import AdamW, build_optimizer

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
    from drive.logs.logset import find_logs
    from drive.world.writer import generate
    from model import get_config

    generate(root / "logs", logs=4, seconds=12.0, seed=0)
    build_cache(
        find_logs(root / "logs"),
        root / "latent",
        root / "shards",
        BuildConfig(get_config("tiny").data),
        input_digest="bench",
        echo=lambda msg: None,
    )
    return root / "latent"


def _spread(values) -> dict:
    from base.timing import Spread

    return Spread.of(values).as_dict()


def _both_clocks(res, fn) -> dict:
    """`fn(result)` on the wall clock and, where recorded, on the CPU-time clock."""
    return {"wall": fn(res), "cpu": fn(res.cpu()) if res.cpu_times is not None else None}


# -- 1. stage 3: frozen vs full, and the FLOP/s of each step ----------------------------


def stage3(config: str, batch_size: int, pairs: int, warmup: int) -> dict:
    import torch

    import model
    from base.timing import paired
    from model.counters import count_flops
    from model.latency import PEAK_N

    cfg = model.get_config(config)
    batch = model.random_batch(cfg, batch_size, torch.Generator().manual_seed(0))
    calls, trainable = {}, {}
    for mode in ("frozen", "full"):
        _, objective, optimizer, trainable[mode] = build(config, "fuse", mode)

        def step(objective=objective, optimizer=optimizer):
            optimizer.zero_grad(set_to_none=True)
            objective(batch, torch.Generator().manual_seed(0))["loss"].backward()
            optimizer.step()

        calls[mode] = step
        if mode == "frozen":
            # The floor of any frozen step: the network's forward once, with no graph and no
            # update.  A frozen step runs this forward and then CAB's, CIF's and the
            # decoder's backward and AdamW, so floor / full bounds frozen / full from below.
            def forward(objective=objective):
                with torch.inference_mode():
                    objective(batch, torch.Generator().manual_seed(0))

            calls["forward floor"] = forward
    gen = torch.Generator().manual_seed(0)
    mm_a, mm_b = (torch.randn(PEAK_N, PEAK_N, generator=gen) for _ in range(2))
    calls["peak/matmul"] = lambda: torch.mm(mm_a, mm_b)
    # Counted once, untimed: one step (forward, backward; AdamW's elementwise work has no
    # FLOP formula) and the matmul.
    flops = {name: count_flops(fn)[1] for name, fn in calls.items()}
    res = paired(calls, pairs=pairs, warmup=warmup)
    mm = flops["peak/matmul"]

    def variant(name: str) -> dict:
        out = {
            "median_ms": res.median(name) * 1e3,
            "min_ms": res.min(name) * 1e3,
            "cpu_median_ms": res.cpu().median(name) * 1e3,
            "flops": flops[name],
            "gflop_per_s": flops[name] / res.median(name) / 1e9,
        }
        if name != "peak/matmul":
            # per round: (step FLOPs / step time) / (matmul FLOPs / matmul time)
            if name in trainable:  # the floor trains nothing
                out["trainable"] = trainable[name]
            out["peak_fraction"] = _both_clocks(
                res, lambda r: _spread([x * flops[name] / mm for x in r.ratios("peak/matmul", name)])
            )
        return out

    return {
        "config": config,
        "batch": batch_size,
        "pairs": res.pairs,
        "warmup": res.warmup,
        "load_before": res.load_before.as_dict(),
        "load_after": res.load_after.as_dict(),
        "load_text": res.load.text(),
        "variants": {name: variant(name) for name in calls},
        "frozen_over_full": _both_clocks(res, lambda r: r.ratio("frozen", "full").as_dict()),
        "floor_over_full": _both_clocks(res, lambda r: r.ratio("forward floor", "full").as_dict()),
        "frozen_over_floor": _both_clocks(res, lambda r: r.ratio("frozen", "forward floor").as_dict()),
        "goals": {
            "frozen_over_full_max": GOAL_FROZEN,
            "peak_fraction_min": GOAL_PEAK if config == PEAK_CONFIG else None,
        },
        "times_ms": {n: [t * 1e3 for t in v] for n, v in res.times.items()},
    }


# -- 2. trainer overhead ---------------------------------------------------------------


def overhead_figures(r, short: int, long: int) -> dict:
    """Per-step costs from the paired runs of `short` and `long` steps: each pair's extra
    time over the extra steps, trainer and bare loop, and their ratio."""
    t, extra = r.times, long - short

    def per_step(who: str) -> list[float]:
        return [(t[f"{who}/{long}"][i] - t[f"{who}/{short}"][i]) / extra for i in range(r.pairs)]

    tr, ba = per_step("trainer"), per_step("bare")
    fixed = [(t[f"trainer/{short}"][i] - t[f"bare/{short}"][i]) - short * (tr[i] - ba[i]) for i in range(r.pairs)]
    # A pair whose longer bare run was not slower resolved no step: noise exceeded it.
    ratios = [a / b for a, b in zip(tr, ba) if b > 0]
    return {
        "per_step_ratio": _spread(ratios) if ratios else None,
        "per_step_pairs_resolved": len(ratios),
        "whole_run_ratio": r.ratio(f"trainer/{long}", f"bare/{long}").as_dict(),
        "trainer_step_ms": statistics.median(tr) * 1e3,
        "bare_step_ms": statistics.median(ba) * 1e3,
        "trainer_fixed_ms": statistics.median(fixed) * 1e3,
        "medians_s": {n: r.median(n) for n in r.names},
    }


def overhead(cache_dir: Path, batch_size: int, steps: tuple[int, int], pairs: int, warmup: int) -> dict:
    """Our trainer vs a bare loop, runs of `steps` = (N1, N2) steps, paired (see module doc)."""
    import torch

    import model
    from base.timing import paired
    from drive.cache.store import LatentCache
    from model.freeze import trainable_parameters
    from model.objective import freeze_unreached, make_objective
    from pipeline.program import StageContext
    from stages import train_coord
    from tasks.brainwam import StagePlan, stage_task
    from tasks.cache_data import CacheSource
    from tasks.env import run_env
    from tasks.params import train_config
    from training.loop import train
    from training.optim import build_optimizer
    from training.validation import Validator, ValLog

    config = "tiny"
    short, long = steps
    cache = LatentCache.open(cache_dir)
    cfg = model.with_variant(model.get_config(config), "brainwam")

    def prepare(net) -> list[str]:
        trainable_parameters(net, "frozen")
        return ["video", "vlm"]

    plan = StagePlan(
        stage="fuse",
        config=cfg,
        config_name=config,
        variant="brainwam",
        build_net=lambda: model.build(cfg, seed=0),
        build_kwargs={},
        prepare=prepare,
    )
    # The same batches for the bare loop, in the trainer's order, gathered beforehand.
    source = CacheSource(cache, batch_size, seed=0, rank=0, world_size=1)
    batches = [source.next_batch() for _ in range(long)]
    root = Path(tempfile.mkdtemp(prefix="bench-overhead-"))
    runs = [0]

    def trainer_run(n: int):
        # The stage's defaults (metrics every step, progress every 2 s), one checkpoint at
        # the end; no validation and no export: work the bare loop does not do.
        params = train_coord.PROGRAM.resolve_params(
            {"model": config, "steps": n, "batch_size": batch_size, "save_every": n}, "bench"
        )
        tcfg = train_config(params)

        def run():
            runs[0] += 1
            work = root / f"run-{runs[0]}"
            ctx = StageContext("bench", "train_coord", params, 0, {}, work, work / "out", work / "checkpoints")
            env = run_env(ctx)
            task = stage_task(ctx, env, plan, cache, Validator(cache, 0, batch_size, batch_size, 0, 1), ValLog(env))
            task = dataclasses.replace(task, validate=None, export=lambda objective: {})
            with contextlib.redirect_stdout(io.StringIO()):  # the progress lines
                train(env, tcfg, task)

        return run, tcfg

    def bare_run(n: int, tcfg):
        def run():
            net = plan.build_net()
            prepare(net)
            objective = make_objective(net, plan.stage)
            freeze_unreached(objective, cfg, plan.stage, "cpu")
            optimizer = build_optimizer(objective, tcfg.optimizer)
            params = [p for p in objective.parameters() if p.requires_grad]
            gen = torch.Generator().manual_seed(0)
            for batch in batches[:n]:
                optimizer.zero_grad(set_to_none=True)
                objective(batch, gen)["loss"].backward()
                if tcfg.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(params, tcfg.grad_clip)
                optimizer.step()

        return run

    calls = {}
    for n in (short, long):
        run, tcfg = trainer_run(n)
        calls[f"trainer/{n}"] = run
        calls[f"bare/{n}"] = bare_run(n, tcfg)
    try:
        res = paired(calls, pairs=pairs, warmup=warmup)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return {
        "config": config,
        "stage": "train_coord (frozen)",
        "batch": batch_size,
        "steps": [short, long],
        "pairs": res.pairs,
        "warmup": res.warmup,
        "load_before": res.load_before.as_dict(),
        "load_after": res.load_after.as_dict(),
        "load_text": res.load.text(),
        "wall": overhead_figures(res, short, long),
        "cpu": overhead_figures(res.cpu(), short, long),
        "goal_per_step_max": GOAL_OVERHEAD,
    }


# -- 3. samples/s per stage ------------------------------------------------------------


def per_stage(cache_dir: Path, batch_size: int, steps: int) -> dict:
    from drive.cache.store import LatentCache
    from tasks.cache_data import CacheSource

    out = {}
    for name, stage, mode in (
        ("train_wam", "wam", None),
        ("train_vla", "vla", None),
        ("train_coord", "fuse", "frozen"),
    ):
        _, objective, optimizer, trainable = build("tiny", stage, mode)
        source = CacheSource(LatentCache.open(cache_dir), batch_size, seed=0, rank=0, world_size=1)
        r = timed_steps(objective, optimizer, source.next_batch, steps)
        out[name] = {**r, "samples_per_s": batch_size / r["step_s"], "trainable": trainable}
    return out


# -- report ----------------------------------------------------------------------------


def _ratio_text(s: dict) -> str:
    return f"{s['median']:.3f} (IQR {s['q1']:.3f}-{s['q3']:.3f}, {s['min']:.3f}-{s['max']:.3f})"


def _verdict(value: float, goal: float, at_most: bool) -> str:
    return "met" if (value <= goal if at_most else value >= goal) else "NOT met"


def report(out: dict) -> str:
    lines = [
        f"bench_training: torch {out['torch']}, {out['threads']} thread(s), batch {out['batch']}, "
        f"{out['pairs']} paired rounds after {out['warmup']} warm-up rounds, {out['cpu']}"
    ]
    for s in out.get("stage3", []):
        lines += [
            "",
            f"stage 3 on `{s['config']}`, one random batch: frozen vs full fine-tuning, paired with a "
            f"1024^3 matmul; {s['load_text']}",
            f"  {'variant':12s} {'median ms':>10s} {'min ms':>9s} {'CPU ms':>9s} {'GFLOP':>8s} {'GFLOP/s':>8s} "
            f"{'trainable':>10s}  % of the matmul peak, per round (IQR)",
        ]
        for name, v in s["variants"].items():
            pf = v.get("peak_fraction")
            peak = "" if pf is None else _pct(pf["wall"]) + f"; CPU time {_pct(pf['cpu'])}"
            trainable = f"{v['trainable']:,}" if "trainable" in v else "-"
            lines.append(
                f"  {name:12s} {v['median_ms']:10.1f} {v['min_ms']:9.1f} {v['cpu_median_ms']:9.1f} "
                f"{v['flops'] / 1e9:8.3f} {v['gflop_per_s']:8.2f} {trainable:>10s}  {peak}"
            )
        goal = s["goals"]["frozen_over_full_max"]
        for clock in ("wall", "cpu"):
            r = s["frozen_over_full"][clock]
            name = "wall clock" if clock == "wall" else "CPU time"
            lines.append(
                f"  frozen / full, paired ({name}): {_ratio_text(r)}"
                f"   goal <= {goal:.2f}: {_verdict(r['median'], goal, True)}"
            )
            lines.append(
                f"    forward floor / full ({name}): {_ratio_text(s['floor_over_full'][clock])}, the lowest "
                f"frozen / full; frozen / forward floor: {_ratio_text(s['frozen_over_floor'][clock])}"
            )
        peak_goal = s["goals"]["peak_fraction_min"]
        if peak_goal is not None:
            for mode in ("frozen", "full"):
                pf = s["variants"][mode]["peak_fraction"]
                lines.append(
                    f"  {mode} step, % of the matmul peak: {_pct(pf['wall'])} wall, {_pct(pf['cpu'])} CPU time"
                    f"   goal >= {100 * peak_goal:.0f} %: {_verdict(pf['wall']['median'], peak_goal, False)}"
                )
    o = out.get("overhead")
    if o:
        short, long = o["steps"]
        w, c = o["wall"], o["cpu"]
        lines += [
            "",
            f"trainer overhead on `{o['config']}`, {o['stage']}, batch {o['batch']} from the latent cache: "
            f"runs of {short} and {long} steps; {o['load_text']}",
            f"  bare loop  {w['bare_step_ms']:8.1f} ms/step (CPU {c['bare_step_ms']:.1f})",
            f"  trainer    {w['trainer_step_ms']:8.1f} ms/step (CPU {c['trainer_step_ms']:.1f}); "
            f"its fixed cost per run over the bare loop (setup, TensorBoard, the final checkpoint): "
            f"{w['trainer_fixed_ms']:.0f} ms (CPU {c['trainer_fixed_ms']:.0f})",
        ]
        goal = o["goal_per_step_max"]
        for clock, f in (("wall clock", w), ("CPU time", c)):
            r, resolved = f["per_step_ratio"], f"{f['per_step_pairs_resolved']} of {o['pairs']} pairs"
            lines.append(
                f"  trainer / bare, per step, paired ({clock}): "
                + (
                    f"{_ratio_text(r)} over {resolved}   goal <= {goal:.2f}: {_verdict(r['median'], goal, True)}"
                    if r
                    else f"unmeasured: no pair timed the extra step above the noise   goal <= {goal:.2f}"
                )
            )
        for clock, f in (("wall clock", w), ("CPU time", c)):
            lines.append(
                f"  trainer / bare, whole {long}-step runs with the final checkpoint ({clock}): "
                f"{_ratio_text(f['whole_run_ratio'])}"
            )
    if out.get("stages"):
        lines += [
            "",
            f"per stage on `tiny`, batches from the latent cache through CacheSource ({out['stage_steps']} steps):",
        ]
        for name, r in out["stages"].items():
            lines.append(
                f"  {name:12s} {1000 * r['step_s']:8.1f} ms/step  {r['samples_per_s']:7.1f} samples/s  "
                f"data wait {100 * r['data_wait_frac']:5.2f} %   goal <= {100 * GOAL_DATA_WAIT:.0f} %: "
                f"{_verdict(r['data_wait_frac'], GOAL_DATA_WAIT, True)}"
            )
    return "\n".join(lines)


def _pct(s: dict) -> str:
    return f"{100 * s['median']:.1f} % (IQR {100 * s['q1']:.1f}-{100 * s['q3']:.1f})"


def main(argv: list[str] | None = None) -> int:
    from base.timing import MIN_PAIRS

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", default="tiny,small", help="stage-3 configs, comma-separated (tiny, small)")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--pairs", type=int, default=MIN_PAIRS, help="timed paired rounds per section")
    parser.add_argument("--warmup", type=int, default=3, help="untimed rounds before them")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--overhead-steps", default="5,25", help="N1,N2: the two run lengths of section 2")
    parser.add_argument("--stage-steps", type=int, default=10, help="timed steps per stage in section 3")
    parser.add_argument("--cache", type=Path, default=None, help="an existing tiny latent cache for sections 2-3")
    parser.add_argument("--no-cache", action="store_true", help="skip sections 2 and 3")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    configs = [c for c in args.configs.split(",") if c]
    bad = [c for c in configs if c not in ("tiny", "small")]
    if bad:
        parser.error(f"--configs: unknown config {bad[0]!r} (use tiny, small)")
    try:
        short, long = (int(x) for x in args.overhead_steps.split(","))
    except ValueError:
        parser.error(f"--overhead-steps: want N1,N2, got {args.overhead_steps!r}")
    if not 0 < short < long:
        parser.error(f"--overhead-steps: want 0 < N1 < N2, got {short},{long}")

    import torch

    from model.latency import cpu_name

    torch.set_num_threads(args.threads)
    out: dict = {
        "batch": args.batch,
        "pairs": args.pairs,
        "warmup": args.warmup,
        "threads": args.threads,
        "torch": torch.__version__,
        "cpu": cpu_name(),
        "command": " ".join(["python -m ops.bench.bench_training", *(sys.argv[1:] if argv is None else argv)]),
        "stage3": [stage3(c, args.batch, args.pairs, args.warmup) for c in configs],
    }
    if not args.no_cache:
        with tempfile.TemporaryDirectory() as tmp:
            cache = args.cache or make_cache(Path(tmp))
            out["overhead"] = overhead(cache, args.batch, (short, long), args.pairs, args.warmup)
            out["stage_steps"] = args.stage_steps
            out["stages"] = per_stage(cache, args.batch, args.stage_steps)
    print(json.dumps(out, indent=2) if args.json else report(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
