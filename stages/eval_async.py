"""Stage `eval_async`: plan every metric-cached scene with asynchronous denoising, score it.

For each configured video-step count k (default 0, 1, 2, 3) the model plans with k video
steps and `action_steps` action steps (the video stream stops at step k and its features
are cached for the rest). Plans are scored with NAVSIM v1 (PDMS) and v2 (EPDMS) together
with the reference planners on the same scenes: constant velocity, the logged human
trajectory and PDM-Closed. The model inputs of a scene come from the latent cache, joined
to the metric cache by scene token.

Ranks: the scenes, sorted by (log, time), are cut into global batches of `batch_size`;
rank r plans and scores batches r, r + W, ... Plans are summed across ranks (each scene
is owned by one rank) so that EC can pair a scene with its predecessor on another rank;
scores are summed the same way and rank 0 writes the report. The noise of a batch is
drawn from (seed, batch index), the same for every k, so the rows compare paired plans
and the result does not depend on the number of ranks.  With `warm_start_steps`, a scene
starts from its previous frame's plan, so scenes are planned in waves (every scene's
previous frame in the wave before), batched within a wave, and plans are summed after
each wave.

Artifact: report.json, tables.md, scenes.csv, scenes.json, plots/<token>.png.
"""

from __future__ import annotations

import time

from base.seeds import derive_seed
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
        "human_filter": Param(bool, True, "NAVSIM v2 human-penalty filter"),
        "plots": Param(int, 4, "BEV plots of this many sample scenes"),
        "device": Param(str, "auto", "auto (this rank's GPU if any), cpu or cuda", choices=("auto", "cpu", "cuda")),
        "dtype": Param(str, "float32", "autocast dtype for planning", choices=("float32", "bfloat16")),
    },
    doc="Asynchronous-denoising evaluation: PDMS/EPDMS tables, per-scene scores, baselines, BEV plots.",
)

# The samples it reads from `latent_cache` are those of the model it evaluates: the sample
# contract of the model artifact behind input `model` (checked at run time by `check_layout`;
# for the built-in specs before any run by tests/layers/test_spec_contracts.py).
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


def select_scenes(metric, latent, split: str, max_scenes: int):
    """Evaluation scenes (linked to their predecessors) and their latent-cache rows."""
    from base.errors import UserError
    from drive.pdm.metric_cache import latent_rows
    from drive.report.score import link_previous

    tokens = metric.tokens if split == "all" else metric.tokens_of(split)
    if not tokens:
        raise UserError(f"metric cache {metric.path}: no scenes in split {split!r}")
    rows = latent_rows(metric, latent, tokens)
    entries = [(t, metric.entry(t)["log"], metric.entry(t)["timestamp_ns"] / 1e9) for t in tokens]
    scenes = link_previous(entries)
    if max_scenes > 0:
        scenes = scenes[:max_scenes]
    kept = {s.token for s in scenes}
    from dataclasses import replace

    scenes = [s if s.previous in kept else replace(s, previous=None) for s in scenes]
    return scenes, [rows[s.token] for s in scenes]


def check_layout(latent, cfg) -> None:
    """The latent cache's sample shapes must be the model config's."""
    from base.errors import UserError
    from model import batch_spec

    for key, (shape, dtype) in batch_spec(cfg).shapes().items():
        arr = latent.arrays.get(key)
        if arr is None:
            raise UserError(f"latent cache {latent.path}: no key {key!r}")
        if tuple(arr.shape[1:]) != shape or arr.dtype != dtype:
            raise UserError(
                f"latent cache {latent.path}: key {key!r} is {arr.dtype} {list(arr.shape[1:])}, "
                f"model config {cfg.name} wants {dtype} {list(shape)}"
            )


def batches(n: int, size: int) -> list[range]:
    return [range(i, min(i + size, n)) for i in range(0, n, size)]


def waves(scenes) -> list[list[int]]:
    """Scene positions by depth in their chain of predecessors: every scene's previous
    frame is in the wave before its own, so a wave can be planned once the last is."""
    depth: dict[str, int] = {}
    out: list[list[int]] = []
    for i, s in enumerate(scenes):
        d = depth[s.previous] + 1 if s.previous in depth else 0
        depth[s.token] = d
        if d == len(out):
            out.append([])
        out[d].append(i)
    return out


def plan_batches(scenes, batch_size: int, warm: bool) -> list[list[list[int]]]:
    """Batches of scene positions, in rounds planned one after the other: one round of
    consecutive scenes without warm starts, else one round per wave.  The same for any
    number of ranks."""
    if not warm:
        return [[list(r) for r in batches(len(scenes), batch_size)]]
    return [[wave[i : i + batch_size] for i in range(0, len(wave), batch_size)] for wave in waves(scenes)]


def plan_scenes(
    net,
    latent,
    scenes,
    rows: list[int],
    rounds: list[list[list[int]]],
    rank: int,
    ranks,
    ks: list[int],
    action_steps: int,
    cache: bool,
    seed: int,
    device,
    dtype: str,
    warm_steps: int = 0,
    progress=lambda done, total: None,
    noise: str = "draw",
    draws: int = 1,
):
    """Plans [N, K, 8, 3] of every scene, each batch planned by one rank.  Batches are
    numbered across rounds; batch b's noise is drawn from (seed, b), the same for every k
    (with `draws` > 1, draw d's from (seed, b, d), and the plan is their mean; with
    `noise = "zero"` nothing is drawn).  With warm starts, a scene whose previous frame was
    planned starts from that plan."""
    import numpy as np
    import torch

    from base.errors import UserError
    from model.warm_start import WarmStart, shift_plan

    keys = ("video_latents", "images", "instruction", "text_features", "ego_history", "ego_status")
    index = {s.token: i for i, s in enumerate(scenes)}
    plans = np.zeros((len(rows), len(ks), net.cfg.horizon, net.cfg.data.pose_dim))
    mine = sum(1 for b in range(sum(len(groups) for groups in rounds)) if b % ranks.world_size == rank)
    done = 0
    progress(0, mine)  # starts the phase's clock before the first batch
    b = 0
    for groups in rounds:
        part, error = np.zeros_like(plans), None
        try:
            for g, idx in enumerate(groups):
                if (b + g) % ranks.world_size != rank:
                    continue
                batch = latent.gather(torch.tensor([rows[i] for i in idx]), keys)
                batch = {k: v.to(device) for k, v in batch.items()}
                prev = [index.get(scenes[i].previous, -1) for i in idx]
                for j, k in enumerate(ks):
                    start = None
                    if warm_steps and any(p >= 0 for p in prev):
                        before = torch.as_tensor(plans[[max(p, 0) for p in prev], j], dtype=torch.float32)
                        start = WarmStart(
                            shift_plan(before.to(device), batch["ego_history"][:, -1].float()),
                            torch.tensor([p >= 0 for p in prev], device=device),
                            warm_steps,
                        )
                    part[idx, j] = plan_draws(
                        net,
                        batch,
                        video_steps=k,
                        action_steps=action_steps,
                        cache=cache,
                        seeds=[draw_seed(seed, b + g, d) for d in range(draws if noise == "draw" else 1)],
                        zero_noise=noise == "zero",
                        warm_start=start,
                        device=device,
                        dtype=dtype,
                    )
                done += 1
                progress(done, mine)
        except UserError as exc:
            error = exc
        ranks.raise_together(error, "eval_async")
        plans += ranks.sum(part)  # every rank holds every plan of this round before the next
        b += len(groups)
    return plans


def _check_sampling(noise: str, draws: int) -> None:
    from base.errors import UserError

    if noise not in NOISES:
        raise UserError(f"eval_async.noise: {noise!r} is not one of {list(NOISES)}")
    if isinstance(draws, bool) or not isinstance(draws, int) or draws < 1:
        raise UserError(f"eval_async.draws: must be an integer >= 1, got {draws!r}")
    if noise == "zero" and draws != 1:
        raise UserError(f"eval_async.draws: must be 1 with noise = 'zero' (every draw is the same plan), got {draws}")


def draw_seed(seed: int, batch: int, draw: int) -> int:
    """The generator seed of noise draw `draw` of planning batch `batch`: a function of
    (seed, batch, draw) alone, so plans do not depend on the rank count.  Draw 0 is the
    stream a single-draw evaluation has always used."""
    if draw == 0:
        return derive_seed(seed, "eval_async", batch)
    return derive_seed(seed, "eval_async", batch, draw)


def mean_plan(plans):
    """The mean of plans [D, B, H, 3]: x and y averaged, heading as the direction of the
    mean unit vector (an arithmetic mean of angles breaks where they wrap at +-pi).  One
    plan is returned as it is."""
    import numpy as np

    plans = np.asarray(plans, dtype=np.float64)
    if len(plans) == 1:
        return plans[0]
    out = plans.mean(axis=0)
    heading = plans[..., 2]
    out[..., 2] = np.arctan2(np.sin(heading).mean(axis=0), np.cos(heading).mean(axis=0))
    return out


def plan_draws(net, batch, *, video_steps, action_steps, cache, seeds, zero_noise, warm_start, device, dtype):
    """One batch's plans [B, H, 3] at one video-step count: one plan per seed in `seeds`
    (each a fresh generator), averaged by `mean_plan`; with `zero_noise` a single plan
    from the prior's mean."""
    import torch

    from base.device import autocast
    from model.sampler import sample

    out = []
    for s in seeds:
        gen = torch.Generator().manual_seed(s)
        with autocast(device, dtype):
            # `net.plan` is this call; the sampler itself takes `zero_noise`.
            traj = sample(
                net,
                batch,
                video_steps=video_steps,
                action_steps=action_steps,
                cache=cache,
                generator=gen,
                warm_start=warm_start,
                zero_noise=zero_noise,
            )
        out.append(traj["trajectory"].float().cpu().numpy())
    return mean_plan(out)


def plan_ego_mlp(net, latent, rows: list[int], rounds, rank: int, ranks, device):
    """The ego-status MLP's plans [N, H, 3] of every scene (deterministic: no noise), in the
    BrainWAM run's batches so a plan does not depend on the rank count; each batch is
    planned by one rank and the plans are summed, so every rank holds all of them."""
    import numpy as np
    import torch

    from base.errors import UserError

    flat = [idx for groups in rounds for idx in groups]
    out = np.zeros((len(rows), net.cfg.horizon, net.cfg.pose_dim))
    error = None
    try:
        for b, idx in enumerate(flat):
            if b % ranks.world_size != rank:
                continue
            batch = latent.gather(torch.tensor([rows[i] for i in idx]), ("ego_history", "ego_status"))
            batch = {k: v.to(device) for k, v in batch.items()}
            out[idx] = net.plan(batch)["trajectory"].float().cpu().numpy()
    except UserError as exc:
        error = exc
    ranks.raise_together(error, "eval_async")
    return ranks.sum(out)


def check_ego_layout(latent, ego_cfg, cfg, where: str) -> None:
    """The MLP must read the cache's ego keys and plan the poses the scorer takes."""
    from base.errors import UserError

    status, history = latent.arrays["ego_status"], latent.arrays["ego_history"]
    want = {
        "ego_status": (ego_cfg.status_dim,),
        "ego_history": (ego_cfg.history_len, ego_cfg.pose_dim),
    }
    for key, arr in (("ego_status", status), ("ego_history", history)):
        if tuple(arr.shape[1:]) != want[key]:
            raise UserError(
                f"{where}: the MLP reads {key} as {list(want[key])}, latent cache {latent.path} has {list(arr.shape[1:])}"
            )
    if (ego_cfg.horizon, ego_cfg.pose_dim) != (cfg.horizon, cfg.data.pose_dim):
        raise UserError(
            f"{where}: the MLP plans {ego_cfg.horizon} x {ego_cfg.pose_dim} poses, "
            f"the model {cfg.horizon} x {cfg.data.pose_dim}"
        )


def pick_plot_scenes(n: int, count: int) -> list[int]:
    """`count` scene positions spread evenly over the evaluated scenes."""
    if count <= 0 or n == 0:
        return []
    if count >= n:
        return list(range(n))
    return sorted({round(i * (n - 1) / (count - 1)) for i in range(count)}) if count > 1 else [0]


def write_report(ctx: StageContext, metric, scenes, plans, scores, ks, methods, facts: dict) -> dict:
    """report.json, tables.md, scenes.csv/json and the plots, from scores [N, M, S] (NaN
    where a method had no plan).  NAVSIM's filter is judged on the report's own
    constant-velocity and human rows; events come from the metric cache when it has them."""
    import numpy as np

    from artifacts.atomic import write_json, write_text
    from drive.report.bev import write_scene_plot
    from drive.report.metrics import SCORE_KEYS
    from drive.report.scenes import scene_records, write_scene_tables
    from drive.report.score import baseline_plans, method_label
    from drive.report.summary import REPORT_JSON, build_report, scene_filter
    from drive.report.tables import paper_tables

    out = ctx.out_dir
    per_method: dict = {}
    for m, method in enumerate(methods):
        vals = np.asarray(scores[:, m], dtype=np.float64)
        if not np.isnan(vals).all():  # a method with no plan anywhere has no row
            per_method[method] = vals
    navsim = scene_filter(per_method, len(scenes))
    events = [metric.events(s.token) for s in scenes] if metric.events_tagged else None
    records = []
    for method, vals in per_method.items():
        for i, s in enumerate(scenes):
            if np.isnan(vals[i]).all():
                continue  # the method had no plan here (no human future)
            records.append(
                {
                    "token": s.token,
                    "log": s.log,
                    "timestamp_s": s.timestamp_s,
                    "method": method[0],
                    "video_steps": method[1],
                    "navsim_filter": bool(navsim.keep[i]),
                    "filter_reason": navsim.reasons[i],
                    "stratum": metric.stratum(s.token),
                    "events": list(events[i]) if events is not None else [],
                    **dict(zip(SCORE_KEYS, map(float, vals[i]))),
                }
            )
    report = build_report(per_method, len(scenes), facts, navsim=navsim, events=events)
    write_json(out / REPORT_JSON, report)
    tables = paper_tables(report)
    write_text(out / "tables.md", tables)
    write_scene_tables(out, scene_records(records))
    plotted = []
    for i in pick_plot_scenes(len(scenes), ctx.params["plots"]):
        s = scenes[i]
        inputs = metric.load(s.token)
        base = baseline_plans(inputs)
        shown = {name: base[(name, None)] for name in ("human", "constant_velocity") if (name, None) in base}
        for j, k in enumerate(ks):
            shown[method_label(("brainwam", k))] = plans[i, j]
        try:
            front = metric.front_jpeg(s.token)
        except (OSError, KeyError):
            front = None
        b = methods.index(("brainwam", ks[-1]))
        title = f"{s.token}  PDMS@{ks[-1]} {100 * scores[i, b, 0]:.1f}  EPDMS@{ks[-1]} {100 * scores[i, b, 1]:.1f}"
        write_scene_plot(out / "plots" / f"{s.token}.png", inputs, shown, front, title)
        plotted.append(s.token)
    report["plots"] = plotted
    write_json(out / REPORT_JSON, report)
    print(tables, flush=True)
    return report


def _rate(items: float, seconds: float) -> float:
    return round(items / seconds, 3) if seconds > 0 else 0.0


def throughput(scenes: int, plan_s: float, score_s: float, per_rank) -> dict:
    """Scenes per second of planning and of scoring: the stage's (every scene over the
    phase's wall time on rank 0) and each rank's (its scenes over its own busy time);
    `per_rank` rows are (scenes, plan seconds, score seconds)."""
    return {
        "plan_scenes_per_s": _rate(scenes, plan_s),
        "score_scenes_per_s": _rate(scenes, score_s),
        "plan_s": round(plan_s, 6),
        "score_s": round(score_s, 6),
        "per_rank": [
            {
                "rank": r,
                "scenes": int(n),
                "plan_s": round(float(tp), 6),
                "score_s": round(float(ts), 6),
                "plan_scenes_per_s": _rate(n, tp),
                "score_scenes_per_s": _rate(n, ts),
            }
            for r, (n, tp, ts) in enumerate(per_rank)
        ],
    }


def main(ctx: StageContext) -> dict:
    import numpy as np
    import torch

    from base.device import pick_device
    from base.errors import UserError
    from base.ranks import Ranks
    from drive.cache.store import LatentCache
    from drive.pdm.metric_cache import MetricCache
    from drive.report.score import BASELINES, EGO_MLP, score_scenes
    from drive.report.summary import json_safe
    from model.persist import BRAINWAM, load_model, read_model_json
    from model.persist import EGO_MLP as MLP_NETWORK

    p = ctx.params
    ks = _check_video_steps(list(p["video_steps"]), p["action_steps"])
    if p["batch_size"] < 1:
        raise UserError(f"eval_async.batch_size: must be >= 1, got {p['batch_size']}")
    _check_sampling(p["noise"], p["draws"])
    if not 0 <= p["warm_start_steps"] < p["action_steps"]:
        raise UserError(
            f"eval_async.warm_start_steps: must be in 0..{p['action_steps'] - 1} "
            f"(below action_steps), got {p['warm_start_steps']}"
        )
    ranks = Ranks(ctx.world_size)
    error: UserError | None = None
    t0 = time.perf_counter()
    plans = None
    try:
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
    except UserError as exc:
        error = exc
    ranks.raise_together(error, "eval_async")
    marks: dict[str, list[float]] = {}  # phase -> this rank's first and last progress call

    def tracked(phase: str, unit: str):
        def report(done: int, total: int) -> None:
            now = time.perf_counter()
            marks.setdefault(phase, [now, now])[1] = now
            ctx.progress(done, total, unit)

        return report

    t_phase = time.perf_counter()
    plans = plan_scenes(
        net,
        latent,
        scenes,
        rows,
        rounds,
        ctx.rank,
        ranks,
        ks,
        p["action_steps"],
        p["cache"],
        ctx.seed,
        device,
        p["dtype"],
        p["warm_start_steps"],
        progress=tracked("plan", "batches"),
        noise=p["noise"],
        draws=p["draws"],
    )
    others = {}
    if ego is not None:
        others[EGO_MLP] = plan_ego_mlp(ego, latent, rows, rounds, ctx.rank, ranks, device)
    t_plan = time.perf_counter() - t0
    t_plan_phase = time.perf_counter() - t_phase
    methods = [("brainwam", k) for k in ks] + [(name, None) for name in others] + [(b, None) for b in BASELINES]
    flat = [idx for groups in rounds for idx in groups]
    positions = [i for b, idx in enumerate(flat) if b % ctx.world_size == ctx.rank for i in idx]
    t1 = time.perf_counter()
    try:
        scores = score_scenes(
            metric,
            scenes,
            plans,
            ks,
            methods,
            positions,
            p["human_filter"],
            on_progress=tracked("score", "scenes"),
            other_plans=others,
        )
    except UserError as exc:
        error = exc
    ranks.raise_together(error, "eval_async")
    scores = ranks.sum(scores)
    t_score = time.perf_counter() - t1
    # Each rank's own scenes and busy seconds per phase (first to last progress call),
    # gathered for rank 0: per-rank throughput, beside the stage's over its wall time.
    own = np.zeros((ctx.world_size, 3))
    own[ctx.rank] = [len(positions), *(marks[k][1] - marks[k][0] if k in marks else 0.0 for k in ("plan", "score"))]
    own = ranks.sum(own)
    if not ctx.is_rank0:
        return {}
    facts = {
        "config": meta["config"],
        "variant": meta["variant"],
        "action_steps": p["action_steps"],
        "video_steps": ks,
        "cache": p["cache"],
        "warm_start_steps": p["warm_start_steps"],
        "noise": p["noise"],
        "draws": p["draws"],
        "split": p["split"],
        "human_filter": p["human_filter"],
        "dtype": p["dtype"],
        "device": str(device),
        "seed": ctx.seed,
        "inputs": {
            k: {"id": a.id, "stage": a.stage, "kind": a.kind, "version": a.version} for k, a in ctx.inputs.items()
        },
    }
    # Timings, ranks and threads are run records (run/summary.json), not results: the
    # report's bytes — and so everything downstream — must not depend on them.
    report = write_report(ctx, metric, scenes, plans, scores, ks, methods, facts)
    ctx.log(f"{len(scenes)} scenes, plan {t_plan:.1f} s, score {t_score:.1f} s")
    summary = {
        "scenes": len(scenes),
        "seconds": {"plan": t_plan, "score": t_score},
        "world_size": ctx.world_size,
        "torch_threads": torch.get_num_threads(),
        "throughput": throughput(len(scenes), t_plan_phase, t_score, own),
    }
    for row in report["rows"]:
        label = row["method"] if row["video_steps"] is None else f"{row['method']}@{row['video_steps']}"
        summary[f"{label}/pdms"] = row["pdms"]
        summary[f"{label}/epdms"] = row["epdms"]
    return json_safe(summary)
