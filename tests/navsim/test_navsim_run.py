"""NAVSIM data through the whole DAG: `brainwam run` of a navsim-shaped spec on a fixture
in the exact NAVSIM format, from import_navsim to an evaluation report; skipped logs are
printed; an all-bad log set exits 2 and commits nothing; the built-in spec plans."""

from __future__ import annotations

import json

import pytest

from artifacts.hashing import sha256_file
from drive.navsim.importer import Importer, Layout
from drive.report.summary import read_report
from tests.navsim import fixture as F

SPEC = """
[pipeline]
name = "navsim-fixture"
seed = 0

[stages.navsim_logs]
program = "import_navsim"
params = {{ root = "{root}", split = "mini" }}
resources = {{ nproc_per_node = 2 }}

[stages.cache_latents]
program = "cache_latents"
inputs = {{ logs = "navsim_logs" }}
params = {{ model = "tiny" }}

[stages.metric_cache]
program = "metric_cache"
inputs = {{ logs = "navsim_logs" }}

[stages.train_wam]
program = "train_wam"
inputs = {{ cache = "cache_latents" }}
params = {{ model = "tiny", steps = 4, batch_size = 4, warmup = 1, save_every = 2, val_every = 2, val_samples = 4 }}

[stages.train_vla]
program = "train_vla"
inputs = {{ cache = "cache_latents" }}
params = {{ model = "tiny", steps = 4, batch_size = 4, warmup = 1, save_every = 2, val_every = 2, val_samples = 4 }}

[stages.train_coord]
program = "train_coord"
inputs = {{ cache = "cache_latents", wam = "train_wam", vla = "train_vla" }}
params = {{ model = "tiny", variant = "brainwam", mode = "frozen", steps = 4, batch_size = 4, warmup = 1, save_every = 2, val_every = 2, val_samples = 4 }}

[stages.eval_async]
program = "eval_async"
inputs = {{ model = "train_coord", metric_cache = "metric_cache", latent_cache = "cache_latents" }}
params = {{ video_steps = [0], plots = 0, batch_size = 4 }}
"""

IMPORT_ONLY = """
[pipeline]
name = "navsim-import"
seed = 0

[stages.navsim_logs]
program = "import_navsim"
params = {{ root = "{root}", split = "mini"{extra} }}
"""


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return F.write_navsim_dataset(
        tmp_path_factory.mktemp("navsim") / "data",
        n_logs=3,
        frames_per_log=24,
        image_size=(128, 72),
        missing_blobs=2,
        with_lidar=False,
    )


@pytest.mark.process
def test_navsim_spec_runs_to_a_report(dataset, tmp_path, cli):
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC.format(root=dataset.root))
    res = cli("run", spec, "--json")
    assert res.rc == 0, res.err[-3000:]
    stages = res.json()["stages"]
    assert {k: v["status"] for k, v in stages.items()} == {k: "ran" for k in stages}
    art = {k: cli.store / "artifacts" / v["artifact"] for k, v in stages.items()}
    log_set = json.loads((art["navsim_logs"] / "log_set.json").read_text())
    assert sorted(e["log_id"] for e in log_set["logs"]) == sorted(dataset.logs)
    # two ranks took disjoint logs; each log's bytes equal a one-process conversion's
    one = Importer(Layout(dataset.root, "mini", dataset.maps_root), tmp_path / "one", 120.0)
    manifest = json.loads((art["navsim_logs"] / "MANIFEST.json").read_text())
    for entry in log_set["logs"]:
        single, _ = one.convert(dataset.log_path(entry["log_id"]), None)
        assert (
            sha256_file(tmp_path / "one" / single["file"])
            == manifest["files"][entry["file"]]["sha256"]
            == sha256_file(art["navsim_logs"] / entry["file"])
        )
    report = read_report(art["eval_async"])
    assert report["scenes"] > 0
    # report rows are keyed by NAVSIM's own current-frame tokens
    tokens = {t for log in dataset.logs.values() for t in log.tokens}
    index = json.loads((art["metric_cache"] / "index.json").read_text())
    assert index["scenes"] and set(index["scenes"]) <= tokens
    # lineage of the report reaches the import
    assert stages["navsim_logs"]["artifact"] in json.dumps(cli("lineage", "eval_async:latest", "--json").json())
    show = cli("show", "navsim_logs:latest", "--json").json()
    metrics = json.dumps(show)
    assert '"images_skipped"' in metrics and '"missing blob": 2' in metrics


def _import_artifacts(cli) -> int:
    listed = cli("artifacts", "--json").json()
    rows = listed if isinstance(listed, list) else listed.get("artifacts", [])
    return sum(1 for a in rows if a.get("stage") == "navsim_logs")


@pytest.mark.process
def test_skipped_logs_are_printed_and_all_bad_exits_2(tmp_path, cli):
    ds = F.write_navsim_dataset(tmp_path / "data", n_logs=2, frames_per_log=16, image_size=(64, 36), with_lidar=False)
    first, second = sorted(ds.logs)
    F.write_evil_log(ds, first)
    spec = tmp_path / "spec.toml"
    spec.write_text(IMPORT_ONLY.format(root=ds.root, extra=""))
    res = cli("run", spec, "--json")
    assert res.rc == 0, res.err[-2000:]
    (rec,) = res.json()["stages"]["navsim_logs"]["skipped"]
    assert rec["item"] == first and "pickle refers to posix.system" in rec["reason"]
    assert _import_artifacts(cli) == 1
    human = cli("run", spec)
    assert first in human.out + human.err and "posix.system" in human.out + human.err

    spec.write_text(IMPORT_ONLY.format(root=ds.root, extra=', max_skipped = "0"'))
    res = cli("run", spec)
    assert res.rc == 2 and "over max_skipped" in res.err

    F.write_evil_log(ds, second)
    spec.write_text(IMPORT_ONLY.format(root=ds.root, extra=", max_logs = 2"))
    res = cli("run", spec)
    assert res.rc == 2 and "all 2 logs were skipped" in res.err
    assert _import_artifacts(cli) == 1  # only the first run's: the failed ones committed nothing


def test_builtin_navsim_spec_plans_on_the_fixture(dataset, tmp_path, cli):
    filt = F.write_scene_filter(tmp_path / "navtest.yaml", list(dataset.logs.values()))
    # planning checks that the pretrained folders exist (not what they hold)
    folders = ("cache_latents.vae_path", "cache_latents.text_encoder_path")
    folders += ("train_wam.pretrained_video", "train_vla.pretrained_vlm")
    pretrained = [arg for key in folders for arg in ("--set", f"{key}={tmp_path}")]
    res = cli(
        "plan",
        "navsim",
        "--set",
        f"navsim_logs.root={dataset.root}",
        "--set",
        "navsim_logs.split=mini",
        "--set",
        f"navsim_logs.scene_filter={filt}",
        *pretrained,
        "--json",
    )
    assert res.rc == 0, res.err
    assert "navsim_logs" in res.out
