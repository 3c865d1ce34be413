"""Stage `eval_async`: plan every metric-cached scene with asynchronous denoising, score it.

For each configured video-step count k (default 0, 1, 2, 3) the model plans with k video
steps and `action_steps` action steps (the video stream stops at step k and its features
are cached for the rest). Plans are scored with NAVSIM v1 (PDMS) and v2 (EPDMS) together
with the reference planners on the same scenes: constant velocity, the logged human
trajectory and PDM-Closed (and the ego-status MLP, given `ego_mlp`). A scene's model
inputs are latent-cache rows, joined to the metric cache by scene token.

Ranks plan and score batches of `batch_size` scenes in turn and sum the results; the
noise of a batch is drawn from (seed, batch index), the same for every k, so rows compare
paired plans and nothing depends on the rank count (tasks/planning.py).  With
`warm_start_steps`, a scene starts from its previous frame's plan, planned a wave before.
With `temporal_ensemble` w, each BrainWAM plan is (1 - w) itself + w the previous frame's
own plan seen from this frame (tasks/planning.py: `ensemble_previous`).

Artifact: report.json, tables.md, scenes.csv, scenes.json, plots/<token>.png.
"""

from __future__ import annotations

import time

from pipeline.program import Input, Param, Program, StageContext

NOISES = ("draw", "zero")

PROGRAM = Program(
    name="eval_async",
    show=("tables.md",),
    output_kind="report",
    inputs={
        "model": Input(("checkpoint", "model"), "a model artifact: model.json + model.safetensors"),
        "metric_cache": Input("metric-cache", "the PDM scorer's inputs per evaluation scene"),
        "latent_cache": Input("latent-cache", "the model inputs of the same scenes, by token"),
        "ego_mlp": Input(
            ("checkpoint", "model"),
            "an ego-status MLP (train_ego_mlp), scored as the method ego_status_mlp beside the baselines",
            optional=True,
        ),
    },
    params={
        "video_steps": Param(list, [0, 1, 2, 3], "video denoising steps to evaluate (each 0..action_steps)"),
        "action_steps": Param(int, 3, "action denoising steps"),
        "split": Param(str, "all", "metric-cache split to evaluate", choices=("all", "train", "val", "test")),
        "max_scenes": Param(int, 0, "evaluate the first N scenes in (log, time) order; 0: all"),
        "batch_size": Param(int, 8, "scenes per planning batch"),
        "cache": Param(bool, True, "reuse video and prefix features across action steps"),
        "warm_start_steps": Param(
            int,
            0,
            "action steps run from the previous frame's plan (moved 0.5 s on, "
            "re-noised; model/warm_start.py) where that frame was evaluated; "
            "0: every plan starts from noise",
        ),
        "noise": Param(
            str,
            "draw",
            "the plans' initial noise: draw (from (seed, batch, draw), the paper's sampling) or "
            "zero (the prior's mean: a deterministic plan)",
            choices=NOISES,
        ),
        "draws": Param(int, 1, "noise draws per plan; > 1: the plan is the mean of that many (noise = draw)"),
        "temporal_ensemble": Param(
            float,
            0.0,
            "weight in [0, 1) of the previous frame's own plan, moved into this frame and 0.5 s on, "
            "blended into each BrainWAM plan where that frame was evaluated (temporal ensembling, "
            "one frame back); 0: each plan alone, as the paper plans",
        ),
        "human_filter": Param(bool, True, "NAVSIM v2 human-penalty filter"),
        "plots": Param(int, 4, "BEV plots of this many sample scenes"),
        "device": Param(str, "auto", "auto (this rank's GPU if any), cpu or cuda", choices=("auto", "cpu", "cuda")),
        "dtype": Param(str, "float32", "autocast dtype for planning", choices=("float32", "bfloat16")),
    },
    doc="Asynchronous-denoising evaluation: PDMS/EPDMS tables, per-scene scores, baselines, BEV plots.",
)

# The samples it reads from `latent_cache` are those of the model it evaluates: the sample
# contract of the model artifact behind input `model` (checked at run time by
# `tasks.planning.check_layout`; for the built-in specs before any run by
# tests/layers/test_spec_contracts.py).
SAMPLES_FROM_INPUT = "model"


def _check_video_steps(values: list, action_steps: int) -> list[int]:
    from base.errors import UserError

    if action_steps < 1:
        raise UserError(f"eval_async.action_steps: must be >= 1, got {action_steps}")
    if not values:
        raise UserError("eval_async.video_steps: empty list")
    out = []
    for v in values:
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= action_steps:
            raise UserError(f"eval_async.video_steps: {v!r} is not an integer in 0..{action_steps} (action_steps)")
        if v in out:
            raise UserError(f"eval_async.video_steps: {v} given twice")
        out.append(v)
    return sorted(out)


def _check_sampling(noise: str, draws: int) -> None:
    from base.errors import UserError

    if noise not in NOISES:
        raise UserError(f"eval_async.noise: {noise!r} is not one of {list(NOISES)}")
    if isinstance(draws, bool) or not isinstance(draws, int) or draws < 1:
        raise UserError(f"eval_async.draws: must be an integer >= 1, got {draws!r}")
    if noise == "zero" and draws != 1:
        raise UserError(f"eval_async.draws: must be 1 with noise = 'zero' (every draw is the same plan), got {draws}")


def _check_params(p: dict) -> list[int]:
    """The video-step counts to evaluate, sorted, once every param is in range."""
    from base.errors import UserError

    ks = _check_video_steps(list(p["video_steps"]), p["action_steps"])
    if p["batch_size"] < 1:
        raise UserError(f"eval_async.batch_size: must be >= 1, got {p['batch_size']}")
    _check_sampling(p["noise"], p["draws"])
    if not 0 <= p["warm_start_steps"] < p["action_steps"]:
        raise UserError(
            f"eval_async.warm_start_steps: must be in 0..{p['action_steps'] - 1} "
            f"(below action_steps), got {p['warm_start_steps']}"
        )
    if not 0.0 <= p["temporal_ensemble"] < 1.0:  # a float already: the param is typed
        raise UserError(f"eval_async.temporal_ensemble: must be a number in [0, 1), got {p['temporal_ensemble']!r}")
    return ks


def main(ctx: StageContext) -> dict:
    from base.ranks import Ranks
    from drive.report.eval_report import throughput, write_report
    from tasks import evaluation
    from tasks.planning import owned_positions

    ks = _check_params(ctx.params)
    ranks = Ranks(ctx.world_size)
    t0 = time.perf_counter()
    run = evaluation.open_inputs(ctx, ranks)
    clock = evaluation.PhaseClock(ctx.progress)
    t_phase = time.perf_counter()
    plans, others = evaluation.plan_methods(run, ctx, ranks, ks, clock.tracked("plan", "batches"))
    t_plan = time.perf_counter() - t0
    t_plan_phase = time.perf_counter() - t_phase
    methods = evaluation.methods_of(ks, others)
    positions = owned_positions(run.rounds, ctx.rank, ctx.world_size)
    t1 = time.perf_counter()
    progress = clock.tracked("score", "scenes")
    scores = evaluation.score_methods(run, ctx, ranks, ks, methods, plans, others, positions, progress)
    t_score = time.perf_counter() - t1
    # Each rank's own scenes and busy seconds, for rank 0's per-rank throughput.
    own = clock.per_rank(ranks, ctx.rank, len(positions))
    if not ctx.is_rank0:
        return {}
    facts = evaluation.report_facts(ctx, run, ks)
    report = write_report(ctx.out_dir, run.metric, run.scenes, plans, scores, ks, methods, facts, ctx.params["plots"])
    n = len(run.scenes)
    ctx.log(f"{n} scenes, plan {t_plan:.1f} s, score {t_score:.1f} s")
    seconds = {"plan": t_plan, "score": t_score}
    return evaluation.run_summary(report, n, seconds, ctx.world_size, throughput(n, t_plan_phase, t_score, own))
