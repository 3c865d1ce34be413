"""The model artifact: save_model / load_model round trips and refusals."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

import model
from base.errors import UserError
from model.persist import MODEL_JSON, MODEL_WEIGHTS, load_model, model_config, read_model_json, save_model


def plan(net, seed=0):
    batch = model.random_batch(net.cfg, 2, torch.Generator().manual_seed(seed), with_target=False)
    return net.plan(batch, video_steps=1, action_steps=2, generator=torch.Generator().manual_seed(1))["trajectory"]


@pytest.mark.parametrize("variant", ["brainwam", "cab-only", "wam-only", "tri-mot"])
def test_round_trip_gives_the_same_plans(tmp_path, variant):
    net = model.build("tiny", variant=variant, seed=4)
    with torch.no_grad():  # move off the seeded init so the weights must come from the file
        for p in net.parameters():
            p.add_(0.01)
    save_model(tmp_path, net, "tiny", variant, seed=4, extra={"step": 7})
    meta = read_model_json(tmp_path)
    assert (meta["config"], meta["variant"], meta["build"], meta["extra"]) == (
        "tiny",
        variant,
        {"seed": 4},
        {"step": 7},
    )
    back = load_model(tmp_path)
    assert back.variant == variant and not back.training
    for (k, a), (k2, b) in zip(net.state_dict().items(), back.state_dict().items()):
        assert k == k2 and torch.equal(a, b), k
    assert torch.equal(plan(net), plan(back))


def test_an_overridden_config_is_rebuilt_exactly(tmp_path):
    cfg = dataclasses.replace(model.get_config("tiny"), action_steps=5, video_steps=1, fusion="gated")
    net = model.build(cfg, seed=0)
    save_model(tmp_path, net, "tiny", "brainwam", seed=0)
    assert model_config(tmp_path) == cfg
    assert load_model(tmp_path).cfg == cfg


def test_an_artifact_from_before_action_norm_loads_with_global_min_max(tmp_path):
    save_model(tmp_path, model.build("tiny", seed=0), "tiny", "brainwam", seed=0)
    meta = json.loads((tmp_path / MODEL_JSON).read_text())
    assert meta["model_config"]["action_norm"] == "train"
    del meta["model_config"]["action_norm"]
    (tmp_path / MODEL_JSON).write_text(json.dumps(meta))
    assert model_config(tmp_path).action_norm == "global"


def test_save_refuses_a_wrong_variant_name_or_build_key(tmp_path):
    net = model.build("tiny", variant="cif-only", seed=0)
    with pytest.raises(ValueError, match="cif-only"):
        save_model(tmp_path, net, "tiny", "brainwam")
    with pytest.raises(TypeError, match="lr"):
        save_model(tmp_path, net, "tiny", "cif-only", lr=1e-4)
    assert not (tmp_path / MODEL_JSON).exists()


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    d = tmp_path_factory.mktemp("saved")
    save_model(d, model.build("tiny", seed=0), "tiny", "brainwam", seed=0)
    return d


def copy_of(saved, tmp_path):
    for name in (MODEL_JSON, MODEL_WEIGHTS):
        (tmp_path / name).write_bytes((saved / name).read_bytes())
    return tmp_path


def edit_json(path, fn):
    meta = json.loads((path / MODEL_JSON).read_text())
    fn(meta)
    (path / MODEL_JSON).write_text(json.dumps(meta))


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda p: (p / MODEL_JSON).unlink(), "no model.json"),
        (lambda p: (p / MODEL_JSON).write_text("{not json"), "not valid JSON"),
        (lambda p: edit_json(p, lambda m: m.update(format=9)), "'format' is 9"),
        (lambda p: edit_json(p, lambda m: m["build"].update(lr=1)), "unknown key 'build.lr'"),
        (lambda p: edit_json(p, lambda m: m["model_config"].update(depth=3)), "model_config: unknown key 'depth'"),
        (lambda p: edit_json(p, lambda m: m["model_config"].update(fusion="bogus")), "unknown fusion 'bogus'"),
        (lambda p: edit_json(p, lambda m: m.update(variant="wam-only")), "says 'wam-only'"),
        (lambda p: edit_json(p, lambda m: m["build"].update(pretrained_vlm="/no/such/dir")), "does not exist"),
        (lambda p: (p / MODEL_WEIGHTS).unlink(), r"model.safetensors: model weights missing"),
        (
            lambda p: (p / MODEL_WEIGHTS).write_bytes((p / MODEL_WEIGHTS).read_bytes()[:1000]),
            r"model.safetensors: unreadable model weights \(",
        ),
    ],
)
def test_a_damaged_artifact_is_refused_in_one_line(saved, tmp_path, damage, message):
    d = copy_of(saved, tmp_path)
    damage(d)
    with pytest.raises(UserError, match=message) as info:
        load_model(d)
    assert "\n" not in str(info.value)


def test_weights_of_another_shape_or_set_are_refused(saved, tmp_path):
    from safetensors.torch import load_file, save_file

    d = copy_of(saved, tmp_path)
    state = load_file(str(d / MODEL_WEIGHTS))
    key = next(iter(state))
    save_file({**state, key: torch.zeros(3, 3)}, str(d / MODEL_WEIGHTS))
    with pytest.raises(UserError, match=f"tensor {key} has shape"):
        load_model(d)
    del state[key]
    save_file(state, str(d / MODEL_WEIGHTS))
    with pytest.raises(UserError, match=f"missing tensor {key}"):
        load_model(d)
