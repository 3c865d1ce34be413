"""Score a planned trajectory in one scene, as NAVSIM's PDM scorer does.

The plan and the PDM-Closed reference are simulated from the true ego state (LQR
tracker + kinematic bicycle, 41 states at 10 Hz) and scored together: EP is normalised
against the better of the two. v2 also applies the human-penalty filter and, given the
scene 0.5 s earlier with its plan, extended comfort.
"""

from __future__ import annotations

import numpy as np

from base.errors import UserError
from drive.pdm.closed import pdm_closed
from drive.pdm.combine import check_version, combine
from drive.pdm.combine import human_filter as apply_human_filter
from drive.pdm.comfort import extended_comfort
from drive.pdm.inputs import SceneInputs
from drive.pdm.rollouts import normalized_scores, score_states
from drive.pdm.scene_geometry import SceneGeometry
from drive.pdm.simulate import simulate
from drive.pdm.trajectory import reference_states


def _ordered(row: dict[str, float], version: str) -> dict[str, float]:
    keys = ("nc", "dac", "ddc", "ttc", "ep", "c") if version == "v1" else ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc", "ec")
    out = {k: row[k] for k in keys}
    out["pdms" if version == "v1" else "epdms"] = combine(out, version)
    out["progress_m"] = row["progress_m"]
    return out


def simulate_plan(inputs: SceneInputs, trajectory: np.ndarray, interval_s: float = 0.5) -> np.ndarray:
    """The (41, 11) simulated states of a rear-axle-frame plan."""
    ref = reference_states(trajectory, interval_s, inputs.ego)
    return simulate(ref[None], inputs.ego, inputs.vehicle)[0]


def score_scene(inputs: SceneInputs, trajectory: np.ndarray, version: str = "v1", *, interval_s: float = 0.5,
                previous: tuple[SceneInputs, np.ndarray] | None = None, human_filter: bool | None = None,
                geometry: SceneGeometry | None = None) -> dict[str, float]:
    """Every sub-metric and the scene's PDMS (v1) or EPDMS (v2).

    trajectory: (N, 3) poses in the t0 rear-axle frame, `interval_s` apart.
    previous (v2): (scene inputs 0.5 s earlier in the same log, the plan made there) for
    EC; without it EC is NaN and carries no weight.
    human_filter (v2): default on when the scene holds the human future.
    """
    check_version(version)
    geo = geometry if geometry is not None else SceneGeometry.build(inputs)
    ref_plan = inputs.pdm_closed_trajectory
    if ref_plan is None:
        ref_plan = pdm_closed(inputs, geometry=geo)
    refs = [reference_states(ref_plan, inputs.plan_interval_s, inputs.ego), reference_states(trajectory, interval_s, inputs.ego)]
    if version == "v1":
        use_filter = False
    elif human_filter is None:
        use_filter = inputs.human_future is not None
    else:
        use_filter = bool(human_filter)
    if use_filter:
        if inputs.human_future is None:
            raise UserError(f"scene {inputs.token}: human filter requested but the scene has no human_future")
        refs.append(reference_states(inputs.human_future, inputs.plan_interval_s, inputs.ego))
    states = simulate(np.stack(refs), inputs.ego, inputs.vehicle)

    sub = score_states(states[:2], geo, version, inputs.human_past)
    agent = normalized_scores(sub, version)[1]
    if version == "v2":
        agent["ec"] = float("nan")
        if previous is not None:
            prev_inputs, prev_plan = previous
            prev_states = simulate_plan(prev_inputs, prev_plan, interval_s)
            agent["ec"], _ = extended_comfort(states[1], prev_states, inputs.timestamp_s - prev_inputs.timestamp_s)
        if use_filter:
            # The human alone, without history: its EP (against itself) and HC are 1.
            human = normalized_scores(score_states(states[2:3], geo, version, None), version)[0]
            agent = apply_human_filter(agent, human)
    return _ordered(agent, version)
