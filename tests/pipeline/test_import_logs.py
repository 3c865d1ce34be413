"""Recorded logs enter the store through import_logs: copied and proven, never linked."""

from __future__ import annotations

import hashlib
import json
import os
import shutil

import pytest

from base.errors import UserError


def _sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _spec(tmp_path, src, name="imp.toml"):
    spec = tmp_path / name
    spec.write_text(f'[stages.logs]\nprogram = "import_logs"\nparams = {{ path = "{src}" }}\n')
    return spec


@pytest.mark.process
def test_import_copies_so_rewriting_a_source_in_place_leaves_the_artifact_intact(tmp_path, cli):
    src = tmp_path / "recorded"
    assert cli("world", "generate", "--out", src, "--logs", "2", "--seconds", "7", "--workers", "1").rc == 0
    (src / "log_set.json").unlink()  # a plain folder of recordings, as a car leaves it
    sources = sorted(src.glob("*.mcap"))
    original = {p.name: _sha(p) for p in sources}
    spec = _spec(tmp_path, src)
    res = cli("run", spec, "--json")
    assert res.json()["stages"]["logs"]["status"] == "ran", res.err
    art = cli("show", "logs:latest", "--json").json()
    root = cli.store / "artifacts" / art["id"]
    listing = json.loads((root / "log_set.json").read_text())
    assert listing["format"] == "brainwam.log-set" and listing["version"] == 1
    assert [(e["file"], e["log_id"], e["sha256"]) for e in listing["logs"]] == [
        (p.name, p.stem, original[p.name]) for p in sources
    ]  # log ids from the logs' log-info
    # Nothing in the store shares an inode with a file outside it.
    for p in sources:
        mine, theirs = os.stat(root / p.name), os.stat(p)
        assert (mine.st_dev, mine.st_ino) != (theirs.st_dev, theirs.st_ino) and mine.st_nlink == 1
    assert cli("run", spec, "--json").json()["stages"]["logs"]["status"] == "cached"

    # Rewrite one recording in place (same size, other bytes) and truncate the other.
    with open(sources[0], "r+b") as f:
        f.seek(os.path.getsize(sources[0]) // 2)
        f.write(b"\x00" * 512)
    with open(sources[1], "r+b") as f:
        f.truncate(os.path.getsize(sources[1]) // 3)
    assert _sha(sources[0]) != original[sources[0].name]
    verify = cli("verify")
    assert verify.rc == 0 and "0 corrupt" in verify.out, verify.out
    assert {p.name: _sha(root / p.name) for p in sources} == original

    # The changed source is imported again into a new artifact; the old one stays whole.
    plan = cli("plan", spec, "--json").json()["stages"]["logs"]
    assert plan["action"] == "run" and "source files changed" in plan["reasons"]
    again = cli("run", spec, "--json").json()["stages"]["logs"]
    assert again["status"] == "ran" and again["artifact"] != art["id"]
    new_root = cli.store / "artifacts" / again["artifact"]
    assert {p.name: _sha(new_root / p.name) for p in sources} == {p.name: _sha(p) for p in sources}
    assert {p.name: _sha(root / p.name) for p in sources} == original
    verify = cli("verify")
    assert verify.rc == 0 and "verified 2 artifacts: 2 checked, 0 corrupt" in verify.out


@pytest.mark.process
def test_two_files_of_one_log_and_a_missing_folder_are_bad_input(tmp_path, cli):
    src = tmp_path / "recorded"
    assert cli("world", "generate", "--out", src, "--logs", "1", "--seconds", "7", "--workers", "1").rc == 0
    first = sorted(src.glob("*.mcap"))[0]
    shutil.copy(first, src / "extra.mcap")  # the same recording under another name
    res = cli("run", _spec(tmp_path, src), "--json")
    reason = res.json()["stages"]["logs"]["reason"]
    assert res.rc == 2 and f"extra.mcap and {first.name} are the same log (log_id '{first.stem}')" in reason
    assert cli("artifacts", "--json").json() == []

    missing = _spec(tmp_path, tmp_path / "x", "nope.toml")
    res = cli("run", missing, "--json")  # refused before the stage starts (pipeline/plan.py: check_preflight)
    assert res.rc == 2 and res.out == ""
    assert res.err.strip() == f"error: {missing}: stages.logs.params.path: {tmp_path / 'x'}: no such folder"


def test_a_source_that_changes_during_the_copy_is_an_error(tmp_path, monkeypatch):
    import stages.import_logs as imp

    src, dst = tmp_path / "a.mcap", tmp_path / "out" / "a.mcap"
    src.write_bytes(b"recorded bytes " * 1000)
    real_copy = imp.copy_file

    def copy_while_appending(a, b):
        with open(a, "ab") as f:  # the recorder is still writing
            f.write(b"more")
        real_copy(a, b)

    monkeypatch.setattr(imp, "copy_file", copy_while_appending)
    with pytest.raises(
        UserError,
        match=rf"stage logs: {src} changed while it was imported \(sha256 \w{{12}} "
        r"before the copy, \w{12} copied\); import it again",
    ):
        imp.import_file(src, dst, "stage logs")
    monkeypatch.setattr(imp, "copy_file", real_copy)
    dst.unlink()
    assert imp.import_file(src, dst, "stage logs") == {"bytes": src.stat().st_size, "sha256": _sha(src)}
