"""In-process checks of the shared training pieces: schedule and optimizer config, data
position, activation checkpointing, NaN stop, bad inputs."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from base.errors import UserError
from pipeline.program import EXIT_HALTED, InputArtifact, StageContext

from .conftest import PARAMS


def artifact(name: str, kind: str, path: Path) -> InputArtifact:
    return InputArtifact(name, f"{name}-id", kind, name, 1, f"{name}-digest", Path(path), {})


def test_lr_warms_up_linearly_then_decays_by_cosine_to_the_floor():
    from training.optim import Constant, WarmupCosine

    cosine = WarmupCosine(warmup=4, min_lr_ratio=0.1)
    f = [cosine.factor(k, steps=10) for k in range(10)]
    assert f[:4] == [0.25, 0.5, 0.75, 1.0]
    assert f[4] == 1.0 and all(a > b for a, b in zip(f[4:], f[5:]))
    assert math.isclose(cosine.factor(10, 10), 0.1)
    assert [Constant(warmup=2).factor(k, 10) for k in range(4)] == [0.5, 1.0, 1.0, 1.0]


def test_stage_params_become_adamw_and_schedule_configs_with_no_decay_groups():
    import stages.train_vla as vla
    from tasks.params import train_config
    from training.optim import AdamW, Constant, WarmupCosine, build_optimizer, build_schedule

    p = vla.PROGRAM.resolve_params({**PARAMS, "weight_decay": 0.05, "adam_beta2": 0.95}, "t")
    cfg = train_config(p)
    assert cfg.optimizer == AdamW(lr=1e-3, betas=(0.9, 0.95), eps=1e-8, weight_decay=0.05)
    assert cfg.schedule == WarmupCosine(warmup=1, min_lr_ratio=0.0)
    assert cfg.val_every == 3 and cfg.progress_every_s == 2.0
    assert train_config({**p, "schedule": "constant"}).schedule == Constant(warmup=1)

    net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.LayerNorm(4), torch.nn.Linear(4, 1))
    net[2].bias.requires_grad_(False)
    opt = build_optimizer(net, cfg.optimizer)
    decay, no_decay = opt.param_groups
    assert [tuple(q.shape) for q in decay["params"]] == [(4, 3), (1, 4)] and decay["weight_decay"] == 0.05
    assert [tuple(q.shape) for q in no_decay["params"]] == [(4,), (4,), (4,)] and no_decay["weight_decay"] == 0.0
    assert decay["betas"] == (0.9, 0.95) and decay["eps"] == 1e-8
    sched = build_schedule(opt, WarmupCosine(warmup=2), steps=4)
    lrs = []
    for _ in range(4):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert lrs == pytest.approx([5e-4, 1e-3, 1e-3, 5e-4])  # warmup 2, then cosine over the other 2
    json.dumps(sched.state_dict())  # the checkpoint stores it as JSON


def test_optimizers_and_schedules_are_one_registry_entry_each():
    import stages.train_vla as vla
    from training.optim import (
        OPTIMIZERS,
        SCHEDULES,
        AdamW,
        Constant,
        WarmupCosine,
        optimizer_named,
        schedule_named,
    )

    assert optimizer_named("adamw", lr=2e-3, weight_decay=0.1) == AdamW(lr=2e-3, weight_decay=0.1)
    assert optimizer_named("adamw", 2e-3, [0.8, 0.9], 1e-6, 0.1) == AdamW(2e-3, (0.8, 0.9), 1e-6, 0.1)
    assert schedule_named("warmup-cosine", 5, 0.2) == WarmupCosine(5, 0.2)
    assert schedule_named("constant", 5, 0.2) == Constant(5)  # a schedule ignores what it has not
    for name, build in SCHEDULES.items():
        build(3, 0.5).check(name)
    for name, build in OPTIMIZERS.items():
        build(1e-3, (0.9, 0.99), 1e-8, 0.01).check(name)
    # The stages' `schedule` param offers every entry, and nothing else.
    assert vla.PROGRAM.params["schedule"].choices == tuple(SCHEDULES)
    assert vla.PROGRAM.params["optimizer"].choices == tuple(OPTIMIZERS)
    with pytest.raises(UserError, match=r"schedule 'linear' is not one of \['warmup-cosine', 'constant'\]"):
        schedule_named("linear", 0)
    with pytest.raises(UserError, match=r"optimizer 'sgd' is not one of \['adamw'\]"):
        optimizer_named("sgd", 1e-3)


def test_the_multi_tensor_adamw_makes_the_per_tensor_loop_s_bits():
    from training.optim import AdamW, build_optimizer

    def train(make):
        torch.manual_seed(0)
        net = torch.nn.Sequential(torch.nn.Linear(5, 7), torch.nn.LayerNorm(7), torch.nn.Linear(7, 2))
        opt = make(net)
        for k in range(6):
            x = torch.randn(9, 5, generator=torch.Generator().manual_seed(k))
            net(x).square().mean().backward()
            opt.step()
            opt.zero_grad()
        return opt, [q.detach().clone() for q in net.parameters()]

    cfg = AdamW(lr=3e-2, betas=(0.9, 0.95), eps=1e-8, weight_decay=0.1)
    opt, ours = train(lambda net: build_optimizer(net, cfg))
    assert all(g["foreach"] is True for g in opt.param_groups)
    from training.optim import param_groups

    _, loop = train(
        lambda net: torch.optim.AdamW(param_groups(net, 0.1), lr=3e-2, betas=(0.9, 0.95), eps=1e-8, foreach=False)
    )
    assert all(torch.equal(a, b) for a, b in zip(ours, loop))


def test_data_position_follows_the_sample_count_across_world_sizes(cache_dir):
    from tasks.cache_data import CacheSource

    two = [CacheSource(cache_dir, 4, seed=1, rank=r, world_size=2) for r in range(2)]
    for _ in range(5):  # crosses an epoch boundary (3 global batches of 4 per epoch)
        for s in two:
            s.next_batch()
    nxt = [s.next_batch()["target"] for s in two]
    one = CacheSource(cache_dir, 4, seed=1, rank=0, world_size=1)
    one.seek(5 * 4)
    assert torch.equal(one.next_batch()["target"], torch.cat(nxt))
    state = two[0].state_dict()
    assert set(state) == {"epoch", "batch", "global_batch"} and all(isinstance(v, int) for v in state.values())
    with pytest.raises(UserError, match="batch size 4"):
        CacheSource(cache_dir, 8, seed=1, rank=0, world_size=1).load_state_dict(state)


def test_activation_checkpointing_recomputes_ffns_with_the_same_loss_and_gradients():
    import model
    from model.objective import make_objective
    from training.parallel import apply_activation_checkpointing

    cfg = model.get_config("tiny")
    batch = model.random_batch(cfg, 2, torch.Generator().manual_seed(0))
    results = []
    for ac in (False, True):
        obj = make_objective(model.build("tiny", seed=0), "fuse")
        if ac:
            # 2 layers each: Wan blocks, WAM expert, vision blocks, Qwen text layers, VLA expert
            assert apply_activation_checkpointing(obj) == 5 * 2
        loss = obj(batch, torch.Generator().manual_seed(1))["loss"]
        loss.backward()
        results.append((loss.detach(), {n: p.grad.clone() for n, p in obj.named_parameters() if p.grad is not None}))
    assert torch.equal(results[0][0], results[1][0])
    assert results[0][1].keys() == results[1][1].keys()
    for name, grad in results[0][1].items():
        torch.testing.assert_close(results[1][1][name], grad, rtol=0, atol=1e-7)


def test_nan_loss_stops_with_the_step_and_keeps_the_last_good_checkpoint(cache_dir, tmp_path, capsys):
    from artifacts.checkpoint import CheckpointManager
    from tests.plugins.bwfault import train_wam as faulty_wam  # train_wam with a NaN at step 3
    from training.stops import TrainingStopped

    params = faulty_wam.PROGRAM.resolve_params({**PARAMS, "nan_at_step": 3}, "stage wam.params")
    ctx = StageContext(
        "wam",
        "t_fault_wam",
        params,
        0,
        {"cache": artifact("cache", "latent-cache", cache_dir)},
        tmp_path,
        tmp_path / "out",
        tmp_path / "checkpoints",
    )
    with pytest.raises(TrainingStopped) as stop:
        faulty_wam.main(ctx)
    assert stop.value.code == EXIT_HALTED
    assert "non-finite loss at step 3" in stop.value.message and "step-000000002 kept" in stop.value.message
    assert CheckpointManager(tmp_path / "checkpoints").complete_steps() == [2]
    assert not (tmp_path / "out" / "model.safetensors").exists()
    progress = json.loads((tmp_path / "progress.json").read_text())
    assert progress["state"] == "nonfinite" and progress["exit_code"] == EXIT_HALTED


def test_stage_three_refuses_a_branch_of_the_wrong_kind(engine_run):
    from tasks.coordination import load_branch

    wam = engine_run.final("wam")
    art = InputArtifact(
        "vla", wam["id"], "checkpoint", "wam", wam["version"], wam["digest"], engine_run.path("wam"), wam
    )
    with pytest.raises(UserError, match=r"model variant is 'wam-only', stage 3 needs 'vla-only'") as err:
        load_branch(art, "vla", "vla-only", "tiny")
    assert "\n" not in str(err.value)
    with pytest.raises(UserError, match="model config is 'tiny', this stage trains 'small'"):
        load_branch(art, "wam", "wam-only", "small")


def test_a_cache_for_another_model_config_is_refused_in_one_line(cache_dir):
    import model
    from tasks.cache_data import open_cache

    with pytest.raises(UserError, match="does not fit model config 'small'") as err:
        open_cache(artifact("cache", "latent-cache", cache_dir), model.get_config("small"))
    assert "\n" not in str(err.value)


def test_bad_params_are_one_line_errors(cache_dir, tmp_path):
    import stages.train_vla as vla

    params = vla.PROGRAM.resolve_params({**PARAMS, "warmup": -1}, "stage vla.params")
    ctx = StageContext(
        "vla",
        "train_vla",
        params,
        0,
        {"cache": artifact("cache", "latent-cache", cache_dir)},
        tmp_path,
        tmp_path / "out",
        tmp_path / "checkpoints",
    )
    with pytest.raises(UserError, match=r"stage vla.params.warmup: must be >= 0, got -1"):
        vla.main(ctx)


@pytest.mark.parametrize(
    ("bad", "line"),
    [
        ({"lr": 0.0}, "lr: must be > 0, got 0.0"),
        ({"adam_beta1": 1.0}, "adam_beta1: must be in [0, 1), got 1.0"),
        ({"adam_beta2": -0.1}, "adam_beta2: must be in [0, 1), got -0.1"),
        ({"adam_eps": 0.0}, "adam_eps: must be > 0, got 0.0"),
        ({"weight_decay": -1.0}, "weight_decay: must be >= 0, got -1.0"),
        ({"warmup": -1}, "warmup: must be >= 0, got -1"),
        ({"min_lr_ratio": 2.0}, "min_lr_ratio: must be in [0, 1], got 2.0"),
        ({"steps": 0}, "steps: must be >= 1, got 0"),
        ({"save_every": 0}, "save_every: must be >= 1, got 0"),
        ({"keep_last": 1}, "keep_last: must be >= 2, got 1"),
        ({"progress_every_s": -1.0}, "progress_every_s: must be >= 0, got -1.0"),
        ({"val_every": 0}, "val_every: must be >= 1, got 0"),
        ({"batch_size": 0}, "batch_size: must be >= 1, got 0"),
    ],
)
def test_a_stage_param_out_of_range_is_named_by_its_key(bad, line):
    # The trainer's rules live in TrainConfig.check; a stage reports them by its params' names.
    import stages.train_wam as wam
    from tasks.params import check_params

    p = wam.PROGRAM.resolve_params(bad, "t")
    with pytest.raises(UserError) as exc:
        check_params(p, "train_wam")
    assert str(exc.value) == f"stage train_wam.params.{line}"
