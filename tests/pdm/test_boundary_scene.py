"""Boundary scenes: DAC and DDC decided by the last bit of the footprint arithmetic.

tests/pdm/data/boundary_*.json are written by `python -m ops.navsim_check.boundary` (run
once with NAVSIM v1.1 and once with `main`, both unmodified): a rotated ego whose one
footprint point (a corner for DAC, the centre at step 38 for DDC) lies exactly on a map
polygon's edge (`out`: NAVSIM's point on the edge, i.e. outside, the naive point one ulp
inside) or one ulp inside it (`in`: the edge through the naive point). Each file holds the
scene as each version's metric cache would, the plan (scored with itself as PDM-Closed, no
human filter) and NAVSIM's sub-scores. Ours must equal them; with the naive arithmetic
(`naive` in the file: rotation-matrix corners, or rear_axle_to_center = (front - rear) / 2)
the scene must score otherwise, so the boundary is real.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import shapely

import drive.pdm.metrics
from drive.pdm import SceneInputs, score_scene, simulate_plan
from drive.pdm.geometry import box_points, ego_points

DATA = Path(__file__).parent / "data"
CASES = {p.stem: json.loads(p.read_text()) for p in sorted(DATA.glob("boundary_*.json"))}
VERSIONS = ("v1", "v2")


def _scene(case: dict, version: str) -> SceneInputs:
    s = case["scenes"][version]
    arrays = {k: np.asarray(a["data"], a["dtype"]).reshape(a["shape"]) for k, a in s["arrays"].items()}
    inputs = SceneInputs.from_arrays(arrays, s["header"])
    return inputs.with_pdm_closed(np.asarray(case["plan"]))


def _naive_corners(states, vehicle):
    """The centre as nuPlan puts it, the corners as centre + R(h) (lon, lat)."""
    h = states[..., 2]
    c, s = np.cos(h), np.sin(h)
    off = vehicle.rear_axle_to_center
    cx, cy = states[..., 0] + off * c, states[..., 1] + off * s
    hl, hw = vehicle.length / 2.0, vehicle.width / 2.0
    pts = [
        np.stack([cx + (c * lon - s * lat), cy + (s * lon + c * lat)], -1)
        for lon, lat in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))
    ]
    return np.stack([*pts, np.stack([cx, cy], -1)], -2)


def _naive_center(states, vehicle):
    """The centre with rear_axle_to_center = (front - rear) / 2, the corners as nuPlan's."""
    h = states[..., 2]
    off = (vehicle.rear_axle_to_front - vehicle.rear_axle_to_rear) / 2.0
    center = np.stack([states[..., 0] + off * np.cos(h), states[..., 1] + off * np.sin(h), h], -1)
    return box_points(center, vehicle.length, vehicle.width)


NAIVE = {"rotation-matrix corners": _naive_corners, "rear_axle_to_center = (front - rear) / 2": _naive_center}


def _row(inputs: SceneInputs, plan: np.ndarray, version: str) -> dict:
    return score_scene(inputs, plan, version, human_filter=False)


def test_boundary_scenes_are_recorded():
    assert sorted(CASES) == ["boundary_dac_in", "boundary_dac_out", "boundary_ddc_in", "boundary_ddc_out"]
    for case in CASES.values():
        assert sorted(case["navsim"]) == list(VERSIONS)


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("name", sorted(CASES))
def test_scores_as_navsim(name, version):
    case = CASES[name]
    inputs, plan = _scene(case, version), np.asarray(case["plan"])
    row = _row(inputs, plan, version)
    nav = case["navsim"][version]
    assert {k: row[k] for k in nav} == nav


@pytest.mark.parametrize("name", sorted(CASES))
def test_the_point_is_on_the_edge(name):
    # Our footprint point is NAVSIM's to the bit, the naive one differs, and exactly one of
    # them lies on the polygon's boundary, the other strictly inside.
    case = CASES[name]
    inputs, plan = _scene(case, "v2"), np.asarray(case["plan"])
    point = case["point"]
    states = simulate_plan(inputs, plan)[point["step"]]
    ours = ego_points(states, inputs.vehicle)[point["index"]]
    naive = NAIVE[case["naive"]](states, inputs.vehicle)[point["index"]]
    assert ours.tolist() == point["navsim"]
    assert naive.tolist() == point["naive"] and naive.tolist() != ours.tolist()
    m = inputs.map
    ring = m.drivable_areas.rings[0] if point["kind"] == "corner" else m.lanes.polygons[0]
    poly = shapely.Polygon(ring)
    on_edge, inside = (ours, naive) if name.endswith("_out") else (naive, ours)
    assert shapely.touches(poly, shapely.Point(on_edge)) and shapely.contains_xy(poly, *inside)


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("name", sorted(CASES))
def test_naive_arithmetic_flips_the_result(name, version, monkeypatch):
    case = CASES[name]
    inputs, plan = _scene(case, version), np.asarray(case["plan"])
    nav = case["navsim"][version]
    monkeypatch.setattr(drive.pdm.metrics, "ego_points", NAIVE[case["naive"]])
    row = _row(inputs, plan, version)
    key = "dac" if "_dac_" in name else "ddc"
    flipped = {"dac": {0.0: 1.0, 1.0: 0.0}, "ddc": {0.5: 1.0, 1.0: 0.5}}[key]
    assert row[key] == flipped[nav[key]]
    score = "pdms" if version == "v1" else "epdms"
    if key == "dac" or version == "v2":  # v1.1 weighs DDC 0
        assert row[score] != nav[score]


def test_both_sides_of_each_boundary():
    # One ulp moves the edge across NAVSIM's point, and its result with it.
    for key, outside, inside in (("dac", 0.0, 1.0), ("ddc", 0.5, 1.0)):
        for version in VERSIONS:
            assert CASES[f"boundary_{key}_out"]["navsim"][version][key] == outside
            assert CASES[f"boundary_{key}_in"]["navsim"][version][key] == inside
