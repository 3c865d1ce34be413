"""The eval stages through the engine: eval on 2 ranks -> compare, with lineage.

The world, caches and model are the session's, committed by copy programs so that the
engine, torchrun and the artifact store are real while nothing is rebuilt. Checks that a
2-rank evaluation equals a 1-rank one, that the stages print their tables, and that the
report's lineage reaches the model, the metric cache and the latent cache.
"""

from __future__ import annotations

import json
import math

import pytest

from drive.report.summary import read_report

pytestmark = pytest.mark.process  # every test here starts processes

SPEC = """
[pipeline]
name = "evaltest"
seed = 0

[stages.latents]
program = "t_copy_latents"
params = {{ src = "{latent}" }}

[stages.metric]
program = "t_copy_metric"
params = {{ src = "{metric}" }}

[stages.model]
program = "t_copy_model"
params = {{ src = "{model}" }}

[stages.eval]
program = "eval_async"
inputs = {{ model = "model", metric_cache = "metric", latent_cache = "latents" }}
params = {{ video_steps = [0, 2], plots = 0, batch_size = 2 }}
resources = {{ nproc_per_node = 2 }}

[stages.eval_warm]
program = "eval_async"
inputs = {{ model = "model", metric_cache = "metric", latent_cache = "latents" }}
params = {{ video_steps = [2], plots = 0, batch_size = 2, warm_start_steps = 1 }}
resources = {{ nproc_per_node = 2 }}

[stages.compare]
program = "compare_reports"
inputs = {{ brainwam = "eval" }}
"""

PROGRAMS = ",".join(
    ["eval_async=stages.eval_async", "compare_reports=stages.compare_reports"]
    + [f"t_copy_{n}=tests.eval.plugins.copy_{n}" for n in ("latents", "metric", "model")]
)


def test_pipeline_runs_eval_on_two_ranks_with_lineage(eval_data, tmp_path, cli, capsys, monkeypatch):
    import stages.eval_async as ev
    from tests.conftest import REPO
    from tests.eval.conftest import artifact, make_ctx

    monkeypatch.setenv("BRAINWAM_PROGRAMS", PROGRAMS)
    monkeypatch.setenv("PYTHONPATH", str(REPO))
    monkeypatch.setenv("BRAINWAM_LOCAL_SLOTS", "3")
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC.format(latent=eval_data.latent, metric=eval_data.metric, model=eval_data.model))
    res = cli("run", spec, "--json")
    assert res.rc == 0, res.err[-3000:]
    stages = res.json()["stages"]
    assert {k: v["status"] for k, v in stages.items()} == {k: "ran" for k in stages}
    path = {k: cli.store / "artifacts" / v["artifact"] for k, v in stages.items()}
    report = read_report(path["eval"])
    summary = json.loads((path["eval"] / "run" / "summary.json").read_text())
    assert summary["world_size"] == 2 and report["scenes"] == 8 and "world_size" not in report
    assert report["inputs"]["model"]["id"] == stages["model"]["artifact"]

    lineage = json.dumps(cli("lineage", "eval:latest", "--json").json())
    for upstream in ("model", "metric", "latents"):
        assert stages[upstream]["artifact"] in lineage

    # The same evaluation in one process gives the same rows.
    art = {
        k: artifact(k, kind, path[s])
        for k, kind, s in (
            ("model", "model", "model"),
            ("metric_cache", "metric-cache", "metric"),
            ("latent_cache", "latent-cache", "latents"),
        )
    }
    ev.main(make_ctx(ev.PROGRAM, {"video_steps": [0, 2], "plots": 0, "batch_size": 2}, art, tmp_path / "single"))
    capsys.readouterr()
    one = read_report(tmp_path / "single")
    assert [(r["method"], r["video_steps"]) for r in one["rows"]] == [
        (r["method"], r["video_steps"]) for r in report["rows"]
    ]
    for a, b in zip(report["rows"], one["rows"]):
        for key in ("pdms", "epdms", "nc", "v2_ec", "ep"):
            assert (math.isnan(a[key]) and math.isnan(b[key])) or a[key] == pytest.approx(b[key], abs=1e-6), key

    # Warm starts plan in waves with a collective after each; 2 ranks equal 1 process.
    warm = read_report(path["eval_warm"])
    assert warm["warm_start_steps"] == 1 and report["warm_start_steps"] == 0
    ev.main(
        make_ctx(
            ev.PROGRAM,
            {"video_steps": [2], "plots": 0, "batch_size": 2, "warm_start_steps": 1},
            art,
            tmp_path / "single_warm",
        )
    )
    capsys.readouterr()
    for a, b in zip(warm["rows"], read_report(tmp_path / "single_warm")["rows"]):
        for key in ("pdms", "epdms", "v2_ec"):
            assert (math.isnan(a[key]) and math.isnan(b[key])) or a[key] == pytest.approx(b[key], abs=1e-6), key

    def brainwam_scenes(folder, k):
        rows = json.loads((folder / "scenes.json").read_text())
        rows = rows["records"]
        return [
            (r["token"], r["progress_m"], r["ep"], r["pdms"])
            for r in rows
            if r["method"] == "brainwam" and r["video_steps"] == k
        ]

    k_warm = next(r for r in warm["rows"] if r["method"] == "brainwam")["video_steps"]
    cold, warmed = brainwam_scenes(path["eval"], k_warm), brainwam_scenes(path["eval_warm"], k_warm)
    assert len(cold) == len(warmed) > 0 and cold != warmed  # the plans changed

    comp = json.loads((path["compare"] / "comparison.json").read_text())
    k2 = next(r for r in report["rows"] if r["method"] == "brainwam" and r["video_steps"] == 2)
    assert comp["rows"][0]["pdms"] == pytest.approx(k2["pdms"])
    # The tables are printed into the stage logs.
    text = "".join(p.read_text() for s in ("eval", "compare") for p in (cli.store / "work" / s).rglob("attempt-*.log"))
    assert "## NAVSIM v1 (PDMS)" in text and "| BrainWAM (stage 3 frozen) | 89.5 |" in text
