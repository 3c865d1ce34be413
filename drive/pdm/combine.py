"""Turning sub-metrics into PDMS (v1.1) and EPDMS (v2), and scenes into a mean.

v1.1: PDMS  = NC * DAC * (5 TTC + 5 EP + 2 C) / 12
v2:   EPDMS = NC * DAC * DDC * TLC * (5 EP + 5 TTC + 2 LK + 2 HC + 2 EC) / 16,
      EC = NaN (no earlier frame) drops its weight: denominator 14.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

import numpy as np

from base.errors import UserError

V1_MULTIPLIERS = ("nc", "dac")
V1_WEIGHTS = {"ttc": 5.0, "ep": 5.0, "c": 2.0}
V2_MULTIPLIERS = ("nc", "dac", "ddc", "tlc")
V2_WEIGHTS = {"ep": 5.0, "ttc": 5.0, "lk": 2.0, "hc": 2.0, "ec": 2.0}
PROGRESS_THRESHOLD_M = 5.0

# Sub-metrics the human-penalty filter may lift to 1 (the human's EP and HC are always 1).
HUMAN_FILTERED = ("nc", "dac", "ddc", "tlc", "ttc", "lk")


def check_version(version: str) -> str:
    if version not in ("v1", "v2"):
        raise UserError(f"score version: unknown {version!r}, expected 'v1' or 'v2'")
    return version


def multipliers(version: str) -> tuple[str, ...]:
    return V1_MULTIPLIERS if check_version(version) == "v1" else V2_MULTIPLIERS


def normalize_progress(
    raw: np.ndarray, mult: np.ndarray, version: str, threshold: float = PROGRESS_THRESHOLD_M
) -> np.ndarray:
    """EP of every proposal from raw progress (m) and multiplier products.

    norm = max_i raw_i * m_i. v2: clip(raw / norm, 0, 1) if norm > threshold else 1.
    v1.1: raw * m / norm if norm > threshold else 1, and 0 where m = 0.
    """
    raw = np.asarray(raw, dtype=np.float64)
    mult = np.asarray(mult, dtype=np.float64)
    norm = float(np.max(raw * mult))
    if check_version(version) == "v2":
        return np.clip(raw / norm, 0.0, 1.0) if norm > threshold else np.ones_like(raw)
    if norm > threshold:
        return raw * mult / norm
    return np.where(mult == 0.0, 0.0, 1.0)


def combine(sub: Mapping[str, float], version: str) -> float:
    """The per-scene score from its sub-metrics."""
    mult = math.prod(float(sub[k]) for k in multipliers(version))
    weights = V1_WEIGHTS if version == "v1" else V2_WEIGHTS
    num = den = 0.0
    for k, w in weights.items():
        v = float(sub[k])
        if math.isnan(v):
            continue  # EC without an earlier frame carries no weight
        num += w * v
        den += w
    return mult * num / den


def human_filter(agent: Mapping[str, float], human: Mapping[str, float]) -> dict[str, float]:
    """Lift to 1 every agent sub-metric that the logged human scored exactly 0 on."""
    out = dict(agent)
    for k in HUMAN_FILTERED:
        if k in human and float(human[k]) == 0.0:
            out[k] = 1.0
    return out


def aggregate(scenes: Iterable[Mapping[str, float]]) -> dict[str, float]:
    """Mean over scenes of each key (NaN entries, e.g. EC without a frame, skipped).

    PDMS/EPDMS are averaged per scene, never recomputed from averaged sub-scores.
    """
    rows = list(scenes)
    if not rows:
        raise UserError("aggregate: no scenes to aggregate")
    keys: list[str] = []
    for r in rows:
        keys.extend(k for k in r if k not in keys)
    out: dict[str, float] = {}
    for k in keys:
        vals = np.array([float(r[k]) for r in rows if k in r], dtype=np.float64)
        finite = vals[~np.isnan(vals)]
        out[k] = float(finite.mean()) if len(finite) else float("nan")
    out["num_scenes"] = float(len(rows))
    return out


def gaussian_weights(distances_m: np.ndarray, sigma2: float = 0.1) -> np.ndarray:
    """v2 stage-2 weights from distances between the stage-1 endpoint and each start.

    w_i = exp(-d_i^2 / (2 sigma^2)), normalised; uniform if the sum is ~0 or NaN.
    """
    d = np.asarray(distances_m, dtype=np.float64)
    w = np.exp(-(d**2) / (2.0 * sigma2))
    total = float(w.sum())
    if not np.isfinite(total) or total < 1e-12:
        return np.full(len(d), 1.0 / len(d)) if len(d) else w
    return w / total


def two_stage_entry_score(
    orig: float,
    now_scores: np.ndarray,
    now_weights: np.ndarray,
    prev: float,
    prev_scores: np.ndarray,
    prev_weights: np.ndarray,
) -> float:
    """(S(orig) * sum w S(now_i) + S(prev) * sum w' S(prev_i)) / 2 for one split entry."""
    g1 = float(orig) * float(np.dot(now_weights, now_scores))
    g2 = float(prev) * float(np.dot(prev_weights, prev_scores))
    return (g1 + g2) / 2.0
