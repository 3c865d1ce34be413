"""Scenes follow the training-sample contract; splits are by log."""

from __future__ import annotations

import numpy as np
import pytest

from base.errors import UserError
from drive.logs.cutting import scenes_from_log
from drive.logs.scenes import COMMANDS, FUTURE_S, HORIZON_STEPS, instruction_bytes, split_of, to_global, to_local


@pytest.fixture(scope="module")
def scenes(log_paths):
    return {p.stem: list(scenes_from_log(p)) for p in log_paths}


def test_scene_shapes_and_frames(scenes, log_paths):
    import cv2

    from drive.logs.reader import open_log

    sc = scenes[log_paths[2].stem]
    assert len(sc) == 21 - 4 - 8  # 10 s at 2 Hz: anchors with 2 s past and 4 s future
    s = sc[3]
    assert s.ego_history.shape == (4, 3) and s.ego_history.dtype == np.float32
    assert s.target.shape == (8, 3) and s.target.dtype == np.float32
    assert s.ego_status.shape == (8,) and s.ego_status.dtype == np.float32
    assert s.ego_status[4:].sum() == 1.0 and COMMANDS[int(np.argmax(s.ego_status[4:]))] == s.command
    assert s.camera_names == ("front",) and len(s.future_front) == 8
    for jpg in (s.images["front"], *s.future_front):
        assert cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR).shape == (64, 128, 3)
    assert s.agents.boxes.shape[0] == HORIZON_STEPS and s.agents.valid.shape[0] == HORIZON_STEPS
    assert s.traffic_lights.states.shape[0] == HORIZON_STEPS
    assert s.route_centerline.shape[1] == 3 and len(s.route_lane_ids) >= 1
    assert {e.kind for e in s.map_elements} >= {"lane", "drivable_area"}
    assert s.calibrations["front"].K.shape == (3, 3)
    # the images are the log's frames at t0 and t0 + 0.5 k
    log = open_log(log_paths[2])
    cam = log.cameras["front"]
    i = int(np.searchsorted(cam.times, s.timestamp_ns))
    assert s.images["front"] == cam.jpegs[i]
    assert s.future_front == tuple(cam.jpegs[i + 1 : i + 9])


def test_targets_are_the_future_in_the_current_frame(scenes):
    for sc in scenes.values():
        for s in sc:
            assert np.allclose(
                to_global(s.target.astype(np.float64), s.ego_pose)[:, :2], s.human_trajectory[:, :2], atol=1e-3
            )
            assert np.allclose(to_local(s.past_human_trajectory[-1:], s.ego_pose), 0.0, atol=1e-9)
            # moving forward in x, with the step sizes the logged speed allows
            steps = np.linalg.norm(np.diff(np.r_[np.zeros((1, 2)), s.target[:, :2]], axis=0), axis=1)
            assert np.all(steps <= 13.0 * 0.5) and np.all(s.target[:, 0] >= -1e-3)
            assert np.allclose(s.ego_states_10hz[::5, 1:3][1:], s.human_trajectory[:, :2], atol=1e-6)
    assert FUTURE_S[-1] == 4.0


def test_semantic_cues_vary(scenes):
    commands = {s.command for sc in scenes.values() for s in sc}
    assert "straight" in commands and commands & {"left", "right"}
    assert len({s.instruction for sc in scenes.values() for s in sc}) >= 4
    reds = [s for sc in scenes.values() for s in sc if s.traffic_lights.red_at(0)]
    assert reds, "no scene shows a red light"


def test_splits_are_by_log(scenes, log_paths):
    for log_id, sc in scenes.items():
        assert {s.split for s in sc} == {split_of(log_id, 0)}
    ids = [f"log-{i}" for i in range(2000)]
    got = [split_of(i, 3) for i in ids]
    assert got == [split_of(i, 3) for i in ids]  # deterministic
    frac = {k: got.count(k) / len(got) for k in ("train", "val", "test")}
    assert 0.75 < frac["train"] < 0.85 and 0.07 < frac["val"] < 0.13 and 0.07 < frac["test"] < 0.13
    assert got != [split_of(i, 4) for i in ids]  # the seed reshuffles
    p = log_paths[0]
    mine = split_of(p.stem, 0)
    other = next(k for k in ("train", "val", "test") if k != mine)
    assert list(scenes_from_log(p, split=other)) == []
    assert len(list(scenes_from_log(p, split=mine))) == len(scenes[p.stem])


def test_stride_and_bad_arguments(scenes, log_paths):
    p = log_paths[1]
    every_other = list(scenes_from_log(p, stride=2))
    assert [s.token for s in every_other] == [s.token for s in scenes[p.stem][::2]]
    with pytest.raises(UserError):
        list(scenes_from_log(p, split="holdout"))
    with pytest.raises(UserError):
        list(scenes_from_log(p, stride=0))


def test_instruction_bytes():
    b = instruction_bytes("Turn left at the intersection ahead.")
    assert b.dtype == np.uint8 and b.shape == (64,)
    assert bytes(b[: b.nonzero()[0][-1] + 1]).decode() == "Turn left at the intersection ahead."
    long = instruction_bytes("é" * 40)  # 80 bytes: cut on a character boundary
    assert bytes(long[long != 0]).decode() == "é" * 32
    odd = instruction_bytes("a" + "é" * 40)  # the 64th byte would split a character
    assert bytes(odd[odd != 0]).decode() == "a" + "é" * 31
