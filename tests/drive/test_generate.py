"""Determinism, parallelism, the stage program and the three-camera rig."""

from __future__ import annotations

import json

import pytest

from base.errors import UserError
from drive.world import generate


@pytest.mark.process
def test_same_seed_same_bytes_any_workers(tmp_path):
    a = generate(tmp_path / "a", logs=2, seconds=7.0, seed=11, workers=1)
    b = generate(tmp_path / "b", logs=2, seconds=7.0, seed=11, workers=2)
    assert a == b
    for e in a["logs"]:
        assert (tmp_path / "a" / e["file"]).read_bytes() == (tmp_path / "b" / e["file"]).read_bytes()
    c = generate(tmp_path / "c", logs=2, seconds=7.0, seed=12, workers=1)
    assert [e["sha256"] for e in c["logs"]] != [e["sha256"] for e in a["logs"]]
    assert not list((tmp_path / "a").glob(".*tmp*"))  # atomic writes leave no temp files


def test_bad_arguments(tmp_path):
    for kwargs in ({"logs": 0}, {"seconds": 3.0}, {"workers": 0}, {"width": 100}, {"views": 2}):
        args = {"logs": 1, "seconds": 7.0, "seed": 0, "workers": 1} | kwargs
        with pytest.raises(UserError):
            generate(tmp_path, args.pop("logs"), args.pop("seconds"), args.pop("seed"), args.pop("workers"), **args)


def test_stage_program_writes_a_log_set(tmp_path):
    from drive.logs.cutting import scenes_from_log
    from drive.logs.reader import open_log
    from pipeline.program import StageContext
    from stages.world_generate import PROGRAM, main

    assert PROGRAM.name == "world_generate" and PROGRAM.output_kind == "log-set" and not PROGRAM.inputs
    params = PROGRAM.resolve_params(
        {"logs": 1, "seconds": 7.0, "workers": 1, "views": 3, "camera_width": 256, "camera_height": 128}, "stage world"
    )
    ctx = StageContext(
        stage="world",
        program="world_generate",
        params=params,
        seed=5,
        inputs={},
        work_dir=tmp_path / "work",
        out_dir=tmp_path / "out",
        checkpoint_dir=tmp_path / "ckpt",
    )
    summary = main(ctx)
    assert summary["logs"] == 1 and summary["seed"] == 5
    manifest = json.loads((tmp_path / "out" / "log_set.json").read_text())
    path = tmp_path / "out" / manifest["logs"][0]["file"]
    log = open_log(path)
    assert log.camera_names == ("front", "left", "right")
    scene = next(scenes_from_log(log))
    assert set(scene.images) == {"front", "left", "right"}
    import cv2
    import numpy as np

    img = cv2.imdecode(np.frombuffer(scene.images["left"], np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (128, 256, 3)
    with pytest.raises(UserError):
        PROGRAM.resolve_params({"logz": 3}, "stage world")
