"""The contract's extensions for recorded logs (NAVSIM): richer maps, changing routes,
frame tokens, time gaps, any number of cameras, faster cameras, agents in base_link,
split topics, and the checks closed on third-party logs."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
from pathlib import Path

import numpy as np
import pytest
import shapely

from base.errors import UserError
from drive.logs import reader as L
from drive.logs.cutting import scenes_from_log
from drive.logs.reader import Gap, LogError, open_log
from drive.logs.scenes import scene_token, split_of
from tests.drive.conftest import json_message, read_messages, rewrite, write_messages

T0 = 1_700_000_000 * 1_000_000_000
SEC = 1_000_000_000
MS = 1_000_000
FRONT = "/cam_front/image_rect_compressed"


def _err(path, **kwargs) -> str:
    with pytest.raises(LogError) as info:
        open_log(path, **kwargs)
    msg = str(info.value)
    assert "\n" not in msg and str(path) in msg
    return msg


def _arr(h, a) -> None:
    a = np.asarray(a)
    if a.dtype.kind == "f":
        a = np.round(a.astype(np.float64), 6) + 0.0  # +0.0: no negative zeros
    h.update(str(a.shape).encode())
    h.update(np.ascontiguousarray(a).tobytes())


def scene_digest(s) -> str:
    """Everything a scene held before the contract was extended, hashed (floats to 1e-6)."""
    h = hashlib.sha256()
    h.update(f"{s.log_id}|{s.token}|{s.timestamp_ns}|{s.split}|{s.camera_names}|{s.command}|{s.instruction}".encode())
    assert sorted(s.images) == sorted(s.camera_names)
    for name in s.camera_names:
        h.update(hashlib.sha256(s.images[name]).digest())
    for jpg in s.future_front:
        h.update(hashlib.sha256(jpg).digest())
    for name in sorted(s.calibrations):
        c = s.calibrations[name]
        h.update(f"{c.name}|{c.frame_id}|{c.width}|{c.height}|{c.distortion_model}".encode())
        for a in (c.K, c.D, c.translation, c.rotation):
            _arr(h, a)
    for a in (
        s.ego_history,
        s.ego_status,
        s.target,
        s.ego_pose,
        s.ego_velocity,
        s.ego_acceleration,
        s.route_centerline,
        s.human_trajectory,
        s.past_human_trajectory,
        s.ego_states_10hz,
    ):
        _arr(h, a)
    h.update(repr(s.vehicle).encode())
    for e in s.map_elements:
        h.update(f"{e.id}|{e.kind}|{e.incoming}|{e.outgoing}|{e.intersection_id}|{e.has_traffic_light}".encode())
        _arr(h, e.polygon)
        if e.centerline is not None:
            _arr(h, e.centerline)
    h.update(repr(s.route_lane_ids).encode())
    h.update(repr((s.agents.track_ids, s.agents.categories)).encode())
    for a in (s.agents.times_s, s.agents.boxes, s.agents.valid, s.traffic_lights.states):
        _arr(h, a)
    h.update(repr(s.traffic_lights.lane_connector_ids).encode())
    return h.hexdigest()[:16]


def _log_digest(scenes) -> str:
    return hashlib.sha256("".join(scene_digest(s) for s in scenes).encode()).hexdigest()[:16]


@pytest.fixture(scope="module")
def three_view(tmp_path_factory) -> Path:
    from drive.world import generate

    out = tmp_path_factory.mktemp("three_view")
    manifest = generate(out, logs=1, seconds=7.0, seed=5, workers=1, views=3, width=256, height=128)
    return out / manifest["logs"][0]["file"]


@pytest.fixture(scope="module")
def originals(log_paths) -> dict[int, list]:
    return {i: list(scenes_from_log(log_paths[i])) for i in (0, 2, JUNCTION)}


# ------------------------------------------------------------- synthetic logs unchanged
# Computed with the code before the contract was extended (commit c614e54): count, first
# token and a digest of every scene of the log. Recomputed when the world was redesigned
# (scenario cycle, stratified splits), by running that commit's scenes_from_log on the
# new world's logs; the current reader gives the same values. Recomputed again when the
# world's map gained NAVSIM's roadblocks (each road's directions, the junction's roadblock
# connectors) and its route their ids: the commit before (a106f08) cutting the new logs,
# which the current cutter matches with route_rule="lanes"; by NAVSIM's rule (the default)
# only the route differs (NAVSIM_ROUTE). Recomputed so again (a106f08's cutter, the
# current one agreeing) when the braking lead was made to brake to a stop, which changes
# the logs of recipe 0 (log 0 and the three-view log).
BEFORE = {
    0: (9, "e914e6eba7781bb0", "ebbccda6cb869b5a"),
    1: (9, "8ea8ed342fa1df8a", "6d280b2e5a32b6dc"),
    2: (9, "bc2015f97403e651", "fd1fee8410fefae0"),
}
BEFORE_THREE_VIEW = (3, "887fe33bc16b79c9", "b7e0f48ba0028c84")
NAVSIM_ROUTE = {0: "931953d79e868d68", 1: "bfe1e5566624c24a", 2: "4aac99107d5e8451", "three": "ef79caf3dbc04dcc"}


def test_synthetic_scenes_are_unchanged(log_paths, three_view):
    for i, expected in BEFORE.items():
        stats: dict[str, int] = {}
        sc = list(scenes_from_log(log_paths[i], stats=stats, route_rule="lanes"))
        assert (len(sc), sc[0].token, _log_digest(sc)) == expected, log_paths[i].name
        assert stats == {"anchors": 21, "scenes": 9, "history before log start": 4, "future past log end": 8}
        navsim = list(scenes_from_log(log_paths[i]))
        assert _log_digest(navsim) == NAVSIM_ROUTE[i]
        for a, b in zip(navsim, sc):  # all but the route as before
            same = dataclasses.replace(a, route_lane_ids=b.route_lane_ids, route_centerline=b.route_centerline)
            assert scene_digest(same) == scene_digest(b)
    sc = list(scenes_from_log(three_view, route_rule="lanes"))
    assert (len(sc), sc[0].token, _log_digest(sc)) == BEFORE_THREE_VIEW
    assert _log_digest(list(scenes_from_log(three_view))) == NAVSIM_ROUTE["three"]
    log = open_log(log_paths[0])
    assert log.gaps == [] and log.frame_tokens == {} and len(log.routes) == 1
    blocks = tuple(
        dict.fromkeys(log.map.lanes.get(k, log.map.lane_connectors.get(k))["roadblock_id"] for k in log.route_lane_ids)
    )
    assert log.routes[0][1].roadblock_ids == blocks and log.route_lane_ids == log.routes[0][1].lane_ids


# ---------------------------------------------------------------------- agents
def test_categories_are_the_scorers():
    from drive.pdm.inputs import CATEGORIES

    assert L.CATEGORIES == CATEGORIES


def _set_meta(d: bytes, t: int, when: int, change) -> bytes:
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    if t != when:
        return d
    m = SceneUpdate.FromString(d)
    change(m.entities[0])
    return m.SerializeToString()


@pytest.mark.parametrize("case", ["unknown", "missing"])
def test_agent_category_is_checked(log_paths, tmp_path, case):
    bad = tmp_path / f"category_{case}.mcap"

    def change(e):
        kv = next(kv for kv in e.metadata if kv.key == "category")
        if case == "unknown":
            kv.value = "truck"
        else:
            e.metadata.remove(kv)

    rewrite(
        log_paths[2],
        bad,
        lambda topic, s, e, t, d: (
            topic,
            s,
            e,
            t,
            _set_meta(d, t, T0 + 2 * SEC, change) if topic == L.AGENTS_TOPIC else d,
        ),
    )
    msg = _err(bad)
    assert "topic /markers/agents" in msg and "log time 2.000 s" in msg
    assert ("'truck'" in msg and "vehicle" in msg) if case == "unknown" else "no category" in msg


def _poses(path) -> dict[int, tuple[float, float, float]]:
    log = open_log(path, validate_images=False)
    return {int(t): tuple(p) for t, p in zip(log.pose_times, log.poses)}


def _to_base_link(d: bytes, ego: tuple[float, float, float]) -> bytes:
    """The same SceneUpdate with every entity relative to the ego rear axle."""
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    from drive.logs.reader import yaw_of
    from drive.logs.writer import quat_from_yaw

    m = SceneUpdate.FromString(d)
    x0, y0, h0 = ego
    c, s = np.cos(h0), np.sin(h0)
    for e in m.entities:
        e.frame_id = "base_link"
        p = e.cubes[0].pose
        dx, dy = p.position.x - x0, p.position.y - y0
        p.position.x, p.position.y = c * dx + s * dy, -s * dx + c * dy
        o = p.orientation
        o.x, o.y, o.z, o.w = quat_from_yaw(yaw_of(np.array([o.x, o.y, o.z, o.w])) - h0)
        meta = {kv.key: kv for kv in e.metadata}
        vx, vy = float(meta["vx"].value), float(meta["vy"].value)
        meta["vx"].value, meta["vy"].value = repr(float(c * vx + s * vy)), repr(float(-s * vx + c * vy))
    return m.SerializeToString()


def test_agents_in_base_link_give_the_same_tracks(log_paths, tmp_path):
    src = log_paths[0]
    poses = _poses(src)
    dst = tmp_path / "base_link.mcap"
    rewrite(
        src,
        dst,
        lambda topic, s, e, t, d: (topic, s, e, t, _to_base_link(d, poses[t]) if topic == L.AGENTS_TOPIC else d),
    )
    a, b = open_log(src), open_log(dst)
    assert sorted(a.tracks) == sorted(b.tracks) and len(a.tracks) > 3
    for k, tr in a.tracks.items():
        assert tr.category == b.tracks[k].category and np.array_equal(tr.times, b.tracks[k].times)
        other = b.tracks[k].states
        cols = [0, 1, 3, 4, 5, 6, 7]
        assert np.allclose(tr.states[:, cols], other[:, cols], rtol=0, atol=1e-9), k
        dh = tr.states[:, 2] - other[:, 2]
        assert np.allclose(np.arctan2(np.sin(dh), np.cos(dh)), 0.0, atol=1e-12), k  # equal up to 2 pi
    assert any(np.abs(tr.states[:, 6:8]).max() > 1.0 for tr in a.tracks.values())  # moving agents were rotated

    odd = tmp_path / "odom.mcap"

    def odom(e):
        e.frame_id = "odom"

    rewrite(
        src,
        odd,
        lambda topic, s, e, t, d: (
            topic,
            s,
            e,
            t,
            _set_meta(d, t, T0 + 3 * SEC, odom) if topic == L.AGENTS_TOPIC else d,
        ),
    )
    msg = _err(odd)
    assert "topic /markers/agents" in msg and "log time 3.000 s" in msg and "'odom'" in msg

    # base_link needs the ego pose at the message's time: here the poses end at 9.5 s
    short = tmp_path / "short_poses.mcap"
    rewrite(
        dst,
        short,
        lambda topic, s, e, t, d: None if (topic == L.TF_TOPIC and t > T0 + 95 * SEC // 10) else (topic, s, e, t, d),
    )
    msg = _err(short)
    assert "topic /markers/agents" in msg and "log time 9.600 s" in msg and "base_link" in msg


# ------------------------------------------------------------------- vehicle metadata
@pytest.mark.parametrize(
    "vehicle, expect",
    [
        ({"wheelbase": 3.0, "mass": 2100}, "unknown key 'mass'"),
        ({"rear_axle_to_front": 4.0, "rear_axle_to_rear": 1.0, "length": 5.5}, "length 5.5"),
        ({"width": -2.0}, "vehicle.width: must be a positive number"),
        ({"width": "wide"}, "width must be a number"),
        ([1, 2], "must be a JSON object"),
    ],
)
def test_vehicle_metadata_is_checked(log_paths, tmp_path, vehicle, expect):
    msgs, meta = read_messages(log_paths[2])
    bad = tmp_path / "vehicle.mcap"
    write_messages(bad, msgs, {**meta, "log-info": {**meta["log-info"], "vehicle": json.dumps(vehicle)}})
    msg = _err(bad)
    assert "metadata log-info.vehicle" in msg and expect in msg


def test_partial_vehicle_takes_the_pacifica_for_the_rest(log_paths, tmp_path):
    msgs, meta = read_messages(log_paths[2])
    good = tmp_path / "vehicle_partial.mcap"
    vehicle = {"rear_axle_to_front": 3.9, "rear_axle_to_rear": 1.0, "length": 4.9}
    write_messages(good, msgs, {**meta, "log-info": {**meta["log-info"], "vehicle": json.dumps(vehicle)}})
    v = open_log(good, validate_images=False).vehicle
    assert (v.rear_axle_to_front, v.rear_axle_to_rear, v.length, v.width, v.wheelbase) == (3.9, 1.0, 4.9, 2.297, 3.089)


# ---------------------------------------------------------------------- split topics
def test_topic_split_over_two_encodings(log_paths, tmp_path):
    from tests.drive.test_foreign_logs import _same_scenes, _to_foxglove_json

    src = log_paths[0]
    msgs, meta = read_messages(src)
    out, k = [], {L.TF_TOPIC: 0, L.AGENTS_TOPIC: 0}
    for topic, sname, senc, sdata, enc, t, data in msgs:
        if topic in k:
            k[topic] += 1
            if k[topic] % 2:  # every other message as Foxglove JSON, on a second channel
                out.append(
                    (topic, sname, "jsonschema", b'{"type": "object"}', "json", t, _to_foxglove_json(sname, data))
                )
                continue
        out.append((topic, sname, senc, sdata, enc, t, data))
    dst = tmp_path / "split.mcap"
    write_messages(dst, out, meta)
    log = open_log(dst)
    assert log.schemas[L.TF_TOPIC] == ("foxglove.FrameTransform", "json+protobuf")
    assert log.schemas[L.AGENTS_TOPIC] == ("foxglove.SceneUpdate", "json+protobuf")
    _same_scenes(src, dst)

    renamed = [
        (m[0], "foxglove.PoseInFrame", *m[2:]) if m[0] == L.TF_TOPIC and m[5] >= T0 + 4 * SEC else m for m in msgs
    ]
    bad = tmp_path / "split_schemas.mcap"
    write_messages(bad, renamed, meta)
    msg = _err(bad)
    assert "topic /tf" in msg and "log time 4.000 s" in msg and "different schemas" in msg
    assert "foxglove.PoseInFrame" in msg and "foxglove.FrameTransform" in msg


# ----------------------------------------------------------------------- maps and routes
# Log 5 of the set (recipe 5 of the scenario cycle): a T-junction with arms 0, 1 and 3, the
# ego turning left from in_0_0 through conn_0_3_0 onto out_3_0. It waits at its red light
# just before the junction and moves off about 6 s into the log, so the futures of the last
# scenes drive in_0_0 outside the junction.
JUNCTION = 5
SQUARE = [[13.0, 3.5], [13.0, 0.0], [245.0, 0.0], [245.0, 3.5]]  # in_0_0, drawn from another corner


def _rich_map(obj: dict) -> dict:
    """The t-junction map with NAVSIM's extra layers: roadblocks holding each arm's lanes,
    roadblock connectors holding the connectors, a car park, a walkway, stop lines."""
    arm = {lane["id"]: lane["id"].split("_")[1] for lane in obj["lanes"]}
    for lane in obj["lanes"]:
        lane["roadblock_id"] = f"road_{arm[lane['id']]}"
        if lane["id"] == "in_0_0":
            lane["polygon"] = SQUARE
    pairs = set()
    for c in obj["lane_connectors"]:
        a, b = c["id"].split("_")[1:3]
        pairs.add((a, b))
        c["roadblock_id"] = f"rbc_{a}_{b}"
        c["stop_line_ids"] = [f"stop_{a}"]
    junction = next(i["polygon"] for i in obj["intersections"])
    # one roadblock per arm, both directions: the world's two halves of each arm joined
    halves: dict[str, list] = {}
    areas = []
    for area in obj["drivable_areas"]:
        if area["id"].startswith("road_"):
            arm_id = "_".join(area["id"].split("_")[:2])
            if arm_id not in halves:
                areas.append({"id": arm_id, "type": "roadblock"})
            halves.setdefault(arm_id, []).append(shapely.Polygon(area["polygon"]))
        else:
            areas.append(area)
    for area in areas:
        if area["id"] in halves:
            joined = shapely.unary_union(halves[area["id"]])
            area["polygon"] = [list(p) for p in joined.exterior.coords[:-1]]
    obj["drivable_areas"] = areas
    obj["drivable_areas"].append(
        {"id": "park_0", "polygon": [[20, 20], [40, 20], [40, 40], [20, 40]], "type": "car_park"}
    )
    obj["roadblock_connectors"] = [{"id": f"rbc_{a}_{b}", "polygon": junction} for a, b in sorted(pairs)]
    obj["walkways"] = [{"id": "walk_0", "polygon": [[-20, 20], [-14, 20], [-14, 40], [-20, 40]]}]
    line = [[13, 9], [13, 1], [14, 1], [14, 9]]
    obj["stop_lines"] = [
        {"id": f"stop_{a}", "polygon": line, "type": "traffic_light"} for a in sorted({a for a, _ in pairs})
    ]
    return obj


ROUTE_A = ["in_0_0", "conn_0_3_0", "out_3_0"]
ROUTE_B = {"lane_ids": ["conn_0_3_0", "out_3_0"], "roadblock_ids": ["road_0", "rbc_0_3", "road_3"]}


def _with_map_and_routes(src: Path, dst: Path, change_map=_rich_map, route_b: dict = ROUTE_B) -> None:
    """The map made richer; the log's route moved to 3 s; a second route from 4.5 s."""
    msgs, meta = read_messages(src)
    out = []
    for m in msgs:
        if m[0] == L.MAP_TOPIC:
            m = json_message(L.MAP_TOPIC, "brainwam.Map", change_map(json.loads(m[6])), m[5])
        elif m[0] == L.ROUTE_TOPIC:
            obj = json.loads(m[6])
            assert obj["lane_ids"] == ROUTE_A
            # route A names lanes only (the world's roadblocks are not the rich map's)
            route_a = {"lane_ids": obj["lane_ids"], "timestamp_ns": T0 + 3 * SEC}
            m = json_message(L.ROUTE_TOPIC, "brainwam.Route", route_a, T0 + 3 * SEC)
        out.append(m)
    t = T0 + 45 * SEC // 10
    out.append(json_message(L.ROUTE_TOPIC, "brainwam.Route", {"timestamp_ns": t, **route_b}, t))
    write_messages(dst, out, meta)


def test_map_layers_and_changing_routes(log_paths, tmp_path, originals):
    from drive.pdm import score_scene
    from drive.pdm.metric_cache import scene_inputs

    dst = tmp_path / "rich.mcap"
    _with_map_and_routes(log_paths[JUNCTION], dst)
    log = open_log(dst)
    m = log.map
    assert np.array_equal(m.lane_polygon("in_0_0"), np.array(SQUARE))
    assert np.array_equal(
        m.lane_polygon("in_0_1"),
        np.concatenate([m.lanes["in_0_1"]["left_boundary"], m.lanes["in_0_1"]["right_boundary"][::-1]]),
    )
    assert m.drivable_area_types == {
        "road_0": "roadblock",
        "road_1": "roadblock",
        "road_3": "roadblock",
        "junction_0": "generic",
        "park_0": "car_park",
    }
    assert m.roadblocks == ("road_0", "road_1", "road_3")
    assert sorted(m.roadblock_connectors) == ["rbc_0_1", "rbc_0_3", "rbc_1_0", "rbc_1_3", "rbc_3_0", "rbc_3_1"]
    assert list(m.walkways) == ["walk_0"] and m.stop_lines["stop_0"]["type"] == "traffic_light"
    assert [(t - T0, r.lane_ids, r.roadblock_ids) for t, r in log.routes] == [
        (3 * SEC, tuple(ROUTE_A), ()),
        (45 * SEC // 10, tuple(ROUTE_B["lane_ids"]), tuple(ROUTE_B["roadblock_ids"])),
    ]
    assert log.route_lane_ids == tuple(ROUTE_A)

    before = originals[JUNCTION]
    on_route_b = ("conn_0_3_0", "out_3_0", "in_0_0", "in_0_1", "in_3_0", "in_3_1", "out_0_0", "out_0_1", "out_3_1")
    # the rule before (route_rule="lanes"): route B's lane ids first, its centreline theirs
    lanes_rule = list(scenes_from_log(log, route_rule="lanes"))
    # NAVSIM's (the default): its roadblocks' lanes block by block, the centreline its
    # Dijkstra's from the ego's lane (in_0_0), the baseline paths concatenated
    scenes = list(scenes_from_log(log))
    assert [s.timestamp_ns for s in scenes] == [s.timestamp_ns for s in before]
    navsim_lanes = ("out_0_0", "in_0_0", "out_0_1", "in_0_1", "conn_0_3_0", "out_3_0", "in_3_0", "out_3_1", "in_3_1")
    navsim_line = np.concatenate([m.centerline(k) for k in ("in_0_0", "conn_0_3_0", "out_3_0")])
    before_lanes = list(scenes_from_log(log_paths[JUNCTION], route_rule="lanes"))
    for s, old, b, bl in zip(scenes, lanes_rule, before, before_lanes):
        assert np.array_equal(s.target, b.target) and s.token == b.token
        if s.timestamp_ns < T0 + 45 * SEC // 10:
            # the first route holds from the log start, though its message is at 3 s; it
            # names no roadblocks, so both rules take its lane ids
            for r in (s, old):
                assert r.route_lane_ids == tuple(ROUTE_A)
                assert np.array_equal(r.route_centerline, bl.route_centerline)
        else:
            assert old.route_lane_ids == on_route_b
            assert np.allclose(old.route_centerline[0, :2], m.lane_connectors["conn_0_3_0"]["centerline"][0])
            assert len(old.route_centerline) < len(bl.route_centerline)
            assert s.route_lane_ids == navsim_lanes
            assert np.array_equal(s.route_centerline[:, :2], navsim_line)
    s = scenes[-1]
    kinds = {e.kind for e in s.map_elements}
    assert kinds == {
        "lane",
        "lane_connector",
        "intersection",
        "drivable_area",
        "crosswalk",
        "roadblock_connector",
        "walkway",
        "stop_line",
    }
    by_id = {(e.kind, e.id): e for e in s.map_elements}
    assert by_id["drivable_area", "park_0"].type == "car_park"
    assert by_id["drivable_area", "junction_0"].type == "generic"
    assert by_id["stop_line", "stop_0"].type == "traffic_light"
    assert by_id["lane", "in_0_0"].roadblock_id == "road_0"
    assert np.array_equal(by_id["lane", "in_0_0"].polygon, np.array(SQUARE))
    assert by_id["lane_connector", "conn_0_3_0"].roadblock_id == "rbc_0_3"
    assert by_id["lane_connector", "conn_0_3_0"].stop_line_ids == ("stop_0",)
    # The scorer ignores the new kinds.  The human drives in_0_0, which only the roadblock
    # set puts on route B: with route B's lane ids alone, driving direction would fail.
    inputs = scene_inputs(s)
    assert set(inputs.route.lane_ids) == set(on_route_b)
    # The scorer gets each area's type: the generic junction area is carried, not drivable.
    types = dict(zip(inputs.map.drivable_areas.ids, inputs.map.drivable_area_types))
    assert types["park_0"] == "car_park" and types["junction_0"] == "generic"
    assert dict(zip(inputs.map.drivable_areas.ids, inputs.map.dac_drivable_mask))["junction_0"] == False  # noqa: E712
    assert score_scene(inputs, inputs.human_future, "v2")["ddc"] == 1.0
    lanes_only = scene_inputs(dataclasses.replace(s, route_lane_ids=tuple(ROUTE_B["lane_ids"])))
    assert score_scene(lanes_only, lanes_only.human_future, "v2")["ddc"] < 1.0


@pytest.mark.parametrize(
    "route_b, expect",
    [
        ({"lane_ids": ["conn_0_3_0"], "roadblock_ids": ["road_9"]}, "route roadblock 'road_9'"),
        ({"lane_ids": ["conn_0_3_0"], "roadblock_ids": ["junction_0"]}, "route roadblock 'junction_0'"),
        ({"lane_ids": ["conn_0_3_0", "nowhere"]}, "route lane 'nowhere' not in the map"),
    ],
)
def test_routes_are_checked_against_the_map(log_paths, tmp_path, route_b, expect):
    bad = tmp_path / "bad_route.mcap"
    _with_map_and_routes(log_paths[JUNCTION], bad, route_b=route_b)
    msg = _err(bad)
    assert "topic /route" in msg and "log time 4.500 s" in msg and expect in msg


def _dup_area(obj):
    obj["drivable_areas"].append(dict(obj["drivable_areas"][0]))
    return obj


def _clash(obj):
    obj["lane_connectors"][0]["id"] = obj["lanes"][0]["id"]
    return obj


def _bad_stop(obj):
    obj = _rich_map(obj)
    obj["stop_lines"][0]["type"] = "rumble_strip"
    return obj


def _bad_area_type(obj):
    obj["drivable_areas"][0]["type"] = "parking"
    return obj


@pytest.mark.parametrize(
    "change, expect",
    [
        (_dup_area, "drivable_areas id 'road_0_out' appears twice"),
        (_clash, "is both a lane and a lane connector"),
        (_bad_stop, "stop_lines/0/type"),
        (_bad_area_type, "drivable_areas/0/type"),
    ],
)
def test_map_is_checked(log_paths, tmp_path, change, expect):
    bad = tmp_path / "bad_map.mcap"
    _with_map_and_routes(log_paths[JUNCTION], bad, change_map=change)
    msg = _err(bad)
    assert "topic /map" in msg and "log time 0.000 s" in msg and expect in msg


# ------------------------------------------------------------------------- frame tokens
def _with_tokens(src: Path, dst: Path, tokens: dict[int, str]) -> None:
    msgs, meta = read_messages(src)
    msgs += [
        json_message(L.FRAME_TOKEN_TOPIC, "brainwam.FrameToken", {"timestamp_ns": t, "token": tok}, t)
        for t, tok in tokens.items()
    ]
    write_messages(dst, msgs, meta)


def test_frame_tokens_name_scenes(log_paths, tmp_path, originals):
    src = log_paths[2]
    log = open_log(src, validate_images=False)
    # 30 ms after each front frame (within the 60 ms match), but 80 ms after the 3.0 s frame
    tokens = {int(t) + (80 if t == T0 + 3 * SEC else 30) * MS: f"tok{k:04d}" for k, t in enumerate(log.front_frames)}
    dst = tmp_path / "tokens.mcap"
    _with_tokens(src, dst, tokens)
    log = open_log(dst)
    assert log.frame_tokens == tokens
    scenes = list(scenes_from_log(log))
    expect = [
        scene_token(log.log_id, s.timestamp_ns)
        if s.timestamp_ns == T0 + 3 * SEC
        else f"tok{(s.timestamp_ns - T0) // (SEC // 2):04d}"
        for s in originals[2]
    ]
    assert [s.token for s in scenes] == expect and expect[0] == "tok0004"
    assert all(np.array_equal(s.target, b.target) for s, b in zip(scenes, originals[2]))

    stats: dict[str, int] = {}
    wanted = {"tok0004", "tok0009", scene_token(log.log_id, T0 + 3 * SEC), "tok9999"}
    picked = list(scenes_from_log(log, tokens=wanted, stats=stats))
    assert [s.token for s in picked] == [expect[0], expect[2], "tok0009"]
    assert stats == {
        "anchors": 21,
        "scenes": 3,
        "history before log start": 4,
        "future past log end": 8,
        "not in tokens": 6,
    }
    with pytest.raises(UserError):
        list(scenes_from_log(log, tokens="tok0004"))

    bad = tmp_path / "dup_tokens.mcap"
    _with_tokens(src, bad, {T0 + 9 * SEC: "dup", T0 + 95 * SEC // 10: "dup"})
    msg = _err(bad)
    assert "topic /frame_token" in msg and "log time 9.500 s" in msg and "'dup'" in msg and "9.000 s" in msg


# ----------------------------------------------------------------------------- time gaps
def _is_pose(data: bytes) -> bool:
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform

    return FrameTransform.FromString(data).child_frame_id == "base_link"


@pytest.mark.parametrize("topic", [L.TF_TOPIC, FRONT, L.DYNAMICS_TOPIC, L.AGENTS_TOPIC])
def test_a_gap_drops_the_scenes_that_cross_it(log_paths, tmp_path, originals, topic):
    """Messages between 7.5 and 8.5 s dropped: scenes whose 6 s window (t0 - 2 ... t0 + 4 s)
    overlaps the gap go; the others are the scenes the whole log gives."""

    def drop(tp, s, e, t, d):
        if tp == topic and T0 + 75 * SEC // 10 < t < T0 + 85 * SEC // 10 and (tp != L.TF_TOPIC or _is_pose(d)):
            return None
        return tp, s, e, t, d

    dst = tmp_path / "gap.mcap"
    rewrite(log_paths[0], dst, drop)
    log = open_log(dst)
    assert log.gaps == [Gap(topic, T0 + 75 * SEC // 10, T0 + 85 * SEC // 10)]
    stats: dict[str, int] = {}
    scenes = list(scenes_from_log(log, stats=stats))
    assert [s.timestamp_ns - T0 for s in scenes] == [2 * SEC, 25 * SEC // 10, 3 * SEC, 35 * SEC // 10]
    assert [scene_digest(s) for s in scenes] == [scene_digest(s) for s in originals[0][:4]]
    front_frames = 20 if topic == FRONT else 21
    assert stats == {
        "anchors": front_frames,
        "scenes": 4,
        "history before log start": 4,
        "future past log end": front_frames - 13,
        "time gap": 5,
    }


def test_gaps_of_other_cameras_drop_only_their_frames(three_view, tmp_path):
    """Extra cameras `back` and `left_side` (copies of the front one); `left` lacks its
    2.5 s frame (that anchor goes) and `back` its 3.0 s frame (that scene has no back view)."""
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform

    msgs, meta = read_messages(three_view)
    out = []
    for m in msgs:
        topic, t, data = m[0], m[5], m[6]
        if topic == "/cam_left/image_rect_compressed" and t == T0 + 25 * SEC // 10:
            continue
        out.append(m)
        for cam in ("back", "left_side"):
            if topic == FRONT and not (cam == "back" and t == T0 + 3 * SEC):
                out.append((L.image_topic(cam), *m[1:]))
            elif topic == "/cam_front/camera_info":
                c = CameraCalibration.FromString(data)
                c.frame_id = L.camera_frame(cam)
                out.append((L.calibration_topic(cam), *m[1:6], c.SerializeToString()))
            elif topic == L.TF_TOPIC and FrameTransform.FromString(data).child_frame_id == "cam_front":
                f = FrameTransform.FromString(data)
                f.child_frame_id = L.camera_frame(cam)
                out.append((*m[:6], f.SerializeToString()))
    dst = tmp_path / "five_views.mcap"
    write_messages(dst, out, meta)
    log = open_log(dst)
    assert log.camera_names == ("front", "left", "right", "back", "left_side")
    assert sorted(log.gaps) == [
        Gap("/cam_back/image_rect_compressed", T0 + 25 * SEC // 10, T0 + 35 * SEC // 10),
        Gap("/cam_left/image_rect_compressed", T0 + 2 * SEC, T0 + 3 * SEC),
    ]
    stats: dict[str, int] = {}
    scenes = list(scenes_from_log(log, stats=stats))
    assert [s.timestamp_ns - T0 for s in scenes] == [2 * SEC, 3 * SEC]
    assert stats == {
        "anchors": 15,
        "scenes": 2,
        "history before log start": 4,
        "future past log end": 8,
        "camera left frame missing": 1,
    }
    assert scenes[0].camera_names == ("front", "left", "right", "back", "left_side")
    assert scenes[1].camera_names == ("front", "left", "right", "left_side")
    assert scenes[0].images["back"] == scenes[0].images["front"] == scenes[0].images["left_side"]
    assert set(scenes[1].images) == set(scenes[1].camera_names)
    assert np.array_equal(scenes[0].calibrations["back"].translation, scenes[0].calibrations["front"].translation)


def test_jpeg_check_decodes_nothing_without_validate_images(log_paths, monkeypatch):
    import cv2

    calls = []
    real = cv2.imdecode
    monkeypatch.setattr(cv2, "imdecode", lambda *a: calls.append(1) or real(*a))
    open_log(log_paths[2], validate_images=False)
    assert calls == []
    open_log(log_paths[2])
    assert len(calls) == 21


# ------------------------------------------------------------------------- faster cameras
def _fast_front(src: Path, dst: Path, times: list[int]) -> None:
    """The front camera at `times`: each frame the latest 2 Hz frame (same bytes)."""
    msgs, meta = read_messages(src)
    frames = sorted((m for m in msgs if m[0] == FRONT), key=lambda m: m[5])
    out = [m for m in msgs if m[0] != FRONT]
    for t in times:
        base = max((f for f in frames if f[5] <= t), key=lambda f: f[5])
        out.append((*base[:5], t, base[6]))
    write_messages(dst, out, meta)


def test_ten_hz_cameras_give_two_hz_scenes(log_paths, tmp_path, originals):
    dst = tmp_path / "front_10hz.mcap"
    _fast_front(log_paths[2], dst, [T0 + k * SEC // 10 for k in range(101)])
    log = open_log(dst)
    assert len(log.front_frames) == 101 and log.gaps == []
    assert [scene_digest(s) for s in scenes_from_log(log)] == [scene_digest(s) for s in originals[2]]
    every: dict[str, int] = {}
    assert len(list(scenes_from_log(log, scene_rate_hz=None, stats=every))) == 41  # 2.0 ... 6.0 s
    assert every["anchors"] == 101
    slow: dict[str, int] = {}
    got = [s.timestamp_ns - T0 for s in scenes_from_log(log, scene_rate_hz=1.0, stats=slow)]
    assert got == [k * SEC for k in range(2, 7)] and slow["anchors"] == 11
    with pytest.raises(UserError):
        list(scenes_from_log(log, scene_rate_hz=0.0))


def test_twelve_hz_jittered_cameras(log_paths, tmp_path):
    rng = np.random.default_rng(0)
    times = [T0 + round(k * SEC / 12) + int(rng.integers(-15, 16)) * MS for k in range(1, 120)]
    dst = tmp_path / "front_12hz.mcap"
    _fast_front(log_paths[2], dst, times)
    stats: dict[str, int] = {}
    scenes = list(scenes_from_log(dst, stats=stats))
    dt = np.diff([s.timestamp_ns for s in scenes]) / SEC
    assert len(scenes) >= 8 and np.all((dt >= 0.44) & (dt <= 0.56)), dt
    # the last frame is at 9.92 s: the anchor at 5.99 s has no frame within 60 ms of 9.99 s
    assert stats == {
        "anchors": 21,
        "scenes": 8,
        "history before log start": 4,
        "future past log end": 8,
        "future front frame missing": 1,
    }
    frames = open_log(dst, validate_images=False).front_frames
    for s in scenes:
        assert s.timestamp_ns in frames
        assert 1.9 < (s.timestamp_ns - T0) / SEC < 6.1


# ------------------------------------------------------------------------- split labels
def test_log_split_labels_the_scenes(log_paths, originals):
    p = log_paths[2]
    mine = split_of(p.stem, 0)
    other = next(k for k in ("train", "val", "test") if k != mine)
    relabelled = list(scenes_from_log(p, log_split=other))
    assert {s.split for s in relabelled} == {other}
    assert [s.token for s in relabelled] == [s.token for s in originals[2]]
    assert len(list(scenes_from_log(p, split=other, log_split=other))) == len(originals[2])
    stats: dict[str, int] = {}
    assert list(scenes_from_log(p, split=mine, log_split=other, stats=stats)) == []
    assert stats == {"anchors": 0, "scenes": 0}
    with pytest.raises(UserError):
        list(scenes_from_log(p, log_split="holdout"))


# ------------------------------------------------------------------------------- docs
def _schema_rows(name: str, schema: dict, where: str = "(message)"):
    req = list(schema.get("required", []))
    yield name, where, tuple(req), tuple(k for k in schema["properties"] if k not in req)
    for key, sub in schema["properties"].items():
        if sub.get("type") == "object" and "properties" in sub:
            yield from _schema_rows(name, sub, f"`{key}`")
        items = sub.get("items")
        if sub.get("type") == "array" and isinstance(items, dict) and "properties" in items:
            yield from _schema_rows(name, items, f"`{key}[]`")


def test_docs_field_table_matches_the_schemas():
    from drive.logs.schemas import SCHEMAS

    text = (Path(__file__).resolve().parents[2] / "docs" / "logs.md").read_text()
    section = text.split("### Message fields", 1)[1].split("\n#", 1)[0]
    documented = set()
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 4 or not cells[0].startswith("`brainwam."):
            continue

        def names(cell):
            return tuple(re.findall(r"`([^`]+)`", cell))

        documented.add((cells[0].strip("`"), cells[1], names(cells[2]), names(cells[3])))
    expected = {row for name, schema in SCHEMAS.items() for row in _schema_rows(name, schema)}
    assert documented == expected
    # and every message schema is in the topics table
    for name in SCHEMAS:
        assert f"`{name}`" in text.split("## Topics", 1)[1].split("\n## ", 1)[0], name


# ------------------------------------------------------------------- errors name a time
def test_a_missing_camera_mount_names_the_calibration(log_paths, tmp_path):
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform

    bad = tmp_path / "no_mount.mcap"
    rewrite(
        log_paths[2],
        bad,
        lambda topic, s, e, t, d: (
            None
            if (topic == L.TF_TOPIC and FrameTransform.FromString(d).child_frame_id == "cam_front")
            else (topic, s, e, t, d)
        ),
    )
    msg = _err(bad)
    assert "topic /cam_front/camera_info" in msg and "log time 10.000 s" in msg and "base_link->cam_front" in msg


def test_agent_velocity_must_be_a_number(log_paths, tmp_path):
    bad = tmp_path / "velocity.mcap"

    def change(e):
        next(kv for kv in e.metadata if kv.key == "vx").value = "fast"

    rewrite(
        log_paths[2],
        bad,
        lambda topic, s, e, t, d: (
            topic,
            s,
            e,
            t,
            _set_meta(d, t, T0 + 15 * SEC // 10, change) if topic == L.AGENTS_TOPIC else d,
        ),
    )
    msg = _err(bad)
    assert "topic /markers/agents" in msg and "log time 1.500 s" in msg and "'fast'" in msg
