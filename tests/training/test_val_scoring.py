"""In-process checks of ego standardisation and of val scoring: the statistics and where
they travel, stage 3's check of its branches, the scored scenes and figures, the table."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import pytest
import torch

import model
from base.errors import UserError
from pipeline.program import InputArtifact


def artifact(name: str, kind: str, path: Path) -> InputArtifact:
    return InputArtifact(name, f"{name}-id", kind, name, 1, f"{name}-digest", Path(path), {})


# -- ego standardisation --------------------------------------------------------------


def test_ego_statistics_standardise_continuous_features_and_leave_the_command_alone():
    from model.brainwam import ego_statistics
    from model.standardise import MIN_STD as EGO_MIN_STD

    gen = torch.Generator().manual_seed(0)
    history = 5.0 * torch.randn(50, 4, 3, generator=gen) + 2.0
    status = torch.zeros(50, 8)
    status[:, 0] = 10.0 + torch.randn(50, generator=gen)  # vx
    status[:, 1] = 0.25  # vy constant: centred, not scaled
    status[:, 2] = 1e-4 * torch.randn(50, generator=gen)  # ax with a std below the floor
    status[torch.arange(50), 4 + torch.arange(50) % 4] = 1.0  # command one-hot
    mean, std = ego_statistics(history, status)
    assert mean.dtype == std.dtype == torch.float32 and mean.shape == std.shape == (20,)
    ego = torch.cat([history.flatten(1), status], 1).double()
    want_mean = ego.mean(0)
    want_std = ego.std(0, unbiased=False)
    torch.testing.assert_close(mean[:13], want_mean[:13].float(), rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(std[:13], want_std[:13].float(), rtol=1e-6, atol=1e-6)
    assert mean[13] == 0.25 and std[13] == 1.0  # vy
    assert float(want_std[14]) < EGO_MIN_STD and std[14] == 1.0  # ax: below the floor
    assert std[15] == 1.0  # ay = 0
    assert torch.equal(mean[16:], torch.zeros(4)) and torch.equal(std[16:], torch.ones(4))  # command
    # Exactly rounded sums: the row order does not change a bit.
    perm = torch.randperm(50, generator=gen)
    again = ego_statistics(history[perm], status[perm])
    assert torch.equal(again[0], mean) and torch.equal(again[1], std)


def test_the_ego_token_reads_standardised_inputs_and_the_statistics_travel_with_the_weights(tmp_path):
    from model.persist import MODEL_JSON, MODEL_WEIGHTS, load_model, save_model

    cfg = model.get_config("tiny")
    batch = model.random_batch(cfg, 3, torch.Generator().manual_seed(1), with_target=False)
    net = model.build("tiny", seed=0)
    raw = net.encode(batch, need_target=False).ego
    assert torch.equal(raw, torch.cat([batch["ego_history"].flatten(1), batch["ego_status"]], 1))  # identity
    mean, std = torch.linspace(-1, 1, 20), torch.linspace(0.5, 3, 20)
    net.set_ego_stats(mean, std)
    assert torch.equal(net.encode(batch, need_target=False).ego, (raw - mean) / std)
    with pytest.raises(UserError, match="std must be > 0"):
        net.set_ego_stats(mean, torch.zeros(20))

    def plan(m):
        return m.plan(batch, video_steps=1, action_steps=2, generator=torch.Generator().manual_seed(2))["trajectory"]

    save_model(tmp_path / "new", net, "tiny", "brainwam", seed=0)
    back = load_model(tmp_path / "new")
    assert all(torch.equal(a, b) for a, b in zip(back.ego_stats(), (mean, std)))
    assert torch.equal(plan(back), plan(net))

    # A model from before ego_norm existed: no statistics in its weights, raw inputs.
    old = tmp_path / "old"
    save_model(old, model.build("tiny", seed=0), "tiny", "brainwam", seed=0)
    meta = json.loads((old / MODEL_JSON).read_text())
    del meta["model_config"]["ego_norm"]
    (old / MODEL_JSON).write_text(json.dumps(meta))
    from safetensors.torch import load_file, save_file

    weights = load_file(str(old / MODEL_WEIGHTS))
    save_file({k: v for k, v in weights.items() if not k.startswith("ego_")}, str(old / MODEL_WEIGHTS))
    legacy = load_model(old)
    assert legacy.cfg.ego_norm == "none" and legacy.ego_stats() is None
    assert torch.equal(plan(legacy), plan(model.build("tiny", seed=0).eval()))


def test_stage_three_refuses_a_branch_trained_with_other_ego_statistics(cache_dir, tmp_path):
    from model.branches import check_ego_stats
    from tasks.cache_data import open_cache, train_ego_statistics

    stats = train_ego_statistics(open_cache(artifact("cache", "latent-cache", cache_dir), model.get_config("tiny")))
    vla = model.build("tiny", variant="vla-only", seed=0)
    vla.set_ego_stats(*stats)
    art = f"input vla (train_vla:v1, {tmp_path})"
    check_ego_stats(vla, "vla", art, stats, cache_dir)  # trained on this cache: accepted
    vla.set_ego_stats(stats[0] + 0.5, stats[1])
    with pytest.raises(UserError, match=r"input vla .*ego statistics differ .*by up to 0\.5.*another cache") as err:
        check_ego_stats(vla, "vla", art, stats, cache_dir)
    assert "\n" not in str(err.value)
    raw = model.build(dataclasses.replace(model.with_variant(model.get_config("tiny"), "vla-only"), ego_norm="none"))
    with pytest.raises(UserError, match="raw ego inputs .*retrain the branch"):
        check_ego_stats(raw, "vla", art, stats, cache_dir)
    # The WAM expert reads no ego token (ego_token "vla"): its statistics are not its inputs.
    wam = model.build("tiny", variant="wam-only", seed=0)
    check_ego_stats(wam, "wam", art, stats, cache_dir)


# -- val scoring ----------------------------------------------------------------------


def test_val_scenes_are_spread_over_the_val_split_in_log_time_order(cache_dir, metric_dir, tmp_path):
    from drive.cache.store import LatentCache
    from drive.pdm.metric_cache import MetricCache
    from drive.pdm.validation import select_val_scenes, spread

    assert spread(10, 4) == [0, 3, 6, 9] and spread(3, 0) == [0, 1, 2] and spread(3, 5) == [0, 1, 2]
    assert spread(5, 1) == [0]
    metric, latent = MetricCache(metric_dir), LatentCache.open(cache_dir)
    tokens, rows = select_val_scenes(metric, latent, 0)
    times = [metric.entry(t)["timestamp_ns"] for t in tokens]
    assert len(tokens) == 4 and times == sorted(times)
    assert all(latent.index["rows"][r]["split"] == "val" and latent.tokens[r] == t for t, r in zip(tokens, rows))
    assert select_val_scenes(metric, latent, 2)[0] == [tokens[0], tokens[3]]
    # A metric cache without val scenes, and a latent cache without the scene, are one line each.
    index = json.loads((metric_dir / "index.json").read_text())
    index["scenes"] = {t: {**e, "split": "test"} for t, e in index["scenes"].items()}
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "index.json").write_text(json.dumps(index))
    with pytest.raises(UserError, match="no scenes in split 'val'"):
        select_val_scenes(MetricCache(tmp_path / "m"), latent, 0)


class HumanPlanner:
    """Plans the logged human trajectory (the cached target) of each row, by its ego status,
    plus `noise` metres of noise drawn from the generator it is given (none with zero_noise)."""

    def __init__(self, latent, noise: float = 0.0):
        self.noise = noise
        self.by_status = {}
        rows = torch.arange(len(latent))
        for status, target in zip(
            latent.gather(rows, ("ego_status",))["ego_status"], latent.gather(rows, ("target",))["target"]
        ):
            self.by_status[status.numpy().tobytes()] = target
        self.calls = []

    def plan(self, batch, video_steps, action_steps, generator, zero_noise):
        self.calls.append((video_steps, action_steps, generator.initial_seed(), zero_noise))
        plans = torch.stack([self.by_status[s.numpy().tobytes()] for s in batch["ego_status"]])
        if zero_noise:
            return {"trajectory": plans}
        return {"trajectory": plans + self.noise * torch.randn(plans.shape, generator=generator)}


def test_scores_are_the_scorer_s_and_the_distance_to_the_human_and_do_not_depend_on_ranks(
    cache_dir, metric_dir, monkeypatch
):
    import numpy as np

    from base.ranks import Ranks
    from drive.cache.store import LatentCache
    from drive.pdm import SceneScorer
    from drive.pdm.metric_cache import MetricCache
    from drive.pdm.validation import ValScorer

    latent, metric = LatentCache.open(cache_dir), MetricCache(metric_dir)

    def scorer(rank=0, world=1, zero_noise=False):
        return ValScorer(
            metric_dir,
            latent,
            scenes=0,
            video_steps=2,
            action_steps=3,
            zero_noise=zero_noise,
            seed=5,
            rank=rank,
            world_size=world,
        )

    planner = HumanPlanner(latent)
    got = scorer().evaluate(planner, "cpu")
    assert got["val_ade"] == 0.0 and got["val_fde"] == 0.0  # the plan is the human's
    want = []
    for token in scorer().tokens:
        inputs = metric.load(token)
        plan = np.asarray(inputs.human_future, np.float64)
        s = SceneScorer(inputs)
        want.append(s.score_versions(s.simulate([plan]), ("v1",))["v1"][0]["pdms"])
    assert got["val_pdms"] == pytest.approx(float(np.mean(want)), abs=1e-6)  # float32 cache vs float64 log
    assert {(v, a, z) for v, a, _, z in planner.calls} == {(2, 3, False)}
    # Noisy plans: two ranks split the batches, each drawing a batch's noise from (seed,
    # batch); their sums (the all-reduce, here done by hand) give the one-rank figures.
    import drive.pdm.validation

    monkeypatch.setattr(drive.pdm.validation, "BATCH", 1)  # 4 batches of the 4 scenes: 2 per rank
    noisy = scorer().evaluate(HumanPlanner(latent, noise=0.5), "cpu")
    assert noisy["val_ade"] > 0.1
    monkeypatch.setattr(Ranks, "_all_reduce", staticmethod(lambda array, op: array))
    parts = [scorer(r, 2).evaluate(HumanPlanner(latent, noise=0.5), "cpu") for r in range(2)]
    assert all(0.0 < part["val_ade"] < noisy["val_ade"] for part in parts)  # each rank scored some
    for key in noisy:
        assert parts[0][key] + parts[1][key] == pytest.approx(noisy[key], abs=1e-12)
    # score_noise = "zero": the planner is told to start from the prior's mean.
    quiet = HumanPlanner(latent, noise=0.5)
    assert scorer(zero_noise=True).evaluate(quiet, "cpu")["val_ade"] == 0.0
    assert {z for *_, z in quiet.calls} == {True}


def test_the_learning_table_lists_every_validation_and_ticks_the_exported_one():
    from drive.report.learning import learning_table

    records = [
        {"step": 0, "val_loss": 1.5, "val_pdms": 0.0, "val_ade": 9.5, "val_fde": 19.25},
        {"step": 3, "val_loss": 1.25, "val_pdms": 0.4567, "val_ade": 8.0, "val_fde": 16.0},
        {"step": 6, "val_loss": 1.0, "val_pdms": float("nan"), "val_ade": 7.0, "val_fde": 15.0},
    ]
    text = learning_table("coord", records, {"step": 3, "metric": "val_pdms"}, 4)
    lines = text.splitlines()
    assert lines[0] == "## coord: validation curve"
    assert lines[2] == "Exported: the weights after step 3 (the best val PDMS; ties: the lower val loss)."
    assert lines[3].endswith("over 4 val scenes.")
    assert lines[-3:] == [
        "| 0 | 1.5000 | 0.0 | 9.500 | 19.250 |  |",
        "| 3 | 1.2500 | 45.7 | 8.000 | 16.000 | ✓ |",
        "| 6 | 1.0000 | – | 7.000 | 15.000 |  |",
    ]
    plain = learning_table("vla", [{"step": 0, "val_loss": 2.0}], {"step": 0, "metric": "val_loss"}, None)
    assert plain.splitlines()[2] == "Exported: the weights after step 0 (the lowest val loss)."
    assert plain.splitlines()[-1] == "| 0 | 2.0000 | – | – | – | ✓ |"
    assert math.isnan(records[2]["val_pdms"])


def test_training_params_that_choose_the_export_are_in_the_fingerprint():
    from pipeline.program import load_program

    for name in ("train_wam", "train_vla", "train_coord"):
        program = load_program(name, "test").program
        params = program.params
        inert = {k for k, p in params.items() if not p.affects_result}
        assert inert == {"save_every", "keep_last", "log_every", "progress_every_s"}, name
        assert params["score_scenes"].default == 64
        assert program.inputs["metric_cache"].optional and program.inputs["metric_cache"].kind_set == ("metric-cache",)
        assert program.show == ("learning.md",)
        assert params["score_noise"].default == "draw" and params["score_noise"].choices == ("draw", "zero")
    assert load_program("train_wam", "test").program.params["score_video_steps"].default == 2
    assert "score_video_steps" not in load_program("train_vla", "test").program.params
