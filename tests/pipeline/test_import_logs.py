"""Recorded logs enter the store through import_logs and feed the latent cache."""

from __future__ import annotations

import json
import shutil


def test_import_then_reimport_only_when_the_folder_changes(tmp_path, cli):
    src = tmp_path / "recorded"
    assert cli("world", "generate", "--out", src, "--logs", "2", "--seconds", "7",
               "--workers", "1").rc == 0
    (src / "log_set.json").unlink()  # a plain folder of recordings, as a car leaves it
    spec = tmp_path / "imp.toml"
    spec.write_text(f'[stages.logs]\nprogram = "import_logs"\nparams = {{ path = "{src}" }}\n')
    res = cli("run", spec, "--json")
    assert res.json()["stages"]["logs"]["status"] == "ran", res.err
    art = cli("show", "logs:latest", "--json").json()
    listing = json.loads((cli.store / "artifacts" / art["id"] / "log_set.json").read_text())
    assert [e["file"] for e in listing["logs"]] == sorted(p.name for p in src.glob("*.mcap"))
    assert cli("run", spec, "--json").json()["stages"]["logs"]["status"] == "cached"

    # A new recording changes the source: plan says so, and the import reruns.
    first = sorted(src.glob("*.mcap"))[0]
    shutil.copy(first, src / "extra.mcap")
    plan = cli("plan", spec, "--json").json()["stages"]["logs"]
    assert plan["action"] == "run" and "source files changed" in plan["reasons"]
    assert cli("run", spec, "--json").json()["stages"]["logs"]["status"] == "ran"

    missing = tmp_path / "nope.toml"
    missing.write_text(f'[stages.logs]\nprogram = "import_logs"\nparams = {{ path = "{tmp_path / "x"}" }}\n')
    res = cli("run", missing, "--json")
    assert res.rc == 2 and "is not a folder of logs" in res.json()["stages"]["logs"]["reason"]
