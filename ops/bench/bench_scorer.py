"""Scorer throughput, the old path against the new, paired: `python -m ops.bench.bench_scorer`.

    python -m ops.bench.bench_scorer [--source world|crafted] [--pairs 30] [--warmup 2]
                                     [--ranks] [--json OUT]

Scenes: `world` (default) is the eval fixture, the world tests/eval/conftest.py builds
(2 logs x 7.5 s, seed 0: 8 scenes) with its metric cache built here; `crafted` is 40
straight-road scenes with a junction and 20 random agents each (the old benchmark's).

Workloads, each timed over every scene, old then new in interleaved rounds
(base/timing.paired: AB BA AB ..., >= 30 rounds after warm-up), on CPU time of this one
process with one BLAS thread (per core):

- `score_scene v1`, `score_scene v2`: one constant-velocity plan per scene, the scene's
  geometry given. v2 with the human filter and, where the scene has a frame 0.5 s
  earlier, EC. Old: tests/pdm/old_scorer.py, which re-simulates PDM-Closed's (and the
  human's, and the previous) plan on every call. New: the references' states from the
  metric cache, the previous plan's states handed on from the frame before.
- `eval scoring`: what eval_async does per scene: 7 methods (4 planner plans, constant
  velocity, human, PDM-Closed), v1 and v2, EC, geometry built. Old: the old report loop
  (two old `score_scene` calls per method). New: drive.report.score.score_scene_methods.
- `metric-cache references`: PDM-Closed planned per scene (old), plus both references
  simulated and kept (new, `with_reference_states`).

`--ranks` also times the new eval scoring over 1 and 2 worker processes (scenes in
batches of 4 dealt round-robin, as eval_async deals batches to ranks), on wall time:
eval_async's scoring speed-up from 1 to 2 ranks, on this machine's cores.

Goal (issue 13): >= 3x the issue's baseline per core, v1 27.7 and v2 13.9 scenes/s.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_var] = "1"  # before numpy is imported: one BLAS thread

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from base.timing import MIN_PAIRS, load_note, paired  # noqa: E402
from drive.pdm.closed import constant_velocity  # noqa: E402
from drive.pdm.crafted import AgentSpec, straight_road  # noqa: E402
from drive.pdm.inputs import SceneInputs  # noqa: E402
from drive.pdm.scene_geometry import SceneGeometry  # noqa: E402
from drive.pdm.scorer import Rollout, SceneScorer, with_reference_states  # noqa: E402
from drive.report.metrics import flat_row  # noqa: E402
from drive.report.score import RolloutCache, link_previous, score_scene_methods  # noqa: E402
from tests.pdm import old_scorer as old  # noqa: E402

BASELINE = {"v1": 27.7, "v2": 13.9}  # scenes/s per core, issue 13
GOAL_X = 3.0


def make_scenes(n: int, agents: int, seed: int) -> list[SceneInputs]:
    rng = np.random.default_rng(seed)
    scenes = []
    for i in range(n):
        specs = []
        for a in range(agents):
            lane = int(rng.integers(0, 2))
            specs.append(
                AgentSpec(
                    f"a{a}",
                    float(rng.uniform(15, 180)),
                    3.5 * lane,
                    np.pi * lane,
                    float(rng.uniform(0, 12)),
                    "vehicle" if rng.random() < 0.8 else "traffic_cone",
                )
            )
        scenes.append(
            straight_road(
                ego_speed=float(rng.uniform(3, 14)),
                agents=specs,
                intersection_x=80.0,
                red_from_step=20 if i % 2 else None,
                token=f"bench{i}",
                timestamp_s=0.5 * i,
            )
        )
    return [with_reference_states(s) for s in scenes]


def world_scenes(root: Path) -> tuple[list[SceneInputs], list[int | None]]:
    """The eval fixture's world and metric cache, in (log, time) order, and the index of
    each scene's frame 0.5 s earlier in its log (EC), if any."""
    from drive.logs.logset import find_logs
    from drive.pdm.metric_cache import MetricCache, MetricCacheConfig, build_metric_cache
    from drive.world.writer import generate

    generate(root / "logs", logs=2, seconds=7.5, seed=0)
    build_metric_cache(
        find_logs(root / "logs"),
        root / "metric",
        root / "metric-parts",
        MetricCacheConfig(splits=("train", "val", "test")),
        echo=lambda msg: None,
    )
    cache = MetricCache(root / "metric")
    linked = link_previous([(t, cache.entry(t)["log"], cache.entry(t)["timestamp_ns"] / 1e9) for t in cache.tokens])
    where = {s.token: i for i, s in enumerate(linked)}
    return [cache.load(s.token) for s in linked], [where[s.previous] if s.previous else None for s in linked]


def method_plans(inputs: SceneInputs, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    plans = {("brainwam", k): inputs.human_future + rng.normal(scale=0.4, size=(8, 3)) for k in range(4)}
    plans[("constant_velocity", None)] = constant_velocity(inputs)
    plans[("human", None)] = inputs.human_future
    plans[("pdm_closed", None)] = inputs.pdm_closed_trajectory
    return plans


class Workloads:
    """Each workload once over every scene, old and new."""

    def __init__(self, scenes: list[SceneInputs], prev: list[int | None]) -> None:
        assert all(p is None or p == i - 1 for i, p in enumerate(prev))
        self.scenes = scenes
        self.prev = prev
        self.cv = [constant_velocity(s) for s in scenes]
        self.geo = [SceneGeometry.build(s) for s in scenes]
        self.old_geo = [old.StepwiseGeometry.of(s) for s in scenes]
        self.plans = [method_plans(s, i) for i, s in enumerate(scenes)]
        self.bare = [replace(s, pdm_closed_trajectory=None, pdm_closed_states=None, human_states=None) for s in scenes]

    def old_score(self, version: str) -> list[dict]:
        rows = []
        for i, s in enumerate(self.scenes):
            p = self.prev[i]
            prev = (self.scenes[p], self.cv[p]) if version == "v2" and p is not None else None
            rows.append(old.score_scene(s, self.cv[i], version, previous=prev, geometry=self.old_geo[i]))
        return rows

    def new_score(self, version: str) -> list[dict]:
        rows, last = [], None
        for i, s in enumerate(self.scenes):
            scorer = SceneScorer(s, self.geo[i])
            states = scorer.simulate([self.cv[i]])
            p = self.prev[i]
            prev = Rollout(self.scenes[p].timestamp_s, last) if version == "v2" and p is not None else None
            rows.append(scorer.score(states, version, previous=[prev])[0])
            last = states[0]
        return rows

    def old_eval(self) -> list[dict]:
        out = []
        for i, s in enumerate(self.scenes):
            geo = old.StepwiseGeometry.of(s)
            p = self.prev[i]
            rows = {}
            for method, plan in self.plans[i].items():
                prev = (self.scenes[p], self.plans[p][method]) if p is not None else None
                rows[method] = flat_row(
                    old.score_scene(s, plan, "v1", geometry=geo),
                    old.score_scene(s, plan, "v2", geometry=geo, previous=prev, human_filter=True),
                )
            out.append(rows)
        return out

    def new_eval(self, indices: list[int] | None = None) -> list[dict]:
        rollouts = RolloutCache()
        out = []
        for i in range(len(self.scenes)) if indices is None else indices:
            p = self.prev[i]
            out.append(
                score_scene_methods(
                    self.scenes[i],
                    self.plans[i],
                    previous=self.scenes[p] if p is not None else None,
                    previous_plans=self.plans[p] if p is not None else None,
                    rollouts=rollouts,
                )
            )
        return out

    def old_references(self) -> None:
        for s in self.bare:
            old.pdm_closed(s)

    def new_references(self) -> None:
        for s in self.bare:
            with_reference_states(s)


def _same(a: list, b: list) -> bool:
    def bits(rows):
        flat = [r for row in rows for r in (row.values() if isinstance(next(iter(row.values())), dict) else [row])]
        return [(tuple(r), np.array(list(r.values()), dtype=np.float64).tobytes()) for r in flat]

    return bits(a) == bits(b)


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


_WORKER: Workloads | None = None


def _worker_init(scenes: list[SceneInputs], prev: list[int | None]) -> None:
    global _WORKER
    _WORKER = Workloads(scenes, prev)


def _worker_eval(indices: list[int]) -> int:
    assert _WORKER is not None
    return len(_WORKER.new_eval(indices))


def rank_speedup(scenes: list[SceneInputs], prev: list[int | None], pairs: int, warmup: int, batch: int = 4):
    """Wall time of the new eval scoring on 1 worker vs 2 (batches dealt round-robin)."""
    import multiprocessing as mp

    batches = [list(range(i, min(i + batch, len(scenes)))) for i in range(0, len(scenes), batch)]
    per_rank = [[i for b, idx in enumerate(batches) if b % 2 == r for i in idx] for r in range(2)]
    with mp.get_context("fork").Pool(2, initializer=_worker_init, initargs=(scenes, prev)) as pool:
        one = lambda: pool.apply(_worker_eval, (list(range(len(scenes))),))  # noqa: E731
        two = lambda: pool.map(_worker_eval, per_rank, chunksize=1)  # noqa: E731
        return paired({"1 rank": one, "2 ranks": two}, pairs=pairs, warmup=warmup, clock=time.perf_counter), per_rank


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--source", choices=("world", "crafted"), default="world")
    ap.add_argument("--scenes", type=int, default=40, help="crafted scenes")
    ap.add_argument("--agents", type=int, default=20, help="agents per crafted scene")
    ap.add_argument("--pairs", type=int, default=MIN_PAIRS)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--ranks", action="store_true", help="also time eval scoring on 1 vs 2 worker processes")
    ap.add_argument("--json", type=Path, default=None, help="write every timing here")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory(prefix="bench-scorer-") as tmp:
        if args.source == "world":
            scenes, prev = world_scenes(Path(tmp))
        else:  # one sequence of frames 0.5 s apart
            scenes = make_scenes(args.scenes, args.agents, 0)
            prev = [None] + list(range(len(scenes) - 1))
    w = Workloads(scenes, prev)
    n = len(scenes)
    # The two paths must agree to the bit before their speeds mean anything.
    checks = {
        "score_scene v1": _same(w.old_score("v1"), w.new_score("v1")),
        "score_scene v2": _same(w.old_score("v2"), w.new_score("v2")),
        "eval scoring": _same(w.old_eval(), w.new_eval()),
    }
    if not all(checks.values()):
        raise SystemExit(f"bench_scorer: old and new scores differ: {checks}")

    workloads = {
        "score_scene v1": (lambda: w.old_score("v1"), lambda: w.new_score("v1")),
        "score_scene v2": (lambda: w.old_score("v2"), lambda: w.new_score("v2")),
        "eval scoring": (w.old_eval, w.new_eval),
        "metric-cache references": (w.old_references, w.new_references),
    }
    start = load_note()
    results = {
        name: paired({"old": a, "new": b}, pairs=args.pairs, warmup=args.warmup, clock=time.process_time)
        for name, (a, b) in workloads.items()
    }
    end = load_note()
    ranks = rank_speedup(scenes, prev, args.pairs, args.warmup) if args.ranks else None

    what = (
        "eval fixture world (2 logs x 7.5 s, seed 0)"
        if args.source == "world"
        else f"crafted straight roads, {args.agents} agents each"
    )
    print(f"scorer throughput: {n} scenes, {what}; {sum(p is not None for p in w.prev)} with a previous frame")
    print(
        f"{cpu_model()}, {start.cores} cores; one process, one BLAS thread, CPU time (per core); "
        f"{args.pairs} interleaved rounds (AB BA ...) after {args.warmup} warm-up; old and new scores bit-identical"
    )
    print(f"before: {start.text()}")
    print(f"after:  {end.text()}")
    print()
    print(
        "| workload | old scenes/s (median, best) | new scenes/s (median, best) | new/old speed-up, paired "
        "(IQR, min-max) | goal |"
    )
    print("|---|---|---|---|---|")
    for name, r in results.items():
        speed = r.ratio("old", "new")
        version = name.split()[-1] if name.startswith("score_scene") else None
        new_rate = n / r.median("new")
        if version:
            need = GOAL_X * BASELINE[version]
            goal = f">= {need:.1f}/s ({GOAL_X:.0f} x {BASELINE[version]}): {'met' if new_rate >= need else 'NOT met'}"
        elif name == "eval scoring":
            goal = f">= {GOAL_X:.0f}x: {'met' if speed.median >= GOAL_X else 'NOT met'}"
        else:
            goal = "-"
        print(
            f"| {name} | {n / r.median('old'):.1f}, {n / r.min('old'):.1f} | {new_rate:.1f}, {n / r.min('new'):.1f} "
            f"| {speed.text()} | {goal} |"
        )
    if ranks is not None:
        r, per_rank = ranks
        print()
        print(
            f"eval scoring on worker processes (wall time; ranks get {[len(p) for p in per_rank]} scenes): "
            f"1 rank {n / r.median('1 rank'):.1f} scenes/s, 2 ranks {n / r.median('2 ranks'):.1f} scenes/s, "
            f"speed-up 1 -> 2 ranks {r.ratio('1 rank', '2 ranks').text()}; {r.load.text()}"
        )
    if args.json:
        out = {
            "scenes": n,
            "source": args.source,
            "cpu": cpu_model(),
            "load_before": start.as_dict(),
            "load_after": end.as_dict(),
            "workloads": {k: v.as_dict() for k, v in results.items()},
        }
        if ranks is not None:
            out["ranks"] = ranks[0].as_dict()
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
