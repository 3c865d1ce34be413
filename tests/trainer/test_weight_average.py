"""The weight average (`ema`): it is what validation scores, a best snapshot holds and
the export writes; it leaves the optimizer's raw weights alone; a checkpoint without it
is refused by a run that keeps one.  A stopped run with an average resuming to the same
bytes is test_trainer_loop's `test_a_stopped_run_resumes_to_the_same_choice_and_bytes`."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch
from safetensors.torch import load_file

from artifacts.checkpoint import CheckpointError
from base.errors import UserError
from tasks.env import run_env
from training.average import WeightAverage, decay_at
from training.loop import train

from .jobs import Job
from .test_trainer_loop import PEAK, config, select_config, selecting, task_for

EMA = 0.8


def recording(task, raw: dict):
    """The task with the weights it trains from recorded at the start of each step:
    raw[k] holds the weights after k optimizer steps."""
    inner = task.step

    def step(model, batch, info):
        if info.micro == 0:
            raw[info.step - 1] = {n: t.detach().clone() for n, t in model.state_dict().items()}
        return inner(model, batch, info)

    return replace(task, step=step)


def replayed(raw: dict, upto: int) -> dict:
    """The average after `upto` steps, computed by hand from the raw weights."""
    avg = {n: t.clone() for n, t in raw[0].items()}
    for k in range(1, upto + 1):
        d = min(EMA, (1 + k) / (10 + k))
        avg = {n: avg[n] + (1 - d) * (raw[k][n] - avg[n]) for n in avg}
    return avg


def test_the_decay_warms_up_to_its_value():
    assert decay_at(0.999, 1) == pytest.approx(2 / 11)
    assert decay_at(0.999, 90) == pytest.approx(91 / 100)
    assert decay_at(0.8, 100) == 0.8
    with pytest.raises(ValueError, match="decay must be in"):
        WeightAverage(torch.nn.Linear(2, 2), [], 1.0)


def test_swapping_in_and_out_gives_back_the_raw_weights_bit_for_bit():
    net = torch.nn.Linear(3, 2)
    params = list(net.parameters())
    avg = WeightAverage(net, params, 0.5)
    with torch.no_grad():
        for p in params:
            p.add_(1.0)
    avg.update(20)  # decay 0.5: the average is halfway to the weights
    raw = [p.detach().clone() for p in params]
    with avg.swapped_in():
        for p, r in zip(params, raw):
            torch.testing.assert_close(p, r - 0.5, rtol=0, atol=1e-6)
    for p, r in zip(params, raw):
        assert torch.equal(p, r)
    assert sorted(avg.state()) == ["bias", "weight"]


def test_validation_and_export_see_the_average_and_training_its_raw_weights(tmp_path):
    plain, averaged = Job(tmp_path / "plain"), Job(tmp_path / "ema")
    raw_plain: dict = {}
    ctx, task = task_for(plain, {})
    train(run_env(ctx), select_config(), recording(selecting(task), raw_plain))
    raw: dict = {}
    validated: dict = {}
    ctx, task = task_for(averaged, {})
    summary = train(run_env(ctx), replace(select_config(), ema=EMA), recording(selecting(task, validated), raw))
    # The optimizer's trajectory is the one without an average, bit for bit.
    assert raw.keys() == raw_plain.keys() == set(range(12))
    for k in raw:
        for n in raw[k]:
            assert torch.equal(raw[k][n], raw_plain[k][n]), (k, n)
    # Every validation scored the average of the weights so far.
    for k in range(0, 12, 2):
        want = replayed(raw, k)
        for n, value in validated[k].items():
            torch.testing.assert_close(value, want[n], rtol=0, atol=1e-6)
    assert any(not torch.equal(validated[4][n], raw[4][n]) for n in raw[4])
    # The export is the best validation's average, bit for bit.
    assert summary["selection"]["step"] == PEAK
    exported = load_file(str(averaged.out / "model.safetensors"))
    for n, value in validated[PEAK].items():
        assert torch.equal(exported[n], value), n
    assert averaged.model_bytes() != plain.model_bytes()


def test_without_a_selection_the_last_average_is_exported(tmp_path):
    plain, job = Job(tmp_path / "plain"), Job(tmp_path / "ema")
    plain.run_here({})
    raw: dict = {}
    ctx, task = task_for(job, {})
    train(run_env(ctx), replace(config({}), ema=EMA), recording(task, raw))
    # The raw weights after the last step are the plain run's export (the same trajectory).
    raw[12] = load_file(str(plain.out / "model.safetensors"))
    want = replayed(raw, 12)
    exported = load_file(str(job.out / "model.safetensors"))
    for n, value in exported.items():
        torch.testing.assert_close(value, want[n], rtol=0, atol=1e-6)
        assert not torch.equal(value, raw[12][n]), n


def test_a_checkpoint_without_an_average_is_refused_by_a_run_that_keeps_one(tmp_path):
    job = Job(tmp_path)
    ctx, task = task_for(job, {})
    train(run_env(ctx), replace(config({}), steps=6), task)
    ctx, task = task_for(job, {})
    with pytest.raises(CheckpointError, match="holds no weight average, this run keeps one of 6"):
        train(run_env(ctx), replace(config({}), ema=EMA), task)


def test_a_decay_outside_its_range_is_a_field_error(tmp_path):
    job = Job(tmp_path)
    ctx, task = task_for(job, {})
    with pytest.raises(UserError, match=r"ema: must be 0 \(no weight average\) or a decay in \(0, 1\), got 1.0"):
        train(run_env(ctx), replace(config({}), ema=1.0), task)
