"""The planning of evaluation scenes: which scenes, in which batches, and their plans.

Scenes are the metric cache's, sorted by (log, time) and linked to the frame 0.5 s
before; their model inputs are latent-cache rows joined by scene token.  They are cut
into global batches, numbered across rounds; rank r plans batches r, r + W, ... and the
plans are summed across ranks, so every rank holds every plan and nothing depends on the
rank count.  A batch's noise is drawn from (seed, batch[, draw]), the same for every
video-step count, so the plans of one scene at different counts are paired.  With warm
starts a scene starts from its previous frame's plan, so scenes are planned in waves.
With a temporal ensemble a plan is blended, after planning, with the previous frame's.
The ego-status MLP plans the same batches, without noise.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from base.device import autocast
from base.errors import UserError
from base.seeds import derive_seed
from drive.pdm.metric_cache import latent_rows
from drive.report.score import link_previous
from model import batch_spec
from model.sampler import sample
from model.warm_start import WarmStart, shift_plan

# What BrainWAM reads of a latent-cache sample when it plans.
PLAN_KEYS = ("video_latents", "images", "instruction", "text_features", "ego_history", "ego_status")


def select_scenes(metric, latent, split: str, max_scenes: int):
    """Evaluation scenes (linked to their predecessors) and their latent-cache rows."""
    tokens = metric.tokens if split == "all" else metric.tokens_of(split)
    if not tokens:
        raise UserError(f"metric cache {metric.path}: no scenes in split {split!r}")
    rows = latent_rows(metric, latent, tokens)
    entries = [(t, metric.entry(t)["log"], metric.entry(t)["timestamp_ns"] / 1e9) for t in tokens]
    scenes = link_previous(entries)
    if max_scenes > 0:
        scenes = scenes[:max_scenes]
    kept = {s.token for s in scenes}
    scenes = [s if s.previous in kept else replace(s, previous=None) for s in scenes]
    return scenes, [rows[s.token] for s in scenes]


def check_layout(latent, cfg) -> None:
    """The latent cache's sample shapes must be the model config's."""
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


def owned_positions(rounds, rank: int, world_size: int) -> list[int]:
    """The scene positions of the batches rank `rank` plans (and scores)."""
    flat = [idx for groups in rounds for idx in groups]
    return [i for b, idx in enumerate(flat) if b % world_size == rank for i in idx]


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
                batch = latent.gather(torch.tensor([rows[i] for i in idx]), PLAN_KEYS)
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
    plans = np.asarray(plans, dtype=np.float64)
    if len(plans) == 1:
        return plans[0]
    out = plans.mean(axis=0)
    heading = plans[..., 2]
    out[..., 2] = np.arctan2(np.sin(heading).mean(axis=0), np.cos(heading).mean(axis=0))
    return out


def blend_plans(current: np.ndarray, other: np.ndarray, weight: float) -> np.ndarray:
    """(1 - weight) current + weight other, for plans [..., H, 3]: x and y linearly, the
    heading as the direction of the weighted unit vectors (as `mean_plan`)."""
    out = (1.0 - weight) * current + weight * other
    a, b = current[..., 2], other[..., 2]
    out[..., 2] = np.arctan2(
        (1.0 - weight) * np.sin(a) + weight * np.sin(b), (1.0 - weight) * np.cos(a) + weight * np.cos(b)
    )
    return out


def ensemble_previous(plans: np.ndarray, scenes, previous_poses: np.ndarray, weight: float) -> np.ndarray:
    """Temporal ensembling one frame back: each scene's plans [N, K, H, 3] blended with
    its previous frame's own plans (not their blends), moved into the scene's frame and one
    waypoint on (`shift_plan`), `weight` on the previous.  A scene whose previous frame was
    not planned keeps its plan.  `previous_poses` [N, 3]: each scene's previous ego pose in
    its own frame, the last row of its `ego_history`."""
    index = {s.token: i for i, s in enumerate(scenes)}
    out = np.array(plans, dtype=np.float64)
    have = [i for i, s in enumerate(scenes) if s.previous in index]
    if weight == 0 or not have:
        return out
    before = [index[scenes[i].previous] for i in have]
    pose = torch.as_tensor(previous_poses[have], dtype=torch.float64)
    for j in range(plans.shape[1]):  # each video-step count
        moved = shift_plan(torch.as_tensor(plans[before, j], dtype=torch.float64), pose).numpy()
        out[have, j] = blend_plans(out[have, j], moved, weight)
    return out


def plan_draws(net, batch, *, video_steps, action_steps, cache, seeds, zero_noise, warm_start, device, dtype):
    """One batch's plans [B, H, 3] at one video-step count: one plan per seed in `seeds`
    (each a fresh generator), averaged by `mean_plan`; with `zero_noise` a single plan
    from the prior's mean."""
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
