"""PDM-Closed equals NAVSIM's own planner on recorded scenes.

tests/pdm/data/navsim_pdm_closed.json.gz holds random scenes (roads of 1-3 lanes on straight,
arc and S-shaped spines, junctions with red lights and lane splits, agents of every class)
with what NAVSIM's `PDMClosedPlanner` (v1.1 and `main` 0a380a9, run unmodified against
nuPlan stand-ins built from the same map data, with its metric-cache processor's
settings) chose: the proposal, its 15 scores, the 41 reference poses its scorer samples
from the metric-cache trajectory, and PDM-Closed's part of EP's normaliser (raw progress
x multipliers of that reference, simulated and scored against the logged future as
`pdm_score` does). The route centreline in each scene is NAVSIM's (the Dijkstra path).
"""

from __future__ import annotations

import gzip
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from drive.pdm.closed import plan_pdm_closed_versions
from drive.pdm.inputs import Agents, SceneInputs, TrafficLights
from drive.pdm.rollouts import reference_part, score_rows
from drive.pdm.scene_geometry import SceneGeometry

DATA = Path(__file__).parent / "data" / "navsim_pdm_closed.json.gz"
GOLDEN = json.loads(gzip.decompress(DATA.read_bytes())) if DATA.exists() else {}


def _scene(case: dict) -> SceneInputs:
    arrays = {k: np.asarray(v) for k, v in case["arrays"].items()}
    return SceneInputs.from_arrays(arrays, case["header"])


def _observed(inputs: SceneInputs, steps: int) -> SceneInputs:
    """The logged future over `steps` 10 Hz steps (v2's metric cache holds 4 s, v1.1's 5 s)."""
    ag = inputs.agents
    agents = Agents(
        ag.track_ids, ag.categories, ag.sizes, ag.poses[:, :steps], ag.velocities[:, :steps], ag.valid[:, :steps]
    )
    lights = inputs.traffic_lights.red_connector_ids[:steps]
    return replace(inputs, agents=agents, traffic_lights=TrafficLights(lights))


@pytest.mark.skipif(not GOLDEN, reason="no recorded NAVSIM scenes")
@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_plan_equals_navsims(name):
    case = GOLDEN[name]
    inputs = _scene(case)
    plans = plan_pdm_closed_versions(inputs)
    for version, steps in (("v1", 51), ("v2", 41)):
        nav, plan = case["navsim"][version], plans[version]
        assert plan.best == nav["best"], version
        np.testing.assert_allclose(plan.scores, nav["scores"], rtol=0, atol=1e-12)
        np.testing.assert_allclose(plan.reference, nav["reference"], rtol=0, atol=1e-9)
        sub = score_rows(plan.states[None], SceneGeometry.build(_observed(inputs, steps)), (version,), None)[version]
        progress, mult = reference_part(sub, 0, version)
        assert progress * mult == pytest.approx(nav["ep_normaliser"], abs=1e-9)
