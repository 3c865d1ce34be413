"""Sub-metrics of simulated state rollouts: what NAVSIM's PDM scorer computes for each
proposal simulated together in one scene, before and after EP normalisation.  Used by the
scene scorer (drive/pdm/scorer.py) and by PDM-Closed to pick its proposal."""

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


def score_states(states: np.ndarray, geo: SceneGeometry, version: str, past: EgoHistory | None,
                 cfg: MetricConfig = MetricConfig()) -> dict[str, np.ndarray]:
    """Every sub-metric (before EP normalisation) of each proposal in (P, T, 11) states."""
    check_version(version)
    areas = ego_areas(states, geo)
    nc = no_at_fault_collisions(states, areas, geo, cfg)
    # v1.1 observes to 5 s when the cache holds 51 steps; v2 stops at 4 s.
    obs = geo.num_obs_steps if version == "v1" else min(geo.num_obs_steps, SIM_STEPS)
    out = {
        "nc": nc,
        "dac": drivable_area_compliance(areas),
        "ddc": driving_direction_compliance(areas, exclude_intersections=version == "v2", cfg=cfg),
        "progress_m": raw_progress(areas, geo),
        "ttc": time_to_collision(states, areas, geo, obs, cfg),
    }
    if version == "v1":
        out["c"] = comfort_v1(states, cfg.dt)
    else:
        out["tlc"] = traffic_light_compliance(areas, geo)
        out["lk"] = lane_keeping(areas, geo, cfg)
        out["hc"] = history_comfort(states, past, geo.inputs.vehicle.rear_axle_to_center, cfg.dt)
    return out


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
