"""How PDM-Closed picks its proposal: NAVSIM v1.1's PDMScorer (`v1`) or HEAD's (`v2`),
applied to the proposals scored together in the forecast; `np.argmax` (the first best).

v1.1 (`scoring/pdm_scorer.py` at v1.1, `_aggregate_scores`): multipliers NC, DAC; EP =
raw x m / max(raw x m) (1 if that max <= 5 m, 0 where m = 0); weighted metrics PROGRESS 5,
TTC 5, COMFORTABLE 2, DRIVING_DIRECTION 0; score = NC DAC (5 EP + 5 TTC + 2 C + 0 DDC) / 12.
HEAD (`_aggregate_pdm_scores`): multipliers NC, DAC, TLC, DDC; EP = clip(raw / max(raw x
m), 0, 1) (1 if that max <= 5 m); weights EP 5, TTC 5, LK 2, HC 2 (two-frame comfort
masked out); score = NC DAC TLC DDC (5 EP + 5 TTC + 2 LK + 2 HC) / 14; HC is 1 (the
planner passes no past).
"""

import numpy as np

from drive.pdm.closed import plan_pdm_closed, proposal_scores
from drive.pdm.crafted import AgentSpec, straight_road


def test_v1_weighs_driving_direction_zero():
    # mult = [1, 1, 0.5]; raw x m = [10, 20, 10], EP = [0.5, 1, 0.5];
    # scores = [(2.5 + 5 + 2) / 12, (5 + 0 + 2) / 12, 0.5 (2.5 + 5 + 0) / 12]: DDC 0 in
    # the first row costs nothing.
    sub = {
        "nc": np.array([1.0, 1.0, 0.5]),
        "dac": np.array([1.0, 1.0, 1.0]),
        "ddc": np.array([0.0, 1.0, 1.0]),
        "progress_m": np.array([10.0, 20.0, 20.0]),
        "ttc": np.array([1.0, 0.0, 1.0]),
        "c": np.array([1.0, 1.0, 0.0]),
    }
    np.testing.assert_allclose(proposal_scores(sub, "v1"), [9.5 / 12, 7 / 12, 0.5 * 7.5 / 12], rtol=1e-15)


def test_v2_multiplies_driving_direction_and_lights():
    # mult = [0.5, 0, 1]; norm = max(12.5, 0, 10) = 12.5, EP = clip([25, 20, 10] / 12.5)
    # = [1, 1, 0.8]; scores = [0.5 * 14 / 14, 0, (4 + 5 + 0 + 2) / 14].
    sub = {
        "nc": np.ones(3),
        "dac": np.ones(3),
        "ddc": np.array([0.5, 1.0, 1.0]),
        "tlc": np.array([1.0, 0.0, 1.0]),
        "progress_m": np.array([25.0, 20.0, 10.0]),
        "ttc": np.ones(3),
        "lk": np.array([1.0, 1.0, 0.0]),
        "hc": np.ones(3),
    }
    np.testing.assert_allclose(proposal_scores(sub, "v2"), [0.5, 0.0, 11 / 14], rtol=1e-15)


def test_short_progress_counts_as_full():
    # max(raw x m) = 4 m <= 5 m: EP 1 for all in v2; in v1 too, except where m = 0.
    sub = {
        "nc": np.array([1.0, 0.0]),
        "dac": np.ones(2),
        "ddc": np.ones(2),
        "tlc": np.ones(2),
        "progress_m": np.array([4.0, 3.0]),
        "ttc": np.ones(2),
        "c": np.ones(2),
        "lk": np.ones(2),
        "hc": np.ones(2),
    }
    np.testing.assert_array_equal(proposal_scores(sub, "v1"), [1.0, 0.0])
    np.testing.assert_array_equal(proposal_scores(sub, "v2"), [1.0, 0.0])


def test_ties_go_to_the_first_proposal_the_slowest_on_the_centreline():
    # Ego at rest behind a stopped car 0.5 m ahead: no proposal moves (test_closed_idm),
    # all score alike, and argmax takes proposal 0: the centreline at 0.2 x the limit.
    car = AgentSpec("car", 4.049 + 0.5 + 2.25, 0.0)
    sc = straight_road(ego_speed=0.0, speed_limit=10.0, agents=[car])
    for version in ("v1", "v2"):
        plan = plan_pdm_closed(sc, version)
        assert np.all(plan.scores == plan.scores[0])
        assert plan.best == 0
        np.testing.assert_array_equal(plan.trajectory[:, 1], 0.0)


def test_a_red_light_costs_v2_only():
    # A red connector 2 m ahead of the bumper: every proposal's footprint reaches it
    # while braking, TLC 0 for all in v2 (all scores 0); v1 has no traffic-light metric
    # and its best (the fastest policy, EP 1) scores 1.
    sc = straight_road(ego_speed=10.0, intersection_x=6.049, red_from_step=0)
    assert plan_pdm_closed(sc, "v2").scores.max() == 0.0
    v1 = plan_pdm_closed(sc, "v1")
    assert v1.scores.max() == 1.0 and v1.best == 4
