"""Scenarios by design: the recipe cycle's coverage, and each staged event happening
early in the log, checked on the simulated trajectories (nothing is drawn)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import find_peaks
from shapely import contains_xy
from shapely.geometry import Polygon

from drive.logs.logset import SCENARIO_EVENTS, SCENARIO_TURNS
from drive.logs.vehicle import EGO
from drive.world.layout import LAYOUTS
from drive.world.paths import wrap
from drive.world.scenarios import SCENARIO_CYCLE, Recipe, recipe_for
from drive.world.writer import simulate

CYCLE = len(SCENARIO_CYCLE)
HZ = 10


def test_any_whole_cycle_covers_every_layout_turn_and_event():
    assert 5 <= CYCLE <= 7
    for start in range(2 * CYCLE):  # any CYCLE consecutive logs, not only those from 0
        recipes = [recipe_for(i) for i in range(start, start + CYCLE)]
        assert {r.layout for r in recipes} == set(LAYOUTS)
        assert {r.turn for r in recipes} == set(SCENARIO_TURNS)
        assert {r.event for r in recipes} == set(SCENARIO_EVENTS)
        assert len({r.stratum for r in recipes}) == CYCLE
    assert any(r.turn == "left" and r.layout in ("intersection", "t_junction") for r in SCENARIO_CYCLE)
    assert recipe_for(1).stratum == "intersection/left/red_light"
    for bad in (
        ("straight", "left", "braking_lead"),
        ("curve", "straight", "curve"),
        ("straight", "straight", "curve"),
    ):
        with pytest.raises(ValueError):
            Recipe(*bad)


@pytest.fixture(scope="module")
def runs():
    """Two whole cycles: seed 0 at 20 s (the default length) and seed 3 at 10 s."""
    return {
        20.0: [simulate(0, i, 20.0) for i in range(CYCLE)],
        10.0: [simulate(3, i, 10.0) for i in range(CYCLE, 2 * CYCLE)],
    }


def _run(runs, seconds: float, event: str):
    return next(r for r in runs[seconds] if r.recipe.event == event)


def _window(run, event: str) -> tuple[int, int]:
    found = [(a, b) for e, a, b in run.windows if e == event]
    assert len(found) == 1, (run.recipe.stratum, run.windows)
    return found[0]


def _ego(run) -> dict[str, np.ndarray]:
    e = np.array([f.ego for f in run.frames])
    return {"s": e[:, 3], "v": e[:, 4], "heading": e[:, 2], "kappa": e[:, 6], "front": e[:, 3] + EGO.rear_axle_to_front}


@pytest.mark.parametrize("seconds", [20.0, 10.0])
def test_every_staged_event_is_in_view_of_the_first_scenes(runs, seconds):
    for run in runs[seconds]:
        assert run.scenario.turn == run.recipe.turn
        assert run.events[0] == run.recipe.event, (run.recipe.stratum, run.windows)
        a, b = _window(run, run.recipe.event)
        assert 0 <= a <= b <= len(run.frames) - 1
        assert a <= 5 * HZ, (run.recipe.stratum, a)  # it starts within the first 5 s
        # scenes anchored every 0.5 s, 2 s of history to 4 s of future: at least two of the
        # first scenes have the event in their future
        anchors = range(2 * HZ, len(run.frames) - 4 * HZ, HZ // 2)
        assert sum(1 for t0 in anchors if a <= t0 + 4 * HZ and b >= t0) >= 2, run.recipe.stratum


@pytest.mark.parametrize("seconds", [20.0, 10.0])
def test_braking_lead_brakes_hard_within_40_m(runs, seconds):
    run = _run(runs, seconds, "braking_lead")
    a, b = _window(run, "braking_lead")
    assert b - a + 1 >= 1.0 * HZ
    ego, path = _ego(run), run.scenario.world.ego.route.path
    lead = next(v for v in run.scenario.world.vehicles if v.id == run.scenario.lead)
    for i in range(a, b + 1):
        row = next(r for r in run.frames[i].vehicles if r[0] == lead.id)
        s, lat = path.project(np.array([row[1:3]]))
        gap = s[0] - lead.length / 2 - ego["front"][i]
        assert row[5] <= -2.0 and 0.0 < gap <= 40.0 and abs(lat[0]) < 0.5, (i, row, gap)
    assert ego["v"][a:].min() < ego["v"][a] - 1.0  # and the ego slows down for it


@pytest.mark.parametrize("seconds", [20.0, 10.0])
def test_an_ego_that_keeps_its_speed_hits_the_braking_lead_within_4_s(runs, seconds):
    """The event costs a planner that ignores it a collision inside the scored horizon,
    while the expert stops behind the lead, which comes to a stop."""
    run = _run(runs, seconds, "braking_lead")
    a, _ = _window(run, "braking_lead")
    ego, path = _ego(run), run.scenario.world.ego.route.path
    lead = next(v for v in run.scenario.world.vehicles if v.id == run.scenario.lead)
    end = min(a + 4 * HZ, len(run.frames) - 1)
    rows = [next(r for r in run.frames[i].vehicles if r[0] == lead.id) for i in range(a, end + 1)]
    rear = path.project(np.array([r[1:3] for r in rows]))[0] - lead.length / 2
    kept = ego["front"][a] + ego["v"][a] * np.arange(len(rows)) / HZ
    assert (kept >= rear).any(), "constant speed from the window's start reaches the lead within 4 s"
    assert (ego["front"][a : end + 1] < rear).all(), "the expert stays behind it"
    assert min(r[4] for r in rows) <= 0.5, "the lead brakes to a stop"


@pytest.mark.parametrize("seconds", [20.0, 10.0])
def test_red_light_stops_the_ego_before_the_stop_line(runs, seconds):
    run = _run(runs, seconds, "red_light")
    a, b = _window(run, "red_light")
    ego = _ego(run)
    s_stop, group, _cid = run.scenario.world.ego.route.stops[0]
    light = np.array([f.lights[group] for f in run.frames])
    gap = s_stop - ego["front"]
    assert light[a] == "red" and 0.0 <= gap[a] <= 60.0
    stopped = np.flatnonzero(ego["v"][a : b + 1] == 0.0) + a
    assert light[stopped[0]] == "red" and (light[stopped] == "red").sum() >= 5, "it stands on red for 0.5 s"
    assert (light[stopped] == "green").sum() <= 10, "and moves off within 1 s of the green"
    assert np.all((gap[stopped] >= 0.0) & (gap[stopped] < 5.0)), "just before its stop line"
    crossed = np.flatnonzero(gap < 0.0)
    assert len(crossed) == 0 or light[crossed[0]] != "red", "it never enters on red"
    if seconds >= 20.0:  # the light turns green in the log and the window ends as the ego moves off
        assert b < len(run.frames) - 1 and light[b] == "green" and ego["v"][b] > 0.05 >= ego["v"][b - 1]
        assert len(crossed) and light[crossed[0]] == "green"  # and it drives through in the log


@pytest.mark.parametrize("seconds", [20.0, 10.0])
def test_pedestrian_crossing_makes_the_ego_yield(runs, seconds):
    run = _run(runs, seconds, "pedestrian_crossing")
    a, b = _window(run, "pedestrian_crossing")
    world = run.scenario.world
    ego, path = _ego(run), world.ego.route.path
    crosser = next(p for p in world.pedestrians if p.id == run.scenario.crosser)
    cw = Polygon(crosser.crosswalk.polygon)
    in_path = 0
    for i in range(a, b + 1):
        row = next(r for r in run.frames[i].pedestrians if r[0] == crosser.id)
        s, lat = path.project(np.array([row[1:3]]))
        if contains_xy(cw, row[1], row[2]) and abs(lat[0]) <= EGO.width / 2 + 0.6 and s[0] > ego["front"][i]:
            in_path += 1
    assert in_path >= (b - a + 1) // 2, "the staged crosser is the one in the ego's path"
    # the ego drives at most half the speed its route allows there
    allowed = np.interp(ego["s"][a : b + 1], path.s, world.ego.vprof)
    assert (ego["v"][a : b + 1] / allowed).min() <= 0.5


def test_stop_and_go_slows_the_ego_down_again_and_again(runs):
    run = _run(runs, 20.0, "stop_and_go")
    a, b = _window(run, "stop_and_go")
    assert a <= 1 * HZ and b >= len(run.frames) - 2 * HZ, "the lead oscillates through the whole log"
    v = _ego(run)["v"][a : b + 1]
    troughs, props = find_peaks(-v, prominence=1.0)
    deep = [t for t, p in zip(troughs, props["prominences"]) if v[t] <= 1.0 and v[t] <= 0.5 * (v[t] + p)]
    assert len(deep) >= 2, (v[troughs], props["prominences"])
    lead = np.array([next((r[4] for r in f.vehicles if r[0] == run.scenario.lead), np.nan) for f in run.frames])
    stops, _ = find_peaks(-lead, prominence=1.5)
    assert (lead[stops] <= 0.3).sum() >= 2, lead[stops]  # the lead comes to a stop, again and again


def test_curve_is_driven_through_its_bend(runs):
    run = _run(runs, 20.0, "curve")
    a, b = _window(run, "curve")
    ego = _ego(run)
    sign = 1.0 if run.recipe.turn == "left" else -1.0
    assert np.all(ego["kappa"][a : b + 1] * sign > 0.0) and np.abs(ego["kappa"][a : b + 1]).max() >= 1 / 150
    turned = float(wrap(ego["heading"][b] - ego["heading"][a])) * sign
    assert np.deg2rad(34.0) <= turned <= np.deg2rad(80.0), np.rad2deg(turned)  # the whole 35-80 degree bend
    assert np.all(ego["kappa"][:a] == 0.0)
