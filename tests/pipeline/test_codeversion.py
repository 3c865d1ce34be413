"""Code versions follow real imports: what a program imports, and nothing else."""

from __future__ import annotations

from pipeline.codeversion import PROJECT_ROOT, closure, code_version


def rel(paths) -> set[str]:
    return {str(p.relative_to(PROJECT_ROOT)) for p in paths}


def test_stage_closures_of_the_real_programs():
    coord = rel(closure("stages.train_coord"))
    wam = rel(closure("stages.train_wam"))
    evaluation = rel(closure("stages.eval_async"))
    # Stage 3 depends on CAB; editing the eval code touches no training stage.
    assert "model/cab.py" in coord and "stages/trainer.py" in coord
    assert "artifacts/checkpoint.py" in wam
    assert not any(f.startswith("drive/pdm/") or f == "stages/eval_async.py" for f in wam | coord)
    assert "stages/eval_async.py" in evaluation and "drive/pdm/scorer.py" in evaluation
    # The orchestrator is never part of a stage's code version.
    assert not any(f.startswith("pipeline/") for f in coord | wam | evaluation)
    assert not any(f.startswith("stages/train_") for f in evaluation)


def test_code_version_is_stable_and_lists_files():
    a, b = code_version("stages.smoke_data"), code_version("stages.smoke_data")
    assert a == b and "stages/smoke_data.py" in a["files"] and len(a["digest"]) == 64
