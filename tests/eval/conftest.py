"""Shared evaluation data: a small generated world, its latent and metric caches, a model.

Built once per session with the data side's own functions (the synthetic world, the
latent-cache build with the seeded random VAE, the metric-cache build), so the eval
stage reads exactly what the pipeline would hand it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest

from pipeline.program import InputArtifact, StageContext

LOGS = 2
SECONDS = 7.5  # 4 scene anchors per log at 2 Hz


@dataclass(frozen=True)
class EvalData:
    root: Path
    logs: Path
    latent: Path
    metric: Path
    model: Path


def artifact(name: str, kind: str, path: Path, version: int = 1) -> InputArtifact:
    return InputArtifact(name, f"{name}-id", kind, name, version, f"{name}-digest", Path(path), {})


def make_ctx(program, params: dict, inputs: dict[str, InputArtifact], out: Path, seed: int = 0) -> StageContext:
    resolved = program.resolve_params(params, program.name)
    return StageContext(
        program.name,
        program.name,
        resolved,
        seed,
        inputs,
        out.parent / f"{out.name}-work",
        out,
        out.parent / f"{out.name}-ckpt",
    )


@pytest.fixture(scope="session")
def eval_data(tmp_path_factory) -> EvalData:
    import model
    from drive.cache.build import BuildConfig, build_cache
    from drive.logs.logset import find_logs
    from drive.pdm.metric_cache import MetricCacheConfig, build_metric_cache
    from drive.world.writer import generate
    from model import get_config
    from model.persist import save_model

    root = tmp_path_factory.mktemp("evaldata")
    generate(root / "logs", logs=LOGS, seconds=SECONDS, seed=0)
    logs = find_logs(root / "logs")
    quiet = lambda msg: None  # noqa: E731
    build_cache(
        logs,
        root / "latent",
        root / "latent-shards",
        BuildConfig(get_config("tiny").data),
        input_digest="t",
        echo=quiet,
    )
    build_metric_cache(
        logs, root / "metric", root / "metric-parts", MetricCacheConfig(splits=("train", "val", "test")), echo=quiet
    )
    save_model(root / "model", model.build("tiny", seed=0), "tiny", "brainwam", seed=0)
    return EvalData(root, root / "logs", root / "latent", root / "metric", root / "model")


def eval_inputs(data: EvalData, model_dir: Path | None = None) -> dict[str, InputArtifact]:
    return {
        "model": artifact("model", "checkpoint", model_dir or data.model),
        "metric_cache": artifact("metric_cache", "metric-cache", data.metric),
        "latent_cache": artifact("latent_cache", "latent-cache", data.latent),
    }


EVAL_KS = [0, 2, 3]


@pytest.fixture(scope="session")
def eval_report(eval_data, tmp_path_factory) -> tuple[Path, dict]:
    """One eval_async run over every scene of the world (3 video-step counts, 2 plots)."""
    import stages.eval_async as ev

    out = tmp_path_factory.mktemp("eval") / "out"
    summary = ev.main(
        make_ctx(ev.PROGRAM, {"video_steps": EVAL_KS, "plots": 2, "batch_size": 3}, eval_inputs(eval_data), out)
    )
    return out, summary
