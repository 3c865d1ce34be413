"""The metric cache starts the ego as NAVSIM's does: logged pose, velocity and
acceleration; steering angle and rate, yaw rate and yaw acceleration 0, even when the
logged ego is turning at t0 (navsim_scenario_utils.ego_status_to_ego_state)."""

from __future__ import annotations

import numpy as np

from drive.logs.cutting import scenes_from_log
from drive.pdm.metric_cache import scene_inputs
from drive.pdm.simulate import BICYCLE_STEP_S


def test_a_turning_ego_starts_without_steering_or_yaw_rate(log_paths):
    turning = [
        s
        for path in log_paths
        for s in scenes_from_log(path, split_seed=0, stride=4)
        if s.ego_states_10hz is not None and abs(float(s.ego_states_10hz[0, 6])) > 0.05
    ]
    assert turning, "the world has no scene whose ego turns at t0"
    scene = turning[0]
    inputs = scene_inputs(scene)
    ego = inputs.ego
    assert (ego.x, ego.y, ego.heading) == tuple(float(a) for a in scene.ego_pose)
    assert (ego.vx, ego.vy, ego.ax, ego.ay) == tuple(float(a) for a in (*scene.ego_velocity, *scene.ego_acceleration))
    assert (ego.steering_angle, ego.steering_rate, ego.yaw_rate, ego.yaw_acceleration) == (0.0, 0.0, 0.0, 0.0)
    # The human's rollout starts there: its first yaw acceleration is measured from 0.
    states = inputs.human_states
    np.testing.assert_array_equal(states[0], ego.to_array())
    assert states[1, 10] == states[1, 9] / BICYCLE_STEP_S
