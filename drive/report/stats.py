"""Uncertainty for report rows: percentile-bootstrap intervals over scenes (and seeds).

Every interval is a 95 % percentile bootstrap by default.  Scenes are the resampled unit,
as in a benchmark table: a row's mean over N scenes gets an interval from `DRAWS` means of
N scenes drawn with replacement.  A paired difference resamples the same scenes for both
methods, so the scene-to-scene spread they share cancels.  With several training seeds,
each draw resamples seeds and scenes together (the same scenes for every seed), so the
interval carries both sources of spread.

Draws come from a fixed generator (`SEED`), so the same scores always give the same
interval and a report's bytes do not depend on when it was written.  NaN marks a scene
that has no score (EC on a log's first frame); such scenes are left out of that row, and
of both sides of a paired difference.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LEVEL = 0.95
DRAWS = 2000
SEED = 20260101
CHUNK = 100  # draws resampled at once


@dataclass(frozen=True)
class Interval:
    mean: float
    lo: float
    hi: float
    n: int  # scenes that entered the mean (per seed)
    seeds: int = 1

    def to_json(self) -> dict:
        return {"mean": self.mean, "lo": self.lo, "hi": self.hi, "n": self.n, "seeds": self.seeds}

    @property
    def excludes_zero(self) -> bool:
        return self.lo > 0.0 or self.hi < 0.0


def _as_matrix(values) -> np.ndarray:
    a = np.asarray(values, dtype=np.float64)
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2:
        raise ValueError(f"bootstrap: expected [scenes] or [seeds, scenes], got shape {list(a.shape)}")
    return a


def bootstrap(values, level: float = LEVEL, draws: int = DRAWS, seed: int = SEED) -> Interval:
    """Mean and percentile interval of `values`, [scenes] or [seeds, scenes] (NaN: no score).

    A scene is kept when every seed scored it, so each draw averages the same scenes for
    every seed.  With one scene (or none) the interval is the mean itself (or NaN)."""
    a = _as_matrix(values)
    a = a[:, ~np.isnan(a).any(axis=0)]
    seeds, n = a.shape
    if n == 0:
        nan = float("nan")
        return Interval(nan, nan, nan, 0, seeds)
    mean = float(a.mean())
    if n == 1 and seeds == 1:
        return Interval(mean, mean, mean, 1, 1)
    rng = np.random.default_rng(seed)
    # Per draw: each seed's mean over the resampled scenes (the same scenes for every
    # seed), in chunks of draws so memory stays bounded at navtest size; the generator's
    # stream is the same as one [draws, n] call.
    per_seed = np.empty((draws, seeds))
    for lo in range(0, draws, CHUNK):
        scene_idx = rng.integers(0, n, size=(min(CHUNK, draws - lo), n))
        per_seed[lo : lo + len(scene_idx)] = a[:, scene_idx].mean(axis=2).T
    seed_idx = rng.integers(0, seeds, size=(draws, seeds)) if seeds > 1 else np.zeros((draws, 1), dtype=np.int64)
    means = np.take_along_axis(per_seed, seed_idx, axis=1).mean(axis=1)
    tail = (1.0 - level) / 2.0
    lo, hi = np.quantile(means, [tail, 1.0 - tail])
    return Interval(mean, float(lo), float(hi), n, seeds)


def paired_difference(a, b, level: float = LEVEL, draws: int = DRAWS, seed: int = SEED, logs=None) -> Interval:
    """Mean of a - b over the scenes both scored, with its paired bootstrap interval
    (scenes resampled; with `logs`, each scene's log, whole logs: `log_bootstrap`).

    `a` and `b` are [scenes] or [seeds, scenes] over the same scenes in the same order; a
    one-seed side (a baseline) is compared with every seed of the other."""
    x, y = _as_matrix(a), _as_matrix(b)
    if x.shape[1] != y.shape[1]:
        raise ValueError(f"paired_difference: {x.shape[1]} scenes against {y.shape[1]}")
    if x.shape[0] != y.shape[0]:
        if y.shape[0] == 1:
            y = np.repeat(y, x.shape[0], axis=0)
        elif x.shape[0] == 1:
            x = np.repeat(x, y.shape[0], axis=0)
        else:
            raise ValueError(f"paired_difference: {x.shape[0]} seeds against {y.shape[0]}")
    if logs is not None:
        return log_bootstrap(x - y, logs, level, draws, seed)
    return bootstrap(x - y, level, draws, seed)


def log_bootstrap(values, logs, level: float = LEVEL, draws: int = DRAWS, seed: int = SEED) -> Interval:
    """Mean of `values`, [scenes] or [seeds, scenes] (NaN: no score), and the percentile
    interval from resampling whole logs (`logs`: each scene's log) with replacement: a
    draw's mean is over every scene of the drawn logs (the same logs for every seed; with
    several seeds, the seeds are resampled too, as in `bootstrap`).  Scenes of one log
    share its layout, traffic and event, so they are far from independent; this is the
    interval for another set of logs like these.  With one log and one seed no spread can
    be measured and the interval is the mean itself."""
    a = _as_matrix(values)
    g = np.asarray(logs)
    if g.shape != (a.shape[1],):
        raise ValueError(f"log_bootstrap: one log per scene expected, got {a.shape[1]} scenes and {g.shape} logs")
    scored = ~np.isnan(a).any(axis=0)
    a, g = a[:, scored], g[scored]
    seeds, n = a.shape
    if n == 0:
        nan = float("nan")
        return Interval(nan, nan, nan, 0, seeds)
    names, which = np.unique(g, return_inverse=True)
    sums = np.stack([np.bincount(which, weights=row, minlength=len(names)) for row in a])  # [seeds, logs]
    counts = np.bincount(which, minlength=len(names)).astype(np.float64)
    mean = float(a.mean())
    if len(names) == 1 and seeds == 1:
        return Interval(mean, mean, mean, n)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(names), size=(draws, len(names)))
    per_seed = (sums[:, idx].sum(axis=2) / counts[idx].sum(axis=1)).T  # [draws, seeds]
    seed_idx = rng.integers(0, seeds, size=(draws, seeds)) if seeds > 1 else np.zeros((draws, 1), dtype=np.int64)
    means = np.take_along_axis(per_seed, seed_idx, axis=1).mean(axis=1)
    tail = (1.0 - level) / 2.0
    lo, hi = np.quantile(means, [tail, 1.0 - tail])
    return Interval(mean, float(lo), float(hi), n, seeds)


def fmt_interval(iv: Interval | dict | None, scale: float = 100.0, digits: int = 1, signed: bool = False) -> str:
    """'91.2 [89.0, 93.1]' (scores shown × 100, as the tables do); '–' for no value.
    `signed` writes every number with its sign, for differences: '+1.5 [-0.4, +3.2]'."""
    if iv is None:
        return "–"
    d = iv.to_json() if isinstance(iv, Interval) else iv
    m = d.get("mean")
    if m is None or (isinstance(m, float) and np.isnan(m)):
        return "–"
    f = f"{{:{'+' if signed else ''}.{digits}f}}"
    return f"{f.format(m * scale)} [{f.format(d['lo'] * scale)}, {f.format(d['hi'] * scale)}]"
