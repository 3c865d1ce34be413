"""The CLI's data and model commands, through the real command parser."""

from __future__ import annotations

import json


def test_world_generate_writes_logs(tmp_path, cli):
    out = tmp_path / "logs"
    res = cli("world", "generate", "--out", out, "--logs", "2", "--seconds", "7", "--seed", "3", "--workers", "1")
    assert res.rc == 0, res.err
    listing = json.loads((out / "log_set.json").read_text())
    assert len(listing["logs"]) == 2 and len(list(out.glob("*.mcap"))) == 2
    bad = cli("world", "generate", "--out", out, "--logs", "0")
    assert bad.rc == 2 and bad.err.count("\n") == 1 and "logs" in bad.err


def test_params_paper_counts(cli):
    res = cli("params", "--model", "paper", "--json")
    assert res.rc == 0, res.err
    counts = res.json()
    for key in ("cab", "cif", "decoder", "wam_action_expert", "vla_action_expert", "video_backbone", "vlm_backbone"):
        assert counts[key] > 0
    assert abs(counts["cab"] - 16.8e6) <= 0.01 * 16.8e6
    assert abs(counts["cif"] - 49.3e6) <= 0.02 * 49.3e6
    assert 4.5e9 < counts["video_backbone"] < 5.5e9 and 3.5e9 < counts["vlm_backbone"] < 4.8e9
