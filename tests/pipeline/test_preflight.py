"""`plan` and `run` check the paths a run needs before any stage starts: a missing
dataset root, scene filter, maps folder or pretrained folder is one line, exit 2, and
nothing is started (the unit tests here fail on any process start) or written to the
store.  Stages that are cached are not checked: they will not read those paths again."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

SPEC = """
[pipeline]
name = "preflight"
seed = 0

[stages.navsim_logs]
program = "import_navsim"
params = {{ root = "{root}", split = "mini", scene_filter = "{scene_filter}" }}

[stages.cache_latents]
program = "cache_latents"
inputs = {{ logs = "navsim_logs" }}
params = {{ model = "tiny", vae_path = "{vae}" }}

[stages.train_wam]
program = "train_wam"
inputs = {{ cache = "cache_latents" }}
params = {{ model = "tiny", steps = 2, pretrained_video = "{video}" }}
"""


def _layout(root: Path) -> Path:
    """The folders of a NAVSIM download (empty: planning reads no pickle)."""
    for sub in ("navsim_logs/mini", "sensor_blobs/mini", "maps"):
        (root / sub).mkdir(parents=True)
    return root


@pytest.fixture
def paths(tmp_path) -> dict[str, Path]:
    out = {"root": _layout(tmp_path / "navsim"), "scene_filter": tmp_path / "navtest.yaml"}
    out["scene_filter"].write_text("log_names: null\ntokens: null\n")
    for key in ("vae", "video"):
        out[key] = tmp_path / "pretrained" / key
        out[key].mkdir(parents=True)
    return out


def _spec(tmp_path: Path, paths: dict[str, Path], **change) -> Path:
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC.format(**{**{k: str(v) for k, v in paths.items()}, **change}))
    return spec


def _error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    return lines[0]


def _store_is_empty(store: Path) -> None:
    for sub in ("artifacts", "work", "runs"):
        folder = store / sub
        assert not folder.exists() or not any(folder.iterdir()), f"{folder} holds {list(folder.iterdir())}"


def test_the_valid_spec_plans(tmp_path, paths, cli):
    res = cli("plan", _spec(tmp_path, paths), "--json")
    assert res.rc == 0, res.err
    actions = {k: v["action"] for k, v in res.json()["stages"].items()}
    assert actions == {"navsim_logs": "run", "cache_latents": "wait", "train_wam": "wait"}


@pytest.mark.parametrize(
    ("change", "where", "missing"),
    [
        ({"root": "{tmp}/nowhere"}, "navsim_logs.params.root", "{tmp}/nowhere: no such folder"),
        (
            {"scene_filter": "{tmp}/navtrain.yaml"},
            "navsim_logs.params.scene_filter",
            "{tmp}/navtrain.yaml: no such file",
        ),
        ({"video": "{tmp}/Wan2.2"}, "train_wam.params.pretrained_video", "{tmp}/Wan2.2: no such folder"),
        ({"vae": "{tmp}/vae"}, "cache_latents.params.vae_path", "{tmp}/vae: no such folder"),
    ],
)
def test_a_missing_path_is_one_line_from_plan_and_run_and_nothing_starts(tmp_path, paths, cli, change, where, missing):
    spec = _spec(tmp_path, paths, **{k: v.format(tmp=tmp_path) for k, v in change.items()})
    expected = f"error: {spec}: stages.{where}: {missing.format(tmp=tmp_path)}"
    for command in (("plan",), ("plan", "--json"), ("run",), ("run", "--json"), ("run", "--dry-run")):
        res = cli(command[0], spec, *command[1:])
        assert res.rc == 2, (command, res.err)
        assert _error_line(res.err) == expected, command
        assert res.out == ""
    _store_is_empty(cli.store)


def test_folders_below_the_root_and_every_missing_path_are_named(tmp_path, paths, cli):
    shutil.rmtree(paths["root"] / "sensor_blobs")
    (paths["root"] / "maps").rmdir()
    (paths["root"] / "maps").write_text("not a folder")
    spec = _spec(tmp_path, paths, video=str(tmp_path / "gone"))
    res = cli("run", spec)
    assert res.rc == 2
    assert _error_line(res.err) == (
        f"error: {spec}: stages.navsim_logs.params.split: {paths['root']}/sensor_blobs/mini: no such folder "
        "(also missing: navsim_logs.maps_root, train_wam.pretrained_video)"
    )
    _store_is_empty(cli.store)


def test_a_slurm_run_is_refused_before_a_job_is_submitted(tmp_path, paths, cli, monkeypatch):
    """The check runs on the submitting host: no sbatch (a process: this unit test would
    fail on it), no submission record."""
    from pipeline.executors import slurm

    monkeypatch.setattr(slurm, "slurm_unavailable", lambda: None)  # as if a controller answered
    spec = _spec(tmp_path, paths, video=str(tmp_path / "Wan2.2"))
    res = cli("run", spec, "--executor", "slurm", "--no-wait")
    assert res.rc == 2
    assert _error_line(res.err) == (
        f"error: {spec}: stages.train_wam.params.pretrained_video: {tmp_path / 'Wan2.2'}: no such folder"
    )
    _store_is_empty(cli.store)
    assert not (cli.store / "slurm").exists()  # Submission.create writes store/slurm/RUN_ID


def test_an_empty_root_is_named_as_unset(tmp_path, paths, cli):
    res = cli("plan", _spec(tmp_path, paths, root=""))
    assert res.rc == 2
    assert "stages.navsim_logs.params.root: not set: give the dataset root" in _error_line(res.err)


def test_the_builtin_navsim_spec_names_its_missing_cluster_paths(cli):
    """The shipped recipe points at /cluster/...; planning it elsewhere says so in one line."""
    res = cli("plan", "navsim")
    assert res.rc == 2
    assert _error_line(res.err) == (
        "error: builtin:navsim: stages.navsim_logs.params.root: /cluster/brainwam/data/navsim: no such folder "
        "(also missing: navsim_logs.scene_filter, cache_latents.vae_path, cache_latents.text_encoder_path, "
        "train_wam.pretrained_video, train_vla.pretrained_vlm)"
    )


def test_unselected_stages_are_not_checked(tmp_path, paths, cli):
    """--only navsim_logs: the training stage will not run, so its folder is not needed."""
    spec = _spec(tmp_path, paths, video=str(tmp_path / "gone"))
    res = cli("plan", spec, "--only", "navsim_logs", "--json")
    assert res.rc == 0, res.err
    assert set(res.json()["stages"]) == {"navsim_logs"}


NEEDS = """
from pathlib import Path

from artifacts.atomic import write_json
from pipeline.program import Param, Program, need_folder

PROGRAM = Program(
    name="t_needs",
    output_kind="dataset",
    params={"folder": Param(str, "")},
    preflight=lambda p: need_folder("folder", p["folder"]),
)


def main(ctx):
    write_json(ctx.out_dir / "value.json", {"folder": ctx.params["folder"]})
    return {}
"""

CACHED = """
[pipeline]
name = "preflight-cached"
seed = 0

[stages.needs]
program = "t_needs"
params = {{ folder = "{folder}" }}

[stages.after]
program = "t_echo"
inputs = {{ src = "needs" }}
"""


@pytest.mark.process
def test_a_cached_stage_is_not_checked_and_a_forced_one_is(tmp_path, plugins, cli, monkeypatch):
    (plugins / "needs.py").write_text(NEEDS)
    monkeypatch.setenv("BRAINWAM_PROGRAMS", "t_echo=bwtest.echo,t_needs=bwtest.needs")
    folder = tmp_path / "pretrained"
    folder.mkdir()
    spec = tmp_path / "cached.toml"
    spec.write_text(CACHED.format(folder=folder))
    first = cli("run", spec, "--json")
    assert first.rc == 0, first.err
    assert {k: v["status"] for k, v in first.json()["stages"].items()} == {"needs": "ran", "after": "ran"}

    folder.rmdir()  # what a cached stage read once is gone: nothing will read it again
    plan = cli("plan", spec, "--json")
    assert plan.rc == 0, plan.err
    assert {k: v["action"] for k, v in plan.json()["stages"].items()} == {"needs": "cached", "after": "cached"}
    again = cli("run", spec, "--json")
    assert again.rc == 0, again.err
    assert {k: v["status"] for k, v in again.json()["stages"].items()} == {"needs": "cached", "after": "cached"}

    runs = sorted((cli.store / "runs").iterdir())
    forced = cli("run", spec, "--force", "needs")
    assert forced.rc == 2
    assert _error_line(forced.err) == f"error: {spec}: stages.needs.params.folder: {folder}: no such folder"
    assert sorted((cli.store / "runs").iterdir()) == runs  # no run was recorded
