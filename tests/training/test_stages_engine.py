"""The three training stages through the engine (2-rank torchrun each): lineage, frozen
branches, validation, and killed-and-resumed runs that end bit-identical."""

from __future__ import annotations

import json
import os
import signal
import subprocess

import pytest

from tests.plugins.bwfault import wait_held
from tests.trainer.jobs import descendants

from .conftest import NPROC, context_for, torchrun_cmd, torchrun_env


def test_every_stage_ran_under_torchrun_and_validation_fell(engine_run):
    for stage in ("wam", "vla", "coord"):
        assert engine_run.result["stages"][stage]["status"] == "ran"
        m = engine_run.final(stage)
        assert m["kind"] == "checkpoint"
        metrics = m["metrics"]
        assert metrics["world_size"] == NPROC[stage] and metrics["step"] == 6
        assert metrics["val_loss_initial_step"] == 0 and metrics["val_loss_final_step"] == 6
        assert metrics["val_loss_final"] < metrics["val_loss_initial"]
        out = engine_run.path(stage)
        val = [json.loads(line) for line in (out / "run" / "val.jsonl").read_text().splitlines()]
        assert [r["step"] for r in val] == [0, 3, 6]
        records = [json.loads(line) for line in (out / "run" / "metrics.jsonl").read_text().splitlines()]
        assert [r["step"] for r in records] == list(range(1, 7))
        for key in ("lr", "grad_norm", "samples_per_s", "data_wait_frac"):
            assert key in records[-1]
        assert any((out / "run" / "tb").iterdir())
    terms = {s: {k for k in engine_run.final(s)["metrics"]["final_terms"]} for s in ("wam", "vla", "coord")}
    assert terms == {"wam": {"loss", "vid", "pred"}, "vla": {"loss", "sem"}, "coord": {"loss", "fuse"}}


def test_lineage_of_stage_three_shows_the_cache_and_both_branches_by_digest(engine_run, cli):
    res = cli("lineage", engine_run.result["stages"]["coord"]["artifact"], "--json", store_dir=engine_run.store)
    assert res.rc == 0, res.err
    text = res.out
    for stage in ("cache", "wam", "vla"):
        assert engine_run.final(stage)["digest"] in text
    inputs = {i["name"]: i for i in engine_run.final("coord")["inputs"]}
    assert set(inputs) == {"cache", "wam", "vla"}
    for name in inputs:
        assert inputs[name]["digest"] == engine_run.final(name)["digest"]
        assert inputs[name]["id"] == engine_run.result["stages"][name]["artifact"]


def test_after_stage_three_every_frozen_tensor_equals_its_branch_checkpoint(engine_run):
    import torch
    from safetensors.torch import load_file

    from model import param_counts

    final = load_file(str(engine_run.path("coord") / "model.safetensors"))
    wam = load_file(str(engine_run.path("wam") / "model.safetensors"))
    vla = load_file(str(engine_run.path("vla") / "model.safetensors"))
    assert set(wam) == {k for k in final if k.startswith("video.")}
    assert set(vla) == {k for k in final if k.startswith("vlm.")}
    for branch in (wam, vla):
        for key, value in branch.items():
            assert torch.equal(final[key], value), key
            assert final[key].dtype == value.dtype
    # Only CAB, the fusion and the decoder trained (and they did move).
    counts = param_counts("tiny")
    metrics = engine_run.final("coord")["metrics"]
    assert metrics["trainable_parameters"] == counts["cab"] + counts["cif"] + counts["decoder"]
    meta = json.loads((engine_run.path("coord") / "model.json").read_text())
    assert (meta["config"], meta["variant"], meta["extra"]["mode"]) == ("tiny", "brainwam", "frozen")
    assert meta["extra"]["frozen_modules"] == ["video", "vlm"]


def test_stage_outputs_load_through_model_io(engine_run):
    from stages.model_io import load_model

    variants = {"wam": "wam-only", "vla": "vla-only", "coord": "brainwam"}
    for stage, variant in variants.items():
        net = load_model(engine_run.path(stage))
        assert net.variant == variant


@pytest.mark.parametrize("stage", ["wam", "vla", "coord"])
@pytest.mark.process
def test_sigkilled_rank_is_restarted_and_the_stage_ends_bit_identical(stage, engine_run, tmp_path):
    """SIGKILL one worker while the ranks hold at step 3 (step 2 committed); torchrun
    --max-restarts 1 restarts the group (the hold is first-attempt only), which resumes
    from step 2 and finishes the same bytes."""
    from artifacts.checkpoint import CheckpointManager

    events = tmp_path / "events"
    context = context_for(
        engine_run, stage, tmp_path / stage, {"hold_at_step": 3, "hold_dir": str(events)}, faults=True
    )
    log = tmp_path / "torchrun.log"
    with open(log, "wb") as fh:
        proc = subprocess.Popen(
            torchrun_cmd(context, nproc=NPROC[stage], max_restarts=1),
            stdout=fh,
            stderr=subprocess.STDOUT,
            env=torchrun_env(),
            start_new_session=True,
        )
    wait_held(events, stage, 3, NPROC[stage], proc=proc, describe=lambda: log.read_text()[-3000:])
    assert CheckpointManager(tmp_path / stage / "checkpoints").complete_steps() == [2]
    workers = descendants(proc.pid)  # the agent's workers (rank processes)
    assert workers
    os.kill(workers[-1], signal.SIGKILL)
    rc = proc.wait(timeout=180)
    assert rc == 0, log.read_text()[-3000:]
    summary = json.loads((tmp_path / stage / "out" / "run" / "summary.json").read_text())
    assert summary["resumed_from_step"] == 2
    assert summary["step"] == 6
    got = (tmp_path / stage / "out" / "model.safetensors").read_bytes()
    assert got == (engine_run.path(stage) / "model.safetensors").read_bytes()


@pytest.mark.process
def test_zero2_sharding_of_stage_three_matches_replicated_training(engine_run, tmp_path):
    """FSDP2 (fully_shard, reshard_after_forward=False) on 2 ranks: the weights of DDP."""
    import torch
    from safetensors.torch import load_file

    context = context_for(engine_run, "coord", tmp_path / "zero2", {"sharding": "zero2"})
    # One restart allowed: gloo on CPU has aborted a worker once in many runs; a restart
    # resumes from the last checkpoint and must still end on the same weights.
    proc = subprocess.run(
        torchrun_cmd(context, nproc=2, max_restarts=1), capture_output=True, text=True, env=torchrun_env(), timeout=240
    )
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-3000:]
    summary = json.loads((tmp_path / "zero2" / "out" / "run" / "summary.json").read_text())
    assert summary["sharding"] == "zero2" and summary["world_size"] == 2
    ours = load_file(str(tmp_path / "zero2" / "out" / "model.safetensors"))
    ref = load_file(str(engine_run.path("coord") / "model.safetensors"))
    assert ours.keys() == ref.keys()
    # Equal up to float summation order: under FSDP2 the gradient norm (for clipping) is
    # reduced over the shards, under DDP over whole tensors.
    for key in ref:
        torch.testing.assert_close(ours[key], ref[key], rtol=1e-4, atol=1e-5)


@pytest.mark.process
def test_stage_stopped_then_resumed_with_other_validation_and_checkpoint_cadence_ends_bit_identical(
    engine_run, tmp_path
):
    """val_every, val_samples, save_every and log_every are declared not to change the
    result: a run killed while it holds at step 3 (step 2 committed) and resumed with all
    four changed ends with the engine run's bytes (that run used val_every 3,
    val_samples 4, save_every 2, log_every 1)."""
    from artifacts.checkpoint import CheckpointManager

    root, events = tmp_path / "vla", tmp_path / "events"
    first = context_for(
        engine_run,
        "vla",
        root,
        {"val_every": 1, "val_samples": 2, "hold_at_step": 3, "hold_dir": str(events)},
        faults=True,
    )
    log = tmp_path / "torchrun.log"
    with open(log, "wb") as fh:
        proc = subprocess.Popen(
            torchrun_cmd(first, nproc=NPROC["vla"]),
            stdout=fh,
            stderr=subprocess.STDOUT,
            env=torchrun_env(),
            start_new_session=True,
        )
    wait_held(events, "vla", 3, NPROC["vla"], proc=proc, describe=lambda: log.read_text()[-3000:])
    for pid in [*descendants(proc.pid), proc.pid]:  # the ranks run in sessions of their own
        os.kill(pid, signal.SIGKILL)
    proc.wait(timeout=60)
    stopped_at = CheckpointManager(root / "checkpoints").complete_steps()[-1]
    assert stopped_at == 2
    # The production program resumes what its fault-injection wrapper began.
    second = context_for(engine_run, "vla", root, {"val_every": 5, "val_samples": 0, "save_every": 5, "log_every": 2})
    done = subprocess.run(
        torchrun_cmd(second, nproc=NPROC["vla"]), capture_output=True, text=True, env=torchrun_env(), timeout=240
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    summary = json.loads((root / "out" / "run" / "summary.json").read_text())
    assert summary["resumed_from_step"] == stopped_at and summary["step"] == 6
    got = (root / "out" / "model.safetensors").read_bytes()
    assert got == (engine_run.path("vla") / "model.safetensors").read_bytes()
