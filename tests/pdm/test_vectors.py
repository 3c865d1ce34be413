"""The hand-derived test vectors of the NAVSIM scoring reference (section 5)."""

import math

import numpy as np
import pytest

from base.errors import UserError
from drive.pdm.combine import aggregate, combine, gaussian_weights, normalize_progress, two_stage_entry_score
from drive.pdm.comfort import extended_comfort
from drive.pdm.metrics import ddc_from_progress, lane_keeping_from_distances

V2_ONES = dict(nc=1.0, dac=1.0, ddc=1.0, tlc=1.0, ep=1.0, ttc=1.0, lk=1.0, hc=1.0, ec=1.0)


def test_v1_combination():
    sub = dict(nc=1.0, dac=1.0, ttc=1.0, ep=0.75, c=1.0)
    assert combine(sub, "v1") == pytest.approx(0.895833, abs=1e-6)
    assert combine({**sub, "nc": 0.5}, "v1") == pytest.approx(0.895833 / 2, abs=1e-6)


def test_v2_combination():
    assert combine({**V2_ONES, "ec": 0.0}, "v2") == pytest.approx(0.875)
    assert combine({**V2_ONES, "lk": 0.0, "ec": 0.0}, "v2") == pytest.approx(0.75)
    assert combine({**V2_ONES, "ddc": 0.5}, "v2") == pytest.approx(0.5)
    assert combine({**V2_ONES, "ec": float("nan")}, "v2") == pytest.approx(1.0)
    # One-stage runs that lose HC and EC cannot pass 12/16 (issue #178's ~0.65 on navtest).
    assert combine({**V2_ONES, "hc": 0.0, "ec": 0.0}, "v2") == pytest.approx(0.75)


def test_ego_progress_vectors():
    # PDM-Closed 20 m, agent 15 m, both compliant.
    assert normalize_progress([20.0, 15.0], [1.0, 1.0], "v1")[1] == pytest.approx(0.75)
    assert normalize_progress([20.0, 15.0], [1.0, 1.0], "v2")[1] == pytest.approx(0.75)
    # PDM-Closed non-compliant: the norm is the agent's own 15 m.
    assert normalize_progress([20.0, 15.0], [0.0, 1.0], "v1")[1] == pytest.approx(1.0)
    assert normalize_progress([20.0, 15.0], [0.0, 1.0], "v2")[1] == pytest.approx(1.0)
    # Norm below 5 m: EP is 1.
    assert normalize_progress([4.0, 3.0], [1.0, 1.0], "v1")[1] == 1.0
    assert normalize_progress([4.0, 3.0], [1.0, 1.0], "v2")[1] == 1.0
    # v2: agent 25 m with DDC 0.5 (masked 12.5), PDM 20 m: clip(25 / 20) = 1.
    assert normalize_progress([20.0, 25.0], [1.0, 0.5], "v2")[1] == pytest.approx(1.0)
    # v1: a broken multiplier zeroes EP, above and below the threshold.
    assert normalize_progress([20.0, 15.0], [1.0, 0.0], "v1")[1] == 0.0
    assert normalize_progress([4.0, 3.0], [1.0, 0.0], "v1")[1] == 0.0


def test_ddc_thresholds():
    assert list(ddc_from_progress([1.9, 3.0, 6.0, 8.0])) == [1.0, 0.5, 0.0, 0.0]


@pytest.mark.parametrize("run,expected", [(20, 0.0), (19, 1.0)])
def test_lane_keeping_run_length(run, expected):
    dist = np.zeros((1, 41))
    dist[0, 5 : 5 + run] = 0.6
    assert lane_keeping_from_distances(dist, np.zeros((1, 41), bool), 20, 0.5)[0] == expected


def test_lane_keeping_intersection_neither_counts_nor_resets():
    dist = np.full((1, 41), 0.6)
    inter = np.zeros((1, 41), bool)
    inter[0, 10:30] = True  # 10 off-centre steps, 20 skipped, 11 more: 21 counted in a row
    assert lane_keeping_from_distances(dist, inter, 20, 0.5)[0] == 0.0
    dist[0, 30] = 0.0  # a centred step outside the intersection resets the run
    assert lane_keeping_from_distances(dist, inter, 20, 0.5)[0] == 1.0


def test_gaussian_weights_and_entry_score():
    w = gaussian_weights(np.array([0.0, 0.5, 1.0]))
    raw = np.exp(-np.array([0.0, 0.25, 1.0]) / 0.2)
    assert raw == pytest.approx([1.0, 0.28650, 0.006738], abs=1e-5)
    assert w == pytest.approx([0.77325, 0.22154, 0.00521], abs=1e-5)
    scores = np.array([1.0, 0.6, 0.0])
    assert 0.9 * float(w @ scores) == pytest.approx(0.81556, abs=1e-5)
    entry = two_stage_entry_score(0.9, scores, w, 1.0, np.array([0.8]), np.array([1.0]))
    assert entry == pytest.approx(0.80778, abs=1e-5)
    assert gaussian_weights(np.array([100.0, 200.0])) == pytest.approx([0.5, 0.5])


def _states_with_signal(n):
    t = np.arange(n) * 0.1
    s = np.zeros((n, 11))
    s[:, 5] = 2.0 * np.sin(t * 2.0)  # ax
    s[:, 2] = 0.3 * np.sin(t)  # heading
    return s


def test_extended_comfort_alignment():
    # prev covers steps 0..40 of a signal, cur steps 5..45: cur[0:36] == prev[5:41].
    sig = _states_with_signal(46)
    cur, prev = sig[5:46], sig[0:41]
    score, rms = extended_comfort(cur, prev, 0.5)
    assert score == 1.0
    assert max(rms.values()) == pytest.approx(0.0, abs=1e-9)
    # Aligned the wrong way, the same plans disagree.
    score_bad, rms_bad = extended_comfort(prev, cur, 0.5)
    assert rms_bad["acceleration"] > 0.7 and score_bad == 0.0


def test_extended_comfort_rejects_far_frames():
    s = _states_with_signal(41)
    with pytest.raises(UserError, match="0.600 s apart"):
        extended_comfort(s, s, 0.6)


def test_aggregate_is_mean_of_scene_scores():
    rows = [dict(nc=1.0, dac=1.0, ttc=1.0, ep=1.0, c=1.0), dict(nc=0.0, dac=1.0, ttc=0.0, ep=0.0, c=1.0)]
    for r in rows:
        r["pdms"] = combine(r, "v1")
    out = aggregate(rows)
    assert out["pdms"] == pytest.approx(0.5)
    # Not the formula on averaged sub-scores (issue #116): that would be 0.5 * 8.5 / 12.
    assert combine({k: out[k] for k in ("nc", "dac", "ttc", "ep", "c")}, "v1") != pytest.approx(out["pdms"])
    assert out["num_scenes"] == 2.0


def test_aggregate_skips_nan_ec():
    out = aggregate([{"ec": float("nan"), "epdms": 1.0}, {"ec": 0.0, "epdms": 0.5}])
    assert out["ec"] == 0.0 and out["epdms"] == 0.75
    with pytest.raises(UserError):
        aggregate([])


def test_unknown_version():
    with pytest.raises(UserError, match="unknown 'v3'"):
        combine(V2_ONES, "v3")
    assert math.isfinite(combine(V2_ONES, "v2"))
