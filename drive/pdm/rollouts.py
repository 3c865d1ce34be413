"""Sub-metrics of simulated state rollouts: what NAVSIM's PDM scorer computes for each
proposal simulated together in one scene, before and after EP normalisation.  Used by the
scene scorer (drive/pdm/scorer.py) and by PDM-Closed to pick its proposal.  A plan is
scored as NAVSIM scores the pair [PDM-Closed, plan]; PDM-Closed's part of that is the same
for every plan of the scene (`reference_part`), so it is computed once per scene."""

from __future__ import annotations

import numpy as np

from drive.pdm.combine import check_version, multipliers, normalize_progress
from drive.pdm.comfort import comfort_v1, history_comfort
from drive.pdm.inputs import SIM_STEPS, EgoHistory
from drive.pdm.metrics import (
    MetricConfig,
    drivable_area_compliance,
    driving_direction_compliance,
    ego_areas,
    lane_keeping,
    no_at_fault_collisions,
    raw_progress,
    time_to_collision,
    traffic_light_compliance,
)
from drive.pdm.scene_geometry import SceneGeometry


def score_states(
    states: np.ndarray, geo: SceneGeometry, version: str, past: EgoHistory | None, cfg: MetricConfig = MetricConfig()
) -> dict[str, np.ndarray]:
    """Every sub-metric (before EP normalisation) of each proposal in (P, T, 11) states,
    the proposals scored together."""
    return score_rows(states, geo, (version,), past, cfg)[version]


def score_rows(
    states: np.ndarray,
    geo: SceneGeometry,
    versions: tuple[str, ...],
    past: EgoHistory | None,
    cfg: MetricConfig = MetricConfig(),
    *,
    comfort_from: int = 0,
    scored_with: np.ndarray | None = None,
) -> dict[str, dict[str, np.ndarray]]:
    """`score_states` of (P, T, 11) states for each of `versions`, sharing what does not
    depend on the version: footprint areas, NC, DAC, progress (and TTC when both versions
    observe the same steps).

    Every sub-metric of a row depends on that row alone, except C and HC, whose filters
    run over the rows scored together (drive/pdm/comfort.py). They are computed for rows
    `comfort_from`.. only (NaN before): over those rows together, or, given `scored_with`
    (the (T, 11) states of PDM-Closed's plan), each as the pair [PDM-Closed, row], which
    is what scoring the row together with PDM-Closed gives it.
    """
    for version in versions:
        check_version(version)
    areas = ego_areas(states, geo)
    shared = {
        "nc": no_at_fault_collisions(states, areas, geo, cfg),
        "dac": drivable_area_compliance(areas),
        "progress_m": raw_progress(areas, geo),
    }
    rest = states[comfort_from:]
    comfort_states = rest if scored_with is None else _pairs(scored_with, rest)

    def padded(values: np.ndarray) -> np.ndarray:
        out = np.full(len(states), np.nan)
        out[comfort_from:] = values if scored_with is None else values[:, 1]
        return out

    ttc: dict[int, np.ndarray] = {}
    out: dict[str, dict[str, np.ndarray]] = {}
    for version in versions:
        # v1.1 observes to 5 s when the cache holds 51 steps; v2 stops at 4 s.
        obs = geo.num_obs_steps if version == "v1" else min(geo.num_obs_steps, SIM_STEPS)
        if obs not in ttc:
            ttc[obs] = time_to_collision(states, areas, geo, obs, cfg)
        sub = {
            "nc": shared["nc"],
            "dac": shared["dac"],
            "ddc": driving_direction_compliance(areas, exclude_intersections=version == "v2", cfg=cfg),
            "progress_m": shared["progress_m"],
            "ttc": ttc[obs],
        }
        if version == "v1":
            sub["c"] = padded(comfort_v1(comfort_states, cfg.dt))
        else:
            sub["tlc"] = traffic_light_compliance(areas, geo)
            sub["lk"] = lane_keeping(areas, geo, cfg)
            sub["hc"] = padded(history_comfort(comfort_states, past, geo.inputs.vehicle.rear_axle_to_center, cfg.dt))
        out[version] = sub
    return out


def _pairs(first: np.ndarray, states: np.ndarray) -> np.ndarray:
    """(T, 11) and (P, T, 11) -> (P, 2, T, 11): [first, proposal p] for each p."""
    out = np.empty((len(states), 2) + states.shape[1:])
    out[:, 0] = first
    out[:, 1] = states
    return out


def reference_part(sub: dict[str, np.ndarray], row: int, version: str) -> tuple[float, float]:
    """PDM-Closed's raw progress and multiplier product, all that the EP normalisation of
    a plan takes from it, from its row of `score_rows`."""
    mult = np.prod([sub[k][row] for k in multipliers(version)])
    return float(sub["progress_m"][row]), float(mult)


def normalized_with_reference(
    sub: dict[str, np.ndarray], reference: tuple[float, float], version: str
) -> list[dict[str, float]]:
    """Per-proposal dicts, EP of each normalised over the pair [PDM-Closed, proposal]
    (`reference` from `reference_part`), as `normalized_scores` of the pair gives it."""
    mult = np.prod([sub[k] for k in multipliers(version)], axis=0)
    rows = []
    for i in range(len(mult)):
        raw = np.array([reference[0], sub["progress_m"][i]])
        ep = normalize_progress(raw, np.array([reference[1], mult[i]]), version)
        row = {k: float(v[i]) for k, v in sub.items()}
        row["ep"] = float(ep[1])
        rows.append(row)
    return rows


def normalized_scores(sub: dict[str, np.ndarray], version: str) -> list[dict[str, float]]:
    """Per-proposal dicts with EP normalised over the proposals scored together."""
    mult = np.prod([sub[k] for k in multipliers(version)], axis=0)
    ep = normalize_progress(sub["progress_m"], mult, version)
    rows = []
    for i in range(len(ep)):
        row = {k: float(v[i]) for k, v in sub.items()}
        row["ep"] = float(ep[i])
        rows.append(row)
    return rows
