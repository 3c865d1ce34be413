"""Score every method's plan on every scene, v1 (PDMS) and v2 (EPDMS), with EC pairing.

A method is a (name, video_steps) pair: ("brainwam", 2), ("constant_velocity", None), ...
EC (v2) compares a plan with the same method's plan for the scene 0.5 s earlier in the
same log, when that scene is evaluated too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drive.report.metrics import flat_row

Method = tuple[str, int | None]
BASELINES: tuple[str, ...] = ("constant_velocity", "human", "pdm_closed")
# Scenes of one log closer than this are consecutive frames (NAVSIM pairs frames 0.5 s apart).
EC_MAX_GAP_S = 0.55


def method_label(method: Method) -> str:
    name, k = method
    return name if k is None else f"{name}@{k}"


@dataclass(frozen=True)
class EvalScene:
    token: str
    log: str
    timestamp_s: float
    previous: str | None = None     # token of the frame 0.5 s earlier in the same log


def link_previous(entries: list[tuple[str, str, float]]) -> list[EvalScene]:
    """(token, log, time) -> scenes sorted by (log, time), each linked to its predecessor."""
    ordered = sorted(entries, key=lambda e: (e[1], e[2], e[0]))
    out: list[EvalScene] = []
    for i, (token, log, t) in enumerate(ordered):
        prev = None
        if i > 0:
            p_token, p_log, p_t = ordered[i - 1]
            if p_log == log and 0.0 < t - p_t < EC_MAX_GAP_S:
                prev = p_token
        out.append(EvalScene(token, log, float(t), prev))
    return out


def baseline_plans(inputs) -> dict[Method, np.ndarray]:
    """The reference planners on one scene: constant velocity, the logged human, PDM-Closed."""
    from drive.pdm import constant_velocity, pdm_closed

    plans: dict[Method, np.ndarray] = {("constant_velocity", None): np.asarray(constant_velocity(inputs), float)}
    if inputs.human_future is not None:
        plans[("human", None)] = np.asarray(inputs.human_future, float)
    ref = inputs.pdm_closed_trajectory if inputs.pdm_closed_trajectory is not None else pdm_closed(inputs)
    plans[("pdm_closed", None)] = np.asarray(ref, float)
    return plans


def score_scene_methods(inputs, plans: dict[Method, np.ndarray], *, previous=None,
                        previous_plans: dict[Method, np.ndarray] | None = None,
                        human_filter: bool = True) -> dict[Method, dict[str, float]]:
    """Flat v1+v2 rows of every method's plan on one scene (one map/agent index shared)."""
    from drive.pdm import SceneGeometry, score_scene

    geo = SceneGeometry.build(inputs)
    use_filter = bool(human_filter) and inputs.human_future is not None
    out: dict[Method, dict[str, float]] = {}
    for method, plan in plans.items():
        prev = None
        if previous is not None and previous_plans is not None and method in previous_plans:
            prev = (previous, previous_plans[method])
        v1 = score_scene(inputs, plan, version="v1", geometry=geo)
        v2 = score_scene(inputs, plan, version="v2", geometry=geo, previous=prev, human_filter=use_filter)
        out[method] = flat_row(v1, v2)
    return out
