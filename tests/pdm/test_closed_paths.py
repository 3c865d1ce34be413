"""PDM-Closed's paths, start and reference as NAVSIM builds them.

- Paths (`utils/pdm_path.py`, `pdm_geometry_utils.parallel_discrete_path`): vertices with
  nuPlan's per-lane headings (`compute_linestring_heading`: towards the next vertex, the
  last repeating the one before; a lane boundary is a repeated vertex in the centreline);
  poses at arc length s interpolate x, y and the unwrapped heading linearly, s clipped to
  [1e-5, length]; the 1 m offsets shift every vertex along its own heading + pi/2.
- Proposals (`abstract_pdm_closed_planner._get_proposal_paths`, `PDMProposalManager`):
  [centreline, -1 m, +1 m] x 5 policies; each starts at the ego projected onto its path.
- Start (`abstract_pdm_planner._get_starting_lane`): among the on-route lanes meeting the
  rear axle, the smallest |heading error| at the nearest centreline vertex; else the first
  on-route lane holding the ego's centre, else the nearest to its footprint. Its speed
  limit sets the targets (none: 15 m/s, `BatchIDMPolicy.update`).
- Reference (`generate_trajectory`, `evaluate/pdm_score.get_trajectory_as_array`): the
  winner's 0.1 s poses stamped t0_us + 100000 k, sampled at int((k 0.1 + t0_s) 1e6) us,
  clipped, x, y and the unwrapped heading linear; these 41 poses are what the scorer's
  tracker follows.
"""

from dataclasses import replace

import numpy as np
import pytest

from drive.pdm import Lanes, with_reference_states
from drive.pdm.closed import plan_pdm_closed, reference_rows, sample_reference, starting_lane
from drive.pdm.crafted import straight_road
from drive.pdm.inputs import EgoState, Route
from drive.pdm.route_path import RoutePath, vertex_headings
from drive.pdm.simulate import simulate


def test_headings_per_lane_run():
    xy = np.array([[0, 0], [1, 0], [1, 1], [1, 1], [2, 1], [3, 2]], float)
    np.testing.assert_allclose(vertex_headings(xy), [0, np.pi / 2, np.pi / 2, 0, np.pi / 4, np.pi / 4], atol=1e-15)


def test_interpolation_and_offset_follow_the_vertex_headings():
    path = RoutePath.from_centerline(np.array([[0, 0], [10, 0], [10, 10]], float))  # headings 0, pi/2, pi/2
    np.testing.assert_allclose(path.interpolate(np.array([5.0])), [[5.0, 0.0, np.pi / 4]], atol=1e-15)
    np.testing.assert_allclose(path.interpolate(np.array([-3.0]))[0], [1e-5, 0.0, np.pi / 2 * 1e-6], atol=1e-15)
    left = path.offset(1.0)  # (0, 0) -> (0, 1); (10, 0) heading pi/2 -> (9, 0); (10, 10) -> (9, 10)
    np.testing.assert_allclose(left.xy, [[0, 1], [9, 0], [9, 10]], atol=1e-15)
    assert left.length == pytest.approx(np.hypot(9, 1) + 10, abs=1e-12)


def test_proposals_start_at_the_ego_projected_on_their_path():
    sc = straight_road()
    sc = replace(sc, ego=EgoState(0.0, 0.5, 0.02, 10.0))
    plan = plan_pdm_closed(sc)
    np.testing.assert_array_equal(plan.proposals[[0, 5, 10], 0], [[0, 0, 0], [0, -1, 0], [0, 1, 0]])
    np.testing.assert_array_equal(plan.reference[0], plan.proposals[plan.best, 0])  # not the ego's pose
    np.testing.assert_array_equal(plan.states[0], sc.ego.to_array())


def test_starting_lane_by_heading_error():
    # Two on-route lanes over the ego: `east` (heading 0) and a diagonal one (heading
    # 0.5); the ego heads 0.4: the diagonal lane (error 0.1 < 0.4) sets the limit 7.
    sc = straight_road()
    m = sc.map
    diag = np.array([[-10.0, -5.46], [10.0, 5.46]])  # atan(10.92 / 20) = 0.4996
    ring = np.array([[-12.0, -8.0], [12.0, 4.0], [8.0, 9.0], [-12.0, -3.0]])
    lanes = Lanes(
        m.lanes.ids + ("diag",),
        m.lanes.polygons + (ring,),
        m.lanes.centerlines + (diag,),
        np.append(m.lanes.speed_limits_mps, 7.0),
    )
    sc = replace(sc, map=replace(m, lanes=lanes), route=Route(("east", "diag"), sc.route.centerline))
    assert starting_lane(sc) == ("east", 10.0)
    turned = replace(sc, ego=EgoState(0.0, 0.0, 0.4, 10.0))
    assert starting_lane(turned) == ("diag", 7.0)


def test_starting_lane_off_the_route_and_unknown_limit():
    # The ego on the oncoming lane (off route): the nearest on-route lane to its footprint.
    sc = straight_road(ego_y=3.5)
    assert starting_lane(sc) == ("east", 10.0)
    m = sc.map
    lanes = replace(m.lanes, speed_limits_mps=np.full(len(m.lanes), np.nan))
    unknown = replace(straight_road(), map=replace(m, lanes=lanes))
    assert starting_lane(unknown) == ("east", None)
    plan = plan_pdm_closed(unknown)  # targets 0.2 .. 1.0 x 15 m/s
    assert plan.speed_limit is None and plan.reference[-1, 0] > 45.0


def test_reference_sampled_at_navsims_microseconds():
    # t0 = 1.6e15 us: the float seconds of some query times truncate a microsecond early,
    # so those poses lie 1e-5 of a step before the knot.
    t0_us = 1_600_000_000_123_457
    poses = np.stack([np.arange(51.0), np.zeros(51), np.zeros(51)], 1)  # x = step index
    out = sample_reference(poses, t0_us)
    query = [int(t * 1e6) for t in (np.arange(0.0, 4.0 + 0.1, 0.1) + t0_us * 1e-6).tolist()]
    expected = (np.clip(query, t0_us, None) - t0_us) / 100000
    np.testing.assert_allclose(out[:, 0], expected, rtol=0, atol=1e-12)
    assert np.any(out[:, 0] != np.arange(41.0))


def test_the_tracker_follows_the_0_1_s_reference_not_the_0_5_s_plan():
    sc = straight_road(speed_limit=15.0)
    cached = with_reference_states(sc)
    plan = plan_pdm_closed(sc, "v2")
    expected = simulate(reference_rows(plan.reference)[None], sc.ego, sc.vehicle)[0]
    np.testing.assert_array_equal(cached.pdm_closed_reference_states["v2"], expected)
    # the 8 poses at 0.5 s, re-interpolated, are tracked differently
    assert np.abs(cached.pdm_closed_states[:, :2] - expected[:, :2]).max() > 1e-3
