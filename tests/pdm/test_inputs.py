"""SceneInputs: storage round trip and one-line errors for malformed contents."""

import json

import numpy as np
import pytest

from base.errors import UserError
from drive.pdm import Agents, SceneInputError, SceneInputs, TrafficLights, score_scene
from drive.pdm.crafted import AgentSpec, straight_road


@pytest.fixture(scope="module")
def scene():
    sc = straight_road(
        agents=[AgentSpec("car", 30, 0, speed=5.0), AgentSpec("cone", 60, 3.5, category="traffic_cone")],
        intersection_x=40,
        red_from_step=10,
        timestamp_s=12.5,
    )
    return sc.with_pdm_closed(np.stack([np.arange(1, 9) * 5.0, np.zeros(8), np.zeros(8)], 1))


def _same(a: SceneInputs, b: SceneInputs) -> None:
    arr_a, head_a = a.to_arrays()
    arr_b, head_b = b.to_arrays()
    assert head_a == head_b
    assert arr_a.keys() == arr_b.keys()
    for k in arr_a:
        np.testing.assert_array_equal(arr_a[k], arr_b[k], err_msg=k)


def test_arrays_round_trip(scene):
    arrays, header = scene.to_arrays()
    json.dumps(header)  # the header is JSON-able
    assert all(isinstance(v, np.ndarray) for v in arrays.values())
    back = SceneInputs.from_arrays(arrays, header)
    _same(scene, back)
    assert back.traffic_lights.red_at(10) == ("east_conn",) and back.traffic_lights.red_at(9) == ()
    assert back.agents.categories == ("vehicle", "traffic_cone")


def test_safetensors_round_trip_scores_identically(scene, tmp_path):
    path = tmp_path / "scene.safetensors"
    scene.save(path)
    back = SceneInputs.load(path)
    _same(scene, back)
    plan = scene.human_future
    a, b = score_scene(back, plan, "v2"), score_scene(scene, plan, "v2")
    assert a.keys() == b.keys()
    np.testing.assert_array_equal(list(a.values()), list(b.values()))  # NaN EC equal to NaN
    assert not list(tmp_path.glob(".*tmp*"))  # written atomically, no leftovers


def test_missing_key_names_file_and_key(scene):
    arrays, header = scene.to_arrays()
    del arrays["agents.poses"]
    with pytest.raises(UserError, match=r"^scene\.st: missing key 'agents.poses'$"):
        SceneInputs.from_arrays(arrays, header, where="scene.st")


def test_bad_shape_and_nan(scene):
    arrays, header = scene.to_arrays()
    arrays["route.centerline"] = np.zeros((5, 3))
    with pytest.raises(SceneInputError, match="route.centerline: expected shape Nx2, got 5x3"):
        SceneInputs.from_arrays(arrays, header)
    arrays, header = scene.to_arrays()
    arrays["ego.state"][3] = np.nan
    with pytest.raises(SceneInputError, match="ego.state: contains NaN"):
        SceneInputs.from_arrays(arrays, header)


def test_inconsistent_offsets(scene):
    arrays, header = scene.to_arrays()
    arrays["map.lanes.polygons.offsets"][-1] += 1
    with pytest.raises(SceneInputError, match="map.lanes.polygons.offsets: inconsistent"):
        SceneInputs.from_arrays(arrays, header)


def test_unknown_category_and_connector(scene):
    arrays, header = scene.to_arrays()
    header["agents.categories"] = ["vehicle", "spaceship"]
    with pytest.raises(SceneInputError, match="track cone has unknown category 'spaceship'"):
        SceneInputs.from_arrays(arrays, header)
    with pytest.raises(SceneInputError, match="step 0 names unknown lane connector 'nope'"):
        SceneInputs(
            scene.token,
            0.0,
            scene.ego,
            scene.map,
            scene.route,
            scene.agents,
            TrafficLights(tuple(("nope",) for _ in range(41))),
        )


def test_wrong_format_and_short_horizon(scene):
    arrays, header = scene.to_arrays()
    with pytest.raises(SceneInputError, match="header.format"):
        SceneInputs.from_arrays(arrays, {**header, "format": 99})
    with pytest.raises(SceneInputError, match="agents: 20 steps, need >= 41"):
        Agents(
            ("a",), ("vehicle",), np.ones((1, 3)), np.zeros((1, 20, 3)), np.zeros((1, 20, 2)), np.ones((1, 20), bool)
        )


def test_corrupt_file(tmp_path):
    path = tmp_path / "bad.safetensors"
    path.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json")
    with pytest.raises(SceneInputError, match="bad.safetensors: not a scene-inputs safetensors file"):
        SceneInputs.load(path)
    with pytest.raises(SceneInputError, match="cannot read"):
        SceneInputs.load(tmp_path / "absent.safetensors")
