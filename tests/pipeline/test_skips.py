"""Skipped inputs are visible and bounded: pipeline/skips.py, and `brainwam run` printing
every skipped log of the cache stages with its reason, live and when cached."""

from __future__ import annotations

import pytest

from base.errors import UserError
from pipeline import skips


def test_budget_parsing_and_limits():
    assert skips.parse_budget("any", "s.max_skipped").limit(8) == 7
    assert skips.parse_budget("", "s.max_skipped").limit(1) == 0
    assert skips.parse_budget("2", "s.max_skipped").limit(100) == 2
    assert skips.parse_budget(" 0 ", "s.max_skipped").limit(5) == 0
    assert skips.parse_budget("25%", "s.max_skipped").limit(8) == 2
    assert skips.parse_budget("10%", "s.max_skipped").limit(30) == 3  # not 2 from 2.9999
    assert skips.parse_budget("12.5%", "s.max_skipped").limit(7) == 0
    for bad in ("-1", "2.5", "150%", "some", "25 %x"):
        with pytest.raises(UserError, match=rf"s.max_skipped: '{bad}' is not a skip budget"):
            skips.parse_budget(bad, "s.max_skipped")


def test_check_fails_on_all_skipped_and_over_budget():
    recs = [skips.record("a.mcap", "a.mcap: truncated\ntraceback"), skips.record("b.mcap", ValueError())]
    assert recs == [{"item": "a.mcap", "reason": "a.mcap: truncated"}, {"item": "b.mcap", "reason": "ValueError"}]
    skips.check([], 0, skips.parse_budget("0", "x"), what="logs", where="st")
    skips.check(recs, 3, skips.parse_budget("any", "x"), what="logs", where="st")
    with pytest.raises(
        UserError,
        match=r"^st: all 2 logs were skipped, nothing to commit "
        r"\(first: a.mcap: truncated\)$",
    ):
        skips.check(recs, 2, skips.parse_budget("100%", "x"), what="logs", where="st")
    with pytest.raises(UserError, match=r"^st: 2 of 8 logs skipped, over max_skipped = '1' \(at most 1\)"):
        skips.check(recs, 8, skips.parse_budget("1", "x"), what="logs", where="st")
    assert skips.lines(recs) == ["a.mcap: truncated", "b.mcap: ValueError"]
    assert skips.from_metrics({"loss": 1.0}) is None and skips.from_metrics({"skipped": []}) == []
    assert skips.from_metrics({"skipped": recs}) == recs


SPEC = """
[pipeline]
name = "skips"
seed = 0

[stages.logs]
program = "import_logs"
params = {{ path = "{src}" }}

[stages.cache_latents]
program = "cache_latents"
inputs = {{ logs = "logs" }}
{metric}
"""

METRIC = """
[stages.metric_cache]
program = "metric_cache"
inputs = { logs = "logs" }
"""


def _recordings(cli, folder, logs: int, bad: list[int]) -> list[str]:
    assert cli("world", "generate", "--out", folder, "--logs", str(logs), "--seconds", "7", "--workers", "2").rc == 0
    (folder / "log_set.json").unlink()
    names = sorted(p.name for p in folder.glob("*.mcap"))
    for i in bad:  # cut half-way: truncated MCAP
        data = (folder / names[i]).read_bytes()
        (folder / names[i]).write_bytes(data[: len(data) // 2])
    return names


@pytest.mark.process
def test_run_prints_skipped_logs_live_and_cached_and_enforces_the_budget(tmp_path, cli):
    src = tmp_path / "recorded"
    # Four logs: with seed 0, logs 0 and 1 are train, 2 val, 3 test; log 0 is cut.
    names = _recordings(cli, src, 4, bad=[0])
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC.format(src=src, metric=METRIC))
    res = cli("run", spec, "--json")
    assert res.rc == 0, res.err[-3000:]
    stages = res.json()["stages"]
    assert "skipped" not in stages["logs"]  # not a stage that skips
    for stage in ("cache_latents", "metric_cache"):
        skipped = stages[stage]["skipped"]
        assert [r["item"] for r in skipped] == [names[0]], stage
        assert skipped[0]["reason"].startswith(f"{names[0]}: truncated or corrupt MCAP after log time")
        assert f"{stage}: skipped 1:" in res.err and f"    {skipped[0]['reason']}" in res.err
    assert stages["cache_latents"]["skipped"] == stages["metric_cache"]["skipped"]
    metrics = cli("show", "cache_latents:latest", "--json").json()["metrics"]
    assert metrics["skipped"] == stages["cache_latents"]["skipped"] and metrics["splits"]["train"] > 0

    # Cached: the records come from the artifact's manifest, printed all the same.
    again = cli("run", spec, "--json")
    cached = again.json()["stages"]
    assert cached["cache_latents"]["status"] == "cached", cached["cache_latents"]
    assert cached["cache_latents"]["skipped"] == stages["cache_latents"]["skipped"]
    assert "cache_latents: skipped 1:" in again.err and skipped[0]["reason"] in again.err

    # No skip allowed: the stage fails (bad input) and commits nothing new.
    strict = cli("run", spec, "--json", "--only", "cache_latents", "--set", "cache_latents.max_skipped=0")
    result = strict.json()["stages"]["cache_latents"]
    assert strict.rc == 2 and result["status"] == "failed"
    assert "cache_latents: 1 of 4 logs skipped, over max_skipped = '0' (at most 0)" in result["reason"]
    arts = [a for a in cli("artifacts", "--json").json() if a["stage"] == "cache_latents"]
    assert [a["id"] for a in arts] == [stages["cache_latents"]["artifact"]]


@pytest.mark.process
def test_a_log_set_of_only_bad_logs_fails_and_commits_nothing(tmp_path, cli):
    src = tmp_path / "recorded"
    _recordings(cli, src, 3, bad=[0, 1, 2])
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC.format(src=src, metric=""))
    res = cli("run", spec, "--json")
    result = res.json()["stages"]["cache_latents"]
    assert res.rc == 2 and result["status"] == "failed" and result["artifact"] is None
    assert "cache_latents: all 3 logs were skipped, nothing to commit" in result["reason"]
    assert [a["stage"] for a in cli("artifacts", "--json").json()] == ["logs"]
