"""nuPlan GPKG maps: one location read once, then cropped around each log's driven path
into a `brainwam.Map` message (docs/logs.md), in the location's UTM metres.

Layers are read with pyogrio and reprojected with the CRS the map names in its `meta`
layer (`projectedCoordSystem`), as the nuPlan devkit does; feature ids (fid) are the ids
every other layer and the logs refer to.  What goes where (docs/navsim.md):
roadblocks (`lane_groups_polygons`) and car parks (`carpark_areas`) are the drivable
areas, which with `intersections` is exactly NAVSIM's drivable set for DAC.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drive.navsim.source import NavsimError

VERSION_FILE = "nuplan-maps-v1.0.json"
LAYERS = (
    "lanes_polygons",
    "lane_connectors",
    "gen_lane_connectors_scaled_width_polygons",
    "baseline_paths",
    "boundaries",
    "lane_groups_polygons",
    "lane_group_connectors",
    "intersections",
    "stop_polygons",
    "carpark_areas",
    "crosswalks",
    "walkways",
)
STOP_LINE_TYPES = ("pedestrian_crossing", "stop_sign", "traffic_light", "turn_stop", "yield", "unknown")


def _fid(value) -> str | None:
    """A feature id as the logs spell it (str of the int), None for NaN / missing."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return None
    try:
        return str(int(value))
    except (TypeError, ValueError):
        return None


def _parts(geom) -> list:
    """Polygon parts, largest first (holes are not kept: docs/navsim.md)."""
    parts = list(geom.geoms) if geom.geom_type.startswith("Multi") else [geom]
    return sorted((p for p in parts if not p.is_empty), key=lambda p: -p.area)


def _ring(poly) -> list[list[float]]:
    xy = np.asarray(poly.exterior.coords)[:-1, :2]
    return np.round(xy, 4).tolist()


def _line(geom) -> np.ndarray:
    if geom.geom_type == "MultiLineString":
        geom = max(geom.geoms, key=lambda g: g.length)
    return np.asarray(geom.coords)[:, :2]


@dataclass
class LocationMap:
    """One location's vector layers in its projected CRS, indexed by fid (str)."""

    location: str
    path: Path
    crs: str
    layers: dict
    read_s: float
    _by_lane: dict = field(default_factory=dict)
    _rows: dict = field(default_factory=dict)

    def where(self, layer: str, fid: str | None = None) -> str:
        return f"{self.path}: layer {layer}" + (f": fid {fid}" if fid is not None else "")

    # --------------------------------------------------------------------- indexes
    def row(self, layer: str, fid: str) -> dict:
        """One feature as a plain dict (its columns and `geometry`): per-row pandas
        look-ups cost ~100 us each, and a crop makes thousands."""
        rows = self._rows.get(layer)
        if rows is None:
            df = self.layers[layer]
            rows = self._rows[layer] = df.to_dict("index")
        return rows[fid]

    def _index(self) -> None:
        if self._by_lane:
            return
        base_lane, base_conn = {}, {}
        for fid in self.layers["baseline_paths"].index:
            row = self.row("baseline_paths", fid)
            for col, table in (("lane_fid", base_lane), ("lane_connector_fid", base_conn)):
                key = _fid(row.get(col))
                if key is not None:
                    if key in table:
                        raise NavsimError(f"{self.where('baseline_paths', fid)}: a second baseline for {col} {key}")
                    table[key] = row["geometry"]
        polys = {}
        layer = "gen_lane_connectors_scaled_width_polygons"
        for fid in self.layers[layer].index:
            row = self.row(layer, fid)
            key = _fid(row.get("lane_connector_fid"))
            if key is not None:
                polys[key] = row
        self._by_lane = {"base_lane": base_lane, "base_conn": base_conn, "conn_poly": polys}

    def _select(self, layer: str, region) -> set[str]:
        df = self.layers[layer]
        if df.empty:
            return set()
        hits = df.sindex.query(region, predicate="intersects")
        return {str(i) for i in df.index[hits]}

    def _boundary(self, fid: str | None, layer: str, owner: str, centerline: np.ndarray) -> list:
        """The boundary polyline, oriented along the travel direction of `centerline`."""
        table = self.layers["boundaries"]
        if fid is None or fid not in table.index:
            raise NavsimError(f"{self.where(layer, owner)}: boundary {fid} not in layer boundaries")
        xy = _line(self.row("boundaries", fid)["geometry"])
        if np.linalg.norm(xy[0] - centerline[0]) > np.linalg.norm(xy[-1] - centerline[0]):
            xy = xy[::-1]
        return np.round(xy, 4).tolist()

    # -------------------------------------------------------------------- the crop
    def crop(
        self, path_xy: np.ndarray, radius: float, *, roadblocks: set[str], connectors: set[str], map_id: str
    ) -> dict:
        """A `brainwam.Map` of everything within `radius` of the driven path, plus the
        route's roadblocks (with their lanes) and the connectors named by traffic lights."""
        from shapely.geometry import LineString, Point

        self._index()
        pts = np.asarray(path_xy, float)
        line = Point(pts[0]) if len(np.unique(pts, axis=0)) < 2 else LineString(pts)
        region = line.buffer(radius)
        L = self.layers
        rb = self._select("lane_groups_polygons", region) | (roadblocks & set(L["lane_groups_polygons"].index))
        rbc = self._select("lane_group_connectors", region) | (roadblocks & set(L["lane_group_connectors"].index))
        unknown = sorted(roadblocks - set(L["lane_groups_polygons"].index) - set(L["lane_group_connectors"].index))
        if unknown:
            raise NavsimError(
                f"{self.path}: route roadblock {unknown[0]} is in neither lane_groups_polygons "
                "nor lane_group_connectors"
            )
        lanes_df, conns_df = L["lanes_polygons"], L["lane_connectors"]
        lanes = self._select("lanes_polygons", region)
        lanes |= {str(i) for i, g in zip(lanes_df.index, lanes_df["lane_group_fid"]) if _fid(g) in roadblocks}
        conns = self._select("lane_connectors", region) | (connectors & set(conns_df.index))
        conns |= {str(i) for i, g in zip(conns_df.index, conns_df["lane_group_connector_fid"]) if _fid(g) in roadblocks}
        missing = sorted(connectors - set(conns_df.index))
        if missing:
            raise NavsimError(f"{self.path}: traffic light lane connector {missing[0]} not in layer lane_connectors")
        for cid in conns:  # both ends of every connector are in the map
            row = self.row("lane_connectors", cid)
            for col in ("exit_lane_fid", "entry_lane_fid"):
                lane = _fid(row.get(col))
                if lane is None or lane not in lanes_df.index:
                    raise NavsimError(f"{self.where('lane_connectors', cid)}: {col} {lane} not in layer lanes_polygons")
                lanes.add(lane)
        clash = lanes & conns
        if clash:
            raise NavsimError(f"{self.path}: id {sorted(clash)[0]} is both a lane and a lane connector")
        succ: dict[str, list[str]] = {}
        pred: dict[str, list[str]] = {}
        for cid in sorted(conns, key=int):
            row = self.row("lane_connectors", cid)
            succ.setdefault(_fid(row["exit_lane_fid"]), []).append(cid)
            pred.setdefault(_fid(row["entry_lane_fid"]), []).append(cid)
        stop_lines = self._select("stop_polygons", region)
        out_lanes = [self._lane(fid, succ.get(fid, []), pred.get(fid, [])) for fid in sorted(lanes, key=int)]
        out_conns = []
        for cid in sorted(conns, key=int):
            entry, stops = self._connector(cid)
            stop_lines |= set(stops) & set(L["stop_polygons"].index)
            out_conns.append(entry)
        drivable = []
        for kind, layer, ids, prefix in (
            ("roadblock", "lane_groups_polygons", rb, ""),
            ("car_park", "carpark_areas", self._select("carpark_areas", region), "carpark-"),
        ):
            for fid in sorted(ids, key=int):
                for k, part in enumerate(_parts(self.row(layer, fid)["geometry"])):
                    drivable.append(
                        {"id": f"{prefix}{fid}" + (f"#{k}" if k else ""), "polygon": _ring(part), "type": kind}
                    )

        def polygons(layer: str, ids) -> list[dict]:
            return [
                {"id": fid, "polygon": _ring(_parts(self.row(layer, fid)["geometry"])[0])}
                for fid in sorted(ids, key=int)
            ]

        stops = []
        for fid in sorted(stop_lines, key=int):
            row = self.row("stop_polygons", fid)
            kind = _fid(row.get("stop_polygon_type_fid"))
            stops.append(
                {
                    "id": fid,
                    "polygon": _ring(_parts(row["geometry"])[0]),
                    "type": STOP_LINE_TYPES[int(kind)] if kind is not None and 0 <= int(kind) < 6 else "unknown",
                }
            )
        return {
            "map_id": map_id,
            "frame_id": "map",
            "lanes": out_lanes,
            "lane_connectors": out_conns,
            "intersections": polygons(
                "intersections",
                self._select("intersections", region)
                | {c["intersection_id"] for c in out_conns if "intersection_id" in c},
            ),
            "drivable_areas": drivable,
            "crosswalks": polygons("crosswalks", self._select("crosswalks", region)),
            "walkways": polygons("walkways", self._select("walkways", region)),
            "roadblock_connectors": polygons("lane_group_connectors", rbc),
            "stop_lines": stops,
        }

    def _lane(self, fid: str, successors: list[str], predecessors: list[str]) -> dict:
        row = self.row("lanes_polygons", fid)
        base = self._by_lane["base_lane"].get(fid)
        if base is None:
            raise NavsimError(f"{self.where('baseline_paths')}: no baseline for lane {fid}")
        center = _line(base)
        entry = {
            "id": fid,
            "centerline": np.round(center, 4).tolist(),
            "left_boundary": self._boundary(_fid(row.get("left_boundary_fid")), "lanes_polygons", fid, center),
            "right_boundary": self._boundary(_fid(row.get("right_boundary_fid")), "lanes_polygons", fid, center),
            "polygon": _ring(_parts(row["geometry"])[0]),
            "roadblock_id": _fid(row.get("lane_group_fid")),
            "predecessors": predecessors,
            "successors": successors,
        }
        speed = row.get("speed_limit_mps")
        if speed is not None and np.isfinite(speed) and speed > 0:
            entry["speed_limit"] = float(speed)
        if entry["roadblock_id"] is None:
            raise NavsimError(f"{self.where('lanes_polygons', fid)}: no lane_group_fid")
        return entry

    def _connector(self, cid: str) -> tuple[dict, list[str]]:
        row = self.row("lane_connectors", cid)
        base = self._by_lane["base_conn"].get(cid)
        if base is None:
            raise NavsimError(f"{self.where('baseline_paths')}: no baseline for lane connector {cid}")
        poly = self._by_lane["conn_poly"].get(cid)
        if poly is None:
            raise NavsimError(
                f"{self.where('gen_lane_connectors_scaled_width_polygons')}: no polygon for lane connector {cid}"
            )
        center = _line(base)
        layer = "gen_lane_connectors_scaled_width_polygons"
        raw_stops = row.get("traffic_light_stop_line_fids")
        stops = [s.strip() for s in str(raw_stops).split(",") if s.strip()] if isinstance(raw_stops, str) else []
        entry = {
            "id": cid,
            "centerline": np.round(center, 4).tolist(),
            "left_boundary": self._boundary(_fid(poly.get("left_boundary_fid")), layer, cid, center),
            "right_boundary": self._boundary(_fid(poly.get("right_boundary_fid")), layer, cid, center),
            "polygon": _ring(_parts(poly["geometry"])[0]),
            "incoming_lane": _fid(row["exit_lane_fid"]),  # exit_lane_fid is the lane it leaves (upstream)
            "outgoing_lane": _fid(row["entry_lane_fid"]),
            "has_traffic_light": bool(stops),
            "stop_line_ids": stops,
        }
        rb = _fid(row.get("lane_group_connector_fid"))
        if rb is not None:
            entry["roadblock_id"] = rb
        inter = _fid(row.get("intersection_fid"))
        if inter is not None and inter in self.layers["intersections"].index:
            entry["intersection_id"] = inter
        speed = row.get("speed_limit_mps")
        if speed is not None and np.isfinite(speed) and speed > 0:
            entry["speed_limit"] = float(speed)
        return entry, stops


def map_file(maps_root: Path, location: str) -> Path:
    """`<maps_root>/<location>/<version>/map.gpkg` from the version file, or NavsimError."""
    index = maps_root / VERSION_FILE
    try:
        versions = json.loads(index.read_text())
    except FileNotFoundError:
        raise NavsimError(f"{index}: missing (a nuPlan maps root holds {VERSION_FILE})") from None
    except ValueError as exc:
        raise NavsimError(f"{index}: not JSON ({exc})") from None
    entry = versions.get(location) if isinstance(versions, dict) else None
    if not isinstance(entry, dict) or not isinstance(entry.get("version"), str):
        raise NavsimError(f"{index}: no version for map location {location!r}")
    path = maps_root / location / entry["version"] / "map.gpkg"
    if not path.is_file():
        raise NavsimError(f"{path}: map of location {location!r} missing")
    return path


def load_location(maps_root: Path, location: str) -> LocationMap:
    """Read one location's layers (NavsimError naming the file and layer on bad input)."""
    import pyogrio

    start = time.perf_counter()
    path = map_file(Path(maps_root), location)
    try:
        present = {name for name, _ in pyogrio.list_layers(path)}
    except Exception as exc:
        raise NavsimError(f"{path}: not a readable GeoPackage ({str(exc).splitlines()[0]})") from None
    for name in ("meta", *LAYERS):
        if name not in present:
            raise NavsimError(f"{path}: layer {name} missing")
    meta = pyogrio.read_dataframe(path, layer="meta", read_geometry=False)
    if "key" not in meta.columns or "value" not in meta.columns:
        raise NavsimError(f"{path}: layer meta: expected columns key, value")
    crs = dict(zip(meta["key"], meta["value"])).get("projectedCoordSystem")
    if not isinstance(crs, str) or not crs:
        raise NavsimError(f"{path}: layer meta: no projectedCoordSystem")
    layers = {}
    for name in LAYERS:
        df = pyogrio.read_dataframe(path, layer=name, fid_as_index=True)
        if df.crs is None:
            raise NavsimError(f"{path}: layer {name}: no CRS")
        try:
            df = df.to_crs(crs)
        except Exception as exc:
            raise NavsimError(
                f"{path}: layer meta: projectedCoordSystem {crs!r} unusable ({str(exc).splitlines()[0]})"
            ) from None
        df.index = df.index.astype(str)
        layers[name] = df
    return LocationMap(location, path, crs, layers, time.perf_counter() - start)
