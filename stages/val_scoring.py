"""Driving scores of a model in training: PDMS and ADE/FDE on val scenes, learning curves.

A training stage given a metric cache (`metric_cache` input) scores its model at every
validation point with `ValScorer`: a fixed set of val scenes (at most `score_scenes`,
spread evenly over the metric cache's val scenes sorted by (log, time)), each planned
from its latent-cache row with a fixed number of video and action steps and fixed noise
(a draw per batch, or the prior's mean with `zero_noise`, as eval_async's `noise`), and
scored with NAVSIM v1 (PDMS, `drive.pdm.SceneScorer`) and by its distance to the
human trajectory (the cached `target`): ADE, the mean over the waypoints, and FDE, at
the last one, both in metres.  Only val scenes are read, never test ones.

Ranks: the chosen scenes are cut into planning batches of `BATCH`; rank r plans and
scores batches r, r + W, ...; the noise of batch b comes from (seed, b).  Per-scene
figures are summed over ranks (each scene has one owner, so the sum is exact) and
averaged in scene order on every rank: the figures do not depend on the number of ranks.

`learning_table` and `write_learning_plot` turn a stage's validation records into the
markdown table its artifact shows (`learning.md`) and the plot beside its loss curves
(`run/learning_curve.png`).
"""

from __future__ import annotations

import io
import json
import math
from pathlib import Path
from typing import Any

from base.errors import UserError

BATCH = 8  # scenes per planning batch, whatever the rank count
KEYS = ("video_latents", "images", "instruction", "text_features", "ego_history", "ego_status")
LEARNING_TABLE = "learning.md"  # in out/: the artifact's table (brainwam shows it)
LEARNING_PLOT = "learning_curve.png"  # in out/run/, beside metrics.jsonl and tb/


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


# -- learning curves ------------------------------------------------------------------


def _cell(value, digits: int, scale: float = 1.0) -> str:
    if value is None or not math.isfinite(value):
        return "–"
    return f"{scale * value:.{digits}f}"


def learning_table(stage: str, records: list[dict], chosen: dict, scored_scenes: int | None) -> str:
    """Markdown: one row per validation (step, val loss, val PDMS, ADE, FDE), the exported
    one ticked.  `records` are val.jsonl records; `chosen` the trainer's selection."""
    from drive.report.markdown import markdown_table

    rule = {"val_pdms": "the best val PDMS; ties: the lower val loss", "val_loss": "the lowest val loss"}
    head = (
        f"## {stage}: validation curve\n\n"
        f"Exported: the weights after step {chosen['step']} ({rule.get(chosen['metric'], chosen['metric'])}).\n"
    )
    if scored_scenes:
        head += (
            f"Val PDMS (NAVSIM v1, x 100) and ADE/FDE (metres, to the human trajectory) over "
            f"{scored_scenes} val scenes.\n"
        )
    head += "\n"
    body = [
        [
            str(r["step"]),
            _cell(r.get("val_loss"), 4),
            _cell(r.get("val_pdms"), 1, 100.0),
            _cell(r.get("val_ade"), 3),
            _cell(r.get("val_fde"), 3),
            "✓" if r["step"] == chosen["step"] else "",
        ]
        for r in records
    ]
    return head + markdown_table(["step", "val loss", "val PDMS", "ADE (m)", "FDE (m)", "chosen"], body)


def write_learning_plot(path: Path, stage: str, records: list[dict], train: list[dict], chosen_step: int) -> None:
    """A PNG of the learning curves: train and val loss (log scale), and, when scored, val
    PDMS and ADE/FDE against the step; the exported step marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from artifacts.atomic import write_bytes

    scored = any(r.get("val_pdms") is not None for r in records)
    fig, axes = plt.subplots(1, 3 if scored else 1, figsize=(13 if scored else 5, 3.6), squeeze=False)
    axes = axes[0]
    steps = [r["step"] for r in records]
    ax = axes[0]
    if train:
        ax.plot([r["step"] for r in train], [r["loss"] for r in train], color="0.7", lw=0.8, label="train loss")
    ax.plot(steps, [r["val_loss"] for r in records], "o-", color="C0", label="val loss")
    ax.set_yscale("log")
    ax.set_ylabel("loss")
    if scored:
        axes[1].plot(steps, [100.0 * r["val_pdms"] for r in records], "o-", color="C2", label="val PDMS")
        axes[1].set_ylabel("PDMS (NAVSIM v1)")
        axes[2].plot(steps, [r["val_ade"] for r in records], "o-", color="C1", label="ADE")
        axes[2].plot(steps, [r["val_fde"] for r in records], "s--", color="C3", label="FDE")
        axes[2].set_ylabel("metres")
    for a in axes:
        a.axvline(chosen_step, color="k", ls=":", lw=1, label=f"exported (step {chosen_step})")
        a.set_xlabel("step")
        a.legend(fontsize=7)
        a.grid(alpha=0.3)
    fig.suptitle(f"{stage}: learning curves", fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    write_bytes(Path(path), buf.getvalue())


def train_records(run_dir: Path) -> list[dict]:
    """The train-loss records of run/metrics.jsonl ({"step", "loss"} each)."""
    path = Path(run_dir) / "metrics.jsonl"
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        if line.strip():
            rec = json.loads(line)
            if isinstance(rec.get("loss"), (int, float)):
                out.append({"step": rec["step"], "loss": rec["loss"]})
    return out
