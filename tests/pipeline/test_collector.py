"""The cycle collector during a rank's start-up (pipeline/collector.py)."""

from __future__ import annotations

import gc
import json
import time

import pytest

from pipeline import collector


@pytest.fixture
def clean_collector():
    """The test process's collector as it was, whatever the test froze or paused."""
    was = gc.isenabled()
    yield
    collector.startup_done()
    gc.unfreeze()
    (gc.enable if was else gc.disable)()


def test_the_pause_lasts_until_start_up_ends_and_then_freezes(clean_collector):
    assert gc.isenabled() and gc.get_freeze_count() == 0
    collector.pause_for_startup()
    assert not gc.isenabled() and collector.paused()
    collector.pause_for_startup()  # once only
    made = [[] for _ in range(100)]
    collector.startup_done()
    assert gc.isenabled() and not collector.paused()
    assert gc.get_freeze_count() >= len(made)  # start-up's objects, the lists among them
    frozen = gc.get_freeze_count()
    collector.startup_done()  # every later progress record: nothing more
    assert gc.isenabled() and gc.get_freeze_count() == frozen


def test_a_collector_already_off_is_left_to_its_owner(clean_collector):
    gc.disable()
    collector.pause_for_startup()
    assert not collector.paused()
    collector.startup_done()
    assert not gc.isenabled() and gc.get_freeze_count() == 0


def test_a_program_without_progress_gets_the_collector_back(clean_collector, monkeypatch):
    monkeypatch.setattr(collector, "STARTUP_LIMIT_S", 0.05)
    collector.pause_for_startup()
    deadline = time.monotonic() + 10.0
    while collector.paused() and time.monotonic() < deadline:
        time.sleep(0.01)
    assert gc.isenabled() and not collector.paused()


@pytest.mark.process
def test_a_rank_starts_with_the_collector_paused_until_its_first_progress(tmp_path, cli, plugins, monkeypatch):
    monkeypatch.setenv("BRAINWAM_PROGRAMS", "t_echo=bwtest.echo,t_collector=bwtest.collector")
    spec = tmp_path / "c.toml"
    spec.write_text('[pipeline]\nname = "c"\n\n[stages.c]\nprogram = "t_collector"\n')
    res = cli("run", spec, "--json")
    assert res.rc == 0, res.err
    art = res.json()["stages"]["c"]["artifact"]
    (state,) = (cli.store / "artifacts").glob(f"{art}*/collector.json")
    seen = json.loads(state.read_text())
    assert seen["before"] == {"enabled": False, "frozen": 0}
    assert seen["after"]["enabled"] and seen["after"]["frozen"] > 1000  # the modules start-up loaded
