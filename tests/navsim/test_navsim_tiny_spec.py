"""The built-in `navsim_tiny` spec, as a user runs it: `brainwam run navsim_tiny --set
navsim_logs.root=ROOT` as a real process, every stage under real torchrun, on a fixture in
NAVSIM's exact on-disk format.  Every stage commits its artifact, the training stages run
on 2 ranks, and the report scores the trained model and every baseline on each scene of
the fixture's test log.  Without the root the run is a one-line exit 2."""

from __future__ import annotations

import json
import math

import pytest

from pipeline.bind import bind
from pipeline.spec import load_spec
from tests.conftest import run_cli_process
from tests.navsim import fixture as F

# 4 logs: the caches' split by log gives 2 train, 1 val, 1 test.  20 frames (10 s) give
# 8 scenes a log (4 frames of history and 8 of future are cut off), which keeps the latent
# cache and the evaluation short; 128 x 72 JPEGs, no LiDAR (nothing reads it).
N_LOGS, FRAMES = 4, 20
SCENES_PER_LOG = FRAMES - 4 - 8
TRAINING = ("train_wam", "train_vla", "train_ego_mlp", "train_coord")
METHODS = {
    ("brainwam", 0),
    ("brainwam", 1),
    ("brainwam", 2),
    ("brainwam", 3),
    ("ego_status_mlp", None),
    ("constant_velocity", None),
    ("human", None),
    ("pdm_closed", None),
}


def _manifest(store, artifact: str) -> dict:
    return json.loads((store / "artifacts" / artifact / "MANIFEST.json").read_text())


@pytest.mark.process
def test_navsim_tiny_runs_every_stage_on_a_navsim_fixture(tmp_path):
    ds = F.write_navsim_dataset(
        tmp_path / "navsim", n_logs=N_LOGS, frames_per_log=FRAMES, image_size=(128, 72), with_lidar=False
    )
    store = tmp_path / "store"
    res = run_cli_process(
        ["run", "navsim_tiny", "--set", f"navsim_logs.root={ds.root}", "--store", store, "--json"], timeout=900
    )
    assert res.rc == 0, res.err[-3000:]

    bound = bind(load_spec("navsim_tiny"))
    stages = res.json()["stages"]
    assert set(stages) == set(bound)
    assert {k: v["status"] for k, v in stages.items()} == {k: "ran" for k in bound}
    manifests = {k: _manifest(store, v["artifact"]) for k, v in stages.items()}
    for name, m in manifests.items():
        assert (m["stage"], m["kind"]) == (name, bound[name].program.output_kind)
    for name in TRAINING:
        assert manifests[name]["metrics"]["world_size"] == 2, name
    assert run_cli_process(["verify", "--store", store]).rc == 0

    art = {k: store / "artifacts" / v["artifact"] for k, v in stages.items()}
    log_set = json.loads((art["navsim_logs"] / "log_set.json").read_text())
    assert sorted(e["log_id"] for e in log_set["logs"]) == sorted(ds.logs)

    # The test split is one whole log of the fixture; the report covers each of its scenes.
    index = json.loads((art["metric_cache"] / "index.json").read_text())
    test_logs = {r["log_id"] for r in index["logs"] if r["split"] == "test"}
    assert len(test_logs) == 1
    (test_log,) = test_logs
    test_tokens = {t for t, s in index["scenes"].items() if s["split"] == "test"}
    assert len(test_tokens) == SCENES_PER_LOG and test_tokens <= set(ds.logs[test_log].tokens)

    report = json.loads((art["eval_async"] / "report.json").read_text())
    assert report["split"] == "test" and report["scenes"] == SCENES_PER_LOG
    assert {(r["method"], r.get("video_steps")) for r in report["rows"]} == METHODS
    for row in report["rows"]:
        assert row["scenes"] == SCENES_PER_LOG and 0.0 <= row["pdms"] <= 1.0, row["method"]
    scenes = json.loads((art["eval_async"] / "scenes.json").read_text())["records"]
    for method, k in METHODS:
        mine = [r for r in scenes if (r["method"], r["video_steps"]) == (method, k)]
        assert {r["token"] for r in mine} == test_tokens and len(mine) == SCENES_PER_LOG, (method, k)
        assert all(r["pdms"] is not None and math.isfinite(r["pdms"]) for r in mine), (method, k)

    # The latency table times each async video-step count and joins its PDMS from the report.
    pdms = {r["video_steps"]: r["pdms"] for r in report["rows"] if r["method"] == "brainwam"}
    table = json.loads((art["bench_latency"] / "latency.json").read_text())["table"]
    timed = {r["video_steps"]: r for r in table if r["schedule"] == "async"}
    assert set(timed) == set(pdms)
    for k, row in timed.items():
        assert row["cached_p50_ms"] > 0 and row["pdms"] == pytest.approx(pdms[k]), k


@pytest.mark.process
def test_navsim_tiny_without_a_root_exits_2_and_commits_nothing(tmp_path):
    store = tmp_path / "store"
    res = run_cli_process(["run", "navsim_tiny", "--store", store])
    assert res.rc == 2, res.err[-2000:]
    assert "navsim_logs" in res.err and "params.root" in res.err
    assert not list(store.glob("artifacts/*/MANIFEST.json"))
