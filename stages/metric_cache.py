"""Stage `metric_cache`: a log set -> the PDM scorer's inputs for every evaluation scene.

See drive/pdm/metric_cache.py for the artifact's layout.  Ranks split the logs; rank 0
writes the index by scene token.
"""

from __future__ import annotations

import time

from pipeline.program import Input, Param, Program, StageContext

PROGRAM = Program(
    name="metric_cache",
    output_kind="metric-cache",
    inputs={"logs": Input("log-set", "a folder of MCAP driving logs with a manifest")},
    params={
        "splits": Param(
            list, ["val", "test"], "scene splits to cache (by log, from the spec seed); each must come out non-empty"
        ),
        "stride": Param(int, 1, "keep every n-th scene anchor of a log"),
        "on_bad_log": Param(
            str,
            "skip",
            "a log that fails the log contract: skip it (recorded) or fail the stage",
            choices=("skip", "fail"),
        ),
        "simulation": Param(
            str,
            "navsim",
            "how plans become states: NAVSIM's simulator as it is (its tracker's jerk-matrix "
            "quirk included), or with nuPlan's true jerk differences (docs/scoring.md)",
            choices=("navsim", "nuplan_lqr"),
        ),
        "max_skipped": Param(
            str,
            "any",
            "most logs that may be skipped: a count ('0', '2'), a percentage "
            "of the logs ('25%') or 'any' (any number short of all)",
        ),
    },
    doc="Precompute map, agents, lights, human and PDM-Closed trajectories per evaluation scene.",
)

PARTS_DIR = "metric-parts"


def main(ctx: StageContext) -> dict:
    from base.ranks import Ranks
    from drive.logs.logset import open_log_set
    from drive.pdm.metric_cache import MetricCacheConfig, build_metric_cache

    p = ctx.params
    splits = tuple(str(s) for s in p["splits"])
    config = MetricCacheConfig(
        split_seed=ctx.seed,
        splits=splits,
        required_splits=splits,
        stride=p["stride"],
        on_bad_log=p["on_bad_log"],
        max_skipped=p["max_skipped"],
        simulation=p["simulation"],
    )
    log_set = open_log_set(ctx.inputs["logs"].path)  # every rank: a bad set fails before any work
    start = time.perf_counter()
    summary = build_metric_cache(
        log_set,
        ctx.out_dir,
        ctx.checkpoint_dir / PARTS_DIR,
        config,
        rank=ctx.rank,
        world_size=ctx.world_size,
        ranks=Ranks(ctx.world_size),
        echo=ctx.log,
        progress=lambda done, total: ctx.progress(done, total, "logs"),
    )
    if not summary:
        return {}
    # `scenes_per_s` is per rank-second of work; this is the stage's, over rank 0's wall time.
    wall = time.perf_counter() - start
    scenes = summary["scenes"]
    summary["throughput"] = {"scenes_per_s": round(scenes / wall, 3) if wall > 0 else 0.0, "wall_s": round(wall, 3)}
    return summary
