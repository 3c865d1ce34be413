"""The NAVSIM fixture generator writes what the format reference (shared/reference/navsim-data-format.md)
describes: read back here with pyogrio / geopandas / pickle / yaml / cv2, as NAVSIM and the devkit read it."""

from __future__ import annotations

import hashlib
import json
import math
import pickletools
import re

import cv2
import geopandas as gpd
import numpy as np
import pyogrio
import pytest
import shapely
import yaml
from shapely.geometry import Point, Polygon

from tests.navsim import fixture as fx

HEX16 = re.compile(r"^[0-9a-f]{16}$")
SPATIAL = [layer for layer in fx.FULL_LAYERS if layer != "meta"]
LOC = "us-pa-pittsburgh-hazelwood"


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return fx.write_navsim_dataset(
        tmp_path_factory.mktemp("navsim"),
        n_logs=3,
        frames_per_log=40,
        seed=0,
        missing_blobs=4,
        drop_frames=2,
        with_scene_filter=True,
        image_size=(320, 180),
    )


@pytest.fixture(scope="module")
def utm(ds):
    """Every layer as the devkit loads it: fid index, reprojected to meta.projectedCoordSystem."""
    return {layer: fx.read_layer_utm(ds.maps_root, LOC, layer) for layer in SPATIAL}


@pytest.fixture(scope="module")
def frames(ds):
    return {name: fx.frames_of(ds, name) for name in ds.logs}


def _drivable(utm):
    return shapely.union_all(
        [*utm["lane_groups_polygons"].geometry, *utm["intersections"].geometry, *utm["carpark_areas"].geometry]
    )


def _yaw(q):
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _footprint(x, y, yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    return [
        (x + c * a - s * b, y + s * a + c * b)
        for a in (fx.EGO_FRONT, -fx.EGO_REAR)
        for b in (fx.EGO_WIDTH / 2, -fx.EGO_WIDTH / 2)
    ]


# --------------------------------------------------------------------------------------- maps


def test_maps_root_has_all_four_locations(ds):
    meta = json.loads((ds.maps_root / "nuplan-maps-v1.0.json").read_text())
    assert meta == {
        "sg-one-north": {"version": "9.17.1964"},
        "us-ma-boston": {"version": "9.12.1817"},
        "us-nv-las-vegas-strip": {"version": "9.15.1915"},
        "us-pa-pittsburgh-hazelwood": {"version": "9.17.1937"},
    }
    assert ds.utm_epsg == {
        "sg-one-north": 32648,
        "us-ma-boston": 32619,
        "us-nv-las-vegas-strip": 32611,
        "us-pa-pittsburgh-hazelwood": 32617,
    }
    for loc, entry in meta.items():
        path = ds.maps_root / loc / entry["version"] / "map.gpkg"
        layers = dict(pyogrio.list_layers(path))
        want = fx.FULL_LAYERS if loc == LOC else fx.MINIMAL_LAYERS
        assert set(layers) == set(want) and layers["meta"] is None
        rows = gpd.read_file(path, layer="meta", engine="pyogrio")
        assert list(rows.columns) == ["key", "value"]
        assert dict(zip(rows.key, rows.value))["projectedCoordSystem"] == f"epsg:{ds.utm_epsg[loc]}"
        conns = fx.read_layer_utm(ds.maps_root, loc, "lane_connectors")
        origin = fx.LOCATIONS[loc][2]
        # stored as lon/lat, reprojected to the location's UTM zone they land at its origin
        assert pyogrio.read_info(path, layer="lane_connectors")["crs"] == "EPSG:4326"
        assert conns.geometry.distance(Point(origin)).max() < 300.0


def test_layers_are_lonlat_keyed_by_fid_and_equal_the_truth(ds, utm):
    truth = ds.map_truth
    path = truth.gpkg
    for layer in SPATIAL:
        info = pyogrio.read_info(path, layer=layer)
        assert info["crs"] == "EPSG:4326", layer
        raw = pyogrio.read_dataframe(path, layer=layer, fid_as_index=True)
        assert list(raw.index) == truth.ids(layer), layer
        if len(raw):
            x0, y0, x1, y1 = raw.total_bounds
            assert -80.1 < x0 < x1 < -79.8 and 40.3 < y0 < y1 < 40.5, layer  # Pittsburgh lon/lat
        for fid, geom in truth.geoms(layer).items():
            assert shapely.equals_exact(utm[layer].geometry[fid], geom, tolerance=1e-6), (layer, fid)
    assert pyogrio.read_info(path, layer="dubins_nodes")["features"] == 0
    assert dict(pyogrio.list_layers(path))["dubins_nodes"] == "Point"
    kinds = {
        "lanes_polygons": ["lane_fid", "lane_group_fid", "lane_index", "left_boundary_fid", "right_boundary_fid"],
        "lane_connectors": ["exit_lane_fid", "entry_lane_fid", "lane_group_connector_fid", "intersection_fid"],
        "gen_lane_connectors_scaled_width_polygons": ["lane_connector_fid"],
        "lane_group_connectors": ["from_lane_group_fid", "to_lane_group_fid", "intersection_fid"],
    }
    for layer, cols in kinds.items():
        for col in cols:
            assert utm[layer][col].dtype.kind == "i", (layer, col)
    for col in ("lane_fid", "lane_connector_fid"):
        assert utm["baseline_paths"][col].dtype.kind == "f"
    assert utm["lane_connectors"]["traffic_light_stop_line_fids"].map(type).eq(str).all()


def test_ids_link_across_layers(ds, utm):
    lanes, conns, gen = utm["lanes_polygons"], utm["lane_connectors"], utm["gen_lane_connectors_scaled_width_polygons"]
    lgs, lgcs, ixs, bps = (
        utm["lane_groups_polygons"],
        utm["lane_group_connectors"],
        utm["intersections"],
        utm["baseline_paths"],
    )
    assert (lanes.lane_fid == lanes.index).all()
    assert set(lanes.lane_group_fid) == set(lgs.index)
    assert all(sorted(g.lane_index) == [0, 1] for _, g in lanes.groupby("lane_group_fid"))
    bounds = set(utm["boundaries"].index)
    for frame in (lanes, lgs, gen):
        assert set(frame.left_boundary_fid) | set(frame.right_boundary_fid) <= bounds
    assert not set(lgs.index) & set(lgcs.index) and not set(lanes.index) & set(conns.index)
    assert set(conns.exit_lane_fid) | set(conns.entry_lane_fid) <= set(lanes.index)
    assert set(conns.lane_group_connector_fid) == set(lgcs.index)
    assert (conns.exit_lane_group_fid == lanes.lane_group_fid[conns.exit_lane_fid].values).all()
    assert (conns.entry_lane_group_fid == lanes.lane_group_fid[conns.entry_lane_fid].values).all()
    assert (lgcs.from_lane_group_fid[conns.lane_group_connector_fid].values == conns.exit_lane_group_fid).all()
    assert (lgcs.to_lane_group_fid[conns.lane_group_connector_fid].values == conns.entry_lane_group_fid).all()
    assert set(conns.intersection_fid) | set(lgcs.intersection_fid) <= set(ixs.index)
    assert sorted(ixs.intersection_type_fid) == [1, 5]
    assert gen.lane_connector_fid.is_unique and set(gen.lane_connector_fid) == set(conns.index)
    lane_rows, conn_rows = bps[bps.lane_connector_fid.isna()], bps[bps.lane_fid.isna()]
    assert len(lane_rows) + len(conn_rows) == len(bps)
    assert sorted(lane_rows.lane_fid.astype(int)) == sorted(lanes.index)
    assert sorted(conn_rows.lane_connector_fid.astype(int)) == sorted(conns.index)
    stops = utm["stop_polygons"]
    controlled = {c for cs in ds.map_truth.controlled_connectors.values() for c in cs}
    for fid, text in conns.traffic_light_stop_line_fids.items():
        ids = [int(x) for x in text.split(",") if x]
        assert (fid in controlled) == bool(ids)
        assert all(stops.stop_polygon_type_fid[i] == 2 for i in ids)
    assert len(controlled) == 16 and len(stops) == 16
    assert set(utm["traffic_lights"].lane_connector_fid) == controlled
    assert lanes.speed_limit_mps.isna().sum() == 1 and np.isnan(lanes.speed_limit_mps[ds.map_truth.nan_speed_lane])
    # the ego routes are roadblocks linked head to tail
    for route in ds.map_truth.routes.values():
        for a, b in zip(route.roadblock_ids, route.roadblock_ids[1:]):
            if a in lgs.index:
                assert lgcs.from_lane_group_fid[b] == a
            else:
                assert lgcs.to_lane_group_fid[a] == b


def test_geometry_runs_in_travel_direction_and_nests(ds, utm):
    lanes, conns, gen = utm["lanes_polygons"], utm["lane_connectors"], utm["gen_lane_connectors_scaled_width_polygons"]
    bps = utm["baseline_paths"]
    lane_path = {int(r.lane_fid): np.asarray(r.geometry.coords) for r in bps.itertuples() if not math.isnan(r.lane_fid)}
    conn_path = {
        int(r.lane_connector_fid): np.asarray(r.geometry.coords)
        for r in bps.itertuples()
        if not math.isnan(r.lane_connector_fid)
    }
    for fid, c in conns.iterrows():
        path = conn_path[fid]
        # exit lane upstream: a connector leaves where its exit lane's baseline ends, enters where the next starts
        assert np.allclose(path[0], lane_path[c.exit_lane_fid][-1], atol=1e-6)
        assert np.allclose(path[-1], lane_path[c.entry_lane_fid][0], atol=1e-6)
        assert np.allclose(np.asarray(c.geometry.coords), path, atol=1e-6)
        ix = utm["intersections"].geometry[c.intersection_fid].buffer(1e-6)
        poly = gen.geometry[gen.index[gen.lane_connector_fid == fid][0]]
        assert ix.contains(poly) and utm["lane_group_connectors"].geometry[c.lane_group_connector_fid].buffer(
            1e-6
        ).contains(poly)
    for fid, lane in lanes.iterrows():
        assert utm["lane_groups_polygons"].geometry[lane.lane_group_fid].buffer(1e-6).contains(lane.geometry)
        assert lane.geometry.buffer(1e-6).contains(shapely.LineString(lane_path[fid]))
    for geom in utm["stop_polygons"].geometry:
        assert any(ix.buffer(1e-6).contains(geom) for ix in utm["intersections"].geometry)
    # each ego route's baselines chain into one continuous centreline in the direction the ego drives
    for route in ds.map_truth.routes.values():
        paths = [lane_path.get(i, conn_path.get(i)) for i in route.lane_ids]
        for a, b in zip(paths, paths[1:]):
            assert np.allclose(a[-1], b[0], atol=1e-6)
        assert abs(sum(shapely.LineString(p).length for p in paths) - route.length) < 0.05


# --------------------------------------------------------------------------------------- log pickles


def test_frames_carry_every_key_with_the_reference_types(ds, frames):
    for name, fs in frames.items():
        assert isinstance(fs, list) and fs
        for f in fs:
            assert set(f) == set(fx.FRAME_KEYS)
            assert HEX16.match(f["token"]) and f["log_name"] == name and f["map_location"] == LOC
            assert type(f["timestamp"]) is int and type(f["frame_idx"]) is int
            for key in ("log_token", "scene_token", "scene_name", "vehicle_name", "lidar_path"):
                assert isinstance(f[key], str)
            for key, shape in (
                ("ego2global_translation", (3,)),
                ("ego2global_rotation", (4,)),
                ("can_bus", (18,)),
                ("lidar2ego_translation", (3,)),
                ("ego2global", (4, 4)),
                ("lidar2ego", (4, 4)),
                ("lidar2global", (4, 4)),
            ):
                assert f[key].dtype == np.float64 and f[key].shape == shape, key
            q = f["ego2global_rotation"]
            assert abs(np.linalg.norm(q) - 1) < 1e-12
            assert np.allclose(f["ego2global"][:3, :3], fx.quat_matrix(q)) and np.allclose(
                f["ego2global"][:3, 3], f["ego2global_translation"]
            )
            assert np.array_equal(f["can_bus"][:7], np.concatenate([f["ego2global_translation"], q]))
            assert isinstance(f["lidar2ego_rotation"], list) and len(f["lidar2ego_rotation"]) == 4
            dyn = f["ego_dynamic_state"]
            assert isinstance(dyn, list) and len(dyn) == 4 and all(type(v) is float for v in dyn)
            cmd = f["driving_command"]
            assert cmd.dtype.kind == "i" and cmd.shape == (4,) and sorted(cmd) == [0, 0, 0, 1]
            assert f["roadblock_ids"] and all(isinstance(r, str) for r in f["roadblock_ids"])
            assert f["traffic_lights"] and all(type(c) is int and type(r) is bool for c, r in f["traffic_lights"])
            assert f["lidar_path"] == f"{name}/MergedPointCloud/{f['token']}.pcd"
            assert list(f["cams"]) == list(fx.CAMERAS)
            for cam, info in f["cams"].items():
                assert set(info) == {
                    "data_path",
                    "sensor2lidar_rotation",
                    "sensor2lidar_translation",
                    "cam_intrinsic",
                    "distortion",
                }
                log, channel, file = info["data_path"].split("/")
                assert (log, channel) == (name, cam) and HEX16.match(file[:-4]) and file.endswith(".jpg")
                assert file[:-4] != f["token"]
                r = info["sensor2lidar_rotation"]
                assert r.shape == (3, 3) and np.allclose(r @ r.T, np.eye(3)) and np.isclose(np.linalg.det(r), 1)
                assert info["sensor2lidar_translation"].shape == (3,) and info["cam_intrinsic"].shape == (3, 3)
                assert info["distortion"].shape == (5,)
            anns = f["anns"]
            n = len(anns["track_tokens"])
            assert anns["gt_boxes"].shape == (n, 7) and anns["gt_boxes"].dtype == np.float64
            assert anns["gt_velocity_3d"].shape == (n, 3) and anns["gt_names"].shape == (n,)
            assert anns["gt_names"].dtype.kind == "U" and len(anns["instance_tokens"]) == n
            assert set(anns["gt_names"]) <= set(fx.CATEGORIES)
        stems = [info["data_path"] for f in fs for info in f["cams"].values()]
        assert len(set(stems)) == len(stems)
    tokens = [f["token"] for fs in frames.values() for f in fs]
    assert len(set(tokens)) == len(tokens)
    instances = [t for fs in frames.values() for f in fs for t in f["anns"]["instance_tokens"]]
    assert len(set(instances)) == len(instances)


def test_truth_matches_pickles_timeline_gap_and_scenes(ds, frames):
    for index, (name, log) in enumerate(ds.logs.items()):
        fs = frames[name]
        assert [f["token"] for f in fs] == log.tokens
        assert [f["timestamp"] for f in fs] == log.timestamps_us
        assert np.array_equal(np.stack([f["ego2global_translation"] for f in fs]), log.ego_xyz)
        assert np.array_equal(np.stack([f["ego2global_rotation"] for f in fs]), log.ego_quat_wxyz)
        assert np.array_equal(np.array([f["ego_dynamic_state"] for f in fs]), log.ego_dynamic_state)
        assert [fx.COMMANDS[int(np.argmax(f["driving_command"]))] for f in fs] == log.commands
        assert [f["roadblock_ids"] for f in fs] == log.roadblock_ids
        assert [f["traffic_lights"] for f in fs] == log.traffic_lights
        steps = np.diff(log.timestamps_us)
        dropped = log.dropped_frames
        assert dropped == ([13, 14] if index == 0 else [])
        assert len(fs) == 40 - len(dropped)
        gap = np.flatnonzero(steps != fx.FRAME_INTERVAL_US)
        if dropped:
            assert list(gap) == [12] and steps[12] == 3 * fx.FRAME_INTERVAL_US
            assert fs[12]["sample_next"] is None and fs[13]["sample_prev"] is None
        else:
            assert not len(gap)
        for a, b in zip(fs, fs[1:]):
            if a["sample_next"] is not None:
                assert a["sample_next"] == b["token"] and b["sample_prev"] == a["token"]
        assert fs[0]["sample_prev"] is None and fs[-1]["sample_next"] is None
        scenes = [f["scene_token"] for f in fs]
        change = scenes.index(scenes[-1])
        assert len(set(scenes)) == 2 and scenes == sorted(scenes, key=scenes.index)
        assert [f["frame_idx"] for f in fs] == list(range(change)) + list(range(len(fs) - change))
        assert all(f["roadblock_ids"] == fs[0]["roadblock_ids"] for f in fs[:change])
        assert all(f["roadblock_ids"] == fs[-1]["roadblock_ids"] for f in fs[change:])
        assert log.scene_tokens == scenes
    assert any(fs[0]["roadblock_ids"] != fs[-1]["roadblock_ids"] for fs in frames.values())


def test_yaw_comes_from_the_full_quaternion(ds):
    for log in ds.logs.values():
        yaws = np.array([_yaw(q) for q in log.ego_quat_wxyz])
        assert np.allclose(yaws, log.ego_yaw, atol=1e-12)
        mats = [fx.quat_matrix(q) for q in log.ego_quat_wxyz]
        pitch = np.array([-math.asin(m[2, 0]) for m in mats])
        roll = np.array([math.atan2(m[2, 1], m[2, 2]) for m in mats])
        assert np.abs(pitch).max() > 0.01 and np.abs(roll).max() > 0.005
        # a yaw-only reading (2 atan2(qz, qw)) is measurably wrong, so the fixture tests yaw extraction
        naive = 2 * np.arctan2(log.ego_quat_wxyz[:, 3], log.ego_quat_wxyz[:, 0])
        assert np.abs(fx._wrap(naive - yaws)).max() > 5e-5


def test_ego_drives_on_the_road_along_its_route(ds, utm):
    assert ds.map_truth.drivable().symmetric_difference(_drivable(utm)).area < 1e-4
    drivable = _drivable(utm).buffer(1e-6)
    blocks = {**utm["lane_groups_polygons"].geometry.to_dict(), **utm["lane_group_connectors"].geometry.to_dict()}
    lanes = {
        **utm["lanes_polygons"].geometry.to_dict(),
        **dict(
            zip(
                utm["gen_lane_connectors_scaled_width_polygons"].lane_connector_fid,
                utm["gen_lane_connectors_scaled_width_polygons"].geometry,
            )
        ),
    }
    main_ix = utm["intersections"].geometry[utm["intersections"].intersection_type_fid == 1].iloc[0]
    bps = utm["baseline_paths"]
    path_of = {
        int(r.lane_fid if not math.isnan(r.lane_fid) else r.lane_connector_fid): r.geometry for r in bps.itertuples()
    }
    for log in ds.logs.values():
        route = ds.map_truth.routes[log.maneuver]
        route_lanes = shapely.union_all([lanes[i] for i in route.lane_ids]).buffer(1e-6)
        centreline = shapely.LineString(np.concatenate([np.asarray(path_of[i].coords) for i in route.lane_ids]))
        inside_ix = 0
        for (x, y, _), yaw, ids in zip(log.ego_xyz, log.ego_yaw, log.roadblock_ids):
            assert drivable.contains(Polygon(_footprint(x, y, yaw)))
            # the baselines point the way the ego faces
            d = centreline.project(Point(x, y))
            a, b = centreline.interpolate(d - 0.25), centreline.interpolate(d + 0.25)
            assert abs(fx._wrap(yaw - math.atan2(b.y - a.y, b.x - a.x))) < 0.1
            assert shapely.union_all([blocks[int(i)] for i in ids]).buffer(1e-6).contains(Point(x, y))
            assert route_lanes.contains(Point(x, y))
            inside_ix += main_ix.contains(Point(x, y))
        assert inside_ix >= 1, log.log_name  # every log crosses the intersection
        # the route starts at the ego's roadblock
        first = blocks[int(log.roadblock_ids[0][0])]
        assert first.buffer(1e-6).contains(Point(log.ego_xyz[0, :2]))


def test_commands_follow_the_route(ds):
    by = {log.maneuver: log for log in ds.logs.values()}
    assert by["straight"].commands[-1] == "unknown" and set(by["straight"].commands) == {"forward", "unknown"}
    assert "left" in by["left"].commands and "right" not in by["left"].commands
    assert "right" in by["right"].commands and "left" not in by["right"].commands


def test_agents_are_ego_frame_boxes_of_the_global_truth(ds, frames, utm):
    on_road = shapely.union_all(
        [*utm["lanes_polygons"].geometry, *utm["gen_lane_connectors_scaled_width_polygons"].geometry]
    ).buffer(1e-6)
    sidewalk = shapely.union_all([*utm["crosswalks"].geometry, *utm["walkways"].geometry]).buffer(1e-6)
    categories, beyond_pi, worst_xy, worst_v = set(), 0, 0.0, 0.0
    for name, log in ds.logs.items():
        seen: dict[str, list[int]] = {}
        for j, (f, truth) in enumerate(zip(frames[name], log.agents)):
            rot, trans, yaw = f["ego2global"][:3, :3], f["ego2global_translation"], log.ego_yaw[j]
            anns = f["anns"]
            assert anns["track_tokens"] == list(truth)
            for box, cat, vel, tok in zip(
                anns["gt_boxes"], anns["gt_names"], anns["gt_velocity_3d"], anns["track_tokens"]
            ):
                x, y, heading, ln, wd, ht, vx, vy, category = truth[tok]
                glob = rot @ box[:3] + trans
                assert np.allclose(glob[:2], (x, y), atol=1e-6) and cat == category
                assert np.allclose(box[3:6], (ln, wd, ht))
                assert abs(box[6] - (heading - yaw)) < 1e-12 and -math.pi <= heading <= math.pi
                assert np.allclose((rot @ vel)[:2], (vx, vy), atol=1e-9)
                beyond_pi += abs(box[6]) > math.pi
                c, s = math.cos(yaw), math.sin(yaw)  # NAVSIM's yaw-only inverse
                worst_xy = max(
                    worst_xy, math.hypot(trans[0] + c * box[0] - s * box[1] - x, trans[1] + s * box[0] + c * box[1] - y)
                )
                worst_v = max(worst_v, math.hypot(c * vel[0] - s * vel[1] - vx, s * vel[0] + c * vel[1] - vy))
                seen.setdefault(tok, []).append(j)
                categories.add(category)
                if category == "pedestrian":
                    assert sidewalk.contains(Point(x, y))
                elif category in ("vehicle", "bicycle") and math.hypot(vx, vy) > 0:
                    assert on_road.contains(Point(x, y))
        sizes = {tok: {tuple(log.agents[j][tok][3:6]) for j in js} for tok, js in seen.items()}
        assert all(len(s) == 1 for s in sizes.values())  # one track, one box size
        n = len(log.tokens)
        assert any(js[0] > 0 and js[-1] < n - 1 for js in seen.values())  # appears mid-log and vanishes
    assert categories == set(fx.CATEGORIES)
    assert beyond_pi > 0
    assert 0.005 < worst_xy < fx.YAW_ONLY_XY_TOL_M and worst_v < fx.YAW_ONLY_VEL_TOL_MPS


def test_traffic_lights_are_connector_states_with_reds(ds, utm):
    gen = utm["gen_lane_connectors_scaled_width_polygons"]
    polys = dict(zip(gen.lane_connector_fid, gen.geometry))
    controlled = {c for cs in ds.map_truth.controlled_connectors.values() for c in cs}
    for log in ds.logs.values():
        states = [dict(lights) for lights in log.traffic_lights]
        assert all(set(s) == controlled for s in states)
        assert any(any(s.values()) for s in states) and any(not all(s.values()) for s in states)
        route = ds.map_truth.routes[log.maneuver]
        mine = next(i for i in route.lane_ids if i in controlled)
        # green while the ego is on its connector, red for it once the ego has gone
        for (x, y, _), s in zip(log.ego_xyz, states):
            if polys[mine].contains(Point(x, y)):
                assert s[mine] is False
        assert states[-1][mine] is True


# --------------------------------------------------------------------------------------- sensors, filter


def test_sensor_blobs_are_jpegs_and_binary_pcds(ds, frames):
    digests, missing_cams = set(), set()
    for name, log in ds.logs.items():
        missing = set(log.missing_blobs)
        missing_cams |= {cam for _, cam in missing}
        for j, f in enumerate(frames[name]):
            for cam, info in f["cams"].items():
                path = ds.sensor_root / info["data_path"]
                assert path.exists() != ((j, cam) in missing)
                if path.exists():
                    data = path.read_bytes()
                    digests.add(hashlib.sha1(data).hexdigest())
                    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
                    assert img.shape == (180, 320, 3)
            header, pts = fx.read_pcd(ds.sensor_root / f["lidar_path"])
            raw = (ds.sensor_root / f["lidar_path"]).read_bytes().split(b"\n")
            assert [line.split(b" ")[0] for line in raw[1:11]] == [
                b"VERSION",
                b"FIELDS",
                b"SIZE",
                b"TYPE",
                b"COUNT",
                b"WIDTH",
                b"HEIGHT",
                b"VIEWPOINT",
                b"POINTS",
                b"DATA",
            ]
            assert header["FIELDS"] == ["x", "y", "z", "intensity", "ring", "lidar_info"]
            assert header["DATA"] == ["binary"] and set(header["COUNT"]) == {"1"}
            assert all(v == str(int(v)) for v in header["VIEWPOINT"])
            assert 240 <= len(pts) < 1000 and int(header["POINTS"][0]) == len(pts)
            assert set(np.unique(pts["lidar_info"])) <= set(range(5))
            assert np.abs(pts["z"][:240]).max() < 0.2  # ground rings in the ego frame
    n_images = sum(len(fs) * 8 for fs in frames.values())
    assert len(digests) == n_images - 4  # every image distinct
    assert sum(len(log.missing_blobs) for log in ds.logs.values()) == 4
    assert "CAM_F0" in missing_cams and len(missing_cams) == 4


def test_scene_filter_is_navtest_style(ds):
    doc = yaml.safe_load(ds.scene_filter.read_text())
    assert list(doc) == [
        "_target_",
        "_convert_",
        "num_history_frames",
        "num_future_frames",
        "frame_interval",
        "has_route",
        "max_scenes",
        "log_names",
        "tokens",
    ]
    assert doc["_target_"] == "navsim.common.dataclasses.SceneFilter" and doc["_convert_"] == "all"
    assert (doc["num_history_frames"], doc["num_future_frames"], doc["frame_interval"]) == (4, 10, 1)
    assert doc["has_route"] is True and doc["max_scenes"] is None
    names = list(ds.logs)
    assert doc["log_names"] == names[:-1]
    index = {t: (name, i) for name in names for i, t in enumerate(ds.logs[name].tokens)}
    assert doc["tokens"] and len(set(doc["tokens"])) == len(doc["tokens"])
    for token in doc["tokens"]:
        name, i = index[token]
        assert name in doc["log_names"] and 4 <= i < len(ds.logs[name].tokens) - 10
    assert sorted(p.name for p in ds.log_dir.iterdir()) == sorted(f"{n}.pkl" for n in names)


# --------------------------------------------------------------------------------------- options, helpers


def test_seeded_deterministic_and_other_locations(tmp_path):
    kw = dict(n_logs=1, frames_per_log=16, image_size=(64, 36), with_lidar=False, location="sg-one-north")
    a = fx.write_navsim_dataset(tmp_path / "a", seed=3, **kw)
    b = fx.write_navsim_dataset(tmp_path / "b", seed=3, **kw)
    c = fx.write_navsim_dataset(tmp_path / "c", seed=4, **kw)
    (name,) = a.logs
    assert a.log_path(name).read_bytes() == b.log_path(name).read_bytes()
    assert sorted(p.read_bytes() for p in (a.sensor_root / name).rglob("*.jpg")) == sorted(
        p.read_bytes() for p in (b.sensor_root / name).rglob("*.jpg")
    )
    assert not list(a.sensor_root.rglob("*.pcd"))
    assert set(c.logs) != set(a.logs) and not set(a.logs[name].tokens) & set(next(iter(c.logs.values())).tokens)
    assert not np.allclose(a.map_truth.origin, c.map_truth.origin)
    layers = dict(pyogrio.list_layers(fx.map_gpkg_path(a.maps_root, "sg-one-north")))
    assert set(layers) == set(fx.FULL_LAYERS)
    assert set(dict(pyogrio.list_layers(fx.map_gpkg_path(a.maps_root, LOC)))) == set(fx.MINIMAL_LAYERS)
    lanes = fx.read_layer_utm(a.maps_root, "sg-one-north", "lanes_polygons")
    assert lanes.crs.to_epsg() == 32648
    log = a.logs[name]
    assert log.map_location == "sg-one-north"
    assert shapely.union_all(lanes.geometry).buffer(1e-6).contains(Point(log.ego_xyz[0, :2]))
    with pytest.raises(ValueError, match="unknown map location"):
        fx.write_maps(tmp_path / "x", "us-ca-nowhere")


def test_default_image_size_is_1920x1080(tmp_path):
    truth = fx.write_maps(tmp_path / "maps", LOC)
    fs, _ = fx.make_frames(truth, 1, n_frames=8)
    fx.write_sensor_blobs(tmp_path / "blobs", fs[:1], with_lidar=False)
    (path,) = (tmp_path / "blobs").rglob("CAM_F0/*.jpg")
    assert cv2.imread(str(path)).shape == (1080, 1920, 3)
    assert fs[0]["cams"]["CAM_F0"]["cam_intrinsic"][0, 2] == 960.0


def test_bad_input_helpers(ds, tmp_path):
    small = fx.write_navsim_dataset(tmp_path, n_logs=1, frames_per_log=12, image_size=(32, 18), with_lidar=False)
    (name,) = small.logs
    before = {
        layer: list(pyogrio.read_dataframe(small.map_truth.gpkg, layer=layer, fid_as_index=True).index)
        for layer in SPATIAL
    }
    fx.drop_layer(small.maps_root, LOC, "baseline_paths")
    layers = dict(pyogrio.list_layers(small.map_truth.gpkg))
    assert set(layers) == set(fx.FULL_LAYERS) - {"baseline_paths"} and layers["dubins_nodes"] == "Point"
    for layer in SPATIAL:
        if layer != "baseline_paths":
            got = pyogrio.read_dataframe(small.map_truth.gpkg, layer=layer, fid_as_index=True)
            assert (
                list(got.index) == before[layer]
                and pyogrio.read_info(small.map_truth.gpkg, layer=layer)["crs"] == "EPSG:4326"
            )
    meta = gpd.read_file(small.map_truth.gpkg, layer="meta", engine="pyogrio")
    assert list(meta.columns) == ["key", "value"]
    assert list(meta.key) == ["projectedCoordSystem", "geographicCoordSystem"]

    fs = fx.frames_of(small, name)
    del fs[3]["anns"]
    fx.rewrite_log(small, name, fs)
    assert "anns" not in fx.frames_of(small, name)[3]

    def globals_of(data: bytes) -> list[str]:
        ops, strings, found = list(pickletools.genops(data)), [], []
        for op, arg, _ in ops:
            if op.name in ("SHORT_BINUNICODE", "BINUNICODE", "UNICODE"):
                strings.append(arg)
            elif op.name == "STACK_GLOBAL":
                found.append(".".join(strings[-2:]))
            elif op.name == "GLOBAL":
                found.append(arg.replace(" ", "."))
        return found

    evil = fx.evil_pickle_bytes()
    assert globals_of(evil) == ["posix.system"] and b"echo pwned" in evil
    path = fx.write_evil_log(small, name)
    data = path.read_bytes()
    assert "posix.system" in globals_of(data) and b"numpy" in data
