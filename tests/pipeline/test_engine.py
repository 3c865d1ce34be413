"""The engine end to end on small real stage programs run under torchrun."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO

pytestmark = pytest.mark.process  # every test here starts processes

SPEC = """
[pipeline]
name = "e"
seed = 1

[stages.a]
program = "t_echo"
params = { value = 2 }

[stages.b]
program = "t_echo"
inputs = { src = "a" }
params = { value = 3 }

[stages.c]
program = "t_echo"
params = { value = 4 }

[stages.r]
program = "t_report"
inputs = { data = "b" }
"""


def statuses(res) -> dict[str, str]:
    assert res.rc in (0, 1, 2), res.err
    return {k: v["status"] for k, v in res.json()["stages"].items()}


def spec(tmp_path, text=SPEC) -> Path:
    path = tmp_path / "e.toml"
    path.write_text(text)
    return path


def flip_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))


def test_run_cache_set_force_only_downstream(tmp_path, cli, plugins):
    path = spec(tmp_path)
    assert statuses(cli("run", path, "--json")) == {"a": "ran", "b": "ran", "c": "ran", "r": "ran"}
    assert set(statuses(cli("run", path, "--json")).values()) == {"cached"}

    # One param changed: exactly that stage and its downstream rerun.
    res = cli("run", path, "--json", "--set", "b.value=30")
    assert statuses(res) == {"a": "cached", "b": "ran", "c": "cached", "r": "ran"}
    assert "params changed: value (3 -> 30)" in res.json()["stages"]["b"]["reason"]
    # Switching back reuses the first artifacts (the store keeps every fingerprint).
    assert set(statuses(cli("run", path, "--json")).values()) == {"cached"}

    # Forcing a stage whose output comes out byte-identical leaves downstream cached.
    res = cli("run", path, "--json", "--force", "a")
    assert statuses(res) == {"a": "ran", "b": "cached", "c": "cached", "r": "cached"}

    res = cli("run", path, "--json", "--only", "c", "--force", "c")
    assert statuses(res) == {"c": "ran"}
    res = cli("run", path, "--json", "--downstream", "b", "--force", "b", "--force", "r")
    assert statuses(res) == {"a": "cached", "b": "ran", "r": "ran"}
    assert "not selected" in res.json()["stages"]["a"]["reason"]

    # Versions count per stage; aliases resolve.
    assert cli("show", "b:v2", "--json").json()["params"]["value"] == 30
    assert cli("show", "b:latest", "--json").json()["version"] == 2
    ledger = list((cli.store / "runs").glob("*.json"))
    assert len(ledger) == 7 and all(json.loads(p.read_text())["finished"] for p in ledger)


def test_code_edits_invalidate_only_importers(tmp_path, cli, plugins):
    path = spec(tmp_path)
    assert cli("run", path, "--json").rc == 0
    (plugins / "unrelated.py").write_text('"""Edited."""\n\nUNUSED = 2\n')
    assert set(statuses(cli("run", path, "--json")).values()) == {"cached"}

    (plugins / "helper.py").write_text((plugins / "helper.py").read_text() + "\n# a comment changes the code version\n")
    plan = cli("plan", path, "--json").json()["stages"]
    assert plan["a"]["action"] == "run" and plan["c"]["action"] == "run"
    assert "code changed: bwtest/helper.py" in plan["a"]["reasons"]
    assert plan["r"]["action"] == "wait"
    # The edit does not change any output, so the report downstream stays cached.
    res = cli("run", path, "--json")
    assert statuses(res) == {"a": "ran", "b": "ran", "c": "ran", "r": "cached"}


def test_failure_skips_dependents_and_rerun_resubmits_only_those(tmp_path, cli, plugins):
    path = spec(tmp_path)
    res = cli("run", path, "--json", "--set", "b.fail=true")
    assert res.rc == 2  # the stage raised a UserError: bad input, one line in the reason
    st = res.json()["stages"]
    assert st["b"]["status"] == "failed" and "told to fail" in st["b"]["reason"]
    assert st["r"]["status"] == "skipped" and "upstream b failed" in st["r"]["reason"]
    assert st["a"]["status"] == "ran" and st["c"]["status"] == "ran"
    res = cli("run", path, "--json")
    assert statuses(res) == {"a": "cached", "b": "ran", "c": "cached", "r": "ran"}
    logs = list((cli.store / "work" / "b").glob("*/logs/attempt-*.log"))
    assert logs, "each attempt keeps its log in the store"


def test_launches_leave_nothing_in_the_temp_dir(tmp_path, cli, plugins, monkeypatch):
    """torchrun's own folders live beside each attempt's log, not in $TMPDIR."""
    tmp = tmp_path / "tmpdir"
    tmp.mkdir()
    monkeypatch.setenv("TMPDIR", str(tmp))
    assert cli("run", spec(tmp_path), "--json").rc == 0
    assert not list(tmp.glob("torchelastic_*"))
    for stage in ("a", "b", "c", "r"):
        (folder,) = (cli.store / "work" / stage).glob("*/logs/attempt-1.torchrun")
        assert folder.is_dir() and any(folder.iterdir()), stage


def test_verify_and_corrupt_inputs(tmp_path, cli, plugins):
    path = spec(tmp_path)
    assert cli("run", path).rc == 0
    assert cli("verify").rc == 0
    a = cli("show", "a:latest", "--json").json()
    target = cli.store / "artifacts" / a["id"] / "value.json"
    flip_byte(target)
    res = cli("verify")
    assert res.rc == 1 and str(target) in res.out and "sha256 mismatch" in res.out
    assert cli("verify", "c:v1").rc == 0

    # A stage refuses a corrupt input and names the file.
    res = cli("run", path, "--json", "--only", "b", "--force", "b")
    st = res.json()["stages"]
    assert st["b"]["status"] == "failed" and str(target) in st["b"]["reason"]
    assert res.rc == 2

    # The stage that made it sees its output is corrupt, reruns and repairs it.
    plan = cli("plan", path, "--json").json()["stages"]
    assert plan["a"]["action"] == "run" and "output missing or corrupt" in plan["a"]["reasons"][0]
    assert statuses(cli("run", path, "--json"))["a"] == "ran"
    assert cli("verify").rc == 0


def test_lineage_lists_every_upstream(tmp_path, cli, plugins):
    path = spec(tmp_path)
    res = cli("run", path)
    assert res.rc == 0
    # The report program declares report.txt as a file to show after the run.
    assert "== r: report.txt ==" in res.err and '"square": 9' in res.err
    graph = cli("lineage", "r:latest", "--json").json()
    refs = {n["ref"]: n for n in graph["artifacts"].values()}
    assert set(refs) == {"r:v1", "b:v1", "a:v1"}
    for node in refs.values():
        assert len(node["digest"]) == 64 and node["code"]["digest"] and node["fingerprint"]
    assert refs["a:v1"]["params"]["value"] == 2 and refs["b:v1"]["params"]["value"] == 3
    assert {(graph["artifacts"][e["from"]]["ref"], e["input"]) for e in graph["edges"]} == {
        ("b:v1", "data"),
        ("a:v1", "src"),
    }
    manifest = cli("show", "r:latest", "--json").json()
    assert manifest["inputs"][0]["digest"] == refs["b:v1"]["digest"]
    assert manifest["environment"]["torch"] and manifest["environment"]["world_size"] == 1
    assert manifest["code"]["files"] and "commit" in manifest["code"]
    dot = cli("lineage", "r:latest", "--dot").out
    assert dot.startswith("digraph") and '-> "' in dot


def test_index_is_rebuilt_from_manifests_and_gc(tmp_path, cli, plugins):
    path = spec(tmp_path)
    assert cli("run", path).rc == 0
    before = cli("artifacts", "--json").json()
    (cli.store / "index.sqlite").unlink()
    assert cli("artifacts", "--json").json() == before
    (cli.store / "artifacts" / ".tmp-abandoned-0000").mkdir()
    res = cli("gc")
    assert ".tmp-abandoned-0000" in res.out
    assert not (cli.store / "artifacts" / ".tmp-abandoned-0000").exists()
    assert cli("artifacts", "--json").json() == before and cli("verify").rc == 0


def test_two_concurrent_runs_share_one_store(tmp_path, plugins):
    path = spec(tmp_path, SPEC.replace("value = 2 }", "value = 2, sleep = 2.0 }"))
    store = tmp_path / "shared"
    cmd = [sys.executable, "-m", "pipeline.cli", "run", str(path), "--store", str(store), "--json"]
    procs = [
        subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, env=os.environ.copy()
        )
        for _ in range(2)
    ]
    outs = [p.communicate(timeout=240) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    runs = [{k: v["status"] for k, v in json.loads(o)["stages"].items()} for o, _ in outs]
    for stage in ("a", "b", "c", "r"):
        # Each stage computed once; the other run found it cached (or waited for it).
        assert sorted(r[stage] for r in runs) == ["cached", "ran"], runs
    listing = subprocess.run(
        [*cmd[:3], "artifacts", "--store", str(store), "--json"], capture_output=True, text=True, cwd=REPO
    )
    versions = [(a["stage"], a["version"]) for a in json.loads(listing.stdout)]
    assert sorted(versions) == [("a", 1), ("b", 1), ("c", 1), ("r", 1)]
    verify = subprocess.run([*cmd[:3], "verify", "--store", str(store)], capture_output=True, text=True, cwd=REPO)
    assert verify.returncode == 0, verify.stdout
    assert not list((store / "locks").glob("stage-*.lock"))


def test_frozen_stage_uses_its_recorded_artifact(tmp_path, cli, plugins):
    path = spec(tmp_path)
    res = cli("run", path, "--json", "--set", "a.frozen=true")
    assert res.rc == 2 and "frozen, but the store has no artifact" in res.err
    assert cli("run", path).rc == 0
    first = cli("show", "a:latest", "--json").json()["id"]
    res = cli("run", path, "--json", "--set", "a.frozen=true", "--set", "a.value=99")
    st = res.json()["stages"]
    assert st["a"] == {
        "status": "cached",
        "artifact": first,
        "wall_s": None,
        "reason": "frozen: using the recorded artifact",
        "resumed_from_step": None,
    }
    assert st["b"]["status"] == "cached"


def test_gc_keeps_referenced_and_newest_checkpoints(tmp_path, cli):
    path = tmp_path / "g.toml"
    # keep_last 4 retires none of the 4 checkpoints while the stage runs, so each is
    # registered (by the watcher while it runs, or by its final sweep) whatever the timing.
    path.write_text('[stages.train]\nprogram = "smoke_train"\nparams = { steps = 8, save_every = 2, keep_last = 4 }\n')
    assert cli("run", path).rc == 0
    ckpts = [a for a in cli("artifacts", "--json").json() if a["stage"] == "train.ckpt"]
    assert len(ckpts) == 4  # every committed checkpoint was registered
    res = cli("gc", "--keep", "2")
    assert "train.ckpt:v1 (step 2)" in res.out and "train.ckpt:v2 (step 4)" in res.out
    left = [a["version"] for a in cli("artifacts", "--json").json() if a["stage"] == "train.ckpt"]
    assert left == [3, 4]
    assert not (cli.store / "work" / "train").exists() or not any((cli.store / "work" / "train").iterdir())
    assert cli("verify").rc == 0
    assert set(statuses(cli("run", path, "--json")).values()) == {"cached"}


def test_a_relative_store_gives_stages_absolute_paths(tmp_path, cli, plugins, monkeypatch):
    # A rank started from another folder (a Slurm step, a rerun by hand) reads its
    # context.json; the paths there must not depend on where `brainwam run` was typed.
    path = spec(tmp_path)
    monkeypatch.chdir(tmp_path)
    assert statuses(cli("run", path, "--json", "--store", "rel-store")) == dict.fromkeys("abcr", "ran")
    (context,) = (tmp_path / "rel-store" / "work" / "b").glob("*/context.json")
    ctx = json.loads(context.read_text())
    monkeypatch.chdir(REPO)
    named = [ctx["out_dir"], ctx["checkpoint_dir"], *(i["path"] for i in ctx["inputs"].values())]
    assert named and all(Path(p).is_absolute() for p in named), named
    assert Path(ctx["inputs"]["src"]["path"]).is_dir()
