"""Session data for the training tests: a small latent cache, the metric cache of its val
scenes, and one engine run of the three training stages on them (torchrun jobs; each
stage scores val PDMS and exports its best validation), whose artifacts the tests
inspect and against which the killed-and-resumed runs are compared."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.conftest import run_cli_process
from tests.plugins.bwfault import WRAPS, programs_env

# One parameter set for every stage; the kill tests reuse it (plus a hold at a step).
PARAMS = {
    "model": "tiny",
    "steps": 6,
    "batch_size": 4,
    "lr": 1e-3,
    "warmup": 1,
    "save_every": 2,
    "val_every": 3,
    "val_samples": 4,
}
PROGRAMS = "t_train_cache=tests.training.plugins,t_train_metric=tests.training.metric_plugin"
# Ranks per stage: stage 3 (the one that joins both branches) runs on 2 ranks; the branch
# stages on 1, which keeps the suite fast (every torchrun launch pays for its imports).
NPROC = {"wam": 1, "vla": 1, "coord": 2}

SPEC = """
[pipeline]
name = "trainingtest"
seed = 3

[stages.cache]
program = "t_train_cache"
params = {{ src = "{cache}" }}

[stages.metric]
program = "t_train_metric"
params = {{ src = "{metric}" }}

[stages.wam]
program = "train_wam"
inputs = {{ cache = "cache", metric_cache = "metric" }}
params = {params}
resources = {{ nproc_per_node = {nproc[wam]} }}

[stages.vla]
program = "train_vla"
inputs = {{ cache = "cache", metric_cache = "metric" }}
params = {params}
resources = {{ nproc_per_node = {nproc[vla]} }}

[stages.coord]
program = "train_coord"
inputs = {{ cache = "cache", wam = "wam", vla = "vla", metric_cache = "metric" }}
params = {params}
resources = {{ nproc_per_node = {nproc[coord]} }}
"""


def toml_table(params: dict) -> str:
    return "{ " + ", ".join(f"{k} = {json.dumps(v)}" for k, v in params.items()) + " }"


def engine_env() -> dict:
    """The training stages' programs, their fault-injection wrappers (tests.plugins.bwfault)
    and the cache-committing test program."""
    return {**programs_env(PROGRAMS), "BRAINWAM_LOCAL_SLOTS": "2"}


@dataclass(frozen=True)
class EngineRun:
    store: Path
    result: dict

    def manifests(self) -> list[dict]:
        return [json.loads(p.read_text()) for p in (self.store / "artifacts").glob("*/MANIFEST.json")]

    def final(self, stage: str) -> dict:
        """The stage's final artifact manifest (not its registered checkpoints)."""
        art = self.result["stages"][stage]["artifact"]
        return json.loads((self.store / "artifacts" / art / "MANIFEST.json").read_text())

    def path(self, stage: str) -> Path:
        return self.store / "artifacts" / self.result["stages"][stage]["artifact"]


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory) -> Path:
    """4 generated logs of 7.5 s (12 train and 4 val scenes) cached for the tiny model;
    beside it (`metric_dir`) the metric cache of the 4 val scenes."""
    from drive.cache.build import BuildConfig, build_cache
    from drive.logs.logset import LogSet, find_logs
    from drive.pdm.metric_cache import MetricCacheConfig, build_metric_cache
    from drive.world.writer import generate
    from model import get_config

    root = tmp_path_factory.mktemp("trainingdata")
    generate(root / "logs", logs=4, seconds=7.5, seed=0)
    found = find_logs(root / "logs")
    # Three train logs and one val log, fixed: these tests need no test split, and their
    # tolerances were set on this data.
    names = sorted(found)
    logs = LogSet.from_paths(
        {n: found[n] for n in names}, splits={n: ("val" if n == names[-1] else "train") for n in names}
    )
    build_cache(
        logs,
        root / "latent",
        root / "shards",
        BuildConfig(get_config("tiny").data),
        input_digest="t",
        echo=lambda msg: None,
    )
    build_metric_cache(
        logs, root / "metric", root / "metric-parts", MetricCacheConfig(splits=("val",)), echo=lambda m: None
    )
    return root / "latent"


@pytest.fixture(scope="session")
def metric_dir(cache_dir) -> Path:
    """The metric cache of the val scenes of `cache_dir`'s logs."""
    return cache_dir.parent / "metric"


@pytest.fixture(scope="session")
def engine_run(cache_dir, metric_dir, tmp_path_factory) -> EngineRun:
    root = tmp_path_factory.mktemp("engine")
    spec = root / "spec.toml"
    spec.write_text(SPEC.format(cache=cache_dir, metric=metric_dir, params=toml_table(PARAMS), nproc=NPROC))
    store = root / "store"
    res = run_cli_process(["run", spec, "--store", store, "--json"], env=engine_env(), timeout=400)
    assert res.rc == 0, res.err[-4000:]
    return EngineRun(store, res.json())


def context_for(run: EngineRun, stage: str, root: Path, params: dict, faults: bool = False) -> Path:
    """A context.json that reruns `stage` of the engine run by hand in `root`; with
    `faults`, through the program's fault-injection wrapper (params may hold its knobs)."""
    from pipeline.program import InputArtifact, StageContext

    manifest = run.final(stage)
    inputs = {}
    for ref in manifest["inputs"]:
        path = run.store / "artifacts" / ref["id"]
        inputs[ref["name"]] = InputArtifact(
            ref["name"],
            ref["id"],
            ref["kind"],
            ref["stage"],
            ref["version"],
            ref["digest"],
            path,
            json.loads((path / "MANIFEST.json").read_text()),
        )
    program = WRAPS[manifest["program"]] if faults else manifest["program"]
    ctx = StageContext(
        stage,
        program,
        {**manifest["params"], **params},
        manifest["seed"],
        inputs,
        root,
        root / "out",
        root / "checkpoints",
    )
    root.mkdir(parents=True, exist_ok=True)
    (root / "checkpoints").mkdir(exist_ok=True)
    path = root / "context.json"
    path.write_text(json.dumps(ctx.to_json()))
    return path


def torchrun_cmd(context: Path, nproc: int = 2, max_restarts: int = 0) -> list[str]:
    import sys

    return [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nnodes",
        "1",
        "--nproc-per-node",
        str(nproc),
        "--max-restarts",
        str(max_restarts),
        "--monitor-interval",
        "0.2",
        "--signals-to-handle",
        "SIGTERM,SIGINT,SIGHUP,SIGQUIT,SIGUSR2",
        "--log-dir",
        str(context.parent / "torchrun"),  # not a torchelastic_* folder in the temp dir
        "-m",
        "pipeline.entry",
        "--context",
        str(context),
    ]


def torchrun_env() -> dict:
    return {
        **os.environ,
        **programs_env(),
        "PYTHONUNBUFFERED": "1",
        "TORCH_ELASTIC_SHUTDOWN_TIMEOUT": "20",
        "TORCH_DISABLE_SHARE_RDZV_TCP_STORE": "1",
    }
