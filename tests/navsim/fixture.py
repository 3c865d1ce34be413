"""A small fabricated NAVSIM / OpenScene dataset in the real on-disk format, for tests.

Follows /work/shared/reference/navsim-data-format.md (sections 1, 2, 4, 5 and the checklist of 8):

    <root>/maps/nuplan-maps-v1.0.json                 all four locations
    <root>/maps/<location>/<version>/map.gpkg         full layer set for the location under test,
                                                      `meta` + `lane_connectors` for the other three
    <root>/navsim_logs/<split>/<log_name>.pkl         list of frame dicts, 0.5 s apart
    <root>/sensor_blobs/<split>/<log_name>/CAM_xx/<image token>.jpg
    <root>/sensor_blobs/<split>/<log_name>/MergedPointCloud/<lidar token>.pcd
    <root>/scene_filter.yaml                          navtest-style SceneFilter (on request)

The world, in local metres (x east, y north, origin at the main intersection's centre; written at
the location's UTM origin plus a seed-dependent offset, stored in the GPKG as EPSG:4326 lon/lat):

  * a 4-way traffic-light intersection [-10, 10]^2 with arms W (250 m), E, N and S (110 m each);
    every arm carries two 3.5 m lanes each way (right-hand traffic, lane_index 0 next to the
    centre line), one roadblock (lane group) per direction and road segment;
  * the W arm has two road segments joined through a 2 m PASS_THROUGH intersection, so lane->lane
    continuity runs through short lane connectors inside roadblock connectors, as in nuPlan;
  * crosswalks just outside the intersection, walkways beside every arm, a car park with a
    driveway south of the E arm.

Every lane connector lies inside an intersection polygon, every lane inside its roadblock, and the
ego's footprint inside lane_groups_polygons u intersections (what NAVSIM's DAC counts as drivable).
Log i drives in from the W arm and goes straight (i % 3 == 0, lane 0), left (1, lane 0) or right
(2, lane 1).  Log 0 ends 8 m before the end of its route, so its last frames get the `unknown`
driving command (the 20 m look-ahead leaves the route).  Invented details (no source states them)
are marked "invented" below.
"""

from __future__ import annotations

import json
import math
import os
import pickle
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path

import cv2
import geopandas as gpd
import numpy as np
import pandas as pd
import pyogrio
import shapely
import yaml
from shapely.geometry import LineString, Polygon, box

# location -> (map version, UTM EPSG of projectedCoordSystem, realistic UTM origin, ground height m)
LOCATIONS: dict[str, tuple[str, int, tuple[float, float], float]] = {
    "sg-one-north": ("9.17.1964", 32648, (365_500.0, 143_700.0), 15.0),
    "us-ma-boston": ("9.12.1817", 32619, (330_500.0, 4_690_000.0), 10.0),
    "us-nv-las-vegas-strip": ("9.15.1915", 32611, (664_600.0, 3_997_000.0), 620.0),
    "us-pa-pittsburgh-hazelwood": ("9.17.1937", 32617, (587_000.0, 4_475_000.0), 240.0),
}
MAPS_VERSION = "nuplan-maps-v1.0"
CAMERAS = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
CATEGORIES = ("vehicle", "pedestrian", "bicycle", "traffic_cone", "barrier", "czone_sign", "generic_object")
COMMANDS = ("left", "forward", "right", "unknown")  # driving_command one-hot order
FULL_LAYERS = (
    "lanes_polygons",
    "lane_connectors",
    "gen_lane_connectors_scaled_width_polygons",
    "baseline_paths",
    "boundaries",
    "lane_groups_polygons",
    "lane_group_connectors",
    "intersections",
    "stop_polygons",
    "crosswalks",
    "walkways",
    "carpark_areas",
    "road_segments",
    "generic_drivable_areas",
    "traffic_lights",
    "dubins_nodes",
    "meta",
)
MINIMAL_LAYERS = ("lane_connectors", "meta")
FRAME_KEYS = (
    "token",
    "frame_idx",
    "timestamp",
    "log_name",
    "log_token",
    "scene_name",
    "scene_token",
    "map_location",
    "roadblock_ids",
    "vehicle_name",
    "can_bus",
    "lidar_path",
    "lidar2ego_translation",
    "lidar2ego_rotation",
    "ego2global_translation",
    "ego2global_rotation",
    "ego_dynamic_state",
    "traffic_lights",
    "driving_command",
    "cams",
    "sample_prev",
    "sample_next",
    "ego2global",
    "lidar2ego",
    "lidar2global",
    "anns",
)
FRAME_INTERVAL_US = 500_000
# Chrysler Pacifica footprint about the rear axle (nuPlan vehicle parameters)
EGO_FRONT, EGO_REAR, EGO_WIDTH = 4.049, 1.127, 2.297
# Agents are stored in the ego frame with the full 3-D ego rotation; NAVSIM turns them back to global
# with the yaw alone. With this fixture's pitch/roll (<= 0.02 / 0.015 rad) that yaw-only inverse is off
# by at most these amounts (asserted in test_fixture.py).
YAW_ONLY_XY_TOL_M = 0.06
YAW_ONLY_VEL_TOL_MPS = 0.01

LANE_W = 3.5
IX = 10.0  # half-size of the main intersection
ARMS = {"W": (-1.0, 0.0), "E": (1.0, 0.0), "N": (0.0, 1.0), "S": (0.0, -1.0)}
SEGMENTS = {"W": ((IX, 120.0), (122.0, 250.0)), "E": ((IX, 110.0),), "N": ((IX, 110.0),), "S": ((IX, 110.0),)}
MPH30, MPH20 = 13.4112, 8.9408
EGO_MANEUVERS = (("straight", 0), ("left", 0), ("right", 1))
# fid ranges per layer keep ids of different layers apart (lanes vs connectors, roadblocks vs connectors)
FID_BASE = {
    "lane_groups_polygons": 1000,
    "lane_group_connectors": 2000,
    "lanes_polygons": 3000,
    "lane_connectors": 4000,
    "boundaries": 5000,
    "baseline_paths": 6000,
    "gen_lane_connectors_scaled_width_polygons": 7000,
    "intersections": 800,
    "stop_polygons": 900,
    "crosswalks": 100,
    "walkways": 200,
    "carpark_areas": 300,
    "road_segments": 400,
    "generic_drivable_areas": 500,
    "traffic_lights": 600,
    "dubins_nodes": 700,
}


# ---------------------------------------------------------------------------------------------
# centrelines


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


@dataclass(frozen=True)
class Piece:
    """A lane or connector centreline: a straight run (curvature 0) or a circular arc, in travel order."""

    start: tuple[float, float]
    heading: float
    length: float
    curvature: float = 0.0  # signed 1/radius, + = turning left

    def at(self, s) -> tuple[np.ndarray, np.ndarray]:
        """Positions [n,2] and headings [n] at arc lengths `s`."""
        s = np.atleast_1d(np.asarray(s, dtype=np.float64))
        h = self.heading + self.curvature * s
        if self.curvature == 0.0:
            dx, dy = s * math.cos(self.heading), s * math.sin(self.heading)
        else:
            k = self.curvature
            dx, dy = (np.sin(h) - math.sin(self.heading)) / k, (math.cos(self.heading) - np.cos(h)) / k
        return np.stack([self.start[0] + dx, self.start[1] + dy], axis=1), h

    def sample(self, step: float) -> tuple[np.ndarray, np.ndarray]:
        return self.at(np.linspace(0.0, self.length, max(2, math.ceil(self.length / step) + 1)))

    def offset(self, lateral: float, step: float) -> np.ndarray:
        """Vertices `lateral` metres to the left (exact for arcs: headings are analytic)."""
        xy, h = self.sample(step)
        return xy + lateral * np.stack([-np.sin(h), np.cos(h)], axis=1)

    def band(self, left: float, right: float, step: float) -> Polygon:
        return Polygon(np.concatenate([self.offset(left, step), self.offset(right, step)[::-1]]))

    def shifted(self, dx: float, dy: float) -> Piece:
        return Piece((self.start[0] + dx, self.start[1] + dy), self.heading, self.length, self.curvature)

    @property
    def step(self) -> float:
        return 5.0 if self.curvature == 0.0 else 1.0


@dataclass
class Route:
    """A drivable path through the map in UTM: roadblocks and lanes/connectors in travel order."""

    roadblock_ids: list[int]  # lane_groups_polygons / lane_group_connectors fids (deduplicated)
    lane_ids: list[int]  # lanes_polygons / lane_connectors fids, one per piece
    piece_roadblocks: list[int]  # the roadblock of each piece
    pieces: list[Piece]

    @property
    def length(self) -> float:
        return float(sum(p.length for p in self.pieces))

    def locate(self, s) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(xy [n,2], heading [n], curvature [n], piece index [n]) at arc lengths `s` (clipped to the route)."""
        s = np.clip(np.atleast_1d(np.asarray(s, dtype=np.float64)), 0.0, self.length)
        ends = np.cumsum([p.length for p in self.pieces])
        idx = np.minimum(np.searchsorted(ends, s, side="right"), len(self.pieces) - 1)
        xy, h, k = np.zeros((len(s), 2)), np.zeros(len(s)), np.zeros(len(s))
        for i in np.unique(idx):
            m = idx == i
            xy[m], h[m] = self.pieces[i].at(s[m] - (ends[i] - self.pieces[i].length))
            k[m] = self.pieces[i].curvature
        return xy, h, k, idx

    def roadblocks_from(self, s: float) -> list[int]:
        """The route's roadblocks from the one at arc length `s` on."""
        first = self.piece_roadblocks[int(self.locate(s)[3][0])]
        ids = self.roadblock_ids
        return ids[ids.index(first) :]


@dataclass
class MapTruth:
    """What write_maps wrote, in UTM metres of `epsg`: rows per layer (attribute dicts with 'fid' and a
    UTM 'geometry'), the ego routes, and the traffic-light-controlled connectors per approach arm."""

    location: str
    version: str
    epsg: int
    gpkg: Path
    origin: np.ndarray  # UTM of the local origin (the main intersection's centre)
    ground_z: float
    rows: dict[str, list[dict]]
    routes: dict[str, Route]  # "straight", "left", "right": the ego routes from the W arm
    controlled_connectors: dict[str, list[int]]
    nan_speed_lane: int  # the lane whose speed_limit_mps is NaN
    _graph: dict = field(repr=False, default_factory=dict)

    def ids(self, layer: str) -> list[int]:
        return [r["fid"] for r in self.rows[layer]]

    def geoms(self, layer: str) -> dict[int, shapely.Geometry]:
        return {r["fid"]: r["geometry"] for r in self.rows[layer]}

    def drivable(self) -> shapely.Geometry:
        """lane_groups_polygons u intersections u carpark_areas: what DAC counts as on-road."""
        parts = [
            g
            for layer in ("lane_groups_polygons", "intersections", "carpark_areas")
            for g in self.geoms(layer).values()
        ]
        return shapely.union_all(parts)

    def route(self, arm: str, turn: str, lane: int) -> Route:
        """Any route entering from `arm` ('W','E','N','S'), turning 'straight'/'left'/'right' in lane `lane`."""
        return _build_route(self._graph, arm, turn, lane, self.origin)

    def local(self, x: float, y: float) -> tuple[float, float]:
        """UTM of a local point."""
        return float(self.origin[0] + x), float(self.origin[1] + y)


# ---------------------------------------------------------------------------------------------
# map construction (local metres; shifted to UTM at the end)


def _arm_rect(arm: str, r0: float, r1: float, lat0: float, lat1: float) -> Polygon:
    """Rectangle r0..r1 along the arm's outward direction, lat0..lat1 to its left."""
    d = np.array(ARMS[arm])
    n = np.array([-d[1], d[0]])
    pts = [r * d + lat * n for r, lat in ((r0, lat0), (r1, lat0), (r1, lat1), (r0, lat1))]
    return shapely.normalize(Polygon(pts))


def _dir_arm(v: np.ndarray) -> str:
    return next(a for a, d in ARMS.items() if np.allclose(d, v))


class _MapBuilder:
    def __init__(self):
        self.rows: dict[str, list[dict]] = {layer: [] for layer in FULL_LAYERS if layer != "meta"}
        self.next = dict(FID_BASE)
        self.lgs: dict[tuple[str, int, str], dict] = {}  # (arm, segment, 'in'/'out') -> roadblock
        self.pass_through: dict[tuple[str, int, str], dict] = {}  # (arm, gap, dir) -> roadblock connector
        self.turns: dict[tuple[str, str], dict] = {}  # (approach arm, turn) -> roadblock connector
        self.lane_pieces: dict[int, Piece] = {}
        self.controlled: dict[str, list[int]] = {a: [] for a in ARMS}

    def add(self, layer: str, geometry, **cols) -> int:
        fid = self.next[layer]
        self.next[layer] += 1
        self.rows[layer].append({"fid": fid, **cols, "geometry": geometry})
        return fid

    def boundary(self, piece: Piece, lateral: float, kind: int) -> int:
        return self.add("boundaries", LineString(piece.offset(lateral, piece.step)), boundary_type_fid=kind)

    def baseline(self, piece: Piece, *, lane: int | None = None, connector: int | None = None) -> None:
        self.add(
            "baseline_paths",
            LineString(piece.sample(piece.step)[0]),
            lane_fid=float(lane) if lane is not None else math.nan,
            lane_connector_fid=float(connector) if connector is not None else math.nan,
        )

    def roadblock(self, arm: str, seg: int, direction: str) -> None:
        r0, r1 = SEGMENTS[arm][seg]
        d = np.array(ARMS[arm])
        t = (d if direction == "out" else -d) + 0.0  # + 0.0 turns -0.0 into 0.0
        n = np.array([-t[1], t[0]])
        start = (r0 if direction == "out" else r1) * d
        edge = Piece((float(start[0]), float(start[1])), math.atan2(t[1], t[0]), r1 - r0)
        bounds = [self.boundary(edge, -k * LANE_W, kind) for k, kind in ((0, 2), (1, 0), (2, 2))]
        fid = self.add(
            "lane_groups_polygons",
            edge.band(0.0, -2 * LANE_W, edge.step),
            left_boundary_fid=bounds[0],
            right_boundary_fid=bounds[2],
        )
        lanes, pieces = [], []
        for k in range(2):
            c = start - (k + 0.5) * LANE_W * n
            piece = Piece((float(c[0]), float(c[1])), edge.heading, edge.length)
            speed = math.nan if (arm, direction, k) == ("N", "out", 1) else MPH30
            lane = self.add(
                "lanes_polygons",
                piece.band(LANE_W / 2, -LANE_W / 2, piece.step),
                lane_group_fid=fid,
                lane_index=k,
                speed_limit_mps=speed,
                left_boundary_fid=bounds[k],
                right_boundary_fid=bounds[k + 1],
                lane_type_fid=0,
                width=LANE_W,
            )
            self.rows["lanes_polygons"][-1]["lane_fid"] = lane
            self.baseline(piece, lane=lane)
            self.lane_pieces[lane] = piece
            lanes.append(lane)
            pieces.append(piece)
        self.lgs[(arm, seg, direction)] = {"fid": fid, "lanes": lanes, "pieces": pieces}

    def connector(
        self,
        exit_lane: int,
        entry_lane: int,
        exit_lg: int,
        entry_lg: int,
        lgc: int,
        ix: int,
        speed: float,
        controlled: str | None,
    ) -> tuple[int, Piece]:
        a, b = self.lane_pieces[exit_lane], self.lane_pieces[entry_lane]
        (p0,), (h0,) = a.at(a.length)
        p1 = np.array(b.start)
        n0 = np.array([-math.sin(h0), math.cos(h0)])
        lateral = float((p1 - p0) @ n0)
        if abs(lateral) < 1e-9:
            piece = Piece((float(p0[0]), float(p0[1])), float(h0), float(np.linalg.norm(p1 - p0)))
        else:  # a quarter circle about the corner
            piece = Piece((float(p0[0]), float(p0[1])), float(h0), abs(lateral) * math.pi / 2, 1.0 / lateral)
        end, _ = piece.at(piece.length)
        assert np.allclose(end[0], p1, atol=1e-9), "connector does not reach its entry lane"
        stops = ""
        if controlled:
            stop = self.add(
                "stop_polygons",
                Piece(piece.start, piece.heading, 1.0).band(LANE_W / 2, -LANE_W / 2, 1.0),
                stop_polygon_type_fid=2,
            )  # 2 = traffic light stop line
            stops = str(stop)
        fid = self.add(
            "lane_connectors",
            LineString(piece.sample(piece.step)[0]),
            exit_lane_fid=exit_lane,
            entry_lane_fid=entry_lane,
            exit_lane_group_fid=exit_lg,
            entry_lane_group_fid=entry_lg,
            lane_group_connector_fid=lgc,
            intersection_fid=ix,
            speed_limit_mps=speed,
            traffic_light_stop_line_fids=stops,
        )
        left, right = self.boundary(piece, LANE_W / 2, 3), self.boundary(piece, -LANE_W / 2, 3)
        self.add(
            "gen_lane_connectors_scaled_width_polygons",
            piece.band(LANE_W / 2, -LANE_W / 2, piece.step),
            lane_connector_fid=fid,
            left_boundary_fid=left,
            right_boundary_fid=right,
        )
        self.baseline(piece, connector=fid)
        if controlled:
            # invented content: nuPlan's traffic_lights layer is not documented
            self.add("traffic_lights", self.rows["stop_polygons"][-1]["geometry"].centroid, lane_connector_fid=fid)
            self.controlled[controlled].append(fid)
        return fid, piece

    def lane_group_connector(
        self, src: dict, dst: dict, ix: int, pairs: list[tuple[int, int]], speed: float, controlled: str | None
    ) -> dict:
        fid = self.next["lane_group_connectors"]
        conns, pieces = {}, {}
        for ka, kb in pairs:
            conns[ka], pieces[ka] = self.connector(
                src["lanes"][ka], dst["lanes"][kb], src["fid"], dst["fid"], fid, ix, speed, controlled
            )
        first = pieces[pairs[0][0]]
        poly = (
            first.band(LANE_W / 2, -1.5 * LANE_W, first.step)
            if len(pairs) == 2
            else first.band(LANE_W / 2, -LANE_W / 2, first.step)
        )
        assert (
            self.add(
                "lane_group_connectors",
                poly,
                from_lane_group_fid=src["fid"],
                to_lane_group_fid=dst["fid"],
                intersection_fid=ix,
            )
            == fid
        )
        return {"fid": fid, "conns": conns, "pieces": pieces}

    def build(self) -> None:
        for arm, segs in SEGMENTS.items():
            for seg in range(len(segs)):
                for direction in ("in", "out"):
                    self.roadblock(arm, seg, direction)
                self.add("road_segments", _arm_rect(arm, segs[seg][0], segs[seg][1], -2 * LANE_W, 2 * LANE_W))
            for gap in range(len(segs) - 1):
                r0, r1 = segs[gap][1], segs[gap + 1][0]
                ix = self.add(
                    "intersections", _arm_rect(arm, r0, r1, -2 * LANE_W, 2 * LANE_W), intersection_type_fid=5
                )  # 5 = PASS_THROUGH
                straight = [(0, 0), (1, 1)]
                self.pass_through[(arm, gap, "out")] = self.lane_group_connector(
                    self.lgs[(arm, gap, "out")], self.lgs[(arm, gap + 1, "out")], ix, straight, MPH30, None
                )
                self.pass_through[(arm, gap, "in")] = self.lane_group_connector(
                    self.lgs[(arm, gap + 1, "in")], self.lgs[(arm, gap, "in")], ix, straight, MPH30, None
                )
        ix = self.add("intersections", box(-IX, -IX, IX, IX), intersection_type_fid=1)  # 1 = TRAFFIC_LIGHT
        for arm in ARMS:
            for turn in ("straight", "left", "right"):
                target = _turn_target(arm, turn)
                pairs = {"straight": [(0, 0), (1, 1)], "left": [(0, 0)], "right": [(1, 1)]}[turn]
                self.turns[(arm, turn)] = self.lane_group_connector(
                    self.lgs[(arm, 0, "in")],
                    self.lgs[(target, 0, "out")],
                    ix,
                    pairs,
                    MPH30 if turn == "straight" else MPH20,
                    arm,
                )
        for arm, segs in SEGMENTS.items():
            self.add("crosswalks", _arm_rect(arm, IX + 1.0, IX + 4.0, -2 * LANE_W, 2 * LANE_W))
            for lat in ((2 * LANE_W, 2 * LANE_W + 3.0), (-2 * LANE_W - 3.0, -2 * LANE_W)):
                self.add("walkways", _arm_rect(arm, IX, segs[-1][1], *lat))
        self.add("carpark_areas", box(30.0, -36.0, 70.0, -12.0))
        self.add("generic_drivable_areas", box(45.0, -12.0, 55.0, -2 * LANE_W))  # driveway over the walkway


def _turn_target(arm: str, turn: str) -> str:
    t = -np.array(ARMS[arm])  # inbound travel direction
    left = np.array([-t[1], t[0]])
    return _dir_arm({"straight": t, "left": left, "right": -left}[turn])


def _build_route(graph: dict, arm: str, turn: str, lane: int, origin: np.ndarray) -> Route:
    lgs, pts, turns = graph["lgs"], graph["pass_through"], graph["turns"]
    if lane not in turns[(arm, turn)]["conns"]:
        raise ValueError(f"no {turn} connector from lane {lane} of arm {arm}")
    target = _turn_target(arm, turn)
    steps: list[tuple[int, int, Piece]] = []

    def add_lg(key):
        lg = lgs[key]
        steps.append((lg["fid"], lg["lanes"][lane], lg["pieces"][lane]))

    def add_conn(c):
        steps.append((c["fid"], c["conns"][lane], c["pieces"][lane]))

    n_in = len(SEGMENTS[arm])
    for seg in reversed(range(n_in)):  # inbound: outermost segment first
        add_lg((arm, seg, "in"))
        if seg > 0:
            add_conn(pts[(arm, seg - 1, "in")])
    add_conn(turns[(arm, turn)])
    for seg in range(len(SEGMENTS[target])):
        add_lg((target, seg, "out"))
        if seg + 1 < len(SEGMENTS[target]):
            add_conn(pts[(target, seg, "out")])
    blocks = [b for b, _, _ in steps]
    return Route(
        roadblock_ids=list(dict.fromkeys(blocks)),
        lane_ids=[lane_id for _, lane_id, _ in steps],
        piece_roadblocks=blocks,
        pieces=[p.shifted(*origin) for _, _, p in steps],
    )


def _write_gpkg(path: Path, layers: dict[str, pd.DataFrame]) -> None:
    """Write every layer (GeoDataFrames in any CRS go to EPSG:4326; plain frames become attribute tables).
    A 'fid' column becomes the GPKG feature id."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    tmp.unlink(missing_ok=True)
    # no fsync per layer (4x faster); the file is renamed into place only when complete
    saved = pyogrio.get_gdal_config_option("OGR_SQLITE_SYNCHRONOUS")
    pyogrio.set_gdal_config_options({"OGR_SQLITE_SYNCHRONOUS": "OFF"})
    try:
        for name, frame in layers.items():
            if isinstance(frame, gpd.GeoDataFrame):
                geom_type = frame.attrs.get("geometry_type")
                pyogrio.write_dataframe(
                    frame.to_crs(4326),
                    tmp,
                    layer=name,
                    driver="GPKG",
                    **({"geometry_type": geom_type} if geom_type else {}),
                )
            else:
                pyogrio.write_dataframe(frame, tmp, layer=name, driver="GPKG")
    finally:
        pyogrio.set_gdal_config_options({"OGR_SQLITE_SYNCHRONOUS": saved})
    os.replace(tmp, path)


def _meta(epsg: int) -> pd.DataFrame:
    return pd.DataFrame(
        {"key": ["projectedCoordSystem", "geographicCoordSystem"], "value": [f"epsg:{epsg}", "epsg:4326"]}
    )


def _frame_of(rows: list[dict], epsg: int, geometry_type: str | None = None) -> gpd.GeoDataFrame:
    if rows:
        frame = gpd.GeoDataFrame(rows, geometry="geometry", crs=f"EPSG:{epsg}")
    else:
        frame = gpd.GeoDataFrame({"fid": np.array([], dtype=np.int64)}, geometry=gpd.GeoSeries([]), crs=f"EPSG:{epsg}")
    frame["fid"] = frame["fid"].astype(np.int64)
    if geometry_type:
        frame.attrs["geometry_type"] = geometry_type
    return frame


def map_gpkg_path(maps_root: Path, location: str) -> Path:
    return Path(maps_root) / location / LOCATIONS[location][0] / "map.gpkg"


def write_maps(maps_root: Path, location: str, seed: int = 0) -> MapTruth:
    """Write the four-location maps root; `location` gets the full map, the others a tiny one.
    The seed moves the map's origin by up to 20 m (everything else is fixed)."""
    if location not in LOCATIONS:
        raise ValueError(f"unknown map location {location!r}; one of {sorted(LOCATIONS)}")
    maps_root = Path(maps_root)
    maps_root.mkdir(parents=True, exist_ok=True)
    (maps_root / f"{MAPS_VERSION}.json").write_text(
        json.dumps({loc: {"version": v[0]} for loc, v in LOCATIONS.items()}, indent=2)
    )
    for other, (_version, epsg, origin, _) in LOCATIONS.items():
        if other != location:
            row = {
                "fid": 1,
                "exit_lane_fid": 2,
                "entry_lane_fid": 3,
                "lane_group_connector_fid": 4,
                "intersection_fid": 5,
                "speed_limit_mps": MPH20,
                "traffic_light_stop_line_fids": "",
                "geometry": LineString([origin, (origin[0] + 20.0, origin[1] + 5.0)]),
            }
            _write_gpkg(
                map_gpkg_path(maps_root, other), {"lane_connectors": _frame_of([row], epsg), "meta": _meta(epsg)}
            )
    version, epsg, base, ground_z = LOCATIONS[location]
    rng = np.random.default_rng([seed, 0x3A9])
    origin = np.array(base) + np.round(rng.uniform(-20.0, 20.0, 2), 3)
    builder = _MapBuilder()
    builder.build()
    rows = {
        layer: [{**r, "geometry": shapely.transform(r["geometry"], lambda c: c + origin)} for r in rs]
        for layer, rs in builder.rows.items()
    }
    layers = {
        layer: _frame_of(rows[layer], epsg, "Point" if layer == "dubins_nodes" else None)
        for layer in FULL_LAYERS
        if layer != "meta"
    }
    layers["meta"] = _meta(epsg)
    path = map_gpkg_path(maps_root, location)
    _write_gpkg(path, layers)
    graph = {"lgs": builder.lgs, "pass_through": builder.pass_through, "turns": builder.turns}
    truth = MapTruth(
        location=location,
        version=version,
        epsg=epsg,
        gpkg=path,
        origin=origin,
        ground_z=ground_z,
        rows=rows,
        routes={},
        controlled_connectors=builder.controlled,
        nan_speed_lane=builder.lgs[("N", 0, "out")]["lanes"][1],
        _graph=graph,
    )
    truth.routes = {turn: truth.route("W", turn, lane) for turn, lane in EGO_MANEUVERS}
    return truth


def read_layer_utm(maps_root: Path, location: str, layer: str) -> gpd.GeoDataFrame:
    """A layer as the nuPlan devkit reads it: indexed by GPKG fid, reprojected to meta.projectedCoordSystem."""
    path = map_gpkg_path(maps_root, location)
    meta = gpd.read_file(path, layer="meta", engine="pyogrio")
    crs = meta.loc[meta["key"] == "projectedCoordSystem", "value"].iloc[0]
    return pyogrio.read_dataframe(path, layer=layer, fid_as_index=True).to_crs(crs)


def rewrite_map(maps_root: Path, location: str, edit: Callable[[dict[str, pd.DataFrame]], None]) -> None:
    """Read every layer of a map (fids kept as a 'fid' column), let `edit` change the dict in place, write it back."""
    path = map_gpkg_path(maps_root, location)
    layers: dict[str, pd.DataFrame] = {}
    for name, geom_type in pyogrio.list_layers(path):
        frame = pyogrio.read_dataframe(path, layer=name, fid_as_index=True).reset_index()
        if isinstance(frame, gpd.GeoDataFrame) and geom_type:
            frame.attrs["geometry_type"] = geom_type
        layers[name] = frame
    edit(layers)
    _write_gpkg(path, layers)


def drop_layer(maps_root: Path, location: str, layer: str) -> None:
    """Rewrite a map without one layer (a bad input)."""
    rewrite_map(maps_root, location, lambda layers: layers.pop(layer))


# ---------------------------------------------------------------------------------------------
# logs


@dataclass
class FixtureLog:
    """Ground truth of one log, per KEPT frame (dropped frames are absent everywhere but dropped_frames).

    agents: per frame {track_token: (x, y, heading, length, width, height, vx, vy, category)} in the GLOBAL
    UTM frame, heading wrapped to [-pi, pi], velocity global. The pickle holds them in the ego frame via the
    full 3-D ego rotation, so NAVSIM's yaw-only inverse recovers them to YAW_ONLY_XY_TOL_M / _VEL_TOL_MPS.
    missing_blobs: (kept frame index, CAM_xx) whose JPEG was not written."""

    log_name: str
    map_location: str
    tokens: list[str]
    timestamps_us: list[int]
    ego_xyz: np.ndarray
    ego_quat_wxyz: np.ndarray
    ego_yaw: np.ndarray
    ego_dynamic_state: np.ndarray
    commands: list[str]
    roadblock_ids: list[list[str]]
    traffic_lights: list[list[tuple[int, bool]]]
    agents: list[dict]
    missing_blobs: list[tuple[int, str]]
    dropped_frames: list[int]
    maneuver: str = ""
    scene_tokens: list[str] = field(default_factory=list)


@dataclass
class FixtureDataset:
    root: Path
    split: str
    maps_root: Path
    logs: dict[str, FixtureLog]
    scene_filter: Path | None
    utm_epsg: dict[str, int]
    map_truth: MapTruth | None = None

    @property
    def log_dir(self) -> Path:
        return self.root / "navsim_logs" / self.split

    @property
    def sensor_root(self) -> Path:
        return self.root / "sensor_blobs" / self.split

    def log_path(self, log_name: str) -> Path:
        return self.log_dir / f"{log_name}.pkl"


def _hex(rng: np.random.Generator, seen: set[str]) -> str:
    while True:
        token = rng.bytes(8).hex()
        if token not in seen:
            seen.add(token)
            return token


def quat_wxyz(yaw, pitch, roll) -> np.ndarray:
    """[n,4] scalar-first quaternions of the intrinsic z-y'-x'' (yaw, pitch, roll) rotation."""
    cy, sy = np.cos(np.asarray(yaw) / 2), np.sin(np.asarray(yaw) / 2)
    cp, sp = np.cos(np.asarray(pitch) / 2), np.sin(np.asarray(pitch) / 2)
    cr, sr = np.cos(np.asarray(roll) / 2), np.sin(np.asarray(roll) / 2)
    return np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )


def quat_matrix(q) -> np.ndarray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _camera_calibration(image_size: tuple[int, int]) -> dict[str, dict[str, np.ndarray]]:
    """Fixed rigs: camera (x right, y down, z forward) -> ego rotation, mount, pinhole intrinsics."""
    w, h = image_size
    yaws = {
        "CAM_F0": 0,
        "CAM_L0": 55,
        "CAM_L1": 110,
        "CAM_L2": 150,
        "CAM_R0": -55,
        "CAM_R1": -110,
        "CAM_R2": -150,
        "CAM_B0": 180,
    }
    out = {}
    for i, cam in enumerate(CAMERAS):
        th = math.radians(yaws[cam])
        rot = np.array([[math.sin(th), 0.0, math.cos(th)], [-math.cos(th), 0.0, math.sin(th)], [0.0, -1.0, 0.0]])
        f = (0.805 if cam == "CAM_F0" else 0.6) * w
        out[cam] = {
            "sensor2lidar_rotation": rot,
            "sensor2lidar_translation": np.array([1.6 + 1.0 * math.cos(th), 0.55 * math.sin(th), 1.85]),
            "cam_intrinsic": np.array([[f, 0.0, w / 2 + 0.5 * i], [0.0, f, h / 2 - 0.25 * i], [0.0, 0.0, 1.0]]),
            "distortion": np.array([-0.356, 0.172, -0.00031, 0.00022, -0.05 + 0.001 * i]),
        }
    return out


@dataclass
class _Track:
    token: str
    category: str
    size: tuple[float, float, float]  # length, width, height
    state: Callable[[int, float], tuple[float, float, float, float, float] | None]  # (j, t) -> x, y, yaw, vx, vy


def _on_route(
    route: Route,
    s_of_t: Callable[[float], float],
    speed: float,
    lateral: float = 0.0,
    wiggle: float = 0.0,
    window: tuple[int, int] | None = None,
):
    def state(j: int, t: float):
        if window and not window[0] <= j < window[1]:
            return None
        s = s_of_t(t)
        if not 0.0 <= s <= route.length - 6.0:  # drives off the end of the map: gone
            return None
        (xy,), (h,), _, _ = route.locate(s)
        xy = xy + lateral * np.array([-math.sin(h), math.cos(h)])
        yaw = float(_wrap(h + wiggle * math.sin(1.3 * t + 0.4)))
        return float(xy[0]), float(xy[1]), yaw, speed * math.cos(h), speed * math.sin(h)

    return state


def _static(x: float, y: float, yaw: float):
    return lambda j, t: (x, y, yaw, 0.0, 0.0)


def _tracks(
    truth: MapTruth, rng: np.random.Generator, seen: set[str], ego_lane: int, s_ego0: float, v0: float, n: int
) -> list[_Track]:
    u = truth.local
    lead = truth.route("W", "straight", 1 - ego_lane)
    oncoming = truth.route("E", "straight", 0)
    waiting = truth.route("S", "straight", 0)
    late = truth.route("E", "straight", 1)
    t_late, t_ped = 0.5 * (n // 4), 0.5 * (n // 3)
    ped_x0, ped_y = u(-9.0, IX + 2.5)

    def ped(j: int, t: float):
        x = ped_x0 + 1.3 * (t - t_ped)
        return (x, ped_y, 0.0, 1.3, 0.0) if t >= t_ped and x <= ped_x0 + 18.0 else None

    def car() -> tuple[float, float, float]:
        return (
            round(float(rng.uniform(4.4, 5.2)), 3),
            round(float(rng.uniform(1.8, 2.1)), 3),
            round(float(rng.uniform(1.45, 1.9)), 3),
        )

    specs = [
        ("vehicle", car(), _on_route(lead, lambda t: s_ego0 + 18.0 + v0 * t, v0, wiggle=0.02)),
        ("vehicle", car(), _on_route(oncoming, lambda t: 15.0 + 9.0 * t, 9.0, wiggle=0.03)),
        ("vehicle", car(), _on_route(waiting, lambda t: waiting.pieces[0].length - 7.0, 0.0)),
        (
            "vehicle",
            car(),
            _on_route(late, lambda t: 5.0 + 8.0 * (t - t_late), 8.0, wiggle=0.02, window=(n // 4, 3 * n // 4)),
        ),
        ("bicycle", (1.8, 0.6, 1.6), _on_route(late, lambda t: 40.0 + 5.0 * t, 5.0, lateral=-1.0, wiggle=0.05)),
        ("pedestrian", (0.6, 0.65, 1.75), ped),
        ("vehicle", car(), _static(*u(40.0, -22.0), -2.5)),  # parked in the car park
        ("barrier", (2.0, 0.4, 1.0), _static(*u(60.0, -14.0), 0.3)),
        ("generic_object", (1.0, 0.9, 1.1), _static(*u(52.0, -30.0), 1.0)),
        ("traffic_cone", (0.4, 0.4, 0.7), _static(*u(-60.0, 7.6), 0.0)),
        ("traffic_cone", (0.4, 0.4, 0.7), _static(*u(-66.0, 7.6), 0.1)),
        ("czone_sign", (0.6, 0.3, 1.5), _static(*u(-72.0, 8.8), 3.1)),
    ]
    return [_Track(_hex(rng, seen), cat, size, state) for cat, size, state in specs]


def _log_name(seed: int, index: int) -> tuple[str, int]:
    """An nuPlan-style log name and its start time in us since the epoch."""
    rng = np.random.default_rng([seed, index, 0x106])
    start = datetime(2021, 5, 12, 22, 0, 38, tzinfo=UTC) + timedelta(
        days=3 * index + int(rng.integers(0, 3)), seconds=int(rng.integers(0, 36_000))
    )
    first = int(rng.integers(100, 9000))
    name = f"{start:%Y.%m.%d.%H.%M.%S}_veh-{int(rng.integers(10, 60)):02d}_{first:05d}_{first + 510:05d}"
    return name, int(start.timestamp()) * 1_000_000 + first * 50_000


def _command(route: Route, s: float, xy: np.ndarray, yaw: float) -> str:
    """OpenScene's rule: the route centreline 20 m ahead, >= 2 m left / <= -2 m right of the ego."""
    if s + 20.0 > route.length:
        return "unknown"
    (p,), _, _, _ = route.locate(s + 20.0)
    lateral = -math.sin(yaw) * (p[0] - xy[0]) + math.cos(yaw) * (p[1] - xy[1])
    return "left" if lateral >= 2.0 else "right" if lateral <= -2.0 else "forward"


@dataclass
class _Drive:
    """The ego's motion at every source frame (arrays over frames)."""

    t: np.ndarray
    s: np.ndarray  # arc length along the route
    xy: np.ndarray
    z: np.ndarray
    yaw: np.ndarray
    quat: np.ndarray
    dyn: np.ndarray  # vx, vy, ax, ay in the ego frame
    yaw_rate: np.ndarray
    s0: float
    v0: float
    t_cleared: float  # when the ego has left the main intersection


def _drive(
    truth: MapTruth, route: Route, maneuver: str, rng: np.random.Generator, n_frames: int, near_end: bool
) -> _Drive:
    """v(t) = v0 + A sin(wt) along the route with a small weave, pitch and roll; the intersection is crossed
    mid-log, or (near_end) the drive stops 8 m before the route's end."""
    big_l = route.length
    turn = route.piece_roadblocks.index(truth._graph["turns"][("W", maneuver)]["fid"])
    ix_start, ix_len = sum(p.length for p in route.pieces[:turn]), route.pieces[turn].length
    t = 0.5 * np.arange(n_frames)
    amp, omega = 0.6, 2 * math.pi / 12.0
    wave = amp * (1 - np.cos(omega * t)) / omega
    v0 = float(rng.uniform(8.0, 12.0))
    dist = v0 * t[-1] + wave[-1]
    if dist > big_l - 40.0:  # slower, so the drive fits the route
        v0 = (big_l - 40.0 - wave[-1]) / t[-1]
        dist = big_l - 40.0
    s0 = min(max(ix_start + ix_len / 2 - dist / 2, 5.0), big_l - 25.0 - dist)
    if near_end and big_l - 8.0 - dist <= ix_start:
        s0 = big_l - 8.0 - dist
    s = s0 + v0 * t + wave
    v = v0 + amp * np.sin(omega * t)
    phase = float(rng.uniform(0, 2 * math.pi))
    sway = 0.15 * np.sin(2 * math.pi * s / 40.0 + phase)
    dsway = 0.15 * 2 * math.pi / 40.0 * np.cos(2 * math.pi * s / 40.0 + phase)
    xy, heading, kappa, _ = route.locate(s)
    xy = xy + sway[:, None] * np.stack([-np.sin(heading), np.cos(heading)], axis=1)
    yaw = _wrap(heading + np.arctan(dsway))
    quat = quat_wxyz(yaw, 0.02 * np.sin(0.7 * t + phase), 0.015 * np.cos(0.9 * t + 2 * phase))
    dyn = np.stack([v, 0.03 * np.sin(1.7 * t + phase), amp * omega * np.cos(omega * t), v * v * kappa], axis=1)
    return _Drive(
        t=t,
        s=s,
        xy=xy,
        z=truth.ground_z + 0.3 * np.sin(s / 60.0),
        yaw=yaw,
        quat=quat,
        dyn=dyn,
        yaw_rate=v * kappa,
        s0=float(s0),
        v0=v0,
        t_cleared=float(np.interp(ix_start + ix_len, s, t)) + 1.0,
    )


def _annotations(
    tracks: list[_Track],
    j: int,
    t: float,
    rot: np.ndarray,
    trans: np.ndarray,
    yaw: float,
    ground_z: float,
    rng: np.random.Generator,
    seen: set[str],
) -> tuple[dict, dict]:
    """(anns in the ego frame, global truth) of the tracks visible (within 100 m) at source frame j."""
    boxes, names, vels, inst, track_ids, agents = [], [], [], [], [], {}
    for track in tracks:
        st = track.state(j, t)
        if st is None or math.hypot(st[0] - trans[0], st[1] - trans[1]) > 100.0:
            continue
        x, y, byaw, vx, vy = st
        ln, wd, ht = track.size
        centre = rot.T @ (np.array([x, y, ground_z + ht / 2]) - trans)  # inverse of the full 3-D rotation
        boxes.append([*centre, ln, wd, ht, byaw - yaw])  # heading NOT wrapped
        vels.append(rot.T @ np.array([vx, vy, 0.0]))
        names.append(track.category)
        inst.append(_hex(rng, seen))
        track_ids.append(track.token)
        agents[track.token] = (x, y, byaw, ln, wd, ht, vx, vy, track.category)
    anns = {
        "gt_boxes": np.array(boxes, dtype=np.float64).reshape(-1, 7),
        "gt_names": np.array(names, dtype=np.str_),
        "gt_velocity_3d": np.array(vels, dtype=np.float64).reshape(-1, 3),
        "instance_tokens": inst,
        "track_tokens": track_ids,
    }
    return anns, agents


def make_frames(
    truth: MapTruth,
    log_index: int,
    *,
    n_frames: int = 40,
    seed: int = 0,
    drop_frames: int = 0,
    image_size: tuple[int, int] = (1920, 1080),
) -> tuple[list[dict], FixtureLog]:
    """The frame dicts of one log (what goes into its pickle) and their ground truth.

    `n_frames` source frames 0.5 s apart; `drop_frames` consecutive ones from n_frames // 3 on are removed
    (sample_prev/next of their neighbours set to None). The scene token changes at source frame n_frames // 2;
    each scene's roadblock_ids run from the ego's roadblock at the scene's first frame to the route's end."""
    if n_frames < 8 or not 0 <= drop_frames <= n_frames // 3:
        raise ValueError(f"n_frames {n_frames} (>= 8) / drop_frames {drop_frames} (<= n_frames // 3) out of range")
    rng = np.random.default_rng([seed, log_index, 0x10C])
    seen: set[str] = set()
    log_name, t0_us = _log_name(seed, log_index)
    maneuver, lane = EGO_MANEUVERS[log_index % len(EGO_MANEUVERS)]
    route = truth.routes[maneuver]
    ego = _drive(truth, route, maneuver, rng, n_frames, near_end=log_index == 0)
    dropped = list(range(n_frames // 3, n_frames // 3 + drop_frames))
    kept = [j for j in range(n_frames) if j not in dropped]
    tokens = {j: _hex(rng, seen) for j in range(n_frames)}
    scene_tokens, log_token = [_hex(rng, seen), _hex(rng, seen)], _hex(rng, seen)
    scene_of = [0 if j < n_frames // 2 else 1 for j in range(n_frames)]
    first_of_scene = {k: min(j for j in kept if scene_of[j] == k) for k in (0, 1)}
    routes = {k: [str(b) for b in route.roadblocks_from(float(ego.s[first_of_scene[k]]))] for k in (0, 1)}
    tracks = _tracks(truth, rng, seen, lane, ego.s0, ego.v0, n_frames)
    calib = _camera_calibration(image_size)
    frames, agents, commands = [], [], []
    frame_idx = {0: 0, 1: 0}
    for pos, j in enumerate(kept):
        ego2global = np.eye(4)
        ego2global[:3, :3], ego2global[:3, 3] = quat_matrix(ego.quat[j]), (*ego.xy[j], ego.z[j])
        rot, trans = ego2global[:3, :3], ego2global[:3, 3].copy()
        anns, truth_agents = _annotations(
            tracks, j, float(ego.t[j]), rot, trans, float(ego.yaw[j]), truth.ground_z, rng, seen
        )
        command = _command(route, float(ego.s[j]), ego.xy[j], float(ego.yaw[j]))
        one_hot = np.zeros(4, dtype=np.int64)
        one_hot[COMMANDS.index(command)] = 1
        k = scene_of[j]
        can_bus = np.zeros(18)
        can_bus[:3], can_bus[3:7] = trans, ego.quat[j]
        can_bus[7:9], can_bus[10:12], can_bus[15] = ego.dyn[j, 2:], ego.dyn[j, :2], ego.yaw_rate[j]
        prev_ok, next_ok = pos > 0 and kept[pos - 1] == j - 1, pos + 1 < len(kept) and kept[pos + 1] == j + 1
        frames.append(
            {
                "token": tokens[j],
                "frame_idx": frame_idx[k],
                "timestamp": t0_us + j * FRAME_INTERVAL_US,
                "log_name": log_name,
                "log_token": log_token,
                "scene_name": f"log-{log_index:04d}-scene-{k:04d}",
                "scene_token": scene_tokens[k],
                "map_location": truth.location,
                "roadblock_ids": list(routes[k]),
                "vehicle_name": log_name.split("_")[1],
                "can_bus": can_bus,
                "lidar_path": f"{log_name}/MergedPointCloud/{tokens[j]}.pcd",
                "lidar2ego_translation": np.zeros(3),
                "lidar2ego_rotation": [1.0, 0.0, 0.0, 0.0],  # lidar == ego
                "ego2global_translation": trans,
                "ego2global_rotation": ego.quat[j].copy(),
                "ego_dynamic_state": [float(d) for d in ego.dyn[j]],
                "traffic_lights": _lights(truth, float(ego.t[j]), ego.t_cleared),
                "driving_command": one_hot,
                "cams": {
                    cam: {
                        "data_path": f"{log_name}/{cam}/{_hex(rng, seen)}.jpg",
                        **{key: val.copy() for key, val in calib[cam].items()},
                    }
                    for cam in CAMERAS
                },
                "sample_prev": tokens[j - 1] if prev_ok else None,
                "sample_next": tokens[j + 1] if next_ok else None,
                "ego2global": ego2global,
                "lidar2ego": np.eye(4),
                "lidar2global": ego2global.copy(),
                "anns": anns,
            }
        )
        frame_idx[k] += 1
        agents.append(truth_agents)
        commands.append(command)
    log = FixtureLog(
        log_name=log_name,
        map_location=truth.location,
        tokens=[tokens[j] for j in kept],
        timestamps_us=[f["timestamp"] for f in frames],
        ego_xyz=np.stack([f["ego2global_translation"] for f in frames]),
        ego_quat_wxyz=ego.quat[kept],
        ego_yaw=ego.yaw[kept],
        ego_dynamic_state=ego.dyn[kept],
        commands=commands,
        roadblock_ids=[list(f["roadblock_ids"]) for f in frames],
        traffic_lights=[list(f["traffic_lights"]) for f in frames],
        agents=agents,
        missing_blobs=[],
        dropped_frames=dropped,
        maneuver=maneuver,
        scene_tokens=[f["scene_token"] for f in frames],
    )
    return frames, log


def _lights(truth: MapTruth, t: float, t_switch: float) -> list[tuple[int, bool]]:
    """E-W has green (its protected-left from the E arm red) until the ego has crossed; one yellow step, then
    N-S green and E-W red."""
    out = []
    for arm, conns in truth.controlled_connectors.items():
        ew = arm in ("W", "E")
        for fid in conns:
            left = fid == truth._graph["turns"][(arm, "left")]["conns"][0]
            if t < t_switch - 0.25:
                red = not ew or (arm == "E" and left)
            elif t < t_switch + 0.25:
                red = not ew  # E-W yellow: not red
            else:
                red = ew
            out.append((int(fid), bool(red)))
    return sorted(out)


def write_log_pickle(path: Path, frames: list[dict]) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        pickle.dump(frames, f, protocol=pickle.HIGHEST_PROTOCOL)


# ---------------------------------------------------------------------------------------------
# sensor blobs


def _base_images(image_size: tuple[int, int]) -> dict[str, np.ndarray]:
    w, h = image_size
    out = {}
    for i, cam in enumerate(CAMERAS):
        corners = np.array(
            [[[40 + 25 * i, 90, 160], [200, 120 + 10 * i, 60]], [[70, 70, 70 + 20 * i], [30 * i % 255, 200, 140]]],
            dtype=np.uint8,
        )
        out[cam] = cv2.resize(corners, (w, h), interpolation=cv2.INTER_LINEAR)
    return out


def _jpeg(base: np.ndarray, label: str, j: int) -> bytes:
    img = base.copy()
    h, w = img.shape[:2]
    scale = max(h / 360.0, 0.3)
    x = int((j * 37) % max(w - w // 5, 1))
    cv2.rectangle(img, (x, h // 2), (x + w // 6, h // 2 + h // 5), (20 + (j * 53) % 200, 40, 230), -1)
    cv2.putText(
        img, label, (4, int(24 * scale) + 2), cv2.FONT_HERSHEY_SIMPLEX, 0.5 * scale, (255, 255, 255), max(1, int(scale))
    )
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 70])
    assert ok
    return buf.tobytes()


PCD_DTYPE = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "u1"), ("lidar_info", "u1")]
)


def pcd_bytes(points: np.ndarray) -> bytes:
    """Binary PCD (section 4): x y z intensity as F4, ring and lidar_info as U1 (invented dtypes)."""
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity ring lidar_info\n"
        "SIZE 4 4 4 4 1 1\nTYPE F F F F U U\nCOUNT 1 1 1 1 1 1\n"
        f"WIDTH {len(points)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(points)}\nDATA binary\n"
    )
    return header.encode("ascii") + points.astype(PCD_DTYPE).tobytes()


def read_pcd(path: Path) -> tuple[dict[str, list[str]], np.ndarray]:
    """(header fields, structured points) of a PCD written by pcd_bytes (a reader for tests)."""
    raw = Path(path).read_bytes()
    end = raw.index(b"DATA binary\n") + len(b"DATA binary\n")
    header = {}
    for line in raw[:end].decode("ascii").splitlines():
        if line and not line.startswith("#"):
            key, *vals = line.split()
            header[key] = vals
    types = {("F", "4"): "<f4", ("U", "1"): "u1", ("U", "2"): "<u2", ("I", "4"): "<i4", ("F", "8"): "<f8"}
    dtype = np.dtype([(n, types[(t, sz)]) for n, t, sz in zip(header["FIELDS"], header["TYPE"], header["SIZE"])])
    return header, np.frombuffer(raw[end:], dtype=dtype, count=int(header["POINTS"][0]))


def _points(frame: dict) -> np.ndarray:
    """A few hundred ego-frame points: ground rings plus points on each box's faces."""
    rng = np.random.default_rng(int(frame["token"], 16))
    n = 240
    ring = rng.integers(0, 32, n)
    r = 3.0 + 1.2 * ring + rng.uniform(-0.2, 0.2, n)
    th = rng.uniform(-np.pi, np.pi, n)
    pts = np.zeros(n, dtype=PCD_DTYPE)
    pts["x"], pts["y"], pts["z"] = r * np.cos(th), r * np.sin(th), rng.normal(0.0, 0.02, n)
    pts["intensity"], pts["ring"], pts["lidar_info"] = rng.uniform(0, 60, n), ring, rng.integers(0, 5, n)
    parts = [pts]
    for bx in frame["anns"]["gt_boxes"]:
        if math.hypot(bx[0], bx[1]) > 50.0:
            continue
        m = 12
        local = rng.uniform(-0.5, 0.5, (m, 3)) * bx[3:6]
        local[:, 0] = np.where(rng.random(m) < 0.5, -0.5, 0.5) * bx[3]  # on the front / back faces
        c, s = math.cos(bx[6]), math.sin(bx[6])
        p = np.zeros(m, dtype=PCD_DTYPE)
        p["x"], p["y"] = bx[0] + c * local[:, 0] - s * local[:, 1], bx[1] + s * local[:, 0] + c * local[:, 1]
        p["z"], p["intensity"] = bx[2] + local[:, 2], rng.uniform(20, 255, m)
        p["ring"], p["lidar_info"] = rng.integers(0, 32, m), rng.integers(0, 5, m)
        parts.append(p)
    return np.concatenate(parts)


def write_sensor_blobs(
    sensor_root: Path,
    frames: list[dict],
    *,
    image_size: tuple[int, int] = (1920, 1080),
    with_lidar: bool = True,
    missing: set[tuple[int, str]] = frozenset(),
) -> None:
    """One JPEG per camera per frame (except `missing` (frame index, CAM) pairs) and one PCD per frame."""
    bases = _base_images(image_size)
    made: set[Path] = set()
    for j, frame in enumerate(frames):
        for cam, info in frame["cams"].items():
            if (j, cam) in missing:
                continue
            path = sensor_root / info["data_path"]
            if path.parent not in made:
                path.parent.mkdir(parents=True, exist_ok=True)
                made.add(path.parent)
            path.write_bytes(_jpeg(bases[cam], f"{frame['log_name'][-11:]} {j} {cam} {path.stem[:6]}", j))
        if with_lidar:
            path = sensor_root / frame["lidar_path"]
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(pcd_bytes(_points(frame)))


def _plan_missing(logs: list[FixtureLog], k: int) -> dict[str, list[tuple[int, str]]]:
    """k (frame, camera) pairs spread over logs and cameras, the first a CAM_F0."""
    out: dict[str, list[tuple[int, str]]] = {log.log_name: [] for log in logs}
    taken, j = 0, 0
    while taken < k:
        log = logs[j % len(logs)]
        pair = ((5 + 7 * (j // len(logs)) + 3 * j) % len(log.tokens), CAMERAS[j % len(CAMERAS)])
        if pair not in out[log.log_name]:
            out[log.log_name].append(pair)
            taken += 1
        j += 1
        if j > 100 * (k + 1):
            raise ValueError(f"cannot omit {k} distinct blobs")
    return out


# ---------------------------------------------------------------------------------------------
# the dataset


def write_scene_filter(path: Path, logs: list[FixtureLog], num_history: int = 4, num_future: int = 10) -> Path:
    """navtest-style SceneFilter YAML: all logs but the last, every other valid current-frame token of them."""
    chosen = logs[:-1] or logs
    tokens = [log.tokens[i] for log in chosen for i in range(num_history, len(log.tokens) - num_future, 2)]
    doc = {
        "_target_": "navsim.common.dataclasses.SceneFilter",
        "_convert_": "all",
        "num_history_frames": num_history,
        "num_future_frames": num_future,
        "frame_interval": 1,
        "has_route": True,
        "max_scenes": None,
        "log_names": [log.log_name for log in chosen],
        "tokens": tokens,
    }
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def write_navsim_dataset(
    root: Path,
    *,
    split: str = "mini",
    n_logs: int = 3,
    frames_per_log: int = 40,
    seed: int = 0,
    location: str = "us-pa-pittsburgh-hazelwood",
    missing_blobs: int = 0,
    drop_frames: int = 0,
    with_scene_filter: bool = False,
    image_size: tuple[int, int] = (1920, 1080),
    with_lidar: bool = True,
) -> FixtureDataset:
    """Write maps, `n_logs` log pickles and their sensor blobs under `root`. `drop_frames` applies to the
    first log only; `missing_blobs` JPEGs are left out across logs and cameras (see FixtureLog.missing_blobs)."""
    if n_logs < 1:
        raise ValueError("n_logs must be >= 1")
    root = Path(root)
    truth = write_maps(root / "maps", location, seed)
    made = [
        make_frames(
            truth,
            i,
            n_frames=frames_per_log,
            seed=seed,
            drop_frames=drop_frames if i == 0 else 0,
            image_size=image_size,
        )
        for i in range(n_logs)
    ]
    ds = FixtureDataset(
        root=root,
        split=split,
        maps_root=root / "maps",
        logs={},
        scene_filter=None,
        utm_epsg={loc: v[1] for loc, v in LOCATIONS.items()},
        map_truth=truth,
    )
    missing = _plan_missing([log for _, log in made], missing_blobs)
    for frames, log in made:
        log.missing_blobs = sorted(missing[log.log_name])
        write_log_pickle(ds.log_path(log.log_name), frames)
        write_sensor_blobs(
            ds.sensor_root, frames, image_size=image_size, with_lidar=with_lidar, missing=set(log.missing_blobs)
        )
        ds.logs[log.log_name] = log
    if with_scene_filter:
        ds.scene_filter = write_scene_filter(root / "scene_filter.yaml", list(ds.logs.values()))
    return ds


# ---------------------------------------------------------------------------------------------
# bad inputs


def frames_of(dataset: FixtureDataset, log_name: str) -> list[dict]:
    """The frames of a log pickle the fixture wrote (plain pickle: test code reading its own output)."""
    with open(dataset.log_path(log_name), "rb") as f:
        return pickle.load(f)


def rewrite_log(dataset: FixtureDataset, log_name: str, frames: list[dict]) -> Path:
    path = dataset.log_path(log_name)
    write_log_pickle(path, frames)
    return path


class _Pwn:
    """Pickles as a call of os.system; never instantiated for anything but pickle.dumps."""

    def __reduce__(self):
        return (os.system, ("echo pwned",))


def evil_pickle_bytes() -> bytes:
    """A log-looking pickle (list of one frame dict) whose payload references os.system. Not executed here."""
    return pickle.dumps([{"token": "0123456789abcdef", "anns": _Pwn()}], protocol=pickle.HIGHEST_PROTOCOL)


def write_evil_pickle(path: Path) -> Path:
    """Write evil_pickle_bytes() to `path` (e.g. as a log pickle)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(evil_pickle_bytes())
    return path


def write_evil_log(dataset: FixtureDataset, log_name: str) -> Path:
    """Replace a log pickle by its real frames with an os.system payload in the middle frame."""
    frames = frames_of(dataset, log_name)
    frames[len(frames) // 2]["anns"] = _Pwn()
    path = dataset.log_path(log_name)
    path.write_bytes(pickle.dumps(frames, protocol=pickle.HIGHEST_PROTOCOL))
    return path
