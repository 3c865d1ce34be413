"""The steps of an `eval_async` run on one rank: open its inputs, plan and score every
method on the rank's batches, time each phase, and the facts its report records.

A step that can fail on one rank raises on every rank together (`Ranks.raise_together`),
so no rank is left waiting in a sum the others never reach.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from base.device import pick_device
from base.errors import UserError
from drive.cache.store import LatentCache
from drive.pdm.metric_cache import MetricCache
from drive.report.score import BASELINES, EGO_MLP, score_scenes
from drive.report.summary import json_safe
from model.persist import BRAINWAM, load_model, read_model_json
from model.persist import EGO_MLP as MLP_NETWORK
from pipeline.program import StageContext
from tasks.planning import (
    check_ego_layout,
    check_layout,
    ensemble_previous,
    plan_batches,
    plan_ego_mlp,
    plan_scenes,
    select_scenes,
)


@dataclass(frozen=True)
class EvalInputs:
    """The opened inputs of an evaluation and the scenes it plans, in batches."""

    device: Any
    meta: dict  # the model's model.json
    net: Any
    metric: MetricCache
    latent: LatentCache
    ego: Any  # the ego-status MLP, or None without input `ego_mlp`
    scenes: list
    rows: list[int]  # each scene's latent-cache row
    rounds: list[list[list[int]]]  # plan_batches


def open_inputs(ctx: StageContext, ranks) -> EvalInputs:
    """The model, both caches and the optional MLP, checked against each other, and the
    scenes to plan; an input one rank refuses stops every rank."""
    opened, error = None, None
    try:
        opened = _open(ctx)
    except UserError as exc:
        error = exc
    ranks.raise_together(error, "eval_async")
    return opened


def _open(ctx: StageContext) -> EvalInputs:
    p = ctx.params
    device = pick_device(p["device"], ctx.local_rank, "eval_async.device")
    meta = read_model_json(ctx.inputs["model"].path, BRAINWAM)
    net = load_model(ctx.inputs["model"].path, device=device, network=BRAINWAM)
    metric = MetricCache(ctx.inputs["metric_cache"].path)
    latent = LatentCache.open(ctx.inputs["latent_cache"].path)
    check_layout(latent, net.cfg)
    ego = None
    if "ego_mlp" in ctx.inputs:
        ego = load_model(ctx.inputs["ego_mlp"].path, device=device, network=MLP_NETWORK)
        check_ego_layout(latent, ego.cfg, net.cfg, f"eval_async.inputs.ego_mlp ({ctx.inputs['ego_mlp'].path})")
    scenes, rows = select_scenes(metric, latent, p["split"], p["max_scenes"])
    rounds = plan_batches(scenes, p["batch_size"], p["warm_start_steps"] > 0)
    return EvalInputs(device, meta, net, metric, latent, ego, scenes, rows, rounds)


def plan_methods(run: EvalInputs, ctx: StageContext, ranks, ks: list[int], progress):
    """BrainWAM's plans [N, K, H, 3] at each video-step count in `ks` (blended with the
    previous frame's by `temporal_ensemble`), and the other planners' (name -> plans
    [N, H, 3]): every scene's, on every rank."""
    p = ctx.params
    plans = plan_scenes(
        run.net,
        run.latent,
        run.scenes,
        run.rows,
        run.rounds,
        ctx.rank,
        ranks,
        ks,
        p["action_steps"],
        p["cache"],
        ctx.seed,
        run.device,
        p["dtype"],
        p["warm_start_steps"],
        progress=progress,
        noise=p["noise"],
        draws=p["draws"],
    )
    if p["temporal_ensemble"] > 0:
        poses = run.latent.gather(torch.tensor(run.rows), ("ego_history",))["ego_history"][:, -1]
        plans = ensemble_previous(plans, run.scenes, poses.double().numpy(), p["temporal_ensemble"])
    others = {}
    if run.ego is not None:
        others[EGO_MLP] = plan_ego_mlp(run.ego, run.latent, run.rows, run.rounds, ctx.rank, ranks, run.device)
    return plans, others


def methods_of(ks: list[int], others: dict) -> list:
    """The report's methods in row order: BrainWAM's, the other planners', the baselines."""
    return [("brainwam", k) for k in ks] + [(name, None) for name in others] + [(b, None) for b in BASELINES]


def score_methods(run: EvalInputs, ctx: StageContext, ranks, ks, methods, plans, others, positions, progress):
    """Scores [N, M, S] of every method on every scene, each scene scored by the rank that
    planned it (`positions`) and summed, so every rank holds all of them."""
    scores, error = None, None
    try:
        scores = score_scenes(
            run.metric,
            run.scenes,
            plans,
            ks,
            methods,
            positions,
            ctx.params["human_filter"],
            on_progress=progress,
            other_plans=others,
        )
    except UserError as exc:
        error = exc
    ranks.raise_together(error, "eval_async")
    return ranks.sum(scores)


class PhaseClock:
    """Passes a phase's progress calls on to the stage and keeps this rank's first and last
    call of each: the seconds the rank was busy in it, whatever it waited for after."""

    def __init__(self, progress) -> None:
        self._progress = progress
        self._marks: dict[str, list[float]] = {}  # phase -> first and last call

    def tracked(self, phase: str, unit: str):
        def report(done: int, total: int) -> None:
            now = time.perf_counter()
            self._marks.setdefault(phase, [now, now])[1] = now
            self._progress(done, total, unit)

        return report

    def busy_s(self, phase: str) -> float:
        first, last = self._marks.get(phase, (0.0, 0.0))
        return last - first

    def per_rank(self, ranks, rank: int, scenes: int) -> np.ndarray:
        """Every rank's (scenes, plan seconds, score seconds), on every rank."""
        own = np.zeros((ranks.world_size, 3))
        own[rank] = [scenes, self.busy_s("plan"), self.busy_s("score")]
        return ranks.sum(own)


def report_facts(ctx: StageContext, run: EvalInputs, ks: list[int]) -> dict:
    """What report.json records of the run: the model, the params that shape the plans and
    the scores, and the inputs.  Timings, ranks and threads are run records
    (run/summary.json), not results: the report's bytes must not depend on them."""
    p = ctx.params
    return {
        "config": run.meta["config"],
        "variant": run.meta["variant"],
        "action_steps": p["action_steps"],
        "video_steps": ks,
        "cache": p["cache"],
        "warm_start_steps": p["warm_start_steps"],
        "noise": p["noise"],
        "draws": p["draws"],
        "temporal_ensemble": p["temporal_ensemble"],
        "split": p["split"],
        "human_filter": p["human_filter"],
        "dtype": p["dtype"],
        "device": str(run.device),
        "seed": ctx.seed,
        "inputs": {
            k: {"id": a.id, "stage": a.stage, "kind": a.kind, "version": a.version} for k, a in ctx.inputs.items()
        },
    }


def run_summary(report: dict, scenes: int, seconds: dict, world_size: int, throughput: dict) -> dict:
    """The run's metrics (run/summary.json): its timings and throughput, and each report
    row's PDMS and EPDMS under the row's label."""
    summary = {
        "scenes": scenes,
        "seconds": seconds,
        "world_size": world_size,
        "torch_threads": torch.get_num_threads(),
        "throughput": throughput,
    }
    for row in report["rows"]:
        label = row["method"] if row["video_steps"] is None else f"{row['method']}@{row['video_steps']}"
        summary[f"{label}/pdms"] = row["pdms"]
        summary[f"{label}/epdms"] = row["epdms"]
    return json_safe(summary)
