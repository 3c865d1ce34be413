"""The ego-status MLP baseline: network, standardisation, artifact, its training stage
(killed and resumed bit-identical, through the engine on 2 ranks), its eval_async row;
and eval_async's sampling params (zero noise, the mean of several draws)."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
import torch

import stages.eval_async as ev
from base.errors import UserError
from base.seeds import derive_seed
from model.ego_mlp import EgoMLPConfig, EgoStatusMLP, build_ego_mlp
from model.persist import EGO_MLP, MODEL_JSON, ego_mlp_config, load_model, read_model_json, save_ego_mlp
from model.standardise import MIN_STD
from tasks.planning import draw_seed, mean_plan, plan_batches, plan_scenes, select_scenes
from tests.eval.conftest import eval_data, eval_inputs, make_ctx  # noqa: F401  (eval_data: a fixture)

from .conftest import engine_env, toml_table


def crafted_status() -> torch.Tensor:
    """Four rows of ego_status: vx 2/4/6/8, vy constant, ax +-1, ay 0/0/0/3, commands."""
    status = torch.zeros(4, 8)
    status[:, 0] = torch.tensor([2.0, 4.0, 6.0, 8.0])
    status[:, 1] = 0.7
    status[:, 2] = torch.tensor([1.0, -1.0, 1.0, -1.0])
    status[:, 3] = torch.tensor([0.0, 0.0, 0.0, 3.0])
    status[torch.arange(4), 4 + torch.tensor([0, 1, 1, 3])] = 1.0
    return status


def test_the_network_has_navsims_layout_and_plans_eight_poses():
    net = EgoStatusMLP(EgoMLPConfig())
    linear = [m for m in net.mlp if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linear] == [(8, 512), (512, 512), (512, 512), (512, 24)]
    assert sum(isinstance(m, torch.nn.ReLU) for m in net.mlp) == 3 and isinstance(net.mlp[-1], torch.nn.Linear)
    assert net(crafted_status()).shape == (4, 8, 3)
    with_history = EgoStatusMLP(EgoMLPConfig(history=True))
    assert with_history.mlp[0].in_features == 8 + 4 * 3
    assert with_history(crafted_status(), torch.randn(4, 4, 3)).shape == (4, 8, 3)
    with pytest.raises(UserError, match="history = true, but the batch has no 'ego_history'"):
        with_history(crafted_status())
    with pytest.raises(UserError, match=r"ego_mlp\.hidden: must be >= 1, got 0"):
        EgoMLPConfig(hidden=0).check()


def test_inputs_are_standardised_with_the_fit_rows_statistics_and_the_command_is_not():
    status = crafted_status()
    net = build_ego_mlp(EgoMLPConfig(hidden=16), seed=1)
    net.fit_standardisation(status)
    f32 = lambda values: torch.tensor(values, dtype=torch.float64).float()  # noqa: E731
    # Population std; vy is constant, so it is only centred (std 1); the command keeps 0/1.
    ay_std = math.sqrt((3 * 0.75**2 + 2.25**2) / 4)
    assert torch.equal(net.input_mean, f32([5.0, 0.7, 0.0, 0.75, 0, 0, 0, 0]))
    assert torch.equal(net.input_std, f32([math.sqrt(5.0), 1.0, 1.0, ay_std, 1, 1, 1, 1]))
    z = (status - net.input_mean) / net.input_std
    torch.testing.assert_close(z[:, [0, 2, 3]].mean(0), torch.zeros(3), rtol=0, atol=1e-6)
    torch.testing.assert_close(z[:, [0, 2, 3]].std(0, correction=0), torch.ones(3), rtol=0, atol=1e-6)
    assert torch.equal(z[:, 1], torch.zeros(4)) and torch.equal(z[:, 4:], status[:, 4:])
    # The network reads exactly the standardised vector.
    assert torch.equal(net(status), net.mlp(z).reshape(4, 8, 3))
    # With history the 12 pose entries are standardised too.
    hist = torch.arange(4 * 12, dtype=torch.float32).reshape(4, 4, 3) ** 1.5
    both = build_ego_mlp(EgoMLPConfig(hidden=16, history=True), seed=1)
    both.fit_standardisation(status, hist)
    zh = (both.features(status, hist) - both.input_mean) / both.input_std
    torch.testing.assert_close(zh[:, 8:].mean(0), torch.zeros(12), rtol=0, atol=1e-5)
    torch.testing.assert_close(zh[:, 8:].std(0, correction=0), torch.ones(12), rtol=0, atol=1e-5)
    # The floor is BrainWAM's: a feature spread below 1 mm(/s) is only centred.
    flat = status.clone()
    flat[:, 0] = 5.0 + torch.tensor([0.0, 4e-4, -4e-4, 0.0])
    net.fit_standardisation(flat)
    assert MIN_STD == 1e-3 and net.input_std[0] == 1.0


def test_the_artifact_round_trips_and_brainwam_readers_refuse_it(tmp_path):
    net = build_ego_mlp(EgoMLPConfig(hidden=32, history=True), seed=5)
    net.fit_standardisation(crafted_status(), torch.randn(4, 4, 3, generator=torch.Generator().manual_seed(0)))
    save_ego_mlp(tmp_path, net, seed=5, extra={"step": 3})
    meta = read_model_json(tmp_path, EGO_MLP)
    assert (meta["network"], meta["build"], meta["extra"]) == ("ego_status_mlp", {"seed": 5}, {"step": 3})
    assert ego_mlp_config(tmp_path) == net.cfg
    back = load_model(tmp_path, network=None)  # whichever model.json names
    assert isinstance(back, EgoStatusMLP) and not back.training
    for (k, a), (k2, b) in zip(net.state_dict().items(), back.state_dict().items()):
        assert k == k2 and torch.equal(a, b), k
    hist = torch.randn(4, 4, 3)
    assert torch.equal(
        back.plan({"ego_status": crafted_status(), "ego_history": hist})["trajectory"],
        net(crafted_status(), hist).detach(),
    )
    for reader in (load_model, read_model_json):
        with pytest.raises(UserError, match="key 'network' is 'ego_status_mlp', this input takes a 'brainwam' model"):
            reader(tmp_path)
    meta["model_config"]["depth"] = 2
    (tmp_path / MODEL_JSON).write_text(json.dumps(meta))
    with pytest.raises(UserError, match=r"model.json: model_config: unknown key 'depth'$"):
        load_model(tmp_path, network=EGO_MLP)


def test_the_stage_has_navsims_network_params_and_none_of_the_backbone_ones():
    # its inert cadence params are checked with the other training programs' (tests/pipeline/test_inert_params.py)
    from pipeline.program import load_program

    params = load_program("train_ego_mlp", "test").program.params
    assert "metric_cache" in load_program("train_ego_mlp", "test").program.inputs
    assert not {"model", "sharding", "activation_checkpointing"} & set(params)
    assert (params["hidden"].default, params["hidden_layers"].default, params["history"].default) == (512, 3, False)


def stage_ctx(cache_dir, root, **params):
    import stages.train_ego_mlp as te
    from pipeline.program import InputArtifact, StageContext

    resolved = te.PROGRAM.resolve_params(params, "stage ego.params")
    cache = InputArtifact("cache", "cache-id", "latent-cache", "cache", 1, "d", cache_dir, {})
    return StageContext("ego", "train_ego_mlp", resolved, 3, {"cache": cache}, root, root / "out", root / "ckpt")


def test_bad_params_are_one_line_errors(cache_dir, tmp_path):
    import stages.train_ego_mlp as te

    for params, message in (
        ({"hidden": 0}, r"stage ego\.params\.hidden: must be >= 1, got 0"),
        ({"hidden_layers": 0}, r"stage ego\.params\.hidden_layers: must be >= 1, got 0"),
        ({"steps": 0}, r"stage ego\.params\.steps: must be >= 1, got 0"),
        ({"batch_size": 100}, r"has 12 samples, fewer than one global batch \(100 x 1 ranks\)"),
    ):
        with pytest.raises(UserError, match=message) as info:
            te.main(stage_ctx(cache_dir, tmp_path / "run", **params))
        assert "\n" not in str(info.value)
    assert not (tmp_path / "run" / "out" / MODEL_JSON).exists()


# -- the stage through the engine, killed and resumed ----------------------------------

FAULT_PROGRAM = "t_fault_ego_mlp=tests.plugins.bwfault.train_ego_mlp"
PARAMS = {"steps": 6, "batch_size": 4, "lr": 1e-3, "save_every": 2, "val_every": 3, "val_samples": 4}
SPEC = """
[pipeline]
name = "egomlp"
seed = 3

[stages.cache]
program = "t_train_cache"
params = {{ src = "{cache}" }}

[stages.ego]
program = "{program}"
inputs = {{ cache = "cache" }}
params = {params}
resources = {{ nproc_per_node = 2, max_restarts = 1 }}
"""


def _run(spec_text: str, root) -> subprocess.Popen:
    from tests.conftest import REPO

    root.mkdir(parents=True)
    (root / "spec.toml").write_text(spec_text)
    env = {**os.environ, **engine_env()}
    env["BRAINWAM_PROGRAMS"] += "," + FAULT_PROGRAM
    cmd = [sys.executable, "-m", "pipeline.cli", "run", str(root / "spec.toml"), "--store", str(root / "store")]
    return subprocess.Popen(
        [*cmd, "--json"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
    )


def _finish(proc: subprocess.Popen, timeout: float = 240) -> dict:
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        raise AssertionError(f"brainwam run did not finish in {timeout} s: {err[-3000:]}") from None
    assert proc.returncode == 0, err[-4000:]
    return json.loads(out)["stages"]["ego"]


@pytest.mark.process
def test_sigkilled_rank_is_restarted_and_the_stage_ends_bit_identical(cache_dir, tmp_path):
    """Two engine runs side by side, 2 ranks each: the production program uninterrupted,
    and its fault wrapper with one rank SIGKILLed while both hold at step 3 (step 2
    committed); torchrun restarts the group once, it resumes from step 2 and writes the
    uninterrupted run's bytes."""
    from artifacts.checkpoint import CheckpointManager
    from tests.plugins.bwfault import held_marker, wait_held

    events = tmp_path / "events"
    victim_params = toml_table({**PARAMS, "hold_at_step": 3, "hold_dir": str(events)})
    reference = _run(SPEC.format(cache=cache_dir, program="train_ego_mlp", params=toml_table(PARAMS)), tmp_path / "ref")
    victim = _run(SPEC.format(cache=cache_dir, program="t_fault_ego_mlp", params=victim_params), tmp_path / "victim")
    try:
        wait_held(events, "ego", 3, 2, proc=victim, timeout=180)
        (ckpts,) = (tmp_path / "victim" / "store" / "work" / "ego").glob("*/checkpoints")
        assert CheckpointManager(ckpts).complete_steps() == [2]
        os.kill(int(held_marker(events, "ego", 3, 1).read_text()), signal.SIGKILL)
        ours, ref = _finish(victim), _finish(reference)
    finally:
        for proc in (reference, victim):
            if proc.poll() is None:
                proc.kill()
    manifest = {}
    for name, result in (("ref", ref), ("victim", ours)):
        path = tmp_path / name / "store" / "artifacts" / result["artifact"] / "MANIFEST.json"
        manifest[name] = json.loads(path.read_text())
    a, b = manifest["ref"], manifest["victim"]
    assert a["metrics"]["resumed_from_step"] is None and a["metrics"]["world_size"] == 2
    assert b["metrics"]["resumed_from_step"] == 2 and b["metrics"]["step"] == 6 and b["metrics"]["world_size"] == 2
    for name in ("model.safetensors", "model.json"):
        assert b["files"][name]["sha256"] == a["files"][name]["sha256"], name
    assert a["metrics"]["network"] == "ego_status_mlp" and a["metrics"]["val_loss_final_step"] == 6


# -- eval_async: the ego_status_mlp row ------------------------------------------------


def ego_artifact(data, root):
    """An (untrained) ego-status MLP standardised on the eval world's cache."""
    from drive.cache.store import LatentCache

    latent = LatentCache.open(data.latent)
    rows = latent.gather(torch.arange(len(latent)), ("ego_status", "ego_history"))
    net = build_ego_mlp(EgoMLPConfig(hidden=64), seed=2)
    net.fit_standardisation(rows["ego_status"], rows["ego_history"])
    save_ego_mlp(root, net, seed=2)
    return root, net


def test_eval_scores_the_ego_mlp_beside_the_baselines(eval_data, tmp_path):  # noqa: F811
    from drive.cache.store import LatentCache
    from drive.pdm.metric_cache import MetricCache
    from drive.report.metrics import SCORE_KEYS
    from drive.report.score import BASELINES, score_scenes
    from tests.eval.conftest import artifact

    path, net = ego_artifact(eval_data, tmp_path / "ego")
    inputs = {**eval_inputs(eval_data), "ego_mlp": artifact("ego_mlp", "checkpoint", path)}
    out = tmp_path / "out"
    params = {"video_steps": [0], "action_steps": 1, "plots": 0, "max_scenes": 4, "batch_size": 4}
    summary = ev.main(make_ctx(ev.PROGRAM, params, inputs, out))
    report = json.loads((out / "report.json").read_text())
    rows = {(r["method"], r["video_steps"]): r for r in report["rows"]}
    assert {("brainwam", 0), ("ego_status_mlp", None), *((b, None) for b in BASELINES)} <= set(rows)
    assert rows[("ego_status_mlp", None)]["scenes"] == 4 and report["inputs"]["ego_mlp"]["id"] == "ego_mlp-id"
    assert (report["noise"], report["draws"]) == ("draw", 1)
    assert summary["ego_status_mlp/pdms"] == rows[("ego_status_mlp", None)]["pdms"]
    records = [r for r in json.loads((out / "scenes.json").read_text())["records"] if r["method"] == "ego_status_mlp"]
    assert len(records) == 4 and all(r["video_steps"] is None for r in records)

    # The scores are those of the MLP's own plans (planned and scored here, apart).
    metric, latent = MetricCache(eval_data.metric), LatentCache.open(eval_data.latent)
    scenes, cache_rows = select_scenes(metric, latent, "all", 4)
    # One batch of the 4 scenes, as main planned them (batch_size 4): the same float32 bits.
    batch = latent.gather(torch.tensor(cache_rows), ("ego_status", "ego_history"))
    own = net.plan(batch)["trajectory"].double().numpy()
    method = ("ego_status_mlp", None)
    direct = score_scenes(
        metric, scenes, np.zeros((4, 0, 8, 3)), [], [method], list(range(4)), True, other_plans={"ego_status_mlp": own}
    )
    by_token = {r["token"]: r for r in records}
    for i, s in enumerate(scenes):
        for k, key in enumerate(SCORE_KEYS):
            want, got = direct[i, 0, k], by_token[s.token][key]
            assert (math.isnan(want) and got is None) or got == want, (s.token, key)


def test_eval_refuses_a_brainwam_model_as_the_ego_mlp_and_bad_sampling_params(eval_data, tmp_path):  # noqa: F811
    from tests.eval.conftest import artifact

    inputs = {**eval_inputs(eval_data), "ego_mlp": artifact("ego_mlp", "checkpoint", eval_data.model)}
    with pytest.raises(UserError, match="key 'network' is 'brainwam', this input takes a 'ego_status_mlp' model"):
        ev.main(make_ctx(ev.PROGRAM, {"plots": 0}, inputs, tmp_path / "a"))
    path, _ = ego_artifact(eval_data, tmp_path / "ego")
    swapped = {**eval_inputs(eval_data, path)}
    with pytest.raises(UserError, match="key 'network' is 'ego_status_mlp', this input takes a 'brainwam' model"):
        ev.main(make_ctx(ev.PROGRAM, {"plots": 0}, swapped, tmp_path / "b"))
    for params, message in (
        ({"noise": "zero", "draws": 2}, r"eval_async\.draws: must be 1 with noise = 'zero'"),
        ({"draws": 0}, r"eval_async\.draws: must be an integer >= 1, got 0"),
    ):
        with pytest.raises(UserError, match=message):
            ev.main(make_ctx(ev.PROGRAM, params, eval_inputs(eval_data), tmp_path / "c"))


# -- eval_async: sampling ----------------------------------------------------------------


PLAN_KEYS = ("video_latents", "images", "instruction", "ego_history", "ego_status")


class OneRankOf:
    """Rank agreement for planning as rank `rank` of `world_size`, without a process group:
    the sums are this rank's own part."""

    def __init__(self, world_size: int) -> None:
        self.world_size = world_size

    def sum(self, array):
        return array

    def raise_together(self, error, who):
        if error is not None:
            raise error


def planning(data):
    from drive.cache.store import LatentCache
    from drive.pdm.metric_cache import MetricCache

    latent = LatentCache.open(data.latent)
    scenes, rows = select_scenes(MetricCache(data.metric), latent, "all", 4)
    net = load_model(data.model)
    rounds = plan_batches(scenes, 2, warm=False)

    def plan(seed=0, ranks=None, rank=0, **kw):
        ranks = ranks or OneRankOf(1)
        return plan_scenes(
            net, latent, scenes, rows, rounds, rank, ranks, [0, 1], 2, True, seed, "cpu", "float32", **kw
        )

    return net, latent, rows, rounds, plan


def test_sampler_zero_noise_reads_no_generator_and_gives_one_plan():
    import model
    from model.sampler import sample

    net = model.build("tiny", seed=0)
    batch = model.random_batch(net.cfg, 2, torch.Generator().manual_seed(3), with_target=False)
    plans = []
    for seed in (1, 2):
        gen = torch.Generator().manual_seed(seed)
        before = gen.get_state()
        plans.append(sample(net, batch, video_steps=1, action_steps=2, generator=gen, zero_noise=True)["trajectory"])
        assert torch.equal(gen.get_state(), before)
    drawn = sample(net, batch, video_steps=1, action_steps=2, generator=torch.Generator().manual_seed(1))
    assert torch.equal(plans[0], plans[1]) and not torch.equal(plans[0], drawn["trajectory"])
    # BrainWAM.plan (what val scoring calls) passes zero_noise to the sampler.
    via_plan = net.plan(
        batch, video_steps=1, action_steps=2, generator=torch.Generator().manual_seed(7), zero_noise=True
    )
    assert torch.equal(via_plan["trajectory"], plans[0])


def test_zero_noise_plans_do_not_depend_on_the_seed(eval_data):  # noqa: F811
    _, _, _, _, plan = planning(eval_data)
    zero = plan(seed=0, noise="zero")
    assert np.array_equal(zero, plan(seed=9, noise="zero"))
    assert not np.array_equal(zero, plan(seed=0))


def test_draws_average_plans_from_seed_batch_and_draw_whatever_the_rank_count(eval_data):  # noqa: F811
    net, latent, rows, rounds, plan = planning(eval_data)
    (groups,) = rounds
    # One draw is the stream eval has always used: (seed, batch index).
    assert all(draw_seed(7, b, 0) == derive_seed(7, "eval_async", b) for b in range(len(groups)))
    three = plan(seed=7, draws=3)
    want = np.zeros_like(three)
    for b, idx in enumerate(groups):
        batch = latent.gather(torch.tensor([rows[i] for i in idx]), PLAN_KEYS)
        for j, k in enumerate([0, 1]):
            each = np.stack(
                [
                    net.plan(
                        batch,
                        video_steps=k,
                        action_steps=2,
                        generator=torch.Generator().manual_seed(draw_seed(7, b, d)),
                    )["trajectory"]
                    .double()
                    .numpy()
                    for d in range(3)
                ]
            )
            want[idx, j, ..., :2] = each[..., :2].mean(0)
            want[idx, j, ..., 2] = np.arctan2(np.sin(each[..., 2]).mean(0), np.cos(each[..., 2]).mean(0))
    np.testing.assert_allclose(three, want, rtol=0, atol=1e-12)
    assert not np.array_equal(three, plan(seed=7))
    # Two ranks plan disjoint batches with the same generators: their parts add up to it.
    halves = [plan(seed=7, draws=3, ranks=OneRankOf(2), rank=r) for r in (0, 1)]
    assert np.array_equal(halves[0] + halves[1], three)


def test_the_mean_of_headings_is_taken_on_the_circle():
    plans = np.zeros((2, 1, 8, 3))
    plans[0, ..., 0], plans[1, ..., 0] = 1.0, 3.0
    plans[0, ..., 2], plans[1, ..., 2] = math.pi - 0.1, -math.pi + 0.1  # both nearly backwards
    mean = mean_plan(plans)
    assert np.array_equal(mean[..., 0], np.full((1, 8), 2.0))
    np.testing.assert_allclose(np.abs(mean[..., 2]), math.pi, rtol=0, atol=1e-12)
    assert np.array_equal(mean_plan(plans[:1]), plans[0])
