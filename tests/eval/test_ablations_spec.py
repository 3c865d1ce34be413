"""The built-in `ablations` spec: the paper's rows with three seeds each, shared upstream
artifacts computed once, seeds paired stage to stage, one table over every seed."""

from __future__ import annotations

import importlib.util

import pytest

from drive.report.compare import ROWS
from pipeline.program import registered_programs
from pipeline.spec import load_spec

SEEDS = (0, 1, 2)
# Table row -> (eval stage, variant of the model it evaluates).
ROW_EVALS = {
    "vla_only": ("eval_vla_only", "vla-only"),
    "wam_only": ("eval_wam_only", "wam-only"),
    "tri_mot": ("eval_tri_mot", "tri-mot"),
    "brainwam": ("eval_brainwam", "brainwam"),
    "cab_only": ("eval_cab_only", "cab-only"),
    "cif_only": ("eval_cif_only", "cif-only"),
    "full_finetune": ("eval_full_finetune", "brainwam"),
    "ego_both": ("eval_ego_both", "brainwam"),
    "other_1": ("eval_lambda_half", "brainwam"),  # BrainWAM over a WAM branch with λ = 0.5
}
SHARED = ("world", "latents", "metric_cache")


@pytest.fixture(scope="module")
def spec():
    return load_spec("ablations")


def test_every_paper_row_is_evaluated_and_compared_with_three_seeds(spec):
    table = spec.stages["ablation_table"]
    assert table.program == "compare_reports"
    expected = {f"{row}@{s}": f"{ev}@{s}" for row, (ev, _) in ROW_EVALS.items() for s in SEEDS}
    expected |= {f"ego_mlp@{s}": f"eval_vla_only@{s}" for s in SEEDS}
    assert table.inputs == expected
    assert {name.partition("@")[0] for name in table.inputs} <= set(ROWS)
    for row, (ev, variant) in ROW_EVALS.items():
        assert spec.groups[ev] == [f"{ev}@{s}" for s in SEEDS]
        for s in SEEDS:
            e = spec.stages[f"{ev}@{s}"]
            assert e.program == "eval_async" and e.params["video_steps"] == [table.params["video_steps"]]
            trained = spec.stages[e.inputs["model"]]
            assert trained.params["variant"] == variant, (row, s)
            assert spec.seed_of(e.name) == s and spec.seed_of(trained.name) == s
    for s in SEEDS:
        full = spec.stages[spec.stages[f"eval_full_finetune@{s}"].inputs["model"]]
        frozen = spec.stages[spec.stages[f"eval_brainwam@{s}"].inputs["model"]]
        assert (full.params["mode"], frozen.params["mode"]) == ("full", "frozen")
        ego = spec.stages[spec.stages[f"eval_vla_only@{s}"].inputs["ego_mlp"]]
        assert (ego.name, ego.program, spec.seed_of(ego.name)) == (f"ego_mlp@{s}", "train_ego_mlp", s)
        assert ego.inputs == {"cache": "latents", "metric_cache": "metric_cache"}
    assert spec.stages["ablation_table"].seed is None


def test_the_world_and_caches_are_shared_and_every_seed_pairs_its_own_checkpoints(spec):
    for name in SHARED:
        assert name in spec.stages and spec.stages[name].seed is None and spec.seed_of(name) == spec.seed
    assert [n for n, s in spec.stages.items() if s.program == "cache_latents"] == ["latents"]
    assert [n for n, s in spec.stages.items() if s.program == "metric_cache"] == ["metric_cache"]
    evals = [n for n, s in spec.stages.items() if s.program == "eval_async"]
    assert len(evals) == 9 * len(SEEDS)
    assert {spec.stages[e].inputs["metric_cache"] for e in evals} == {"metric_cache"}
    assert {spec.stages[e].inputs["latent_cache"] for e in evals} == {"latents"}
    # every trained stage chose its export on val scenes, so every row is scored on test ones
    assert {spec.stages[e].params["split"] for e in evals} == {"test"}
    coords = [n for n, s in spec.stages.items() if s.program == "train_coord"]
    assert len(coords) == 7 * len(SEEDS)
    for c in coords:
        s = spec.seed_of(c)
        wam = {"coord_ego_both": "wam_ego_both", "coord_lambda_half": "wam_lambda_half"}.get(
            spec.stages[c].table, "wam"
        )
        assert spec.stages[c].inputs == {
            "cache": "latents",
            "wam": f"{wam}@{s}",
            "vla": f"vla@{s}",
            "metric_cache": "metric_cache",
        }, c
    branches = [n for n, s in spec.stages.items() if s.program in ("train_wam", "train_vla")]
    assert branches == [f"{g}@{s}" for g in ("wam", "vla", "wam_ego_both", "wam_lambda_half") for s in SEEDS]
    # Apart from its seed, every expansion of a trained stage is the same stage.
    for group in ("wam", "vla", "wam_ego_both", "ego_mlp", "coord_brainwam", "coord_tri_mot"):
        members = [spec.stages[n] for n in spec.groups[group]]
        assert [m.seed for m in members] == list(SEEDS)
        assert all(m.params == members[0].params and m.program == members[0].program for m in members)


def test_the_ego_token_row_differs_from_brainwam_in_the_ego_token_alone(spec):
    """One extra stage 1 per seed (the WAM expert's inputs differ), one stage 3, one eval; the rest shared."""
    for s in SEEDS:
        ego, base = spec.stages[f"coord_ego_both@{s}"], spec.stages[f"coord_brainwam@{s}"]
        wam_ego, wam = spec.stages[f"wam_ego_both@{s}"], spec.stages[f"wam@{s}"]
        ego_params, wam_ego_params = dict(ego.params), dict(wam_ego.params)
        assert ego_params.pop("ego_token") == "both" and wam_ego_params.pop("ego_token") == "both"
        assert ego_params == base.params and wam_ego_params == wam.params
        assert wam_ego.inputs == wam.inputs and ego.inputs["vla"] == base.inputs["vla"] == f"vla@{s}"
    others = [
        st
        for st in spec.stages.values()
        if st.program in ("train_wam", "train_coord") and st.table not in ("wam_ego_both", "coord_ego_both")
    ]
    assert others and all("ego_token" not in st.params for st in others)  # the paper's placement, the default


def test_the_lambda_row_differs_from_brainwam_in_its_wam_branch_lambda_alone(spec):
    """λ = 0.5 is a model config field the spec sets (no code): one stage 1 per seed with
    it, one stage 3 and one eval over that branch; the VLA branch and the rest shared."""
    from pipeline.bind import bind
    from tasks.params import stage_config

    bound = bind(spec)
    for s in SEEDS:
        lam, wam = spec.stages[f"wam_lambda_half@{s}"], spec.stages[f"wam@{s}"]
        lam_params = dict(lam.params)
        assert lam_params.pop("model.flow.lambda_pred") == 0.5 and lam_params == wam.params
        assert lam.inputs == wam.inputs
        coord, base = spec.stages[f"coord_lambda_half@{s}"], spec.stages[f"coord_brainwam@{s}"]
        assert coord.params == base.params and coord.inputs == {**base.inputs, "wam": f"wam_lambda_half@{s}"}
        assert stage_config(bound[lam.name].params, "wam-only").flow.lambda_pred == 0.5
        assert stage_config(bound[wam.name].params, "wam-only").flow.lambda_pred == 1.0
    others = [n for n, b in bound.items() if not n.startswith("wam_lambda_half@")]
    assert all(k != "model.flow.lambda_pred" for n in others for k in bound[n].params)


def test_the_spec_binds_and_plans_with_one_shared_upstream(spec, cli):
    from pipeline.bind import bind

    programs = registered_programs()
    missing = sorted(
        p
        for p in {s.program for s in spec.stages.values()}
        if p not in programs or importlib.util.find_spec(programs[p]) is None
    )
    if missing:
        pytest.skip(f"programs not registered yet: {missing}")
    bound = bind(spec)
    assert bound["ablation_table"].program.output_kind == "comparison"
    assert len(bound["ablation_table"].upstream) == 10 * len(SEEDS)
    res = cli("plan", "ablations", "--json")
    assert res.rc == 0, res.err
    planned = res.json()["stages"]
    assert set(planned) == set(spec.stages)
    assert planned["world"]["action"] == "run"
    assert all(planned[n]["action"] == "wait" for n in planned if n != "world")
    # `--set` on a matrix stage reaches every seed; on one expansion, that seed only.
    res = cli("plan", "ablations", "--json", "--set", "wam.steps=50", "--set", "wam@2.steps=60")
    assert [res.json()["stages"][f"wam@{s}"]["params"]["steps"] for s in SEEDS] == [50, 50, 60]


# What val chose for `tiny` and the ablation rows must share: the budget, the optimiser's
# schedule, the batch, the actions' origin, and the sampling of val scores and of plans.
RECIPE = (
    "steps",
    "lr",
    "warmup",
    "batch_size",
    "val_every",
    "val_samples",
    "score_noise",
    "noise",
    "model.action_origin",
)


def test_every_row_trains_and_plans_with_the_recipe_val_chose_for_tiny(spec):
    tiny = load_spec("tiny").stages
    by_program = {st.program: st for st in tiny.values()}
    checked = set()
    for name, st in spec.stages.items():
        ref = by_program.get(st.program)
        if ref is None or st.program in ("world_generate", "cache_latents", "metric_cache"):
            continue
        for key in RECIPE:
            if key in ref.params or key in st.params:
                assert st.params.get(key) == ref.params.get(key), f"{name}.{key}"
        checked.add(st.program)
    assert checked == {"train_wam", "train_vla", "train_ego_mlp", "train_coord", "eval_async"}
