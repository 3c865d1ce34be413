"""Model config fields set from a spec (`model.FIELD` params of the training stages):
they reach the built config and the loss, enter the fingerprint, and a stage that sets
none keeps the params and fingerprint it had."""

from __future__ import annotations

import pytest
import torch

from pipeline.bind import bind
from pipeline.plan import fingerprint, result_params
from pipeline.program import load_program
from pipeline.spec import load_spec
from tasks.params import stage_config
from tests.pipeline.test_spec import one_line_error

LAMBDA = "model.flow.lambda_pred"


def fp(bound) -> str:
    return fingerprint(bound, 0, {"digest": "code"}, {})


def test_lambda_reaches_the_config_and_the_loss_as_lambda_times_l_pred():
    import model

    program = load_program("train_wam", "test").program
    configs = [stage_config(program.resolve_params(given, "test"), "wam-only") for given in ({}, {LAMBDA: 0.5})]
    assert [c.flow.lambda_pred for c in configs] == [1.0, 0.5]
    assert configs[0] == model.with_variant(model.get_config("tiny"), "wam-only")  # no field: as before
    torch.set_num_threads(1)
    batch = model.random_batch(configs[0], 2, torch.Generator().manual_seed(0))
    one, half = (model.build(c, seed=0).loss_wam(batch, torch.Generator().manual_seed(3)) for c in configs)
    assert torch.equal(one["vid"], half["vid"]) and torch.equal(one["pred"], half["pred"])
    assert torch.equal(one["loss"], one["vid"] + one["pred"])
    assert torch.equal(half["loss"], half["vid"] + 0.5 * half["pred"])
    assert not torch.equal(one["loss"], half["loss"])


def test_a_set_field_enters_the_fingerprint_and_no_other_stage_changes():
    spec = load_spec("ablations")
    base = bind(spec)
    changed = bind(load_spec("ablations", [f"coord_brainwam@1.{LAMBDA}=0.5", "wam.model.cab_layers=[1]"]))
    assert result_params(changed["coord_brainwam@1"])[LAMBDA] == 0.5
    assert result_params(changed["wam@0"])["model.cab_layers"] == [1]
    assert stage_config(changed["wam@0"].params, "wam-only").cab_layers == (1,)
    moved = {name for name in base if fp(base[name]) != fp(changed[name])}
    assert moved == {"coord_brainwam@1", "wam@0", "wam@1", "wam@2"}
    for name, b in base.items():
        if name not in moved:
            assert result_params(b) == result_params(changed[name])
        # Beyond the declared params, only the model fields the spec gives: every network
        # stage's action origin (tiny's recipe) and one branch's λ.
        given = set(b.params) - set(load_program(b.spec.program, "test").program.params)
        expected = {"model.action_origin"} if b.spec.program in ("train_wam", "train_vla", "train_coord") else set()
        if b.spec.table == "wam_lambda_half":
            expected.add(LAMBDA)
        assert given == expected, name


@pytest.mark.parametrize(
    "item, fragment",
    [
        (
            "coord_brainwam.model.flow.lambda_prd=0.5",
            "--set coord_brainwam@0.model.flow.lambda_prd: unknown key 'model.flow.lambda_prd' "
            "(did you mean 'model.flow.lambda_pred'?)",
        ),
        (
            "coord_brainwam.model.flow.lambda_pred=half",
            "stages.coord_brainwam@0.params.model.flow.lambda_pred: expected float, got str 'half'",
        ),
        ("wam.model.expert.width=true", "stages.wam@0.params.model.expert.width: expected int, got bool True"),
        ("wam.model.cab_layers=[0, 1.5]", "stages.wam@0.params.model.cab_layers: expected int, got float 1.5"),
        ("wam.model.flow.lambda_pred=-1", "stages.wam@0.params.model.flow.lambda_pred: model config tiny: "),
        ("wam.model.data.frame_hw=[64, 64]", "'model.data.frame_hw' cannot be set: it is the sample contract"),
        ("wam.model.ego_token=both", "'model.ego_token' cannot be set: the stage's `ego_token` param sets it"),
        ("coord_brainwam.model.fusion=mean", "model.fusion: makes the model 'cab-only', this stage trains 'brainwam'"),
    ],
)
def test_bad_model_fields_are_one_line_naming_stage_and_key(cli, item, fragment):
    line = one_line_error(cli("plan", "ablations", "--set", item))
    assert fragment in line, line


def test_an_exported_model_is_rebuilt_with_its_set_fields(tmp_path):
    import model
    from model.persist import model_config, save_model

    program = load_program("train_wam", "test").program
    cfg = stage_config(program.resolve_params({LAMBDA: 0.5, "model.flow.video_shift": 3.0}, "test"), "wam-only")
    torch.set_num_threads(1)
    save_model(tmp_path, model.build(cfg, seed=0), "tiny", "wam-only")
    assert model_config(tmp_path) == cfg


def test_stage_three_refuses_a_branch_trained_under_other_model_fields():
    import dataclasses

    import model
    from base.errors import UserError
    from model.branches import check_branch_fields

    cfg = stage_config(load_program("train_coord", "test").program.resolve_params({}, "test"), "brainwam")
    wam = model.with_variant(cfg, "wam-only")
    shifted = dataclasses.replace(wam, flow=dataclasses.replace(wam.flow, video_shift=1.0))
    art = "input wam (train_wam:v3, /store/wam)"

    class Net:
        def __init__(self, c):
            self.cfg = c

    check_branch_fields(Net(wam), "wam", art, cfg)  # the same fields: accepted
    half = dataclasses.replace(wam, flow=dataclasses.replace(wam.flow, lambda_pred=0.5))
    check_branch_fields(Net(half), "wam", art, cfg)  # a loss weight shapes no branch computation
    with pytest.raises(UserError) as exc:
        check_branch_fields(Net(shifted), "wam", art, cfg)
    assert str(exc.value) == (
        "input wam (train_wam:v3, /store/wam): its model field flow.video_shift is 1.0, this stage builds 5.0"
    )
    other = dataclasses.replace(wam, expert=dataclasses.replace(wam.expert, width=wam.expert.width * 2))
    with pytest.raises(UserError, match="its model field expert differs$"):
        check_branch_fields(Net(other), "wam", art, cfg)
    # actions measured from another rollout mean other things to the branch's expert
    turned = dataclasses.replace(wam, action_origin="turn")
    with pytest.raises(UserError, match="its model field action_origin is 'turn', this stage builds 'velocity'$"):
        check_branch_fields(Net(turned), "wam", art, cfg)
