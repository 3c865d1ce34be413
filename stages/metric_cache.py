"""Stage `metric_cache`: a log set -> the PDM scorer's inputs for every evaluation scene.

See drive/metric_cache.py for the artifact's layout.  Ranks split the logs; rank 0
writes the index by scene token.
"""

from __future__ import annotations

from pipeline.program import Input, Param, Program, StageContext

PROGRAM = Program(
    name="metric_cache",
    output_kind="metric-cache",
    inputs={"logs": Input("log-set", "a folder of MCAP driving logs with a manifest")},
    params={
        "splits": Param(list, ["val", "test"], "scene splits to cache (by log, from the spec seed)"),
        "stride": Param(int, 1, "keep every n-th scene anchor of a log"),
        "on_bad_log": Param(str, "skip", "a log that fails to read: skip it (recorded) or fail the stage",
                            choices=("skip", "fail")),
    },
    doc="Precompute map, agents, lights, human and PDM-Closed trajectories per evaluation scene.",
)

PARTS_DIR = "metric-parts"


def main(ctx: StageContext) -> dict:
    from drive.cache.build import SingleProcess, TorchDistributed
    from drive.metric_cache import MetricCacheConfig, build_metric_cache
    from stages.cache_latents import find_logs

    p = ctx.params
    config = MetricCacheConfig(split_seed=ctx.seed, splits=tuple(str(s) for s in p["splits"]),
                               stride=p["stride"], on_bad_log=p["on_bad_log"])
    collective = TorchDistributed() if ctx.world_size > 1 else SingleProcess()
    summary = build_metric_cache(find_logs(ctx.inputs["logs"].path), ctx.out_dir, ctx.checkpoint_dir / PARTS_DIR,
                                 config, rank=ctx.rank, world_size=ctx.world_size, collective=collective)
    return summary or {}
