"""Bad CLI input is one line and exit 2, and a read-only command creates no store."""

from __future__ import annotations


def _one_line(res) -> str:
    assert res.rc == 2 and res.out == "" and res.err.count("\n") == 1, (res.rc, res.out, res.err)
    return res.err


def test_a_store_that_is_a_file_is_refused(cli, tmp_path):
    path = tmp_path / "a-file"
    path.write_text("not a store")
    for args in (("artifacts",), ("verify",), ("plan", "tiny"), ("run", "tiny")):
        assert f"--store {path}: not a folder" in _one_line(cli(*args, "--store", path))
    assert path.read_text() == "not a store"


def test_read_only_commands_never_create_a_store(cli, tmp_path):
    store = tmp_path / "nowhere"
    for args in (("artifacts",), ("verify",), ("show", "train:latest"), ("lineage", "0123456789abcdef"), ("gc",)):
        assert "no artifact store there" in _one_line(cli(*args, "--store", store))
    # plan answers against an empty store: everything would run.
    res = cli("plan", "tiny", "--json", "--store", store)
    assert res.rc == 0, res.err
    assert not store.exists()


def test_a_missing_id_is_named_as_missing(cli):
    cli("plan", "tiny")  # nothing in the store
    cli.store.joinpath("artifacts").mkdir(parents=True)
    err = _one_line(cli("show", "0123456789abcdef"))
    assert f"no artifact 0123456789abcdef in the store {cli.store}" in err
    assert "is not an artifact id" in _one_line(cli("show", "not-a-ref"))


def test_unknown_stage_names_are_refused_before_anything_runs(cli):
    for flag in ("--force", "--only", "--downstream"):
        err = _one_line(cli("run", "tiny", flag, "nosuch"))
        assert "nosuch" in err
    assert not (cli.store / "runs").exists() or not any((cli.store / "runs").iterdir())
