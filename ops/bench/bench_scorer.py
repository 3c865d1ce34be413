"""Scoring throughput on crafted scenes: `python -m ops.bench.bench_scorer [--scenes N] [--agents A]`.

Prints scenes/s for PDM-Closed alone and for score_scene (v1, v2) with the reference
cached, on one process.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from drive.pdm.closed import constant_velocity, pdm_closed
from drive.pdm.crafted import AgentSpec, straight_road
from drive.pdm.scene_geometry import SceneGeometry
from drive.pdm.scorer import score_scene


def make_scenes(n: int, agents: int, seed: int) -> list:
    rng = np.random.default_rng(seed)
    scenes = []
    for i in range(n):
        specs = []
        for a in range(agents):
            lane = int(rng.integers(0, 2))
            specs.append(AgentSpec(f"a{a}", float(rng.uniform(15, 180)), 3.5 * lane, np.pi * lane,
                                   float(rng.uniform(0, 12)), "vehicle" if rng.random() < 0.8 else "traffic_cone"))
        scenes.append(straight_road(ego_speed=float(rng.uniform(3, 14)), agents=specs, intersection_x=80.0,
                                    red_from_step=20 if i % 2 else None, token=f"bench{i}"))
    return scenes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenes", type=int, default=40)
    ap.add_argument("--agents", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    scenes = make_scenes(args.scenes, args.agents, args.seed)

    t0 = time.perf_counter()
    geos = [SceneGeometry.build(s) for s in scenes]
    t_geo = time.perf_counter() - t0
    t0 = time.perf_counter()
    cached = [s.with_pdm_closed(pdm_closed(s, g)) for s, g in zip(scenes, geos)]
    t_closed = time.perf_counter() - t0
    print(f"scenes={len(scenes)} agents/scene={args.agents}")
    print(f"geometry build      {len(scenes) / t_geo:8.1f} scenes/s")
    print(f"pdm_closed          {len(scenes) / t_closed:8.1f} scenes/s")
    for version in ("v1", "v2"):
        t0 = time.perf_counter()
        rows = [score_scene(s, constant_velocity(s), version, geometry=g) for s, g in zip(cached, geos)]
        dt = time.perf_counter() - t0
        key = "pdms" if version == "v1" else "epdms"
        print(f"score_scene {version}      {len(scenes) / dt:8.1f} scenes/s   mean {key} {np.mean([r[key] for r in rows]):.4f}")


if __name__ == "__main__":
    main()
