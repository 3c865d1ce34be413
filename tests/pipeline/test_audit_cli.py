"""Auditing a real run: the `smoke` spec run twice, the second time with one param
changed and torch's CPU kernels capped at their plainest (`ATEN_CPU_CAPABILITY`), then
`lineage --downstream`, `artifacts --derived-from` and `diff` over it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.entry import VECTOR_FLAGS
from tests.conftest import run_cli_process

pytestmark = pytest.mark.process

# Kept small: one rank, few steps (the audit needs versions, not a trained model).
SMALL = ["--set", "train.resources.nproc_per_node=1", "--set", "train.save_every=3"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    store = tmp_path_factory.mktemp("audit") / "store"
    out = {"store": store}
    for name, steps, env in (("first", 6, None), ("second", 3, {"ATEN_CPU_CAPABILITY": "default"})):
        res = run_cli_process(
            ["run", "smoke", "--store", store, "--quiet", "--json", *SMALL, "--set", f"train.steps={steps}"], env=env
        )
        assert res.rc == 0, res.err
        out[name] = {k: v["artifact"] for k, v in res.json()["stages"].items()}
    assert out["first"]["data"] == out["second"]["data"]  # cached: only train and report reran
    return out


def test_downstream_of_the_raw_dataset_lists_every_derived_artifact(runs, cli):
    s = runs["store"]
    listing = cli("artifacts", "--json", "--store", s).json()
    data = next(a for a in listing if a["stage"] == "data")
    assert data["id"] == runs["first"]["data"]
    res = cli("lineage", "data:v1", "--downstream", "--json", "--store", s)
    assert res.rc == 0, res.err
    graph = res.json()
    nodes = graph["artifacts"]
    # Everything else in the store was derived from the dataset: both runs' train and
    # report, and every checkpoint the trainer registered (2 + 1).
    assert set(nodes) == {a["id"] for a in listing} - {data["id"]}
    refs = {n["ref"]: n for n in nodes.values()}
    assert set(refs) == {
        "train:v1",
        "train:v2",
        "report:v1",
        "report:v2",
        "train.ckpt:v1",
        "train.ckpt:v2",
        "train.ckpt:v3",
    }
    assert {n["check"] for n in nodes.values()} == {"ok"}
    assert [refs[r]["status"] for r in ("train:v1", "train:v2", "report:v1", "report:v2")] == [
        "superseded",
        "current",
        "superseded",
        "current",
    ]
    assert refs["report:v2"]["id"] == runs["second"]["report"] and refs["train:v1"]["id"] == runs["first"]["train"]
    assert {(e["input"], e["to"]) for e in graph["edges"] if e["from"] == data["id"]} >= {
        ("dataset", runs["first"]["train"]),
        ("data", runs["second"]["report"]),
    }
    # The raw file digests that let an auditor find which dataset held a file.
    up = cli("lineage", "report:v2", "--json", "--store", s).json()
    assert "data.safetensors" in up["artifacts"][data["id"]]["files"]


def test_artifacts_derived_from_filters_the_listing(runs, cli):
    s = runs["store"]
    res = cli("artifacts", "--derived-from", "train:v1", "--json", "--store", s)
    assert res.rc == 0, res.err
    assert [a["id"] for a in res.json()] == [runs["first"]["report"]]
    res = cli("artifacts", "--derived-from", "train:v2", "--store", s)
    assert res.rc == 0 and res.out.splitlines()[0].split()[:2] == [runs["second"]["report"], "report:v2"]
    assert len(res.out.splitlines()) == 1
    res = cli("artifacts", "--derived-from", "report:v1", "--json", "--store", s)
    assert res.rc == 0 and res.json() == []


def test_diff_names_the_changed_param_through_the_input_chain(runs, cli):
    s = runs["store"]
    res = cli("diff", "report:v1", "report:v2", "--json", "--store", s)
    assert res.rc == 0, res.err
    d = res.json()
    assert (d["a"]["id"], d["b"]["id"], d["same"]) == (runs["first"]["report"], runs["second"]["report"], False)
    ch = d["changes"]
    # Each stage ran on the machine's own kernels, then on the capped ones.
    native = subprocess.run(
        [sys.executable, "-c", "import torch; print(torch.backends.cpu.get_cpu_capability())"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    kernels = {"kernel_caps": {"old": "", "new": "ATEN_CPU_CAPABILITY=default"}}
    if native != "DEFAULT":
        kernels["cpu_capability"] = {"old": native, "new": "DEFAULT"}
    assert ch["params"] == {} and ch["environment"] == kernels
    assert list(ch["inputs"]) == ["model"]  # data is the same artifact on both sides
    model = ch["inputs"]["model"]
    assert (model["a"]["ref"], model["b"]["ref"]) == ("train:v1", "train:v2")
    assert model["changes"]["params"] == {"steps": {"old": 6, "new": 3}}
    assert model["changes"]["inputs"] == {} and model["changes"]["environment"] == kernels
    # And the CPU each ran on, by the name and vector flags /proc/cpuinfo gives it.
    info = Path("/proc/cpuinfo").read_text().splitlines()
    cpu = next(line for line in info if line.startswith("model name")).split(":", 1)[1].strip()
    flags = next(line for line in info if line.startswith("flags")).split(":", 1)[1].split()
    env = cli("show", "train:v1", "--json", "--store", s).json()["environment"]
    assert env["cpu"].startswith(f"{cpu} (family ") and env["cpu_capability"] == native
    assert env["cpu_vector"] == " ".join(f for f in VECTOR_FLAGS if f in flags)
    # Both runs used the same sources (a file edited while the fixture ran would show here).
    assert ch["code"] == {} and model["changes"]["code"] == {}, model["changes"]["code"]
    named = [(r["path"], r["section"], r["key"], r["old"], r["new"]) for r in d["rows"] if r["section"] != "fields"]

    def capped(path):
        return [(path, "environment", key, kernels[key]["old"], kernels[key]["new"]) for key in sorted(kernels)]

    assert named == [
        *capped([]),
        ([], "input", "model", "train:v1", "train:v2"),
        (["model"], "params", "steps", 6, 3),
        *capped(["model"]),
    ]
    text = cli("diff", "train:v1", "train:v2", "--store", s)
    assert text.rc == 0
    assert [line.split() for line in text.out.splitlines() if " params " in line] == [
        [".", "params", "steps", "6", "3"]
    ]
