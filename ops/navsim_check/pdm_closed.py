"""Our PDM-Closed (drive/pdm/closed.py) against NAVSIM's own planner, run unmodified.

Needs NAVSIM's and nuPlan's source on the path (neither is on PyPI) with the few packages
their imports pull in (pyquaternion, rasterio, aioboto3, ...), for example the extracted
copies under /tmp/ref:

    PYTHONPATH=.:/tmp/ref/navsim:/tmp/ref/nuplan:/tmp/ref/deps \\
        python -m ops.navsim_check.pdm_closed --scenes 200 --seed 0 --version v2

`--version` names the NAVSIM on the path: v2 for `main`, v1 for a v1.1 checkout (it is
checked). Each random world of ops/navsim_check/scenes.py (seeds from `--seed`; below 1000
"stress" traffic, from 1000 "calm") is planned by NAVSIM's `PDMClosedPlanner` against nuPlan
stand-ins of the world's map (ops/navsim_check/navsim_side.py) and by ours on the SceneInputs
of the same world. Each side builds its own route from the map, the route's roadblock ids
and the ego (ours: drive/logs/route.py `navsim_route`); ours takes NAVSIM's
drivable-map set. It prints how many centreline and route-lane sets are equal, how many
chosen proposals agree, how many plans (8 poses at 0.5 s, against the metric-cache
trajectory as NAVSIM's scorer samples it) differ by more than 1e-9 m and the largest
difference, the largest difference of the 41 reference poses, and how many EP normalisers
(PDM-Closed's raw progress x multipliers against the logged future) are equal within 1e-9,
with the range of their ratio.

`--centerline` compares only the route, on four variants of each world's route (as given,
the first roadblock dropped, a gap, reversed: what NAVSIM's roadblock correction repairs):
corrected roadblocks, route lanes, starting lane, Dijkstra lanes, path-found flag and the
centreline with its headings, vertex for vertex. `--write-route-golden PATH` writes NAVSIM's
route on the crafted lane graphs of `scenes.crafted_route_worlds` (the file
tests/pdm/test_route_centerline.py replays).

`--write-golden PATH` writes, for a handful of quantised worlds, the scene arrays and
NAVSIM's chosen proposal, 15 scores, 41 reference poses and EP normaliser: the file
tests/pdm/test_closed_navsim.py replays in CI, where NAVSIM cannot be installed. It holds
both versions; a run adds the version on the path to PATH, so run it once with each
checkout (the second run checks that the scenes are the same).
"""

from __future__ import annotations

import argparse
import gzip
import json
import os
import time
from pathlib import Path

import numpy as np
import shapely

from drive.logs.route import GraphLane, LaneGraph, NavsimRoute, RouteError, navsim_route
from drive.logs.vehicle import VehicleParams
from drive.pdm.closed import plan_pdm_closed
from drive.pdm.geometry import global_to_local
from drive.pdm.inputs import Agents, EgoState, Lanes, MapData, Polygons, Route, SceneInputs, TrafficLights
from drive.pdm.rollouts import reference_part, score_rows
from drive.pdm.scene_geometry import SceneGeometry
from ops.navsim_check import scenes

STEPS = {"v1": 51, "v2": 41}  # the logged future each version's metric cache holds (10 Hz)
GOLDEN_SEEDS = (1008, 1100, 1047, 1065, 27, 113, 20)


def lane_graph(world: dict) -> LaneGraph:
    """Our lane graph of a world: lanes with their successors, roadblocks and connectors
    with their polygons (links read from the lanes), intersections."""
    lanes = {
        k: GraphLane(k, np.asarray(v["centerline"], float), shapely.Polygon(v["polygon"]), v["block"], tuple(v["succ"]))
        for k, v in world["lanes"].items()
    }
    blocks = {k: (v["kind"] == "connector", shapely.Polygon(v["polygon"])) for k, v in world["blocks"].items()}
    areas = tuple((k, shapely.Polygon(v)) for k, v in world["intersections"].items())
    return LaneGraph.linked(lanes, blocks, areas, where=f"world {world['seed']}")


def our_route(world: dict) -> NavsimRoute:
    """Our centreline of a world by NAVSIM's rule (drive/logs/route.py), from the map,
    the route's roadblocks and the ego, with the Pacifica NAVSIM's planner is given."""
    e = world["ego"]
    v = VehicleParams()
    return navsim_route(
        lane_graph(world),
        world["route"],
        np.array([e["x"], e["y"], e["h"]]),
        (v.length, v.width, v.rear_axle_to_center),
    )


def scene_inputs(world: dict, nav: dict, steps: int, route: NavsimRoute | None = None) -> SceneInputs:
    """Our SceneInputs of a world, with NAVSIM's drivable-map set; the route lanes and the
    centreline are ours (`route`, by NAVSIM's rule), else NAVSIM's (as its metric cache keeps
    them from its planner run)."""
    lanes, blocks = world["lanes"], world["blocks"]
    tokens = list(zip(nav["drivable_tokens"], nav["drivable_types"]))

    def of(kind):
        return [t for t, k in tokens if k == kind]

    def lanes_of(ids):
        return Lanes(
            tuple(ids),
            tuple(lanes[i]["polygon"] for i in ids),
            tuple(lanes[i]["centerline"] for i in ids),
            np.array([lanes[i]["speed_limit"] for i in ids], float),
        )

    roadblocks, connectors, inters = of("ROADBLOCK"), of("LANE_CONNECTOR"), of("INTERSECTION")
    map_data = MapData(
        Polygons(tuple(roadblocks), tuple(blocks[b]["polygon"] for b in roadblocks)),
        lanes_of(of("LANE")),
        lanes_of(connectors),
        Polygons(tuple(inters), tuple(world["intersections"][i] for i in inters)),
        drivable_area_types=("roadblock",) * len(roadblocks),
    )
    known = set(connectors)
    red = tuple(tuple(c for c in world["red"][t] if c in known) for t in range(steps))
    ags = world["agents"]
    agents = (
        Agents(
            tuple(a["id"] for a in ags),
            tuple(a["category"] for a in ags),
            np.array([a["size"] for a in ags]),
            np.stack([a["poses"][:steps] for a in ags]),
            np.stack([a["vels"][:steps] for a in ags]),
            np.stack([a["valid"][:steps] for a in ags]),
        )
        if ags
        else Agents.empty(steps)
    )
    e = world["ego"]
    return SceneInputs(
        token=f"w{world['seed']}",
        timestamp_s=world["timestamp_us"] / 1e6,
        ego=EgoState(e["x"], e["y"], e["h"], e["vx"], 0.0, e["ax"], 0.0),
        map=map_data,
        route=(
            Route(route.lane_ids, route.centerline)
            if route is not None
            else Route(tuple(nav["route_lane_ids"]), nav["centerline"][:, :2])
        ),
        agents=agents,
        traffic_lights=TrafficLights(red if any(red) else ()),
    )


def compare_one(world: dict, nav: dict, version: str) -> dict:
    """One world: NAVSIM's results against ours."""
    route = our_route(world)
    inputs = scene_inputs(world, nav, STEPS[version], route)
    geo = SceneGeometry.build(inputs)
    ours = plan_pdm_closed(inputs, version, geometry=geo)
    nav_ref = nav["ep_norm"]["reference"]  # the metric-cache trajectory as NAVSIM's scorer samples it
    nav8 = global_to_local(nav_ref[5::5], inputs.ego.to_array()[:3])
    sub = score_rows(ours.states[None], geo, (version,), None)[version]
    progress, mult = reference_part(sub, 0, version)
    return dict(
        seed=world["seed"],
        route_same=centerline_agrees(route, nav),
        agree=nav["best"] == ours.best,
        d_plan=float(np.abs(nav8[:, :2] - ours.trajectory[:, :2]).max()),
        d_reference=float(np.hypot(*(nav_ref[:, :2] - ours.reference[:, :2]).T).max()),
        ep_navsim=nav["ep_norm"]["value"],
        ep_ours=progress * mult,
    )


def centerline_agrees(ours: NavsimRoute, nav: dict) -> bool:
    """Our route equal to NAVSIM's: roadblocks, route lanes, and every centreline vertex."""
    xy = np.column_stack([ours.centerline, ours.headings])
    return (
        list(ours.roadblock_ids) == list(nav["route_roadblock_ids"])
        and list(ours.lane_ids) == list(nav["route_lane_ids"])
        and xy.shape == nav["centerline"].shape
        and bool(np.array_equal(xy, nav["centerline"]))
    )


def route_variants(world: dict) -> list[tuple[str, dict]]:
    """The world's route and three that NAVSIM's roadblock correction must repair: the first
    roadblock dropped (the ego may start before the route), a middle one dropped (a gap),
    the route reversed (none linked)."""
    route = list(world["route"])
    out = [("route", route)]
    if len(route) > 1:
        out.append(("first dropped", route[1:]))
    if len(route) > 2:
        out.append(("gap", route[:1] + route[2:]))
        out.append(("reversed", route[::-1]))
    return [(name, {**world, "route": r}) for name, r in out]


def synthetic_world(seed: int) -> dict:
    """A world of the synthetic generator's map (drive/world/layout.py, its map message as
    written to logs), with a route of roadblocks along random successors and an ego near
    the route's first lane (sometimes beside it, turned or on another lane)."""
    from drive.world.layout import LAYOUTS, make_layout

    rng = np.random.default_rng(seed)
    kind = LAYOUTS[seed % len(LAYOUTS)]
    m = make_layout(kind, rng, float(rng.uniform(60, 200))).to_json()
    entries = {e["id"]: e for e in m["lanes"] + m["lane_connectors"]}
    succ = {k: list(e["successors"]) if "successors" in e else [e["outgoing_lane"]] for k, e in entries.items()}
    lane_ids = [e["id"] for e in m["lanes"]]
    path = [lane_ids[int(rng.integers(len(lane_ids)))]]
    while succ[path[-1]] and len(path) < 3:
        path.append(succ[path[-1]][int(rng.integers(len(succ[path[-1]])))])
    route = list(dict.fromkeys(entries[k]["roadblock_id"] for k in path))
    c = np.asarray(entries[path[0]]["centerline"], float)
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))]
    at = rng.uniform(0, s[-1])
    x, y = np.interp(at, s, c[:, 0]), np.interp(at, s, c[:, 1])
    k = min(int(np.searchsorted(s, at)), len(c) - 1)
    d = c[k] - c[max(k - 1, 0)] if k > 0 else c[1] - c[0]
    h = float(np.arctan2(d[1], d[0]))
    lateral = rng.choice([0.0, rng.normal(0, 0.8), rng.uniform(-6, 6)])
    x, y = x - np.sin(h) * lateral, y + np.cos(h) * lateral
    h += float(rng.choice([rng.normal(0, 0.05), rng.normal(0, 0.6), np.pi]))
    lanes = {}
    for k, e in entries.items():
        poly = np.concatenate([np.asarray(e["left_boundary"], float), np.asarray(e["right_boundary"], float)[::-1]])
        kind_ = "connector" if k not in lane_ids else "lane"
        lanes[k] = dict(
            id=k,
            kind=kind_,
            block=e["roadblock_id"],
            centerline=np.asarray(e["centerline"], float),
            polygon=poly,
            speed_limit=e["speed_limit"],
            succ=succ[k],
            pred=[],
        )
    blocks = {
        a["id"]: dict(id=a["id"], kind="roadblock", polygon=np.asarray(a["polygon"], float), lanes=[], inc=[], out=[])
        for a in m["drivable_areas"]
        if a["type"] == "roadblock"
    }
    for r in m["roadblock_connectors"]:
        blocks[r["id"]] = dict(
            id=r["id"], kind="connector", polygon=np.asarray(r["polygon"], float), lanes=[], inc=[], out=[]
        )
    for k, lane in lanes.items():
        blocks[lane["block"]]["lanes"].append(k)
    for lane in lanes.values():
        for t in lane["succ"]:
            lanes[t]["pred"].append(lane["id"])
            a, b = lane["block"], lanes[t]["block"]
            if a != b and b not in blocks[a]["out"]:
                blocks[a]["out"].append(b)
                blocks[b]["inc"].append(a)
    return dict(
        seed=f"{kind} {seed}",
        lanes=lanes,
        blocks=blocks,
        intersections={i["id"]: np.asarray(i["polygon"], float) for i in m["intersections"]},
        route=route,
        ego=dict(x=float(x), y=float(y), h=float(np.arctan2(np.sin(h), np.cos(h))), vx=5.0, ax=0.0),
        timestamp_us=1_600_000_000_000_000,
    )


def compare_centerlines(n: int, first: int) -> None:
    """Our centreline against NAVSIM's, vertex for vertex, on every route variant."""
    from ops.navsim_check import navsim_side

    t0 = time.perf_counter()
    rows, failed = [], []
    worlds = [(seed, route_variants(scenes.make_world(seed))) for seed in range(first, first + n)]
    worlds += [(seed, [("synthetic map", synthetic_world(seed))]) for seed in range(first, first + n)]
    for seed, variants in worlds:
        for name, world in variants:
            try:
                nav = navsim_side.route(world)
            except Exception as exc:
                nav_error = f"{type(exc).__name__}: {exc}"
                try:
                    our_route(world)
                    failed.append(f"{seed} {name}: NAVSIM fails ({nav_error[:80]}), ours does not")
                except RouteError:
                    rows.append(dict(seed=seed, name=name, same=True, both_fail=True))
                continue
            ours = our_route(world)
            xy = np.column_stack([ours.centerline, ours.headings])
            d = float(np.abs(xy - nav["centerline"]).max()) if xy.shape == nav["centerline"].shape else np.inf
            same = (
                centerline_agrees(ours, nav)
                and ours.start_lane == nav["start_lane"]
                and list(ours.lane_path) == nav["lane_path"]
                and ours.path_found == nav["path_found"]
            )
            rows.append(
                dict(
                    seed=seed,
                    name=name,
                    same=same,
                    d=d,
                    corrected=list(nav["route_roadblock_ids"]) != list(dict.fromkeys(world["route"])),
                    found=nav["path_found"],
                )
            )
    done = [r for r in rows if not r.get("both_fail")]
    total = len(rows) + len(failed)
    print(
        f"route centreline, seeds {first}..{first + n - 1}: {total} routes ({len(done)} planned), "
        f"{n} of them on synthetic-world maps"
    )
    print(
        f"  equal vertex for vertex (and roadblocks, lanes, start lane, lane path) {sum(r['same'] for r in rows)}/{total}"
    )
    print(f"  max vertex difference {max((r['d'] for r in done), default=0.0):.1e}")
    print(
        f"  routes NAVSIM corrected {sum(r['corrected'] for r in done)}, no path found {sum(not r['found'] for r in done)}"
    )
    print(f"  both fail alike {len(rows) - len(done)}")
    bad = [f"{r['seed']} {r['name']}" for r in rows if not r["same"]] + failed
    for line in bad[:20]:
        print(f"  differs: {line}")
    print(f"  {time.perf_counter() - t0:.0f} s")


def compare(n: int, first: int, version: str) -> None:
    from ops.navsim_check import navsim_side

    t0 = time.perf_counter()
    rows, skipped = [], []
    for seed in range(first, first + n):
        world = scenes.make_world(seed)
        try:
            nav = navsim_side.run(world)
        except Exception as exc:  # a world NAVSIM's planner cannot plan: skipped, and said so
            skipped.append(f"{seed}: {type(exc).__name__}: {exc}"[:200])
            continue
        rows.append(compare_one(world, nav, version))
    if not rows:
        print(f"no scene planned ({len(skipped)} skipped)")
        return
    d_plan = np.array([r["d_plan"] for r in rows])
    ratio = np.array(
        [r["ep_ours"] / r["ep_navsim"] if r["ep_navsim"] > 0 else (1.0 if r["ep_ours"] == 0 else np.inf) for r in rows]
    )
    ep_equal = sum(abs(r["ep_ours"] - r["ep_navsim"]) <= 1e-9 for r in rows)
    print(f"PDM-Closed {version}, seeds {first}..{first + n - 1}: {len(rows)} scenes, {len(skipped)} skipped")
    print(f"  our centreline = NAVSIM's  {sum(r['route_same'] for r in rows)}/{len(rows)} (built by each side)")
    print(f"  chosen proposal agrees     {sum(r['agree'] for r in rows)}/{len(rows)}")
    print(f"  plans differing > 1e-9 m   {int((d_plan > 1e-9).sum())}/{len(rows)} (max {d_plan.max():.2e} m)")
    print(f"  41 reference poses         max {max(r['d_reference'] for r in rows):.2e} m")
    print(
        f"  EP normaliser equal (1e-9) {ep_equal}/{len(rows)} "
        f"(max abs diff {max(abs(r['ep_ours'] - r['ep_navsim']) for r in rows):.2e}, "
        f"ratio ours/NAVSIM {ratio.min():.4f}..{ratio.max():.4f})"
    )
    disagree = [r["seed"] for r in rows if not r["agree"]]
    if disagree:
        print(f"  disagreeing seeds: {disagree}")
    other = [r["seed"] for r in rows if not r["route_same"]]
    if other:
        print(f"  seeds with another centreline: {other}")
    for line in skipped:
        print(f"  skipped {line}")
    print(f"  {time.perf_counter() - t0:.0f} s")


def write_golden(path: str, version: str, seeds: tuple[int, ...] = GOLDEN_SEEDS) -> None:
    """Add NAVSIM's results of `version` on the quantised golden worlds to PATH."""
    from ops.navsim_check import navsim_side

    target = Path(path)
    out = json.loads(gzip.decompress(target.read_bytes())) if target.exists() else {}
    for seed in seeds:
        world = scenes.quantized(scenes.make_world(seed))
        nav = navsim_side.run(world)
        arrays, header = scene_inputs(world, nav, STEPS["v1"]).to_arrays()
        case = {"arrays": {k: np.asarray(a).tolist() for k, a in arrays.items()}, "header": header}
        key = f"world_{seed}"
        if key in out:
            old = {k: out[key][k] for k in ("arrays", "header")}
            if json.loads(json.dumps(case)) != old:
                raise SystemExit(f"{path}: {key} differs from this run's scene (another generator or route?)")
        entry = out.setdefault(key, {**case, "navsim": {}})
        entry["navsim"][version] = {
            "best": nav["best"],
            "scores": np.asarray(nav["scores"]).tolist(),
            "reference": nav["ep_norm"]["reference"].tolist(),
            "ep_normaliser": nav["ep_norm"]["value"],
        }
        entry["navsim"] = dict(sorted(entry["navsim"].items()))
    tmp = f"{path}.tmp"
    with gzip.open(tmp, "wt") as f:
        f.write(json.dumps(out, separators=(",", ":")))
    os.replace(tmp, path)
    held = sorted({v for case in out.values() for v in case["navsim"]})
    missing = [v for v in STEPS if any(v not in case["navsim"] for case in out.values())]
    print(f"wrote {path}: {len(out)} scenes, versions {held}" + (f"; still missing {missing}" if missing else ""))


def _jsonable(value):
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def write_route_golden(path: str) -> None:
    """NAVSIM's route (corrected roadblocks, route lanes, starting lane, Dijkstra lanes and
    whether they reach the target, centreline with headings) on each crafted lane graph of
    ops/navsim_check/scenes.py, with the graph: tests/pdm/test_route_centerline.py replays it."""
    from ops.navsim_check import navsim_side

    out = {}
    for world in scenes.crafted_route_worlds():
        nav = navsim_side.route(world)
        ours = our_route(world)
        graph = {
            "lanes": {
                k: {f: v[f] for f in ("block", "centerline", "polygon", "succ")} for k, v in world["lanes"].items()
            },
            "blocks": {k: {f: v[f] for f in ("kind", "polygon")} for k, v in world["blocks"].items()},
            "route": world["route"],
            "ego": [world["ego"]["x"], world["ego"]["y"], world["ego"]["h"]],
        }
        out[world["seed"]] = _jsonable({"graph": graph, "navsim": {k: nav[k] for k in sorted(nav)}})
        print(f"  {world['seed']}: {'same' if centerline_agrees(ours, nav) else 'DIFFERS'} (ours against NAVSIM's)")
    tmp = f"{path}.tmp"
    Path(tmp).write_text(json.dumps(out, indent=1) + "\n")
    os.replace(tmp, path)
    print(f"wrote {path}: {len(out)} lane graphs")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0, help="first seed (from 1000: the calm profile)")
    parser.add_argument("--version", choices=sorted(STEPS), default="v2", help="the NAVSIM on the path")
    parser.add_argument("--write-golden", metavar="PATH")
    parser.add_argument(
        "--centerline", action="store_true", help="compare only the route centreline, on every route variant"
    )
    parser.add_argument("--write-route-golden", metavar="PATH", help="NAVSIM's route on the crafted lane graphs")
    args = parser.parse_args()
    from ops.navsim_check.navsim_side import navsim_version

    if navsim_version() != args.version:
        raise SystemExit(f"the NAVSIM on the path is {navsim_version()}, not {args.version}")
    if args.centerline:
        compare_centerlines(args.scenes, args.seed)
    elif args.scenes > 0:
        compare(args.scenes, args.seed, args.version)
    if args.write_route_golden:
        write_route_golden(args.write_route_golden)
    if args.write_golden:
        write_golden(args.write_golden, args.version)


if __name__ == "__main__":
    main()
