"""The built-in `tiny` and `navsim` specs: they bind to the training programs with the
intended recipe."""

from __future__ import annotations

from pipeline.bind import bind
from pipeline.spec import load_spec
from tests.plugins.bwfault.faults import FAULT_PARAMS

TRAINING = ("train_wam", "train_vla", "train_coord")
# Fault injection lives in the test plugin tests.plugins.bwfault; the old production knobs too.
TEST_KNOBS = {"sleep_per_step", "fail_at_step", *FAULT_PARAMS}


def test_no_stage_of_the_tiny_spec_carries_a_test_knob():
    """A manifest records its stage's bound params: the program's declared params, resolved."""
    bound = bind(load_spec("tiny"))
    assert set(TRAINING) <= set(bound)
    for name, stage in bound.items():
        assert not TEST_KNOBS & set(stage.program.params), name
        assert not TEST_KNOBS & set(stage.params), name
    assert {"sleep_per_step", "nan_at_step"}.isdisjoint(bound["train_wam"].params)


def test_no_manifest_of_a_training_run_carries_a_test_knob(engine_run):
    manifests = engine_run.manifests()
    assert {m["program"] for m in manifests} >= set(TRAINING)
    for m in manifests:
        assert not TEST_KNOBS & set(m["params"]), m["stage"]


def test_tiny_spec_runs_the_whole_pipeline_with_two_rank_training(cli):
    spec = load_spec("tiny")
    assert list(spec.stages) == [
        "world_generate",
        "cache_latents",
        "metric_cache",
        "train_wam",
        "train_vla",
        "train_ego_mlp",
        "train_coord",
        "eval_async",
        "bench_latency",
    ]
    for name in TRAINING:
        stage = spec.stages[name]
        assert stage.program == name and stage.resources.nproc_per_node == 2
        assert stage.params["model"] == "tiny"
    # Every training stage scores val PDMS and exports its best validation; the report is
    # then made on the test scenes alone, which no choice has looked at.
    for name in ("train_wam", "train_vla", "train_ego_mlp"):
        assert spec.stages[name].inputs == {"cache": "cache_latents", "metric_cache": "metric_cache"}
    assert spec.stages["train_coord"].inputs == {
        "cache": "cache_latents",
        "wam": "train_wam",
        "vla": "train_vla",
        "metric_cache": "metric_cache",
    }
    assert spec.stages["eval_async"].inputs["model"] == "train_coord"
    assert spec.stages["eval_async"].inputs["ego_mlp"] == "train_ego_mlp"
    assert spec.stages["eval_async"].params["split"] == "test"
    # Sampling chosen on val (docs/eval.md, Sampling); the program's default stays the paper's.
    assert spec.stages["eval_async"].params["noise"] == "zero"
    # The world: whole scenario cycles, so every stratum reaches every split.
    from drive.world.scenarios import SCENARIO_CYCLE

    assert spec.stages["world_generate"].params["logs"] % len(SCENARIO_CYCLE) == 0
    res = cli("plan", "tiny", "--json")
    assert res.rc == 0, res.err


def test_navsim_spec_validates_and_carries_the_paper_recipe(cli, tmp_path):
    # The cluster's paths, here: planning checks they exist (tests/pipeline/test_preflight.py).
    root = tmp_path / "navsim"
    for sub in ("navsim_logs/trainval", "sensor_blobs/trainval", "maps"):
        (root / sub).mkdir(parents=True)
    (tmp_path / "navtrain.yaml").write_text("tokens: null\n")
    here = [f"navsim_logs.root={root}", f"navsim_logs.scene_filter={tmp_path / 'navtrain.yaml'}"]
    for key in ("vae_path", "text_encoder_path"):
        here.append(f"cache_latents.{key}={tmp_path}")
    here += [f"train_wam.pretrained_video={tmp_path}", f"train_vla.pretrained_vlm={tmp_path}"]
    res = cli("plan", "navsim", "--json", *(arg for item in here for arg in ("--set", item)))
    assert res.rc == 0, res.err  # a fresh store: the logs are imported first
    planned = res.json()["stages"]
    assert planned["navsim_logs"]["action"] == "run"
    for name in TRAINING:
        assert planned[name]["action"] == "wait"
    spec = load_spec("navsim")
    for name in TRAINING:
        stage = spec.stages[name]
        p = stage.params
        assert (p["model"], p["steps"], p["save_every"], p["batch_size"]) == ("paper", 100_000, 3000, 48)
        assert (p["lr"], p["weight_decay"], p["warmup"], p["bf16"], p["sharding"]) == (5e-5, 0.01, 200, True, "zero2")
        assert p["activation_checkpointing"] is True
        assert stage.resources.nproc_per_node == 8 and stage.resources.gpus_per_node == 8
        assert p["batch_size"] // stage.resources.nproc_per_node == 6
        assert stage.inputs["metric_cache"] == "metric_cache"  # val PDMS chooses the exported checkpoint
    assert spec.stages["train_wam"].params["pretrained_video"].startswith("/")
    assert spec.stages["train_vla"].params["pretrained_vlm"].startswith("/")
    assert spec.stages["train_coord"].params["mode"] == "frozen"
