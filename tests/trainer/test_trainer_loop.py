"""The trainer loop on one rank in this process: outputs, resume, accumulation, data."""

from __future__ import annotations

import json
import os
import signal
from dataclasses import replace

import pytest
import torch
from safetensors.torch import load_file, save_file

from base.errors import UserError
from base.seeds import derive_seed
from pipeline.program import EXIT_HALTED, EXIT_PREEMPTED, InputArtifact
from stages import smoke_train
from tasks.env import run_env
from training.config import DataSpec, TrainConfig
from training.data import ShuffledSource
from training.loop import train
from training.stops import TrainingStopped

from .jobs import BASE, Job


def config(params: dict) -> TrainConfig:
    return smoke_train.train_config(
        smoke_train.PROGRAM.resolve_params({**BASE, "progress_every_s": 0.0, **params}, "test")
    )


def task_for(job: Job, params: dict):
    ctx = job.ctx(smoke_train.PROGRAM.resolve_params({**BASE, **params}, "test"))
    return ctx, smoke_train.build_task(ctx)


def test_outputs_metrics_and_progress(tmp_path):
    job = Job(tmp_path)
    summary = job.run_here({"save_every": 4})
    assert summary["step"] == 12 and summary["resumed_from_step"] is None
    assert summary["checkpoints_saved"] == [4, 8, 12] and summary["samples_seen"] == 96
    assert set(load_file(str(job.out / "model.safetensors"))) == {
        "0.weight",
        "0.bias",
        "2.weight",
        "2.bias",
        "4.weight",
        "4.bias",
    }
    assert json.loads((job.out / "train_state.json").read_text()) == {"step": 12, "samples_seen": 96, "seed": 7}
    records = [json.loads(x) for x in (job.out / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == list(range(1, 13))
    assert {"loss", "loss.mae", "lr", "grad_norm", "samples_per_s", "data_wait_frac"} <= set(records[0])
    assert records[-1]["loss"] < records[0]["loss"]  # it learns
    assert 0.0 <= records[0]["data_wait_frac"] <= 1.0
    assert list((job.out / "run" / "tb").glob("events.out.tfevents.*"))
    progress = job.progress()
    assert progress["done"] == progress["total"] == 12 and progress["unit"] == "steps" and progress["state"] == "done"
    assert progress["eta_s"] == 0.0 and progress["loss"] == pytest.approx(summary["final_loss"])


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path):
    a, b, c = Job(tmp_path / "a"), Job(tmp_path / "b"), Job(tmp_path / "c")
    a.run_here({})
    b.run_here({})
    assert a.model_bytes() == b.model_bytes()
    smoke_train.main(replace(c.ctx(smoke_train.PROGRAM.resolve_params(BASE, "t")), seed=8))
    assert c.model_bytes() != a.model_bytes()


def test_signal_in_process_saves_exits_75_and_resume_is_bit_identical(tmp_path):
    ref = Job(tmp_path / "ref")
    ref.run_here({})
    job = Job(tmp_path / "job")
    ctx, task = task_for(job, {})
    inner = task.step

    def step(model, batch, info):
        if info.step == 5:
            os.kill(os.getpid(), signal.SIGUSR2)  # arrives mid-step; acted on at its end
        return inner(model, batch, info)

    before = signal.getsignal(signal.SIGUSR2)
    with pytest.raises(TrainingStopped) as stop:
        train(run_env(ctx), config({}), replace(task, step=step))
    assert stop.value.code == EXIT_PREEMPTED and "at step 5" in stop.value.message
    assert job.steps() == [3, 5]
    assert signal.getsignal(signal.SIGUSR2) is before  # handlers restored
    summary = job.run_here({})
    assert summary["resumed_from_step"] == 5
    assert job.model_bytes() == ref.model_bytes()
    # The resumed artifact's metrics cover every step once, equal to the uninterrupted run's.
    steps = [json.loads(x) for x in (job.out / "run" / "metrics.jsonl").read_text().splitlines()]
    ref_steps = [json.loads(x) for x in (ref.out / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in steps] == list(range(1, 13))
    assert [r["loss"] for r in steps] == [r["loss"] for r in ref_steps]
    # A rerun after completion resumes at the end and reproduces the same outputs.
    again = job.run_here({})
    assert again["resumed_from_step"] == 12 and job.model_bytes() == ref.model_bytes()


def test_gradient_accumulation_matches_the_larger_batch(tmp_path):
    whole, split = Job(tmp_path / "whole"), Job(tmp_path / "split")
    whole.run_here({"batch_size": 16, "steps": 6})
    s = split.run_here({"batch_size": 8, "grad_accum": 2, "steps": 6})
    assert s["samples_seen"] == 96
    a, b = load_file(str(whole.out / "model.safetensors")), load_file(str(split.out / "model.safetensors"))
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=1e-5, atol=1e-6)


def test_bf16_autocast_trains(tmp_path):
    job, plain = Job(tmp_path / "bf16"), Job(tmp_path / "fp32")
    summary = job.run_here({"bf16": True, "steps": 6})
    plain.run_here({"steps": 6})
    assert summary["final_loss"] is not None and summary["final_loss"] < 1.0
    assert job.model_bytes() != plain.model_bytes()


def test_resume_with_changed_batch_is_refused(tmp_path):
    job = Job(tmp_path)
    job.run_here({"steps": 6})
    with pytest.raises(UserError, match="samples per step"):
        job.run_here({"steps": 12, "batch_size": 16})


def test_reshard_without_seekable_data_stops_clearly(tmp_path, killed: Job):
    job = killed.clone(tmp_path)
    ctx, task = task_for(job, {})
    build = task.build_data

    class NoSeek:
        def __init__(self, src):
            self.src, self.global_batch = src, src.global_batch
            self.next_batch, self.state_dict = src.next_batch, src.state_dict
            self.load_state_dict = src.load_state_dict

    with pytest.raises(UserError, match="saved with 2 ranks.*cannot be repositioned") as err:
        train(run_env(ctx), config({}), replace(task, build_data=lambda spec: NoSeek(build(spec))))
    assert "\n" not in str(err.value)


def write_dataset(tmp_path, tensors: dict) -> InputArtifact:
    art = tmp_path / "dataset"
    art.mkdir()
    save_file(tensors, str(art / "data.safetensors"))
    return InputArtifact("dataset", "ds-1", "dataset", "data", 1, "0" * 64, art, {})


def test_dataset_input_is_used(tmp_path):
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(40, 3, generator=gen)
    ds = write_dataset(tmp_path, {"x": x, "y": x[:, :1] * 2})
    job = Job(tmp_path / "job")
    ctx = job.ctx(smoke_train.PROGRAM.resolve_params({**BASE, "steps": 4}, "t"))
    ctx.inputs["dataset"] = ds
    smoke_train.main(ctx)
    weights = load_file(str(job.out / "model.safetensors"))
    assert weights["0.weight"].shape[1] == 3 and weights["4.weight"].shape[0] == 1


@pytest.mark.parametrize(
    "tensors, message",
    [
        ({"x": torch.zeros(8, 2)}, "missing tensor 'y'"),
        ({"x": torch.zeros(8, 2), "y": torch.zeros(8)}, "'y' must be a 2-D float tensor"),
        ({"x": torch.zeros(8, 2), "y": torch.zeros(7, 1)}, "x has 8 rows but y has 7"),
        ({"x": torch.full((8, 2), float("nan")), "y": torch.zeros(8, 1)}, "'x' holds NaN"),
    ],
)
def test_bad_dataset_is_a_one_line_user_error(tmp_path, tensors, message):
    ds = write_dataset(tmp_path, tensors)
    with pytest.raises(UserError, match=message) as err:
        smoke_train.load_dataset(ds.file("data.safetensors"))
    assert "data.safetensors" in str(err.value)


def test_unreadable_dataset_file(tmp_path):
    path = tmp_path / "data.safetensors"
    path.write_bytes(b"\x00garbage")
    with pytest.raises(UserError, match="unreadable dataset file"):
        smoke_train.load_dataset(path)


def test_shuffled_source_order_partition_and_seek():
    def source(rank, world, batch=4):
        return ShuffledSource(lambda idx: idx.clone(), 10, batch, DataSpec(3, rank, world))

    one = source(0, 1)
    seen = [one.next_batch() for _ in range(6)]  # 2 batches per epoch; tail of 2 skipped
    assert all(len(b) == 4 for b in seen)
    assert set(torch.cat(seen[:2]).tolist()) <= set(range(10))
    assert not torch.equal(seen[0], seen[2])  # a new order each epoch
    r0, r1 = source(0, 2), source(1, 2)
    for b in seen:
        assert torch.equal(torch.cat([r0.next_batch(), r1.next_batch()]), b)
    jumped = source(0, 1)
    jumped.seek(5 * 4)
    assert torch.equal(jumped.next_batch(), seen[5])
    restored = source(0, 1)
    restored.load_state_dict(one.state_dict())
    assert torch.equal(restored.next_batch(), one.next_batch())
    with pytest.raises(UserError, match="multiple of world size 3"):
        source(0, 3)
    with pytest.raises(UserError, match="saved for batch size 4"):
        source(0, 1, batch=2).load_state_dict(one.state_dict())


def test_derive_seed_is_stable_and_distinct():
    assert derive_seed(7, "rank-stream", 0, 0) == derive_seed(7, "rank-stream", 0, 0)
    assert derive_seed(7, "rank-stream", 0, 0) != derive_seed(7, "rank-stream", 1, 0)
    assert 0 <= derive_seed(2**40, "x") < 2**63


def test_invalid_config_is_refused(tmp_path):
    job = Job(tmp_path)
    with pytest.raises(UserError, match="grad_accum: must be >= 1"):
        job.run_here({"grad_accum": 0})
    with pytest.raises(UserError, match="keep_last: must be >= 2"):
        job.run_here({"keep_last": 1})


@pytest.mark.process
def test_program_declaration_imports_without_torch():
    import subprocess
    import sys

    code = (
        "import sys, stages.smoke_train as m, training.loop, artifacts.checkpoint; "
        "assert 'torch' not in sys.modules, 'torch imported'; "
        "assert m.PROGRAM.inputs['dataset'].optional; "
        "assert m.PROGRAM.output_kind == 'checkpoint'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


# -- checkpoint selection by validation -------------------------------------------------

PEAK = 6  # the synthetic validation figure is best after this many steps


def selecting(task, weights: dict | None = None):
    """The smoke task validated by a figure that peaks at step PEAK (every 2 steps); each
    validated step's weights are recorded in `weights`."""
    from training.selection import Selection

    def validate(model, k):
        if weights is not None:
            weights[k] = {name: t.detach().clone() for name, t in model.state_dict().items()}
        return {"score": -abs(k - PEAK), "other": float(k)}

    return replace(task, validate=validate, selection=Selection(by=(("score", "max"),)))


def select_config() -> TrainConfig:
    return replace(config({}), val_every=2)  # validations at 0, 2, ..., 12; saves at 3, 6, 9, 12


def best_files(job: Job) -> list[str]:
    return sorted(p.name for p in (job.ckpt / "best").iterdir())


def test_the_best_validation_is_exported_bit_identically_after_retention_removed_its_checkpoint(tmp_path):
    job = Job(tmp_path)
    ctx, task = task_for(job, {})
    weights: dict = {}
    summary = train(run_env(ctx), select_config(), selecting(task, weights))
    assert job.steps() == [9, 12]  # keep_last 2: the checkpoint of step 6 is gone
    exported = load_file(str(job.out / "model.safetensors"))
    assert exported.keys() == weights[PEAK].keys()
    for name, value in weights[PEAK].items():
        assert torch.equal(exported[name], value), name
    assert any(not torch.equal(exported[n], weights[12][n]) for n in exported)  # not the last weights
    chosen = summary["selection"]
    assert (chosen["step"], chosen["metric"], chosen["value"]) == (PEAK, "score", 0.0)
    assert chosen["by"] == [["score", "max"]]
    assert chosen["curve"] == [{"step": k, "score": -abs(k - PEAK), "other": float(k)} for k in range(0, 13, 2)]
    assert json.loads((job.out / "train_state.json").read_text())["exported_step"] == PEAK
    # Only the weights some checkpoint or the export still needs are kept.
    assert best_files(job) == ["step-000000006.safetensors"]


@pytest.mark.parametrize("ema", [0.0, 0.8], ids=["raw", "weight-average"])
@pytest.mark.parametrize("stop, at", [("preempt", 5), ("preempt", 8), ("crash", 8)])
def test_a_stopped_run_resumes_to_the_same_choice_and_bytes(tmp_path, stop, at, ema):
    """Preempted before or after the best step (saved there), or crashed after it (resumed
    from step 6, whose curve ends at step 4; the killed attempt's later snapshot is stale);
    with a weight average too (training.average: part of every checkpoint)."""
    cfg = replace(select_config(), ema=ema)
    ref = Job(tmp_path / "ref")
    ctx, task = task_for(ref, {})
    want = train(run_env(ctx), cfg, selecting(task))
    job = Job(tmp_path / "job")
    ctx, task = task_for(job, {})
    inner = task.step

    def step(model, batch, info):
        if info.step == at and stop == "preempt":
            os.kill(os.getpid(), signal.SIGUSR2)
        if info.step == at and stop == "crash":
            raise RuntimeError("node lost")
        return inner(model, batch, info)

    with pytest.raises(TrainingStopped if stop == "preempt" else RuntimeError):
        train(run_env(ctx), cfg, selecting(replace(task, step=step)))
    resumed_from = at if stop == "preempt" else 6
    assert job.steps()[-1] == resumed_from
    ctx, task = task_for(job, {})
    got = train(run_env(ctx), cfg, selecting(task))
    assert got["resumed_from_step"] == resumed_from
    assert got["selection"] == want["selection"]
    assert job.model_bytes() == ref.model_bytes()
    assert best_files(job) == best_files(ref)


def test_selection_ranks_by_each_figure_in_turn_then_the_earliest_step():
    from training.selection import Selection

    nan = float("nan")
    curve = [
        {"step": 0, "pdms": 0.5, "loss": 3.0},
        {"step": 2, "pdms": 0.7, "loss": 2.0},
        {"step": 4, "pdms": 0.7, "loss": 1.0},
        {"step": 6, "pdms": nan, "loss": 0.5},
        {"step": 8, "pdms": 0.7, "loss": 1.0},
    ]
    assert Selection(by=(("pdms", "max"), ("loss", "min"))).best(curve)["step"] == 4
    assert Selection(by=(("pdms", "max"),)).best(curve)["step"] == 2
    assert Selection(by=(("loss", "min"),)).best(curve)["step"] == 6
    assert Selection(by=(("pdms", "min"),)).best(curve)["step"] == 0  # NaN ranks last either way
    assert Selection(by=(("pdms", "max"),)).best([{"step": 0, "pdms": nan}, {"step": 2, "pdms": nan}])["step"] == 0
    assert Selection(by=(("pdms", "max"),)).best([]) is None
    with pytest.raises(UserError, match="mode for 'pdms' is 'up'"):
        Selection(by=(("pdms", "up"),)).check("t")


def test_a_validation_without_the_selected_figure_is_refused(tmp_path):
    from training.selection import Selection

    job = Job(tmp_path)
    ctx, task = task_for(job, {})
    bad = replace(task, validate=lambda model, k: {"other": 1.0}, selection=Selection(by=(("score", "max"),)))
    with pytest.raises(KeyError, match="validate returned no 'score'"):
        train(run_env(ctx), select_config(), bad)
    with pytest.raises(UserError, match="selection needs a validate hook"):
        train(run_env(ctx), select_config(), replace(task, selection=Selection(by=(("score", "max"),))))


def test_non_finite_gradient_is_named_with_its_step_when_the_check_waits_for_a_log_step(tmp_path):
    job = Job(tmp_path)
    ctx, task = task_for(job, {})
    inner = task.step

    def step(model, batch, info):
        terms = inner(model, batch, info)
        if info.step == 4:  # a finite loss whose gradient is NaN: d sqrt(y)/dy at y = 0, times 0
            terms = {**terms, "loss": terms["loss"] + torch.sqrt(0.0 * next(model.parameters()).sum())}
        return terms

    with pytest.raises(TrainingStopped) as stop:
        # checked at step 6 (the next log and save), reported as step 4
        train(run_env(ctx), replace(config({}), log_every=3), replace(task, step=step))
    assert stop.value.code == EXIT_HALTED
    message = stop.value.message
    assert message.startswith("non-finite gradient at step 4 on rank 0 (loss ") and "the loss was finite" in message
    assert "last checkpoint step-000000003 kept" in message
    assert job.steps() == [3]  # nothing saved after the bad step
    assert [json.loads(x)["step"] for x in (ctx.run_dir / "metrics.jsonl").read_text().splitlines()] == [3]
    progress = job.progress()
    assert progress["state"] == "nonfinite" and progress["done"] == 3 and progress["unit"] == "steps"
    assert progress["message"] == message


def test_the_non_finite_check_names_the_earliest_step_and_the_rank_that_saw_it():
    import numpy as np

    from base.ranks import Ranks
    from training.stops import FiniteWatch

    class TwoRanks(Ranks):
        """Rank 0's view of a 2-rank sum: rank 1 saw a NaN loss at step 2."""

        def sum(self, array):
            other = np.zeros((2, 4))
            other[1] = [2, FiniteWatch.LOSS + FiniteWatch.GRAD, float("nan"), float("nan")]
            return array + other.ravel()

    watch = FiniteWatch(torch.device("cpu"))
    watch.note(1, torch.tensor(0.5), torch.tensor(1.0))
    assert watch.check(Ranks(1), 0) is None
    watch.note(2, torch.tensor(0.5), torch.tensor(1.0))
    watch.note(3, torch.tensor(0.5), torch.tensor(float("inf")))  # rank 0: the gradient, a step later
    watch.note(4, torch.tensor(float("nan")), torch.tensor(1.0))  # not the first: ignored
    assert watch.check(Ranks(1), 0).describe().startswith("non-finite gradient at step 3 on rank 0 (loss 0.5, grad")
    watch.pending = True
    bad = watch.check(TwoRanks(2), 0)
    assert (bad.step, bad.rank, bad.loss_bad, bad.grad_bad) == (2, 1, True, True)
    assert bad.describe() == "non-finite loss at step 2 on rank 1 (loss nan, grad norm nan)"
