"""The built-in `ablations` spec: the paper's rows, shared upstream artifacts, one table."""

from __future__ import annotations

import pytest

from pipeline.program import registered_programs
from pipeline.spec import load_spec
from stages.compare_reports import ROWS

ROW_VARIANTS = {
    "vla_only": "vla-only",
    "wam_only": "wam-only",
    "tri_mot": "tri-mot",
    "brainwam": "brainwam",
    "cab_only": "cab-only",
    "cif_only": "cif-only",
    "full_finetune": "brainwam",
    "ego_both": "brainwam",
}


@pytest.fixture(scope="module")
def spec():
    return load_spec("ablations")


def upstream(spec, stage: str, name: str) -> str:
    return spec.stages[stage].inputs[name]


def test_every_paper_row_is_evaluated_and_compared(spec):
    table = spec.stages["ablation_table"]
    assert table.program == "compare_reports"
    assert set(table.inputs) == set(ROW_VARIANTS) and set(table.inputs) <= set(ROWS)
    for row, variant in ROW_VARIANTS.items():
        ev = spec.stages[table.inputs[row]]
        assert ev.program == "eval_async" and ev.params["video_steps"] == [table.params["video_steps"]]
        trained = spec.stages[ev.inputs["model"]]
        assert trained.params["variant"] == variant
    full = spec.stages[spec.stages[table.inputs["full_finetune"]].inputs["model"]]
    frozen = spec.stages[spec.stages[table.inputs["brainwam"]].inputs["model"]]
    assert (full.params["mode"], frozen.params["mode"]) == ("full", "frozen")


def test_every_variant_shares_one_of_each_upstream_artifact(spec):
    evals = [n for n, s in spec.stages.items() if s.program == "eval_async"]
    assert {upstream(spec, e, "metric_cache") for e in evals} == {"metric_cache"}
    assert {upstream(spec, e, "latent_cache") for e in evals} == {"latents"}
    coords = [n for n, s in spec.stages.items() if s.program == "train_coord"]
    assert len(coords) == 6
    for c in coords:
        wam = "wam_ego_both" if c == "coord_ego_both" else "wam"
        assert (upstream(spec, c, "wam"), upstream(spec, c, "vla"), upstream(spec, c, "cache")) == (
            wam,
            "vla",
            "latents",
        )
    assert [n for n, s in spec.stages.items() if s.program in ("train_wam", "train_vla")] == [
        "wam",
        "vla",
        "wam_ego_both",
    ]
    assert [n for n, s in spec.stages.items() if s.program == "cache_latents"] == ["latents"]


def test_the_ego_token_row_differs_from_brainwam_in_the_ego_token_alone(spec):
    """One extra stage 1 (the WAM expert's inputs differ), one stage 3, one eval; the rest shared."""
    ego, base = spec.stages["coord_ego_both"], spec.stages["coord_brainwam"]
    wam_ego, wam = spec.stages["wam_ego_both"], spec.stages["wam"]
    assert ego.params.pop("ego_token") == "both" and wam_ego.params.pop("ego_token") == "both"
    assert ego.params == base.params and wam_ego.params == wam.params
    assert wam_ego.inputs == wam.inputs and ego.inputs["vla"] == base.inputs["vla"] == "vla"
    others = [
        s
        for n, s in spec.stages.items()
        if s.program in ("train_wam", "train_coord") and n not in ("wam_ego_both", "coord_ego_both")
    ]
    assert all("ego_token" not in s.params for s in others)  # the paper's placement, the default
    assert spec.stages["ablation_table"].inputs["ego_both"] == "eval_ego_both"


def test_the_spec_binds_to_the_registered_programs(spec, monkeypatch):
    from pipeline.bind import bind

    monkeypatch.setenv("BRAINWAM_PROGRAMS", "eval_async=stages.eval_async,compare_reports=stages.compare_reports")
    import importlib.util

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
