"""Code versions follow real imports: what a program imports, and nothing else."""

from __future__ import annotations

import json

import pytest

from pipeline.codeversion import PROJECT_ROOT, closure, code_version


def rel(paths) -> set[str]:
    return {str(p.relative_to(PROJECT_ROOT)) for p in paths}


def test_stage_closures_of_the_real_programs():
    coord = rel(closure("stages.train_coord"))
    wam = rel(closure("stages.train_wam"))
    evaluation = rel(closure("stages.eval_async"))
    # Stage 3 depends on CAB; a training stage scores val PDMS to choose its export, so it
    # depends on the scorer, but editing the eval stage or its report touches none (of
    # drive/report/ they hold the markdown helper and their own learning curves).
    assert "model/cab.py" in coord and "training/loop.py" in coord
    assert "artifacts/checkpoint.py" in wam
    assert "drive/pdm/scorer.py" in coord and "drive/pdm/validation.py" in wam
    assert "stages/eval_async.py" not in wam | coord
    assert {f for f in wam | coord if f.startswith("drive/report/")} == {
        "drive/report/__init__.py",
        "drive/report/learning.py",
        "drive/report/markdown.py",
    }
    assert "stages/eval_async.py" in evaluation and "drive/pdm/scorer.py" in evaluation
    # The orchestrator is never part of a stage's code version.
    assert not any(f.startswith("pipeline/") for f in coord | wam | evaluation)
    assert not any(f.startswith("stages/train_") for f in evaluation)


def test_code_version_is_stable_and_lists_files():
    a, b = code_version("stages.smoke_data"), code_version("stages.smoke_data")
    assert a == b and "stages/smoke_data.py" in a["files"] and len(a["digest"]) == 64


def test_the_code_index_remembers_files_by_stat_and_sees_every_edit(tmp_path, monkeypatch):
    import os

    from pipeline import codeversion

    pkg = tmp_path / "site" / "bwindex"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "prog.py").write_text("from bwindex import helper\n")
    (pkg / "helper.py").write_text("X = 1\n")
    old = 1_000_000_000 * 1_600_000_000  # long before now: not racy
    for f in pkg.iterdir():
        os.utime(f, ns=(old, old))
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    index_file = tmp_path / "store" / "cache" / "code-index.json"

    first = codeversion.CodeIndex(index_file)
    a = code_version("bwindex.prog", first)
    first.save()
    assert set(a["files"]) == {"bwindex/__init__.py", "bwindex/prog.py", "bwindex/helper.py"}

    def no_parsing(*_args):
        raise AssertionError("a remembered file was parsed again")

    monkeypatch.setattr(codeversion, "_imports_in", no_parsing)
    assert code_version("bwindex.prog", codeversion.CodeIndex(index_file)) == a
    monkeypatch.undo()
    monkeypatch.syspath_prepend(str(tmp_path / "site"))

    (pkg / "helper.py").write_text("X = 2\n")  # same size, new mtime (now: racy)
    index = codeversion.CodeIndex(index_file)
    b = code_version("bwindex.prog", index)
    assert b["files"]["bwindex/helper.py"] != a["files"]["bwindex/helper.py"] and b["digest"] != a["digest"]
    index.save()
    remembered = json.loads(index_file.read_text())["files"]
    assert str(pkg / "helper.py") not in remembered  # edited just now: not remembered yet
    assert all(entry["stamp"][2] == old for path, entry in remembered.items() if path != str(pkg / "helper.py"))


def test_the_packages_code_versions_follow_are_the_sites():
    from pipeline import codeversion, site

    # Declared in pyproject.toml's brainwam.packages; stale install metadata shows up here.
    declared = set(site.declared(site.PACKAGES).values())
    assert declared == {"stages", "tasks", "artifacts", "model", "training", "drive", "ops", "base"}
    assert {p: codeversion.declared_roots()[p] for p in declared} == {p: PROJECT_ROOT for p in declared}
    assert not hasattr(codeversion, "PROJECT_PACKAGES")  # pipeline/ names none of them


def test_the_cli_lists_the_sites_built_in_specs(capsys):
    import pytest

    from pipeline.cli import build_parser
    from pipeline.spec import builtin_specs

    with pytest.raises(SystemExit):
        build_parser().parse_args(["plan", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert f"a built-in spec name ({', '.join(builtin_specs())})" in help_text
    assert "tiny" in builtin_specs()


def test_stale_metadata_without_the_packages_group_is_an_error_not_a_short_code_version(monkeypatch):
    from base.errors import UserError
    from pipeline import codeversion, site

    real = site.declared
    monkeypatch.setattr(site, "declared", lambda group: {} if group == site.PACKAGES else real(group))
    codeversion.declared_roots.cache_clear()
    try:
        with pytest.raises(UserError, match="installed package metadata is stale; reinstall"):
            codeversion.declared_roots()
    finally:
        monkeypatch.setattr(site, "declared", real)
        codeversion.declared_roots.cache_clear()
    assert "model" in codeversion.declared_roots()
