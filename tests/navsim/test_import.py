"""import_navsim's library path on fixtures in the exact NAVSIM/OpenScene format: what a
pickle, its blobs and the nuPlan map say comes out of the MCAP reader unchanged."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from drive.logs.cutting import scenes_from_log
from drive.logs.reader import open_log
from drive.navsim.importer import Importer, Layout, plan_import
from drive.navsim.source import NavsimError
from tests.navsim import fixture as F

COMMAND = {"left": "left", "forward": "straight", "right": "right", "unknown": "unknown"}


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    root = tmp_path_factory.mktemp("navsim")
    ds = F.write_navsim_dataset(
        root / "data",
        n_logs=3,
        frames_per_log=30,
        image_size=(160, 90),
        missing_blobs=3,
        drop_frames=2,
        with_lidar=False,
    )
    layout = Layout(ds.root, ds.split, ds.maps_root)
    importer = Importer(layout, root / "out", 120.0)
    plan = plan_import(layout)
    done = {}
    for path in plan.pickles:
        entry, stats = importer.convert(path, None)
        done[entry["log_id"]] = (entry, stats, open_log(root / "out" / entry["file"]))
    return ds, done


def _wrap(a):
    return np.arctan2(np.sin(a), np.cos(a))


def test_ego_commands_lights_and_tokens_round_trip(converted):
    ds, done = converted
    assert set(done) == set(ds.logs)
    for name, truth in ds.logs.items():
        _, stats, log = done[name]
        stamps = np.asarray(truth.timestamps_us, np.int64) * 1000
        assert np.array_equal(log.pose_times, stamps)
        assert np.allclose(log.poses[:, :2], truth.ego_xyz[:, :2], atol=1e-9, rtol=0)
        assert np.allclose(_wrap(log.poses[:, 2] - truth.ego_yaw), 0.0, atol=1e-9)
        assert np.allclose(log.velocity, truth.ego_dynamic_state[:, :2], atol=1e-12)
        assert np.allclose(log.acceleration, truth.ego_dynamic_state[:, 2:], atol=1e-12)
        assert log.commands == [COMMAND[c] for c in truth.commands]
        assert [dict(sorted(d.items())) for d in log.lights] == [
            dict(sorted((str(cid), "red" if red else "unknown") for cid, red in frame))
            for frame in truth.traffic_lights
        ]
        assert [log.frame_tokens[int(t)] for t in stamps] == truth.tokens
        assert stats["frames"] == len(truth.tokens)
        entry = done[name][0]
        assert entry["bytes"] == log.path.stat().st_size and "sha256" not in entry  # the manifest has it


def test_agents_are_global_boxes_with_stable_track_tokens(converted):
    ds, done = converted
    for name, truth in ds.logs.items():
        log = done[name][2]
        stamps = np.asarray(truth.timestamps_us, np.int64) * 1000
        for k, agents in enumerate(truth.agents):
            for tid, (x, y, h, length, width, height, vx, vy, cat) in agents.items():
                track = log.tracks[tid]
                (j,) = np.flatnonzero(track.times == stamps[k])
                got = track.states[j]
                assert track.category == cat
                assert np.hypot(got[0] - x, got[1] - y) <= F.YAW_ONLY_XY_TOL_M
                assert abs(_wrap(got[2] - h)) <= 1e-6
                assert np.allclose(got[3:6], (length, width, height), atol=1e-9)
                assert np.hypot(got[6] - vx, got[7] - vy) <= F.YAW_ONLY_VEL_TOL_MPS
        sightings = sum(len(a) for a in truth.agents)
        assert sum(len(t.times) for t in log.tracks.values()) == sightings


def test_routes_follow_the_scene_roadblocks(converted):
    ds, done = converted
    for name, truth in ds.logs.items():
        log = done[name][2]
        changes = [rb for k, rb in enumerate(truth.roadblock_ids) if k == 0 or rb != truth.roadblock_ids[k - 1]]
        assert [list(r.roadblock_ids) for _, r in log.routes] == [list(dict.fromkeys(rb)) for rb in changes]
        for _, route in log.routes:
            lanes = {**log.map.lanes, **log.map.lane_connectors}
            assert {lanes[i]["roadblock_id"] for i in route.lane_ids} <= set(route.roadblock_ids)
            # consecutive path elements are linked in the lane graph
            for a, b in zip(route.lane_ids, route.lane_ids[1:]):
                assert (
                    log.map.lane_connectors[b]["incoming_lane"] == a
                    if b in log.map.lane_connectors
                    else log.map.lane_connectors[a]["outgoing_lane"] == b
                )


def test_cameras_pass_jpeg_bytes_through_and_missing_blobs_are_reasons(converted):
    ds, done = converted
    missing_total = 0
    for name, truth in ds.logs.items():
        _, stats, log = done[name]
        frames = F.frames_of(ds, name)
        assert len(log.cameras) == 8
        missing = set(truth.missing_blobs)
        missing_total += len(missing)
        for cam, ours in (("CAM_F0", "front"), ("CAM_L2", "left_rear"), ("CAM_B0", "back")):
            stream = log.cameras[ours]
            want = [(k, f["cams"][cam]) for k, f in enumerate(frames) if (k, cam) not in missing]
            assert len(stream.jpegs) == len(want)
            for jpeg, (_, info) in zip(stream.jpegs, want):
                assert jpeg == (ds.sensor_root / info["data_path"]).read_bytes()
            assert np.allclose(stream.calibration["K"], frames[0]["cams"][cam]["cam_intrinsic"])
            assert np.allclose(stream.calibration["D"], frames[0]["cams"][cam]["distortion"])
            assert (stream.calibration["width"], stream.calibration["height"]) == (160, 90)
            assert np.allclose(stream.extrinsic[0], frames[0]["cams"][cam]["sensor2lidar_translation"])
        assert stats["skipped_images"] == ({"missing blob": len(missing)} if missing else {})
    assert missing_total == 3


def test_dropped_source_frames_are_counted_and_never_inside_a_scene(converted):
    ds, done = converted
    (gapped,) = [n for n, t in ds.logs.items() if t.dropped_frames]
    _, stats, log = done[gapped]
    assert stats["dropped_source_frames"] == 2 and stats["gaps"] == 1
    gap = next(g for g in log.gaps if g.topic == "/tf")
    counts: dict = {}
    scenes = list(scenes_from_log(log, stats=counts))
    assert scenes and counts["time gap"] > 0
    for s in scenes:
        assert not (s.timestamp_ns - 2_000_000_000 < gap.end_ns and gap.start_ns < s.timestamp_ns + 4_000_000_000)
        assert s.token in ds.logs[gapped].tokens  # NAVSIM's current-frame token


def test_map_keeps_navsim_drivable_set_and_lane_polygons(converted):
    ds, done = converted
    truth = ds.map_truth
    log = next(iter(done.values()))[2]
    m = log.map
    roadblocks = {str(f) for f in truth.ids("lane_groups_polygons")}
    types = m.drivable_area_types
    assert {i for i, t in types.items() if t == "roadblock"} <= roadblocks
    assert set(types.values()) <= {"roadblock", "car_park"}
    assert any(t == "car_park" for t in types.values())
    lanes = truth.geoms("lanes_polygons")
    for lid, lane in m.lanes.items():
        ring = np.asarray(lanes[int(lid)].exterior.coords)[:-1, :2]
        assert np.allclose(lane["polygon"], ring, atol=1e-3)  # 4-decimal rounding of UTM metres
    assert set(m.roadblock_connectors) and set(m.walkways) and set(m.stop_lines)


# ----------------------------------------------------------------------------- bad input


@pytest.fixture
def small(tmp_path):
    ds = F.write_navsim_dataset(tmp_path / "data", n_logs=1, frames_per_log=16, image_size=(64, 36), with_lidar=False)
    name = next(iter(ds.logs))
    return ds, name, Importer(Layout(ds.root, ds.split, ds.maps_root), tmp_path / "out", 120.0)


def _convert(ds, name, importer):
    return importer.convert(ds.log_path(name), None)


def test_wrong_key_types_name_file_frame_and_key(small):
    ds, name, importer = small
    original = F.frames_of(ds, name)
    frames = copy.deepcopy(original)
    frames[3]["timestamp"] = str(frames[3]["timestamp"])
    path = F.rewrite_log(ds, name, frames)
    with pytest.raises(NavsimError) as err:
        _convert(ds, name, importer)
    assert str(err.value) == (
        f"{path}: frame 3 (token {frames[3]['token']}): key 'timestamp': expected int microseconds, got str"
    )
    frames = copy.deepcopy(original)
    frames[5]["anns"]["gt_boxes"] = frames[5]["anns"]["gt_boxes"][:, :6]
    F.rewrite_log(ds, name, frames)
    with pytest.raises(NavsimError, match=r"frame 5 \(token \w+\): key 'anns.gt_boxes': expected shape \(None, 7\)"):
        _convert(ds, name, importer)
    frames = copy.deepcopy(original)
    del frames[2]["cams"]["CAM_R2"]
    F.rewrite_log(ds, name, frames)
    with pytest.raises(NavsimError, match=r"frame 2 \(token \w+\): key 'cams.CAM_R2': missing"):
        _convert(ds, name, importer)
    assert not importer.out_dir.exists() or not list(importer.out_dir.iterdir())  # nothing half-written


def test_unknown_category_and_unknown_location(small):
    ds, name, importer = small
    original = F.frames_of(ds, name)
    frames = copy.deepcopy(original)
    k = next(i for i, f in enumerate(frames) if len(f["anns"]["gt_names"]))
    frames[k]["anns"]["gt_names"] = np.array(["spaceship"] + list(frames[k]["anns"]["gt_names"][1:]))
    F.rewrite_log(ds, name, frames)
    with pytest.raises(
        NavsimError, match=rf"frame {k} \(token \w+\): key 'anns.gt_names': unknown category 'spaceship'"
    ):
        _convert(ds, name, importer)
    frames = copy.deepcopy(original)
    for f in frames:
        f["map_location"] = "us-ca-nowhere"
    F.rewrite_log(ds, name, frames)
    with pytest.raises(
        NavsimError, match=r"frame 0 \(token \w+\): key 'map_location': unknown map location 'us-ca-nowhere'"
    ):
        _convert(ds, name, importer)


def test_missing_map_layer_is_named(small):
    ds, name, importer = small
    F.drop_layer(ds.maps_root, "us-pa-pittsburgh-hazelwood", "baseline_paths")
    with pytest.raises(NavsimError, match=r"map\.gpkg: layer baseline_paths missing$"):
        _convert(ds, name, importer)


def test_a_pickle_that_imports_anything_else_is_never_run(small, tmp_path, monkeypatch):
    ds, name, importer = small
    monkeypatch.chdir(tmp_path)
    F.write_evil_log(ds, name)
    with pytest.raises(NavsimError, match=r"pickle refers to posix\.system, which a NAVSIM log never holds"):
        _convert(ds, name, importer)
    assert not importer.out_dir.exists() or not list(importer.out_dir.iterdir())


def test_a_log_converts_with_the_collector_paused_and_resumes_it_after(small, monkeypatch):
    # The collector is paused for one log (drive/navsim/heap.py): on during a conversion it
    # walks the location's map every so often and finds nothing to free.
    import gc

    import drive.navsim.importer as importer_module

    ds, name, importer = small
    seen = []
    real = importer_module.parse_log

    def parse(obj, path):
        seen.append(gc.isenabled())
        return real(obj, path)

    monkeypatch.setattr(importer_module, "parse_log", parse)
    assert gc.isenabled()
    _convert(ds, name, importer)
    assert seen == [False] and gc.isenabled()
    frames = copy.deepcopy(F.frames_of(ds, name))
    frames[3]["timestamp"] = str(frames[3]["timestamp"])
    F.rewrite_log(ds, name, frames)
    with pytest.raises(NavsimError):
        _convert(ds, name, importer)
    assert seen == [False, False] and gc.isenabled()  # on again after a failure too
    gc.disable()
    try:
        with pytest.raises(NavsimError):
            _convert(ds, name, importer)
        assert not gc.isenabled()  # a caller's disabled collector stays disabled
    finally:
        gc.enable()
