"""NAVSIM PDM scoring: PDMS (v1.1) and EPDMS (v2) of planned trajectories.

    from drive.pdm import SceneInputs, score_scene, aggregate, pdm_closed
    row = score_scene(inputs, plan, version="v2")   # every sub-metric + "epdms"
    summary = aggregate(rows)                        # per-key mean over scenes

Many plans of one scene: `SceneScorer` (the references simulated and scored once).  A
planner in training, on a fixed set of val scenes: `drive.pdm.validation.ValScorer`.
"""

from drive.pdm.closed import constant_velocity, pdm_closed
from drive.pdm.combine import aggregate, combine, human_filter, normalize_progress
from drive.pdm.comfort import extended_comfort
from drive.pdm.inputs import (
    Agents,
    EgoHistory,
    EgoState,
    Lanes,
    MapData,
    Polygons,
    Route,
    SceneInputError,
    SceneInputs,
    TrafficLights,
    VehicleParams,
)
from drive.pdm.scene_geometry import SceneGeometry
from drive.pdm.scorer import Rollout, SceneScorer, score_scene, simulate_plan, with_reference_states

__all__ = [
    "Agents",
    "EgoHistory",
    "EgoState",
    "Lanes",
    "MapData",
    "Polygons",
    "Rollout",
    "Route",
    "SceneGeometry",
    "SceneInputError",
    "SceneInputs",
    "SceneScorer",
    "TrafficLights",
    "VehicleParams",
    "aggregate",
    "combine",
    "constant_velocity",
    "extended_comfort",
    "human_filter",
    "normalize_progress",
    "pdm_closed",
    "score_scene",
    "simulate_plan",
    "with_reference_states",
]
