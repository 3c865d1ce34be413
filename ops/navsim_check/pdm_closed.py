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
of the same world, given what NAVSIM's metric cache stores from its run: the route lanes,
the Dijkstra centreline and the drivable-map set. It prints how many chosen proposals agree,
how many plans (8 poses at 0.5 s, against the metric-cache trajectory as NAVSIM's scorer
samples it) differ by more than 1 mm and the largest difference, the largest difference of
the 41 reference poses, and how many EP normalisers (PDM-Closed's raw progress x
multipliers against the logged future) are equal within 1e-6, with the range of their ratio.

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

from drive.pdm.closed import plan_pdm_closed
from drive.pdm.geometry import global_to_local
from drive.pdm.inputs import Agents, EgoState, Lanes, MapData, Polygons, Route, SceneInputs, TrafficLights
from drive.pdm.rollouts import reference_part, score_rows
from drive.pdm.scene_geometry import SceneGeometry
from ops.navsim_check import scenes

STEPS = {"v1": 51, "v2": 41}  # the logged future each version's metric cache holds (10 Hz)
GOLDEN_SEEDS = (1008, 1100, 1047, 1065, 27, 113, 20)


def scene_inputs(world: dict, nav: dict, steps: int) -> SceneInputs:
    """Our SceneInputs of a world, with what NAVSIM's metric cache keeps of its planner run:
    its route lanes, its centreline and its drivable-map set."""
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
        route=Route(tuple(nav["route_lane_ids"]), nav["centerline"][:, :2]),
        agents=agents,
        traffic_lights=TrafficLights(red if any(red) else ()),
    )


def compare_one(world: dict, nav: dict, version: str) -> dict:
    """One world: NAVSIM's results against ours."""
    inputs = scene_inputs(world, nav, STEPS[version])
    geo = SceneGeometry.build(inputs)
    ours = plan_pdm_closed(inputs, version, geometry=geo)
    nav_ref = nav["ep_norm"]["reference"]  # the metric-cache trajectory as NAVSIM's scorer samples it
    nav8 = global_to_local(nav_ref[5::5], inputs.ego.to_array()[:3])
    sub = score_rows(ours.states[None], geo, (version,), None)[version]
    progress, mult = reference_part(sub, 0, version)
    return dict(
        seed=world["seed"],
        agree=nav["best"] == ours.best,
        d_plan=float(np.abs(nav8[:, :2] - ours.trajectory[:, :2]).max()),
        d_reference=float(np.hypot(*(nav_ref[:, :2] - ours.reference[:, :2]).T).max()),
        ep_navsim=nav["ep_norm"]["value"],
        ep_ours=progress * mult,
    )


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
    ep_equal = sum(abs(r["ep_ours"] - r["ep_navsim"]) <= 1e-6 for r in rows)
    print(f"PDM-Closed {version}, seeds {first}..{first + n - 1}: {len(rows)} scenes, {len(skipped)} skipped")
    print(f"  chosen proposal agrees     {sum(r['agree'] for r in rows)}/{len(rows)}")
    print(f"  plans differing > 1 mm     {int((d_plan > 1e-3).sum())}/{len(rows)} (max {d_plan.max():.2e} m)")
    print(f"  41 reference poses         max {max(r['d_reference'] for r in rows):.2e} m")
    print(
        f"  EP normaliser equal (1e-6) {ep_equal}/{len(rows)} "
        f"(max abs diff {max(abs(r['ep_ours'] - r['ep_navsim']) for r in rows):.2e}, "
        f"ratio ours/NAVSIM {ratio.min():.4f}..{ratio.max():.4f})"
    )
    disagree = [r["seed"] for r in rows if not r["agree"]]
    if disagree:
        print(f"  disagreeing seeds: {disagree}")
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0, help="first seed (from 1000: the calm profile)")
    parser.add_argument("--version", choices=sorted(STEPS), default="v2", help="the NAVSIM on the path")
    parser.add_argument("--write-golden", metavar="PATH")
    args = parser.parse_args()
    from ops.navsim_check.navsim_side import navsim_version

    if navsim_version() != args.version:
        raise SystemExit(f"the NAVSIM on the path is {navsim_version()}, not {args.version}")
    if args.scenes > 0:
        compare(args.scenes, args.seed, args.version)
    if args.write_golden:
        write_golden(args.write_golden, args.version)


if __name__ == "__main__":
    main()
