"""ops/heldout_spec.py: the `tiny` spec with a second held-out world appended binds, keeps
the spec's own stages as they are, and points the new evaluation at the spec's weights."""

from __future__ import annotations

import pytest

from base.errors import SpecError
from ops import heldout_spec
from pipeline.bind import bind
from pipeline.spec import load_spec, parse_spec

NEW = ("world_heldout", "cache_heldout", "metric_heldout")


def test_the_heldout_spec_binds_and_keeps_the_spec_s_own_stages(capsys):
    assert heldout_spec.main(["--seed", "3", "--ensemble", "0.0,0.5"]) == 0
    spec = parse_spec("heldout", capsys.readouterr().out)
    tiny = load_spec("tiny")
    assert spec.name == "tiny-heldout"
    for name, stage in tiny.stages.items():  # unchanged, so their fingerprints match a tiny run's
        assert spec.stages[name] == stage
    bound = bind(spec)
    assert {s: spec.seed_of(s) for s in NEW} == dict.fromkeys(NEW, 3) and spec.seed_of("train_coord") == 0
    assert bound["world_heldout"].params["logs"] == bound["world_generate"].params["logs"]
    assert bound["cache_heldout"].params["model"] == bound["cache_latents"].params["model"]
    for new, own in (("world_heldout", "world_generate"), ("cache_heldout", "cache_latents")):
        assert spec.stages[new].resources == tiny.stages[own].resources  # as the spec runs its own
    assert spec.stages["metric_heldout"].resources == tiny.stages["metric_cache"].resources
    evals = sorted(s for s in bound if s.startswith("eval_heldout@"))
    assert [bound[s].params["temporal_ensemble"] for s in evals] == [0.0, 0.5]
    for s in evals:
        assert bound[s].params["split"] == "all" and bound[s].params["noise"] == bound["eval_async"].params["noise"]
        assert spec.stages[s].resources == tiny.stages["eval_async"].resources
        assert spec.stages[s].inputs == {
            "model": "train_coord",
            "metric_cache": "metric_heldout",
            "latent_cache": "cache_heldout",
            "ego_mlp": "train_ego_mlp",
        }


def test_the_spec_s_own_world_seed_and_a_spec_without_the_stages_are_refused(tmp_path):
    with pytest.raises(SpecError, match="--seed 0: the spec's own world has that seed"):
        heldout_spec.heldout_spec("tiny", 0, [0.0])
    with pytest.raises(SpecError, match="smoke: no stage 'world_generate'"):
        heldout_spec.heldout_spec("smoke", 1, [0.0])
