"""The expert ego, over every generated scene: inside NAVSIM's comfort limits, on the
drivable area, collision-free, and never past a stop line on red."""

from __future__ import annotations

import numpy as np
import shapely
from scipy.signal import savgol_filter
from shapely.geometry import Polygon
from shapely.ops import unary_union

from drive.logs.cutting import scenes_from_log
from drive.logs.reader import open_log

DT = 0.1


def _savgol(x, window, poly, deriv=0):
    return savgol_filter(x, window_length=min(window, len(x)), polyorder=poly, deriv=deriv, delta=DT, mode="interp")


def _comfort(heading, v, ax, ay) -> dict[str, float]:
    """NAVSIM v2 comfort quantities (pdm_comfort_metrics windows) over a 10 Hz series."""
    h = np.unwrap(heading)
    ax_s = _savgol(ax, 8, 2)
    acc = _savgol(np.hypot(ax, ay), 8, 2)
    return {
        "lon_acc_min": float(ax_s.min()),
        "lon_acc_max": float(ax_s.max()),
        "lat_acc": float(np.abs(_savgol(ay, 8, 2)).max()),
        "jerk": float(np.abs(_savgol(acc, 15, 2, 1)).max()),
        "lon_jerk": float(np.abs(_savgol(ax_s, 15, 2, 1)).max()),
        "yaw_rate": float(np.abs(_savgol(h, 5, 2, 1)).max()),
        "yaw_acc": float(np.abs(_savgol(h, 5, 3, 2)).max()),
    }


def check_comfort(path) -> dict[str, float]:
    log = open_log(path, validate_images=False)
    c = _comfort(log.poses[:, 2], log.velocity[:, 0], log.acceleration[:, 0], log.acceleration[:, 1])
    assert -4.05 < c["lon_acc_min"] and c["lon_acc_max"] < 2.40, (path.name, c)
    assert c["lat_acc"] < 4.89 and c["jerk"] < 8.37 and c["lon_jerk"] < 4.13, (path.name, c)
    assert c["yaw_rate"] < 0.95 and c["yaw_acc"] < 1.93, (path.name, c)
    return c


def test_expert_comfort_limits(log_paths):
    worst = {}
    for path in log_paths:
        for k, val in check_comfort(path).items():
            worst[k] = max(worst.get(k, -np.inf), abs(val))
    # the set is not trivially calm: someone brakes and someone turns
    assert worst["lon_acc_min"] > 0.5 and worst["yaw_rate"] > 0.1


def _boxes(b: np.ndarray) -> np.ndarray:
    x, y, h, L, W = b[:, 0], b[:, 1], b[:, 2], b[:, 3], b[:, 4]
    c, s = np.cos(h), np.sin(h)
    corners = []
    for dx, dy in ((0.5, 0.5), (0.5, -0.5), (-0.5, -0.5), (-0.5, 0.5)):
        corners.append(np.stack([x + c * dx * L - s * dy * W, y + s * dx * L + c * dy * W], 1))
    return shapely.polygons(np.stack(corners, 1))


def check_road_and_collisions(path) -> int:
    """Checks every 10 Hz step of scenes 4 s apart; returns how many steps it checked."""
    checked = 0
    log = open_log(path, validate_images=False)
    m = log.map
    road = unary_union([Polygon(p) for p in [*m.drivable_areas.values(), *m.intersections.values()]]).buffer(0.05)
    scenes = list(scenes_from_log(log, stride=8))
    assert scenes
    for sc in scenes:
        for k, state in enumerate(sc.ego_states_10hz):
            ego = Polygon(sc.vehicle.footprint(state[1:4]))
            assert road.contains(ego), f"{path.name}: ego off the drivable area at t0+{k * DT:.1f}s"
            valid = sc.agents.valid[k]
            if valid.any():
                hit = shapely.intersects(_boxes(sc.agents.boxes[k, valid]), ego)
                ids = np.array(sc.agents.track_ids)[valid][hit]
                assert not hit.any(), f"{path.name}: ego collides with {list(ids)} at {sc.token} t0+{k * DT:.1f}s"
            checked += 1
    return checked


def test_expert_stays_on_road_and_never_collides(log_paths):
    assert sum(check_road_and_collisions(p) for p in log_paths) > 300


def check_red_lights(path) -> int | None:
    """Stop-line crossings checked (None without a signalised route); asserts none on red."""
    log = open_log(path, validate_images=False)
    conns = [
        lid
        for lid in log.route_lane_ids
        if lid in log.map.lane_connectors and log.map.lane_connectors[lid]["has_traffic_light"]
    ]
    if not conns:
        return None
    cid = conns[0]
    stop = log.map.lane_connectors[cid]["centerline"][0]
    entry_dir = np.diff(log.map.lane_connectors[cid]["centerline"][:2], axis=0)[0]
    entry_dir /= np.linalg.norm(entry_dir)
    front = log.poses[:, :2] + log.vehicle.rear_axle_to_front * np.stack(
        [np.cos(log.poses[:, 2]), np.sin(log.poses[:, 2])], 1
    )
    past = (front - stop) @ entry_dir > 0
    crossings = np.nonzero(~past[:-1] & past[1:])[0]
    for i in crossings:
        j = int(np.searchsorted(log.light_times, log.pose_times[i + 1], side="right")) - 1
        assert log.lights[j][cid] != "red", f"{path.name}: ego crossed the stop line on red"
    return len(crossings)


def test_expert_never_enters_on_red(log_paths):
    crossings = [n for n in map(check_red_lights, log_paths) if n is not None]
    assert len(crossings) >= 2 and sum(crossings) >= 1


def test_expert_scores_high_and_constant_velocity_clearly_less(log_paths):
    """NAVSIM v1 over the generated scenes: the logged expert's mean PDMS is >= 0.95 and
    constant velocity's clearly lower (every scene of every log, one every second)."""
    from drive.pdm import constant_velocity, score_scene
    from drive.pdm.metric_cache import scene_inputs

    expert, cv = [], []
    for path in log_paths:
        for scene in scenes_from_log(path, split_seed=0, stride=2):
            inputs = scene_inputs(scene)
            expert.append(score_scene(inputs, inputs.human_future, "v1"))
            cv.append(score_scene(inputs, constant_velocity(inputs), "v1"))
    mean = {k: float(np.mean([r[k] for r in expert])) for k in ("pdms", "nc", "dac", "ep")}
    cv_pdms = float(np.mean([r["pdms"] for r in cv]))
    assert len(expert) >= 30
    assert mean["pdms"] >= 0.95 and mean["nc"] == 1.0 and mean["dac"] == 1.0, mean
    assert cv_pdms <= mean["pdms"] - 0.1, (cv_pdms, mean)
