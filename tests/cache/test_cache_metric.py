"""The metric cache: evaluation scenes as PDM scorer inputs, round trip without pickle."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from base.errors import UserError
from drive.logs.logset import LogSet
from drive.pdm import SceneInputs, score_scene, simulate_plan
from drive.pdm.metric_cache import MetricCache, MetricCacheConfig, build_metric_cache, scene_inputs
from tests.cache.cache_scenes import SCENES_PER_LOG, FixtureReader, make_scene, write_logs

# Fixed splits, as an importer writes them into log_set.json, give each log its role.
TRAIN, VAL, TEST, BAD, BAD_TRAIN = "log-000", "log-003", "log-017", "log-bad-val", "log-bad-train"
ROLES = {TRAIN: "train", VAL: "val", TEST: "test", BAD: "val", BAD_TRAIN: "train"}


def build(tmp: Path, names: list[str], tag: str = "out", **kw) -> tuple[dict, Path]:
    paths = write_logs(tmp / "logs", names)
    logs = LogSet.from_paths(paths, splits={f"{n}.mcap": ROLES[n] for n in names if n in ROLES})
    summary = build_metric_cache(
        logs, tmp / tag, tmp / f"{tag}-parts", MetricCacheConfig(**kw), reader=FixtureReader(), echo=lambda m: None
    )
    return summary, tmp / tag


def arrays_equal(a: SceneInputs, b: SceneInputs) -> None:
    arr_a, head_a = a.to_arrays()
    arr_b, head_b = b.to_arrays()
    assert head_a == head_b
    assert sorted(arr_a) == sorted(arr_b)
    for key in arr_a:
        np.testing.assert_array_equal(arr_a[key], arr_b[key], err_msg=key)


def test_round_trip_of_every_evaluation_scene(tmp_path):
    summary, out = build(tmp_path, [TRAIN, VAL, TEST])
    cache = MetricCache(out)
    assert summary["scenes"] == len(cache) == 2 * SCENES_PER_LOG  # the train log is left out
    assert summary["splits"] == {"test": SCENES_PER_LOG, "val": SCENES_PER_LOG}
    assert {cache.entry(t)["log"] for t in cache.tokens} == {f"{VAL}.mcap", f"{TEST}.mcap"}
    for k in range(SCENES_PER_LOG):
        scene = make_scene(VAL, k)
        loaded = cache.load(scene.token)
        direct = scene_inputs(scene)
        arrays_equal(loaded, direct)
        assert loaded.pdm_closed_trajectory is not None and loaded.pdm_closed_trajectory.shape == (8, 3)
        assert loaded.agents.num_steps == 41 and loaded.human_past.states.shape == (5, 11)
        # The scorer gives the same answer on the stored inputs as on fresh ones.
        assert score_scene(loaded, scene.target, version="v2") == pytest.approx(
            score_scene(direct, scene.target, version="v2"), nan_ok=True
        )
        assert cache.front_jpeg(scene.token) == scene.images["front"]
    assert cache.tokens_of("test") == sorted(make_scene(TEST, k).token for k in range(SCENES_PER_LOG))


def test_scene_inputs_carry_map_agents_lights_and_route(tmp_path):
    scene = make_scene(VAL, 1)
    inputs = scene_inputs(scene)
    assert inputs.map.lanes.ids == ("lane-1",) and inputs.map.lane_connectors.ids == ("conn-1",)
    assert inputs.map.intersections.ids == ("int-1",) and inputs.map.drivable_areas.ids == ("road-1",)
    assert inputs.route.lane_ids == ("lane-1", "conn-1")
    assert inputs.agents.track_ids == ("car-1", "cone-1")
    assert inputs.agents.valid[1].sum() == 30  # the cone vanishes after step 29
    np.testing.assert_allclose(inputs.agents.sizes[0], (4.5, 1.9, 1.6))
    assert inputs.traffic_lights.red_at(19) == () and inputs.traffic_lights.red_at(20) == ("conn-1",)
    np.testing.assert_allclose(inputs.human_past.times_s, [-2.0, -1.5, -1.0, -0.5, 0.0])
    np.testing.assert_allclose(inputs.human_past.states[:-1, 3], scene.ego_velocity[0], rtol=1e-6)
    assert (inputs.ego.x, inputs.ego.y) == (scene.ego_pose[0], scene.ego_pose[1])


def test_a_bad_log_is_skipped_with_its_reason_and_the_rest_is_complete(tmp_path):
    bad = BAD
    summary, out = build(tmp_path, [VAL, bad, TEST])
    cache = MetricCache(out)
    assert summary["skipped"] == [{"item": f"{bad}.mcap", "reason": cache.skipped[0]["reason"]}]
    assert cache.skipped[0]["log"] == f"{bad}.mcap" and "JPEG does not decode" in cache.skipped[0]["reason"]
    assert len(cache) == 2 * SCENES_PER_LOG
    assert not any(cache.entry(t)["log"] == f"{bad}.mcap" for t in cache.tokens)
    # Per-log records in the index: split, scenes held, the cutter's counts, the skip reason.
    records = {r["log"]: r for r in cache.index["logs"]}
    assert records[f"{VAL}.mcap"] == {
        "log": f"{VAL}.mcap",
        "log_id": VAL,
        "split": "val",
        "scenes": SCENES_PER_LOG,
        "anchors": SCENES_PER_LOG,
        "dropped": {},
        "skipped": None,
    }
    assert records[f"{bad}.mcap"]["skipped"] == cache.skipped[0]["reason"]
    with pytest.raises(UserError, match=f"{bad}.mcap: topic /cam_front"):
        build(tmp_path / "fail", [VAL, bad], on_bad_log="fail")


def test_splits_come_from_the_whole_set_and_a_train_log_is_checked_too(tmp_path):
    names = ["log-a", "log-b", "log-c", "log-d", BAD_TRAIN]
    summary, out = build(tmp_path, names, required_splits=("val", "test"))
    paths = {f"{n}.mcap": tmp_path for n in names}
    assigned = LogSet.from_paths(paths, splits={f"{BAD_TRAIN}.mcap": "train"}).splits(0)
    assert sorted(assigned.values()) == ["test", "train", "train", "train", "val"]  # 5 logs: 3 / 1 / 1
    cache = MetricCache(out)
    assert {cache.entry(t)["log"] for t in cache.tokens} == {n for n, s in assigned.items() if s != "train"}
    # A bad train log is put through the contract and skipped, as in the latent cache.
    assert [r["item"] for r in summary["skipped"]] == [f"{BAD_TRAIN}.mcap"]
    with pytest.raises(UserError, match=r"metric_cache: 1 of 5 logs skipped, over max_skipped = '0'"):
        build(tmp_path / "zero", names, max_skipped="0")
    with pytest.raises(
        UserError,
        match=r"metric_cache: split 'val' gets no log: the 2 logs are assigned "
        r"train 2, val 0, test 0",
    ):
        build(tmp_path / "few", ["log-a", "log-b"], required_splits=("val", "test"))


def test_same_logs_give_identical_bytes(tmp_path):
    _, a = build(tmp_path / "a", [VAL, TEST])
    _, b = build(tmp_path / "b", [VAL, TEST])

    def digests(root: Path) -> dict[str, str]:
        return {
            p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*"))
            if p.is_file()
        }

    assert digests(a) == digests(b) and len(digests(a)) == 2 + 4 * SCENES_PER_LOG


def test_corrupt_or_unknown_scene_files_name_the_file(tmp_path):
    _, out = build(tmp_path, [VAL])
    cache = MetricCache(out)
    token = cache.tokens[0]
    path = out / cache.entry(token)["file"]
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(UserError, match=f"{path}: not a scene-inputs safetensors file"):
        cache.load(token)
    with pytest.raises(UserError, match="no scene with token 'nope'"):
        cache.load("nope")
    (out / "index.json").write_text(json.dumps({"format": "other", "version": 1}))
    with pytest.raises(UserError, match="format 'other' v1, expected 'brainwam-metric-cache' v4$"):
        MetricCache(out)


def test_an_older_cache_is_refused_in_one_line(tmp_path):
    # Version 1 held no simulated reference states (and version 2 not NAVSIM's
    # simulation): its index and its scene files are both refused, each with one line
    # saying what to do.
    _, out = build(tmp_path, [VAL])
    cache = MetricCache(out)
    token = cache.tokens[0]
    path = out / cache.entry(token)["file"]
    arrays, header = cache.load(token).to_arrays()
    SceneInputs.from_arrays(arrays, header)
    for key in ("pdm_closed_states", "human_states"):
        del arrays[key]
    with pytest.raises(
        UserError,
        match=r"^x\.safetensors: header\.format: scene inputs of format 1, this scorer "
        r"reads format 4: rebuild the metric cache$",
    ) as err:
        SceneInputs.from_arrays(arrays, {**header, "format": 1}, where="x.safetensors")
    assert "\n" not in str(err.value)
    index = json.loads((out / "index.json").read_text())
    (out / "index.json").write_text(json.dumps({**index, "version": 1}))
    with pytest.raises(UserError, match=r"v1, expected 'brainwam-metric-cache' v4 \(an older cache: rebuild it") as err:
        MetricCache(out)
    assert "\n" not in str(err.value) and path.exists()


def test_scenes_hold_the_references_simulated_once(tmp_path):
    # The stored states are exactly what simulating the stored plans gives, so scoring
    # from them changes nothing.
    _, out = build(tmp_path, [VAL])
    cache = MetricCache(out)
    for token in cache.tokens:
        inputs = cache.load(token)
        assert inputs.pdm_closed_states.shape == inputs.human_states.shape == (41, 11)
        np.testing.assert_array_equal(
            inputs.pdm_closed_states, simulate_plan(inputs, inputs.pdm_closed_trajectory, inputs.plan_interval_s)
        )
        np.testing.assert_array_equal(
            inputs.human_states, simulate_plan(inputs, inputs.human_future, inputs.plan_interval_s)
        )
