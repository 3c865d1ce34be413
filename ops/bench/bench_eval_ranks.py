"""eval_async's planning and scoring on 1 rank against 2, paired:
`python -m ops.bench.bench_eval_ranks`.

    .venv/bin/python -m ops.bench.bench_eval_ranks [--pairs 12] [--warmup 1] [--logs 2]
                                                  [--batch-size 2] [--json OUT]

The data is the eval fixture's (tests/eval/conftest.py builds the same): a generated world
of `--logs` logs x 7.5 s (seed 0; 4 scenes a log), its latent cache (tiny layout, the
seeded random VAE), its metric cache and a random-weight `tiny` model, committed to a
scratch store so the worker gets real artifact handles.

One 2-rank group is started the way the local executor starts a stage (torchrun
--standalone, `pipeline.entry`, gloo), running this module's worker program. In it the
two world sizes take turns, interleaved (base/timing.paired: 1 2, 2 1, 1 2, ...) after
`--warmup` untimed rounds: "1 rank" is rank 0 planning and scoring every scene alone (as
eval_async does with world size 1) while rank 1 waits; "2 ranks" is the stage's own
dealing, batches of `--batch-size` scenes round-robin, plans and scores summed across the
ranks. Planning is tasks.planning.plan_scenes (video steps 0..3, the `tiny` spec's),
scoring drive.report.score.score_scenes, each timed on rank 0 (for 2 ranks, until both
ranks hold every result). One intra-op thread per rank (torchrun's default for 2 ranks).
Process start-up (imports, model load) is left out: on a loaded 2-core machine it takes
tens of seconds and would swamp a few seconds of work; it is the same for both.

Printed: seconds (median, best) per phase and world size, scenes/s, the speed-up 1 -> 2
ranks as the median of the per-round ratios with its spread, whether both give the same
plans and scores to the bit, and the load average with the core count: on 2 cores 2.0x
is the ceiling, and other work on the machine takes from it.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from pipeline.program import Input, Param, Program, StageContext

REPO = Path(__file__).resolve().parents[2]
WORLDS = ("1 rank", "2 ranks")
PHASES = ("total", "plan", "score")
VIDEO_STEPS = [0, 1, 2, 3]
ACTION_STEPS = 3  # eval_async's default
WORKER = "bench_eval_ranks"

PROGRAM = Program(
    name=WORKER,
    output_kind="benchmark",
    inputs={
        "model": Input("model"),
        "metric_cache": Input("metric-cache"),
        "latent_cache": Input("latent-cache"),
    },
    params={
        "pairs": Param(int, 12, "timed rounds, each running 1 and 2 ranks once"),
        "warmup": Param(int, 1, "untimed rounds first"),
        "batch_size": Param(int, 2, "scenes per planning batch"),
    },
    doc="The worker of ops/bench/bench_eval_ranks.py: 1 rank vs 2, interleaved, in one 2-rank group.",
)


# ------------------------------------------------------------------ the worker (2 ranks)


def main(ctx: StageContext) -> dict:
    """Both ranks run the same rounds in the same order; rank 0 keeps the times."""
    import numpy as np
    import torch

    from base.ranks import Ranks
    from base.timing import paired
    from drive.cache.store import LatentCache
    from drive.pdm.metric_cache import MetricCache
    from drive.report.score import BASELINES, score_scenes
    from model.persist import load_model
    from tasks.planning import plan_batches, plan_scenes, select_scenes

    if ctx.world_size != 2:
        raise RuntimeError(f"{WORKER}: runs on 2 ranks, got {ctx.world_size}")
    p = ctx.params
    device = torch.device("cpu")
    net = load_model(ctx.inputs["model"].path, device=device)
    metric = MetricCache(ctx.inputs["metric_cache"].path)
    latent = LatentCache.open(ctx.inputs["latent_cache"].path)
    scenes, rows = select_scenes(metric, latent, "all", 0)
    rounds = plan_batches(scenes, p["batch_size"], False)
    flat = [idx for groups in rounds for idx in groups]
    ks = VIDEO_STEPS
    methods = [("brainwam", k) for k in ks] + [(b, None) for b in BASELINES]
    both = Ranks(2)
    times: dict[str, dict[str, list[float]]] = {w: {ph: [] for ph in PHASES} for w in WORLDS}
    results: dict[str, tuple] = {}

    def plan_and_score(world: str, rank: int, ranks: Ranks) -> None:
        t0 = time.perf_counter()
        plans = plan_scenes(
            net, latent, scenes, rows, rounds, rank, ranks, ks, ACTION_STEPS, True, ctx.seed, device, "float32"
        )
        t1 = time.perf_counter()
        positions = [i for b, idx in enumerate(flat) if b % ranks.world_size == rank for i in idx]
        scores = ranks.sum(score_scenes(metric, scenes, plans, ks, methods, positions, True))
        t2 = time.perf_counter()
        for ph, s in zip(PHASES, (t2 - t0, t1 - t0, t2 - t1)):
            times[world][ph].append(s)
        results.setdefault(world, (plans, scores))

    def alone() -> None:
        if ctx.rank == 0:
            plan_and_score("1 rank", 0, Ranks(1))
        both.sum(np.zeros(1))  # rank 1 waits here, blocked, not spinning

    def shared() -> None:
        plan_and_score("2 ranks", ctx.rank, both)

    res = paired(dict(zip(WORLDS, (alone, shared))), pairs=p["pairs"], warmup=p["warmup"], cpu_clock=None)
    if not ctx.is_rank0:
        return {}
    (pa, sa), (pb, sb) = results["1 rank"], results["2 ranks"]
    same = pa.tobytes() == pb.tobytes() and np.array_equal(sa, sb, equal_nan=True)
    timed = {w: {ph: v[p["warmup"] :] for ph, v in times[w].items()} for w in WORLDS}
    return {
        "scenes": len(scenes),
        "scenes_per_rank": [sum(len(idx) for b, idx in enumerate(flat) if b % 2 == r) for r in range(2)],
        "threads": torch.get_num_threads(),
        "identical": bool(same),
        "timing": res.as_dict(),
        "phases": timed,
    }


# ------------------------------------------------------------------ the script


def build_inputs(root: Path, logs: int) -> dict:
    """The eval fixture, committed to a scratch store: input name -> its InputArtifact."""
    import model
    from artifacts.store import Store
    from drive.cache.build import BuildConfig, build_cache
    from drive.logs.logset import find_logs
    from drive.pdm.metric_cache import MetricCacheConfig, build_metric_cache
    from drive.world.writer import generate
    from model import get_config
    from model.persist import save_model
    from pipeline.program import InputArtifact

    quiet = lambda msg: None  # noqa: E731
    generate(root / "logs", logs=logs, seconds=7.5, seed=0)
    found = find_logs(root / "logs")
    build_cache(
        found,
        root / "latent",
        root / "latent-shards",
        BuildConfig(get_config("tiny").data),
        input_digest="b",
        echo=quiet,
    )
    build_metric_cache(
        found, root / "metric", root / "metric-parts", MetricCacheConfig(splits=("train", "val", "test")), echo=quiet
    )
    save_model(root / "model", model.build("tiny", seed=0), "tiny", "brainwam", seed=0)
    store = Store(root / "store")
    inputs = {}
    for name, kind, folder in (
        ("model", "model", "model"),
        ("metric_cache", "metric-cache", "metric"),
        ("latent_cache", "latent-cache", "latent"),
    ):
        manifest, _ = store.commit(root / folder, kind=kind, stage=name, fingerprint=name, record={"program": WORKER})
        path = store.path_of(manifest["id"])
        inputs[name] = InputArtifact(
            name, manifest["id"], kind, name, manifest["version"], manifest["digest"], path, manifest
        )
    return inputs


def run_worker(root: Path, inputs: dict, params: dict) -> dict:
    """The worker on 2 ranks, started as the local executor starts a stage; its summary."""
    from pipeline.executors.base import StageJob, worker_env
    from pipeline.executors.local import LocalExecutor
    from pipeline.spec import Resources

    ctx = StageContext(WORKER, WORKER, params, 0, inputs, root / "work", root / "out", root / "ckpt", world_size=2)
    root.mkdir(parents=True, exist_ok=True)
    context = root / "context.json"
    context.write_text(json.dumps(ctx.to_json()))
    programs = ",".join(filter(None, [os.environ.get("BRAINWAM_PROGRAMS", ""), f"{WORKER}={__spec__.name}"]))
    env = {"BRAINWAM_PROGRAMS": programs, "OMP_NUM_THREADS": "1"}
    job = StageJob(WORKER, "bench", root / "work", context, root / "attempt.log", Resources(nproc_per_node=2), 1, env)
    with open(job.log_path, "wb") as log:
        cmd = LocalExecutor().command(job)
        rc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env=worker_env(job), cwd=REPO).returncode
    if rc != 0:
        tail = job.log_path.read_text(errors="replace").strip().splitlines()[-8:]
        sys.exit(f"bench_eval_ranks: the 2-rank worker exited {rc}:\n" + "\n".join(tail))
    return json.loads((ctx.run_dir / "summary.json").read_text())


def results_of(summary: dict) -> dict:
    """PairedResult per phase, from the worker's times."""
    from base.timing import LoadNote, PairedResult

    t = summary["timing"]
    loads = [LoadNote(t[k]["load_avg_1min"], t[k]["cores"]) for k in ("load_before", "load_after")]
    return {
        ph: PairedResult({w: summary["phases"][w][ph] for w in WORLDS}, t["warmup"], t["order"], *loads)
        for ph in PHASES
    }


def cli() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=12, help="timed rounds (each runs 1 and 2 ranks once)")
    ap.add_argument("--warmup", type=int, default=1, help="untimed rounds first")
    ap.add_argument("--logs", type=int, default=2, help="logs of the generated world (4 scenes each)")
    ap.add_argument("--batch-size", type=int, default=2, help="scenes per planning batch")
    ap.add_argument("--json", type=Path, default=None, help="write the worker's summary here")
    args = ap.parse_args()
    params = PROGRAM.resolve_params({"pairs": args.pairs, "warmup": args.warmup, "batch_size": args.batch_size}, WORKER)
    with tempfile.TemporaryDirectory(prefix="bench-eval-ranks-") as tmp:
        inputs = build_inputs(Path(tmp), args.logs)
        summary = run_worker(Path(tmp) / "run", inputs, params)
    res = results_of(summary)
    one, two = WORLDS
    n = summary["scenes"]
    load = res["total"]
    cores = load.load_before.cores
    print(
        f"eval_async planning and scoring, 1 rank vs 2: {n} scenes (world of {args.logs} logs x 7.5 s), "
        f"video steps {VIDEO_STEPS}, batch {args.batch_size}, ranks get {summary['scenes_per_rank']} scenes; "
        f"{args.pairs} interleaved rounds (1 2, 2 1, ...) after {args.warmup} warm-up; "
        f"{summary['threads']} thread per rank; {cores} cores: 2.0x is the ceiling"
    )
    print(f"before: {load.load_before.text()}")
    print(f"after:  {load.load_after.text()}")
    print(f"plans and scores, 1 rank vs 2: {'bit-identical' if summary['identical'] else 'DIFFER'}")
    print()
    print(
        "| phase | 1 rank: s (median, best) | 2 ranks: s (median, best) | scenes/s 1 -> 2 | speed-up, paired (IQR, min-max) |"
    )
    print("|---|---|---|---|---|")
    for ph, label in (("plan", "planning"), ("score", "scoring"), ("total", "both")):
        r = res[ph]
        print(
            f"| {label} | {r.median(one):.2f}, {r.min(one):.2f} | {r.median(two):.2f}, {r.min(two):.2f} "
            f"| {n / r.median(one):.1f} -> {n / r.median(two):.1f} | {r.ratio(one, two).text()} |"
        )
    if args.json:
        args.json.write_text(json.dumps(summary, indent=1))


if __name__ == "__main__":
    cli()
