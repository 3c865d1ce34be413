"""Training throughput lands in every training artifact's metrics (the run records, which
no digest covers), counted over the steps the attempt itself ran."""

from __future__ import annotations

import pytest

from artifacts.manifest import payload_digest
from tests.trainer.jobs import Job


def test_throughput_counts_the_steps_of_this_attempt(tmp_path):
    job = Job(tmp_path)
    first = job.run_here({"steps": 12})
    rate = first["throughput"]
    assert first["resumed_from_step"] is None and 0 < rate["train_s"] <= first["wall_s"]
    assert rate["steps_per_s"] * rate["train_s"] == pytest.approx(12, rel=1e-4)
    assert rate["samples_per_s"] == rate["steps_per_s"] * 8  # batch_size 8, one micro-batch a step

    more = job.run_here({"steps": 16})  # resumes from the step-12 checkpoint
    assert more["resumed_from_step"] == 12
    assert more["throughput"]["steps_per_s"] * more["throughput"]["train_s"] == pytest.approx(4, rel=1e-4)

    done = job.run_here({"steps": 16})  # resumes at the end: no step ran, no rate
    assert done["resumed_from_step"] == 16
    assert done["throughput"] == {"samples_per_s": None, "steps_per_s": None, "train_s": 0.0}


@pytest.mark.process
@pytest.mark.parametrize("stage", ["wam", "vla", "coord"])
def test_each_training_artifact_records_its_throughput_outside_its_digest(engine_run, stage):
    manifest = engine_run.final(stage)
    metrics = manifest["metrics"]
    rate = metrics["throughput"]
    assert rate["samples_per_s"] > 0 and rate["steps_per_s"] > 0 and rate["train_s"] > 0
    assert rate["samples_per_s"] == pytest.approx(rate["steps_per_s"] * metrics["samples_seen"] / metrics["step"])
    # The metrics are the run's summary, a run record: the payload digest leaves it out.
    assert "run/summary.json" in manifest["files"]
    assert manifest["digest"] == payload_digest(manifest["files"])
    assert payload_digest({k: v for k, v in manifest["files"].items() if k != "run/summary.json"}) == manifest["digest"]
