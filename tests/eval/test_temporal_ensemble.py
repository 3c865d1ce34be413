"""eval_async's temporal ensemble: a plan blended with its previous frame's, moved into its
frame (tasks/planning.py: `blend_plans`, `ensemble_previous`; the stage's param)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

import stages.eval_async as ev
from base.errors import UserError
from base.ranks import Ranks
from drive.report.score import EvalScene
from tasks import evaluation
from tasks.planning import blend_plans, ensemble_previous
from tests.eval.conftest import eval_inputs, make_ctx


def straight(step: float, y: float = 0.0) -> np.ndarray:
    """Eight waypoints `step` metres apart along x, at lateral offset y, heading 0."""
    return np.stack([step * np.arange(1, 9), np.full(8, y), np.zeros(8)], axis=-1)


SCENES = [EvalScene("a0", "a", 0.0), EvalScene("a1", "a", 0.5, "a0"), EvalScene("b0", "b", 0.0)]
# Each scene's previous ego pose in its own frame: 2 m behind (a1 came from a0).
POSES = np.array([[-2.0, 0.0, 0.0], [-2.0, 0.0, 0.0], [-2.0, 0.0, 0.0]])


def test_a_plan_that_continues_the_previous_one_is_unchanged_at_any_weight():
    plans = np.stack([straight(2.0), straight(2.0), straight(3.0)])[:, None]  # [N, K=1, H, 3]
    for w in (0.25, 0.5, 0.9):
        assert np.allclose(ensemble_previous(plans, SCENES, POSES, w), plans, atol=1e-12)


def test_the_blend_weights_the_previous_plan_and_leaves_first_frames_alone():
    plans = np.stack([straight(2.0), straight(2.0, y=1.0), straight(3.0, y=5.0)])[:, None]
    out = ensemble_previous(plans, SCENES, POSES, 0.25)
    assert np.array_equal(out[0], plans[0]) and np.array_equal(out[2], plans[2])  # no previous frame
    assert np.allclose(out[1, 0, :, 1], 0.75) and np.allclose(out[1, 0, :, 0], plans[1, 0, :, 0])
    assert np.array_equal(ensemble_previous(plans, SCENES, POSES, 0.0), plans)
    # every video-step count is blended with the previous frame's plan at the same count
    two = np.concatenate([plans, plans + [0.0, 2.0, 0.0]], axis=1)
    out2 = ensemble_previous(two, SCENES, POSES, 0.5)
    assert np.allclose(out2[1, 0, :, 1], 0.5) and np.allclose(out2[1, 1, :, 1], 2.5)


def test_headings_blend_as_directions_across_the_wrap():
    a, b = straight(1.0), straight(1.0)
    a[:, 2], b[:, 2] = math.pi - 0.1, -math.pi + 0.1
    h = blend_plans(a, b, 0.5)[:, 2]
    assert np.allclose(np.abs(h), math.pi)  # not 0, the arithmetic mean
    # a quarter of the way along the 0.2 rad between them, measured as directions
    turn = math.atan2(0.25 * math.sin(0.2), 0.75 + 0.25 * math.cos(0.2))
    assert np.allclose(blend_plans(a, b, 0.25)[:, 2], math.pi - 0.1 + turn, atol=1e-12)


def test_the_stage_blends_every_plan_with_its_previous_frames_and_records_the_weight(eval_data, tmp_path):
    ranks = Ranks(1)
    params = {"video_steps": [0], "plots": 0, "noise": "zero"}
    plans = {}
    for w in (0.0, 0.5):
        ctx = make_ctx(ev.PROGRAM, {**params, "temporal_ensemble": w}, eval_inputs(eval_data), tmp_path / f"p{w}")
        run = evaluation.open_inputs(ctx, ranks)
        plans[w], _ = evaluation.plan_methods(run, ctx, ranks, [0], lambda done, total: None)
    index = {s.token: i for i, s in enumerate(run.scenes)}
    firsts = [i for i, s in enumerate(run.scenes) if s.previous is None]
    later = [i for i, s in enumerate(run.scenes) if s.previous is not None]
    assert firsts and later
    assert np.array_equal(plans[0.5][firsts], plans[0.0][firsts])
    poses = run.latent.gather(torch.tensor(run.rows), ("ego_history",))["ego_history"][:, -1]
    assert np.allclose(plans[0.5], ensemble_previous(plans[0.0], run.scenes, poses.double().numpy(), 0.5))
    assert not np.allclose(plans[0.5][later], plans[0.0][later])
    assert all(run.scenes[i].previous in index for i in later)

    out = tmp_path / "report"
    ev.main(make_ctx(ev.PROGRAM, {**params, "temporal_ensemble": 0.5}, eval_inputs(eval_data), out))
    assert json.loads((out / "report.json").read_text())["temporal_ensemble"] == 0.5


@pytest.mark.parametrize("bad", [-0.1, 1.0, 2])
def test_a_weight_outside_0_1_is_refused(eval_data, tmp_path, bad):
    with pytest.raises(UserError, match=r"temporal_ensemble: must be a number in \[0, 1\)"):
        ev.main(make_ctx(ev.PROGRAM, {"temporal_ensemble": bad}, eval_inputs(eval_data), tmp_path / "x"))
