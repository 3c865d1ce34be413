"""Driving scores of a planner in training: PDMS and ADE/FDE on a fixed set of val scenes.

A training stage given a metric cache (`metric_cache` input) scores its model at every
validation point with `ValScorer`: a fixed set of val scenes (at most `score_scenes`,
spread evenly over the metric cache's val scenes sorted by (log, time)), each planned
from its latent-cache row with a fixed number of video and action steps and fixed noise
(a draw per batch, or the prior's mean with `zero_noise`, as eval_async's `noise`), and
scored with NAVSIM v1 (PDMS, `drive.pdm.SceneScorer`) and by its distance to the
human trajectory (the cached `target`): ADE, the mean over the waypoints, and FDE, at
the last one, both in metres.  Only val scenes are read, never test ones.  The planner
is any object with `plan(batch, video_steps=, action_steps=, generator=, zero_noise=)`.

Ranks: the chosen scenes are cut into planning batches of `BATCH`; rank r plans and
scores batches r, r + W, ...; the noise of batch b comes from (seed, b).  Per-scene
figures are summed over ranks (each scene has one owner, so the sum is exact) and
averaged in scene order on every rank: the figures do not depend on the number of ranks.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from base.errors import UserError

BATCH = 8  # scenes per planning batch, whatever the rank count
KEYS = ("video_latents", "images", "instruction", "text_features", "ego_history", "ego_status")


def spread(n: int, count: int) -> list[int]:
    """`count` positions spread evenly over 0..n-1 (all of them when count is 0 or >= n)."""
    if count <= 0 or count >= n:
        return list(range(n))
    if count == 1:
        return [0]
    return [round(i * (n - 1) / (count - 1)) for i in range(count)]


def select_val_scenes(metric, latent, count: int) -> tuple[list[str], list[int]]:
    """Tokens and latent-cache rows of the val scenes scored: `count` of the metric cache's
    val scenes (0: all) spread evenly over them in (log, time) order."""
    from drive.pdm.metric_cache import latent_rows

    tokens = metric.tokens_of("val")
    if not tokens:
        raise UserError(f"metric cache {metric.path}: no scenes in split 'val' (scoring during training reads them)")
    rows = latent_rows(metric, latent, tokens, "val scene")
    ordered = sorted(tokens, key=lambda t: (metric.entry(t)["log"], metric.entry(t)["timestamp_ns"], t))
    picked = [ordered[i] for i in spread(len(ordered), count)]
    return picked, [rows[t] for t in picked]


def trajectory_errors(plan, target) -> tuple[float, float]:
    """(ADE, FDE) in metres of a plan [L, 3] against the human's [L, 3] (x, y only)."""
    import numpy as np

    d = np.linalg.norm(np.asarray(plan, np.float64)[:, :2] - np.asarray(target, np.float64)[:, :2], axis=1)
    return float(d.mean()), float(d[-1])


class ValScorer:
    """PDMS (NAVSIM v1), ADE and FDE of a model's plans on a fixed set of val scenes."""

    def __init__(
        self,
        metric_path: Path | str,
        latent,
        *,
        scenes: int,
        video_steps: int,
        action_steps: int,
        zero_noise: bool = False,
        seed: int,
        rank: int,
        world_size: int,
    ):
        from drive.pdm.metric_cache import MetricCache

        self.metric = MetricCache(metric_path)
        self.latent = latent
        self.tokens, self.rows = select_val_scenes(self.metric, latent, scenes)
        self.video_steps, self.action_steps, self.zero_noise = video_steps, action_steps, zero_noise
        self.seed, self.rank, self.world_size = seed, rank, world_size
        self.batches = [list(range(i, min(i + BATCH, len(self.tokens)))) for i in range(0, len(self.tokens), BATCH)]
        self._scorers: dict[str, Any] = {}  # this rank's scenes: the scorer keeps what no plan changes

    @property
    def scenes(self) -> int:
        return len(self.tokens)

    def _scorer(self, token: str):
        from drive.pdm import SceneScorer

        if token not in self._scorers:
            self._scorers[token] = SceneScorer(self.metric.load(token))
        return self._scorers[token]

    def evaluate(self, net, device) -> dict[str, float]:
        """All ranks together: mean val_pdms, val_ade, val_fde over the scenes.  `net` plans
        (`net.plan(batch, video_steps=, action_steps=, generator=)`)."""
        import numpy as np
        import torch

        from base.ranks import Ranks
        from base.seeds import derive_seed

        ranks = Ranks(self.world_size)
        per_scene = np.zeros((len(self.tokens), 3))
        error = None
        try:
            for b, idx in enumerate(self.batches):
                if b % self.world_size != self.rank:
                    continue
                rows = torch.tensor([self.rows[i] for i in idx])
                batch = {k: v.to(device) for k, v in self.latent.gather(rows, KEYS).items()}
                target = self.latent.gather(rows, ("target",))["target"].double().numpy()
                gen = torch.Generator().manual_seed(derive_seed(self.seed, "val_score", b))
                out = net.plan(
                    batch,
                    video_steps=self.video_steps,
                    action_steps=self.action_steps,
                    generator=gen,
                    zero_noise=self.zero_noise,
                )
                plans = out["trajectory"].detach().double().cpu().numpy()
                for j, i in enumerate(idx):
                    scorer = self._scorer(self.tokens[i])
                    row = scorer.score_versions(scorer.simulate([plans[j]]), ("v1",))["v1"][0]
                    per_scene[i] = (row["pdms"], *trajectory_errors(plans[j], target[j]))
        except UserError as exc:
            error = exc
        ranks.raise_together(error, "val scoring")
        per_scene = ranks.sum(per_scene)
        pdms, ade, fde = (float(per_scene[:, c].mean()) for c in range(3))
        return {"val_pdms": pdms, "val_ade": ade, "val_fde": fde}
