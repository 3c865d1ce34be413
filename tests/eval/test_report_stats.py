"""Bootstrap intervals and paired differences (drive/report/stats.py), and the report
sections built from them: rows with intervals, the filtered rows, event subsets, the
tables and the per-scene files."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from base.errors import UserError
from drive.report.metrics import EC_SIGNALS, SCORE_KEYS
from drive.report.scenes import COLUMNS, write_scene_tables
from drive.report.stats import DRAWS, Interval, bootstrap, fmt_interval, log_bootstrap, paired_difference
from drive.report.summary import build_report, read_report, scene_matrix
from drive.report.tables import paper_tables

PDMS, EPDMS = SCORE_KEYS.index("pdms"), SCORE_KEYS.index("epdms")


# ----------------------------------------------------------------------------- intervals


def test_constant_scores_give_a_zero_width_interval():
    iv = bootstrap([0.7] * 9)
    assert iv.lo == iv.mean == iv.hi and iv.n == 9 and iv.seeds == 1
    assert iv.mean == pytest.approx(0.7, abs=1e-15)


def test_the_interval_holds_the_mean_and_narrows_with_more_scenes():
    rng = np.random.default_rng(3)
    small, large = rng.random(20), rng.random(2000)
    for data in (small, large):
        iv = bootstrap(data)
        assert iv.lo < iv.mean < iv.hi and iv.mean == pytest.approx(data.mean(), abs=1e-15)
    # the width shrinks as 1/sqrt(n): 100x the scenes, about a tenth of the width
    ratio = (bootstrap(large).hi - bootstrap(large).lo) / (bootstrap(small).hi - bootstrap(small).lo)
    assert 0.05 < ratio < 0.2


def test_pinned_values_of_a_small_array():
    # Fixed generator: these numbers are the same on every run and machine.
    iv = bootstrap([0.25, 0.5, 0.75, 1.0, 0.0])
    assert (iv.mean, iv.lo, iv.hi, iv.n) == (
        pytest.approx(0.5, abs=1e-12),
        pytest.approx(0.2, abs=1e-12),
        pytest.approx(0.8, abs=1e-12),
        5,
    )
    d = paired_difference([0.25, 0.5, 0.75, 1.0, 0.0], [0.0, 0.5, 0.25, 1.0, 0.0])
    assert (d.mean, d.lo, d.hi) == (
        pytest.approx(0.15, abs=1e-12),
        pytest.approx(0.0, abs=1e-12),
        pytest.approx(0.35, abs=1e-12),
    )
    assert bootstrap([0.25, 0.5, 0.75, 1.0, 0.0]) == iv  # deterministic


def test_a_paired_difference_of_identical_scores_is_exactly_zero():
    a = np.random.default_rng(0).random(50)
    d = paired_difference(a, a.copy())
    assert (d.mean, d.lo, d.hi, d.n) == (0.0, 0.0, 0.0, 50)
    assert not d.excludes_zero


def test_a_paired_difference_cancels_the_shared_scene_spread():
    # b = a - 0.1 on every scene: the unpaired intervals overlap, the paired one is a point.
    a = np.random.default_rng(1).random(40)
    d = paired_difference(a, a - 0.1)
    assert d.lo == pytest.approx(0.1, abs=1e-12) and d.hi == pytest.approx(0.1, abs=1e-12)
    assert d.excludes_zero and bootstrap(a).lo < bootstrap(a - 0.1).hi


def test_nan_scenes_are_left_out_of_both_sides():
    a = [0.5, float("nan"), 1.0, 0.0]
    b = [0.25, 0.75, float("nan"), 0.0]
    assert bootstrap(a).n == 3 and bootstrap(a).mean == pytest.approx(0.5, abs=1e-15)
    d = paired_difference(a, b)
    assert d.n == 2 and d.mean == pytest.approx(0.125, abs=1e-15)
    empty = bootstrap([float("nan")] * 3)
    assert empty.n == 0 and np.isnan(empty.mean) and fmt_interval(empty) == "–"


def test_seeds_by_scenes():
    a = np.array([[0.25, 0.5, 0.75, np.nan], [0.5, 0.75, 1.0, 0.0]])
    iv = bootstrap(a)
    # a scene counts only where every seed scored it; the mean is over seeds and scenes
    assert (iv.n, iv.seeds) == (3, 2) and iv.mean == pytest.approx(0.625, abs=1e-15)
    assert iv.lo < iv.mean < iv.hi
    # one baseline row against every seed of a model
    base = np.array([0.25, 0.5, 0.75, 0.0])
    d = paired_difference(a, base)
    assert (d.n, d.seeds) == (3, 2) and d.mean == pytest.approx(0.125, abs=1e-15)
    with pytest.raises(ValueError, match="3 scenes against 4"):
        paired_difference(a[:, :3], base)
    with pytest.raises(ValueError, match="2 seeds against 3"):
        paired_difference(a, np.zeros((3, 4)))
    with pytest.raises(ValueError, match=r"expected \[scenes\] or \[seeds, scenes\]"):
        bootstrap(np.zeros((2, 2, 2)))


def test_interval_text():
    iv = Interval(0.912, 0.89, 0.931, 10)
    assert fmt_interval(iv) == "91.2 [89.0, 93.1]"
    assert fmt_interval(Interval(0.015, -0.004, 0.032, 10), signed=True) == "+1.5 [-0.4, +3.2]"
    assert fmt_interval(None) == "–" and fmt_interval(iv.to_json()) == "91.2 [89.0, 93.1]"


# ------------------------------------------------------------------------------ reports

N = 6
CV = [0.9, 0.8, 0.3, 0.5, 0.85, 0.6]  # scenes 0 and 4 trivial (> 0.8); scene 1 exactly 0.8: kept
HUMAN = [1.0, 0.9, 0.95, 0.7, 0.8, 1.0]  # scene 3 unsolvable (< 0.8); scene 4 exactly 0.8
MODEL = [0.5, 0.7, 0.9, 0.6, 0.8, 1.0]
EGO = [0.4, 0.6, 0.7, 0.6, 0.8, 0.9]
EVENTS = [(), ("red_light",), ("braking_lead", "curve"), (), ("pedestrian_crossing",), ("stop_and_go",)]
KEPT = [1, 2, 5]
CAMERA = [1, 2, 4]


def matrix(pdms: list[float]) -> np.ndarray:
    m = np.full((N, len(SCORE_KEYS)), 0.9)
    m[:, PDMS] = pdms
    m[:, EPDMS] = np.asarray(pdms) - 0.1
    return m


def crafted(replace: dict | None = None) -> dict:
    per = {
        ("brainwam", 2): matrix(MODEL),
        ("constant_velocity", None): matrix(CV),
        ("human", None): matrix(HUMAN),
        ("ego_status_mlp", None): matrix(EGO),
        **(replace or {}),
    }
    return build_report(per, N, {"variant": "brainwam", "action_steps": 3}, events=EVENTS)


def row(rows: list[dict], method: str) -> dict:
    return next(r for r in rows if r["method"] == method)


def test_rows_carry_intervals_and_paired_differences():
    report = crafted()
    model = row(report["rows"], "brainwam")
    assert model["pdms"] == pytest.approx(np.mean(MODEL), abs=1e-15) and model["scenes"] == N
    assert model["intervals"]["pdms"] == bootstrap(MODEL).to_json()
    assert model["intervals"]["epdms"] == bootstrap(np.asarray(MODEL) - 0.1).to_json()
    assert set(model["differences"]) == {"constant_velocity", "ego_status_mlp"}
    assert model["differences"]["ego_status_mlp"]["pdms"] == paired_difference(MODEL, EGO).to_json()
    assert model["differences"]["constant_velocity"]["pdms"]["mean"] == pytest.approx(
        np.mean(np.subtract(MODEL, CV)), abs=1e-15
    )
    # no row is compared with itself
    assert set(row(report["rows"], "constant_velocity")["differences"]) == {"ego_status_mlp"}
    assert set(row(report["rows"], "ego_status_mlp")["differences"]) == {"constant_velocity"}


def test_without_the_ego_mlp_row_only_constant_velocity_is_a_reference():
    per = {("brainwam", 2): matrix(MODEL), ("constant_velocity", None): matrix(CV), ("human", None): matrix(HUMAN)}
    report = build_report(per, N, {"variant": "brainwam"})
    assert all(set(r["differences"]) <= {"constant_velocity"} for r in report["rows"])
    assert "ego-MLP" not in paper_tables(report) and "| Δ vs CV |" in paper_tables(report)
    assert report["events"]["tagged"] is False and report["events"]["names"] == []
    assert report["camera_events"]["scenes"] == 0
    assert "records no events" in paper_tables(report)


def test_the_filtered_section_holds_the_same_rows_over_kept_scenes():
    report = crafted()
    f = report["filtered"]
    assert f["threshold"] == 0.8
    assert f["counts"] == {
        "total": 6,
        "kept": 3,
        "dropped_trivial": 2,
        "dropped_unsolvable": 1,
        "dropped_unscored": 0,
    }
    model = row(f["rows"], "brainwam")
    assert model["scenes"] == 3 and model["pdms"] == pytest.approx(np.mean([MODEL[i] for i in KEPT]), abs=1e-15)
    assert model["intervals"]["pdms"] == bootstrap([MODEL[i] for i in KEPT]).to_json()
    assert (
        model["differences"]["ego_status_mlp"]["pdms"]
        == paired_difference([MODEL[i] for i in KEPT], [EGO[i] for i in KEPT]).to_json()
    )
    assert [(r["method"], r["video_steps"]) for r in f["rows"]] == [
        (r["method"], r["video_steps"]) for r in report["rows"]
    ]


def test_event_subsets_and_camera_events():
    report = crafted()
    ev = report["events"]
    assert ev["tagged"] and ev["names"] == ["braking_lead", "red_light", "pedestrian_crossing", "stop_and_go", "curve"]
    assert ev["scenes"] == {"braking_lead": 1, "red_light": 1, "pedestrian_crossing": 1, "stop_and_go": 1, "curve": 1}
    cell = row(ev["rows"], "brainwam")["by_event"]["red_light"]
    assert cell["scenes"] == 1 and cell["pdms"]["mean"] == MODEL[1]
    cam = report["camera_events"]
    assert cam["events"] == ["red_light", "pedestrian_crossing", "braking_lead"] and cam["scenes"] == 3
    model = row(cam["rows"], "brainwam")
    assert model["scenes"] == 3 and model["pdms"] == pytest.approx(np.mean([MODEL[i] for i in CAMERA]), abs=1e-15)
    assert (
        model["differences"]["ego_status_mlp"]["pdms"]
        == paired_difference([MODEL[i] for i in CAMERA], [EGO[i] for i in CAMERA]).to_json()
    )


def test_tagged_scenes_without_any_event_print_one_line():
    per = {("brainwam", 2): matrix(MODEL), ("constant_velocity", None): matrix(CV)}
    report = build_report(per, N, {}, events=[()] * N)
    assert report["events"]["tagged"] and report["events"]["scenes"] == dict.fromkeys(report["events"]["names"], 0)
    md = paper_tables(report)
    assert "No evaluated scene's future overlaps an event window of its log." in md and "## Camera events" not in md


def test_a_method_without_a_plan_on_some_scenes_counts_only_its_scenes():
    human = matrix(HUMAN)
    human[0] = np.nan  # no human future on scene 0: the filter cannot judge it
    report = crafted({("human", None): human})
    assert row(report["rows"], "human")["scenes"] == 5
    assert row(report["rows"], "human")["differences"]["constant_velocity"]["pdms"]["n"] == 5
    assert report["filtered"]["counts"]["dropped_unscored"] == 1
    assert report["filtered"]["counts"]["dropped_trivial"] == 1


def test_tables_show_both_tables_with_scene_counts(tmp_path):
    report = crafted()
    md = paper_tables(report)
    heads = [ln for ln in md.splitlines() if ln.startswith("#")]
    assert heads == [
        "# Evaluation: 6 scenes, 3 action steps",
        "## NAVSIM v1 (PDMS), all 6 scenes",
        "## NAVSIM v2 (EPDMS), all 6 scenes",
        "## NAVSIM filter",
        "### NAVSIM v1 (PDMS), 3 of 6 scenes kept by the NAVSIM filter",
        "### NAVSIM v2 (EPDMS), 3 of 6 scenes kept by the NAVSIM filter",
        "## Events: PDMS per event subset (its scene count beside each event)",
        "## Camera events (red_light ∪ pedestrian_crossing ∪ braking_lead; 3 scenes)",
        "## EC: which bounds the failures cross",
    ]
    assert "| Method | Video steps | NC | DAC | TTC | C | EP | PDMS | Δ vs CV | Δ vs ego-MLP |" in md
    model = row(report["rows"], "brainwam")
    iv, d = model["intervals"]["pdms"], model["differences"]["constant_velocity"]["pdms"]
    line = next(ln for ln in md.splitlines() if ln.startswith("| BrainWAM | 2 |"))
    cells = [c.strip() for c in line.split("|")[1:-1]]
    assert cells[7] == f"{100 * model['pdms']:.1f} [{100 * iv['lo']:.1f}, {100 * iv['hi']:.1f}]"
    assert cells[8] == f"{100 * d['mean']:+.1f} [{100 * d['lo']:+.1f}, {100 * d['hi']:+.1f}]"
    assert "2 trivial (constant velocity PDMS > 0.8), 1 unsolvable (human PDMS < 0.8)" in md
    assert "| BrainWAM | 2 | 90.0 [90.0, 90.0] | 70.0 [70.0, 70.0] |" in md  # events: braking_lead, red_light
    # a report round-trips through report.json, and its bytes do not depend on the run
    (tmp_path / "report.json").write_text(json.dumps(report, allow_nan=False))
    back = read_report(tmp_path)
    assert back["filtered"]["counts"]["kept"] == 3 and paper_tables(back) == md
    assert json.dumps(crafted()) == json.dumps(report)


def test_scene_files_carry_the_filter_flag_events_and_stratum(tmp_path):
    records = [
        {
            "token": f"t{i}",
            "log": "L",
            "timestamp_s": 0.5 * i,
            "method": "constant_velocity",
            "video_steps": None,
            "navsim_filter": i in KEPT,
            "filter_reason": None if i in KEPT else "trivial",
            "stratum": "urban" if i else None,
            "events": list(EVENTS[i]),
            **dict(zip(SCORE_KEYS, matrix(CV)[i].tolist())),
        }
        for i in range(N)
    ]
    write_scene_tables(tmp_path, records)
    with open(tmp_path / "scenes.csv", newline="") as f:
        lines = list(csv.DictReader(f))
    assert list(lines[0]) == list(COLUMNS)
    assert [ln["navsim_filter"] for ln in lines] == ["false", "true", "true", "false", "false", "true"]
    assert lines[2]["events"] == "braking_lead;curve" and lines[0]["events"] == "" and lines[0]["stratum"] == ""
    data = json.loads((tmp_path / "scenes.json").read_text())
    assert data["records"][1]["navsim_filter"] is True and data["records"][2]["events"] == ["braking_lead", "curve"]


def test_scene_matrix_and_bad_shapes():
    m = scene_matrix([dict(zip(SCORE_KEYS, [0.5] * len(SCORE_KEYS))), None])
    assert m.shape == (2, len(SCORE_KEYS)) and np.isnan(m[1]).all() and (m[0] == 0.5).all()
    s = len(SCORE_KEYS)
    with pytest.raises(ValueError, match=rf"scores are \[2, {s}\], not \[3, {s}\]"):
        build_report({("brainwam", 0): m}, 3, {})


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda d: d["rows"][0].pop("intervals"), r"rows\[0\]\.intervals: missing or not an object"),
        (lambda d: d["rows"][0]["intervals"]["pdms"].pop("hi"), r"rows\[0\]\.intervals\.pdms: needs keys"),
        (lambda d: d["rows"][0]["intervals"]["epdms"].update(n=-1), r"intervals\.epdms\.n: expected a non-negative"),
        (
            lambda d: d["rows"][0]["differences"]["constant_velocity"]["pdms"].update(lo="x"),
            r"differences\.constant_velocity\.pdms\.lo: expected a number",
        ),
        (lambda d: d.pop("filtered"), "filtered: missing or not an object"),
        (lambda d: d["filtered"]["counts"].update(kept=4), r"filtered\.counts: kept and dropped do not add up"),
        (lambda d: d["filtered"]["rows"][1].pop("pdms"), r"filtered\.rows\[1\]: missing key 'pdms'"),
        (lambda d: d["events"].update(tagged="yes"), r"events\.tagged: expected true or false"),
        (lambda d: d["events"]["rows"][0]["by_event"].pop("curve"), r"by_event\.curve: missing or not an object"),
        (lambda d: d["camera_events"].update(scenes=None), r"camera_events\.scenes: expected a non-negative"),
        (lambda d: d.update(version=4), "not a brainwam-eval-report report of version 1 or 2 or 3"),
        (lambda d: d.pop("ec"), "ec: missing or not an object"),
        (
            lambda d: d["ec"]["rows"][0]["over_bound"].pop("jerk"),
            r"ec\.rows\[0\]\.over_bound\.jerk: expected a non-negative",
        ),
        (lambda d: d["ec"]["rows"][1].update(failed=-1), r"ec\.rows\[1\]\.failed: expected a non-negative"),
        (lambda d: d["ec"]["bounds"].pop("yaw_rate"), r"ec\.bounds\.yaw_rate: expected a number"),
    ],
)
def test_a_malformed_report_is_refused_naming_the_key(tmp_path, edit, message):
    data = json.loads(json.dumps(crafted()))
    edit(data)
    (tmp_path / "report.json").write_text(json.dumps(data))
    with pytest.raises(UserError, match=message):
        read_report(tmp_path)


def test_ec_section_counts_failures_by_bound_and_against_the_human():
    ec, sig = SCORE_KEYS.index("v2_ec"), {s: SCORE_KEYS.index(f"v2_ec_{s}") for s in EC_SIGNALS}

    def ec_matrix(scores: list[float], over: dict[str, list[int]]) -> np.ndarray:
        m = matrix(MODEL)
        m[:, ec] = scores
        for col in sig.values():
            m[:, col] = np.where(np.isnan(scores), np.nan, 0.0)  # within every bound
        for s, scenes in over.items():
            m[scenes, sig[s]] = {"acceleration": 0.71, "jerk": 0.51, "yaw_rate": 0.11, "yaw_accel": 0.11}[s]
        return m

    nan = float("nan")
    human = ec_matrix([nan, 1, 1, 0, 1, 1], {"jerk": [3]})
    model = ec_matrix([nan, 0, 1, 0, 0, 1], {"jerk": [1, 3], "yaw_rate": [1, 4], "yaw_accel": [4]})
    # a signal exactly at its bound is within it (EC needs RMS <= bound), even on a failure
    model[1, sig["acceleration"]] = 0.7
    report = crafted({("brainwam", 2): model, ("human", None): human})
    assert report["ec"]["bounds"] == {"acceleration": 0.7, "jerk": 0.5, "yaw_rate": 0.1, "yaw_accel": 0.1}
    got = {(r["method"], r["video_steps"]): r for r in report["ec"]["rows"]}
    bw = got[("brainwam", 2)]
    assert (bw["scored"], bw["failed"]) == (5, 3)
    assert bw["over_bound"] == {"acceleration": 0, "jerk": 2, "yaw_rate": 2, "yaw_accel": 1}
    assert bw["failed_where_human_passes"] == 2  # scenes 1 and 4; the human fails scene 3 too
    assert "failed_where_human_passes" not in got[("human", None)]
    assert got[("human", None)]["over_bound"]["jerk"] == 1
    md = paper_tables(report)
    assert "| BrainWAM | 2 | 5 | 3 | 0 | 2 | 2 | 1 | 2 |" in md


def test_a_version_2_report_is_still_read(tmp_path):
    data = json.loads(json.dumps(crafted()))
    data["version"] = 2
    data.pop("ec")
    for section in (data, data["filtered"], data["camera_events"]):
        section["rows"] = [{k: v for k, v in r.items() if not k.startswith("v2_ec_")} for r in section["rows"]]
    (tmp_path / "report.json").write_text(json.dumps(data))
    back = read_report(tmp_path)
    assert back["version"] == 2 and "ec" not in back
    assert np.isnan(back["rows"][0]["v2_ec_jerk"]) and np.isnan(back["filtered"]["rows"][0]["v2_ec_jerk"])
    assert back["rows"][0]["v2_ec"] == data["rows"][0]["v2_ec"]
    assert "## EC" not in paper_tables(back)


def test_a_version_1_report_is_still_read(tmp_path):
    data = json.loads(json.dumps(crafted()))
    v1 = {k: v for k, v in data.items() if k not in ("filtered", "events", "camera_events", "intervals")}
    v1["version"] = 1
    v1["rows"] = [{k: v for k, v in r.items() if k not in ("intervals", "differences")} for r in data["rows"]]
    (tmp_path / "report.json").write_text(json.dumps(v1))
    back = read_report(tmp_path)
    assert back["version"] == 1 and back["rows"][0]["pdms"] == data["rows"][0]["pdms"]
    assert "## NAVSIM v1 (PDMS), 6 scenes" in paper_tables(back)


def test_draws_are_the_documented_count():
    assert DRAWS == 2000


# --------------------------------------------------------------------------- by log

LOGS = ["a", "a", "a", "b", "b", "c"]  # kept scenes 1, 2 (log a) and 5 (log c)


def test_resampling_logs_spans_the_logs_own_means():
    # Two logs of constant values: scenes resampled give a narrow interval around the
    # pooled mean, logs resampled span from one log's value to the other's.
    values = [1.0] * 10 + [0.0] * 30
    logs = ["x"] * 10 + ["y"] * 30
    iv = log_bootstrap(values, logs)
    assert iv.mean == pytest.approx(0.25) and iv.n == 40
    assert (iv.lo, iv.hi) == (0.0, 1.0)  # a quarter of the draws hold only y, a quarter only x
    narrow = bootstrap(values)
    assert 0.05 < narrow.lo < 0.25 < narrow.hi < 0.45
    assert log_bootstrap([0.5, float("nan"), 0.7], ["x", "y", "x"]).to_json() == Interval(0.6, 0.6, 0.6, 2).to_json()
    # seeds are resampled too: one log, two seeds of constant scores
    two = log_bootstrap([[1.0, 1.0], [0.0, 0.0]], ["x", "x"])
    assert (two.mean, two.lo, two.hi, two.seeds) == (0.5, 0.0, 1.0, 2)
    with pytest.raises(ValueError, match="one log per scene expected"):
        log_bootstrap([1.0, 2.0, 3.0], ["x", "y"])


def test_the_by_log_section_resamples_logs_and_gives_each_logs_mean():
    per = {
        ("brainwam", 2): matrix(MODEL),
        ("constant_velocity", None): matrix(CV),
        ("human", None): matrix(HUMAN),
        ("ego_status_mlp", None): matrix(EGO),
    }
    strata = ["s/a"] * 3 + ["s/b"] * 2 + ["s/c"]
    report = build_report(per, N, {"variant": "brainwam"}, events=EVENTS, logs=LOGS, strata=strata)
    section = report["by_log"]
    assert section["logs"] == [
        {"log": "a", "stratum": "s/a", "scenes": 3, "kept": 2},
        {"log": "b", "stratum": "s/b", "scenes": 2, "kept": 0},
        {"log": "c", "stratum": "s/c", "scenes": 1, "kept": 1},
    ]
    pairs = [(r["method"], r["video_steps"], r["reference"]) for r in section["rows"]]
    assert pairs == [
        ("brainwam", 2, "constant_velocity"),
        ("brainwam", 2, "ego_status_mlp"),
        ("ego_status_mlp", None, "constant_velocity"),
    ]
    vs_mlp = section["rows"][1]
    diff = np.subtract(MODEL, EGO)
    assert vs_mlp["all"]["pdms"] == log_bootstrap(diff, LOGS).to_json()
    assert vs_mlp["kept"]["pdms"] == log_bootstrap(diff[KEPT], np.asarray(LOGS)[KEPT]).to_json()
    assert vs_mlp["per_log"]["a"]["all"]["pdms"] == pytest.approx(np.mean(diff[:3]), abs=1e-15)
    assert vs_mlp["per_log"]["a"]["kept"]["pdms"] == pytest.approx(np.mean(diff[1:3]), abs=1e-15)
    assert vs_mlp["per_log"]["b"]["kept"]["pdms"] is None  # no kept scene
    text = paper_tables(report)
    assert "## By log: the differences with whole logs resampled (3 logs)" in text
    want = fmt_interval(vs_mlp["all"]["pdms"], signed=True)
    assert f"| BrainWAM (2 video steps) − Ego-status MLP | {want} |" in text
    assert f"| b | s/b | 2 | 0 | {100 * np.mean(np.subtract(MODEL, CV)[3:5]):+.1f} | – |" in text


def test_without_logs_there_is_no_by_log_section():
    report = crafted()
    assert "by_log" not in report and "By log" not in paper_tables(report)
