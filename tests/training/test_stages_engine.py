"""The three training stages through the engine (torchrun jobs): lineage, frozen branches,
validation with val PDMS and the export of the best validation, and killed-and-resumed
runs that end bit-identical."""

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
        # Every validation planned and scored the 4 val scenes of the metric cache.
        assert metrics["val_scored_scenes"] == 4
        for r in val:
            assert 0.0 <= r["val_pdms"] <= 1.0 and 0.0 < r["val_ade"] < r["val_fde"]
        records = [json.loads(line) for line in (out / "run" / "metrics.jsonl").read_text().splitlines()]
        assert [r["step"] for r in records] == list(range(1, 7))
        for key in ("lr", "grad_norm", "samples_per_s", "data_wait_frac"):
            assert key in records[-1]
        assert any((out / "run" / "tb").iterdir())
    terms = {s: {k for k in engine_run.final(s)["metrics"]["final_terms"]} for s in ("wam", "vla", "coord")}
    assert terms == {"wam": {"loss", "vid", "pred"}, "vla": {"loss", "sem"}, "coord": {"loss", "fuse"}}


def test_each_stage_exports_its_best_validation_by_val_pdms_and_records_the_choice(engine_run):
    """The choice is the best val PDMS (ties: the lower val loss, then the earlier step) of
    the validation curve, which equals val.jsonl; model.json, the metrics, train_state.json
    and learning.md all name it; the learning curves are plotted beside the loss curves."""
    for stage in ("wam", "vla", "coord"):
        out = engine_run.path(stage)
        val = [json.loads(line) for line in (out / "run" / "val.jsonl").read_text().splitlines()]
        chosen = engine_run.final(stage)["metrics"]["selection"]
        assert chosen["metric"] == "val_pdms" and chosen["by"] == [["val_pdms", "max"], ["val_loss", "min"]]
        keys = ("step", "val_loss", "val_pdms", "val_ade", "val_fde")
        assert chosen["curve"] == [{k: r[k] for k in keys} for r in val]
        best = min(val, key=lambda r: (-r["val_pdms"], r["val_loss"], r["step"]))
        assert chosen["step"] == best["step"] and chosen["value"] == best["val_pdms"]
        assert json.loads((out / "model.json").read_text())["extra"]["selection"] == chosen
        assert json.loads((out / "train_state.json").read_text())["exported_step"] == chosen["step"]
        table = (out / "learning.md").read_text()
        ticked = [line.split("|")[1].strip() for line in table.splitlines() if line.endswith("| ✓ |")]
        assert ticked == [str(chosen["step"])], table
        assert (out / "run" / "learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_show_prints_the_manifest_then_the_programs_tables(engine_run, cli):
    """`brainwam show` ends with the payload files the program lists in `show`."""
    res = cli("show", engine_run.result["stages"]["coord"]["artifact"], store_dir=engine_run.store)
    assert res.rc == 0, res.err
    table = (engine_run.path("coord") / "learning.md").read_text().rstrip()
    assert res.out.endswith(f"\n== learning.md ==\n{table}\n"), res.out[-800:]
    assert res.out.index("  program: ") < res.out.index("== learning.md ==")


def test_lineage_of_stage_three_shows_the_cache_and_both_branches_by_digest(engine_run, cli):
    res = cli("lineage", engine_run.result["stages"]["coord"]["artifact"], "--json", store_dir=engine_run.store)
    assert res.rc == 0, res.err
    text = res.out
    for stage in ("cache", "wam", "vla"):
        assert engine_run.final(stage)["digest"] in text
    inputs = {i["name"]: i for i in engine_run.final("coord")["inputs"]}
    assert set(inputs) == {"cache", "wam", "vla", "metric_cache"}
    for name, stage in (("cache", "cache"), ("wam", "wam"), ("vla", "vla"), ("metric_cache", "metric")):
        assert inputs[name]["digest"] == engine_run.final(stage)["digest"]
        assert inputs[name]["id"] == engine_run.result["stages"][stage]["artifact"]


def test_after_stage_three_every_frozen_tensor_equals_its_branch_checkpoint(engine_run):
    import torch
    from safetensors.torch import load_file

    import model
    from model import param_counts
    from pipeline.program import InputArtifact
    from tasks.cache_data import open_cache, train_action_statistics, train_ego_statistics

    final = load_file(str(engine_run.path("coord") / "model.safetensors"))
    wam = load_file(str(engine_run.path("wam") / "model.safetensors"))
    vla = load_file(str(engine_run.path("vla") / "model.safetensors"))
    ego = {"ego_mean", "ego_std", "action_scale"}  # the ego and action standardisations, the same in all three
    assert set(wam) - ego == {k for k in final if k.startswith("video.")}
    assert set(vla) - ego == {k for k in final if k.startswith("vlm.")}
    for branch in (wam, vla):
        for key, value in branch.items():
            assert torch.equal(final[key], value), key
            assert final[key].dtype == value.dtype
    # ... and equal to the statistics of the cache's train split.
    cache = engine_run.path("cache")
    art = InputArtifact("cache", "c", "latent-cache", "cache", 1, "d", cache, {})
    cfg = model.get_config("tiny")
    mean, std = train_ego_statistics(open_cache(art, cfg))
    assert torch.equal(final["ego_mean"], mean) and torch.equal(final["ego_std"], std)
    action_std = train_action_statistics(open_cache(art, cfg), cfg)
    for net in (final, wam, vla):
        assert torch.equal(net["action_scale"], action_std)
    # Only CAB, the fusion and the decoder trained (and they did move).
    counts = param_counts("tiny")
    metrics = engine_run.final("coord")["metrics"]
    assert metrics["trainable_parameters"] == counts["cab"] + counts["cif"] + counts["decoder"]
    meta = json.loads((engine_run.path("coord") / "model.json").read_text())
    assert (meta["config"], meta["variant"], meta["extra"]["mode"]) == ("tiny", "brainwam", "frozen")
    assert meta["extra"]["frozen_modules"] == ["video", "vlm"]


def test_stage_outputs_load_through_model_persist(engine_run):
    from model.persist import load_model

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
    # Val PDMS planned under FSDP2 (every unit gathered) picks the validation DDP picked.
    assert summary["selection"]["step"] == engine_run.final("coord")["metrics"]["selection"]["step"]
    ours = load_file(str(tmp_path / "zero2" / "out" / "model.safetensors"))
    ref = load_file(str(engine_run.path("coord") / "model.safetensors"))
    assert ours.keys() == ref.keys()
    # Equal up to float summation order: under FSDP2 the gradient norm (for clipping) is
    # reduced over the shards, under DDP over whole tensors.
    for key in ref:
        torch.testing.assert_close(ours[key], ref[key], rtol=1e-4, atol=1e-5)


@pytest.mark.process
def test_stage_stopped_then_resumed_with_other_checkpoint_and_log_cadence_ends_bit_identical(engine_run, tmp_path):
    """save_every, log_every and progress_every_s are declared not to change the result: a
    run killed while it holds at step 3 (step 2 committed) and resumed with all three
    changed ends with the engine run's bytes (that run used save_every 2, log_every 1).
    (val_every and val_samples choose the exported validation, so they change it.)"""
    from artifacts.checkpoint import CheckpointManager

    root, events = tmp_path / "vla", tmp_path / "events"
    first = context_for(
        engine_run,
        "vla",
        root,
        {"save_every": 1, "log_every": 3, "hold_at_step": 3, "hold_dir": str(events)},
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
    assert stopped_at == 2  # save_every 1: steps 1 and 2 committed before the hold at 3
    # The production program resumes what its fault-injection wrapper began.
    second = context_for(engine_run, "vla", root, {"save_every": 5, "log_every": 2, "progress_every_s": 0.0})
    done = subprocess.run(
        torchrun_cmd(second, nproc=NPROC["vla"]), capture_output=True, text=True, env=torchrun_env(), timeout=240
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    summary = json.loads((root / "out" / "run" / "summary.json").read_text())
    assert summary["resumed_from_step"] == stopped_at and summary["step"] == 6
    got = (root / "out" / "model.safetensors").read_bytes()
    assert got == (engine_run.path("vla") / "model.safetensors").read_bytes()
    for name in ("model.json", "learning.md"):  # the same choice, from the same curve
        assert (root / "out" / name).read_bytes() == (engine_run.path("vla") / name).read_bytes(), name
