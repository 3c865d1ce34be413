"""compare_reports, and the report building blocks: rows, means, EC links, tables, report.json checks."""

from __future__ import annotations

import json
import math
import shutil

import pytest

import stages.compare_reports as cr
from base.errors import UserError
from drive.report.eval_report import pick_plot_scenes
from drive.report.metrics import SCORE_KEYS, V1_KEYS, V2_KEYS, flat_row, mean_rows
from drive.report.score import link_previous
from drive.report.summary import build_report, json_safe, read_report, scene_matrix
from drive.report.tables import paper_tables, pct
from tasks.planning import batches
from tests.eval.conftest import artifact, make_ctx


def scores(v: float, ec: float = float("nan")):
    v1 = {k: v for k in V1_KEYS}
    v2 = {k: v for k in V2_KEYS} | {"ec": ec, "nc": 1.0}
    return v1, v2


def test_flat_rows_keep_v1_unprefixed_and_v2_prefixed():
    v1, v2 = scores(0.5)
    v1["nc"] = 0.0
    row = flat_row(v1, v2)
    assert list(row) == list(SCORE_KEYS)
    assert (row["nc"], row["v2_nc"], row["pdms"], row["epdms"]) == (0.0, 1.0, 0.5, 0.5)
    assert math.isnan(row["v2_ec"])


def test_means_skip_nan_and_the_report_is_strict_json():
    rows = [flat_row(*scores(0.2)), flat_row(*scores(0.6, ec=0.5)), flat_row(*scores(1.0, ec=1.0))]
    m = mean_rows(rows)
    assert m["pdms"] == pytest.approx(0.6) and m["v2_ec"] == pytest.approx(0.75)
    report = build_report(
        {
            ("brainwam", 1): scene_matrix([rows[0], None, None]),
            ("human", None): scene_matrix(rows),
            ("brainwam", 0): scene_matrix(rows),
        },
        3,
        {"variant": "brainwam", "action_steps": 3},
    )
    assert [(r["method"], r["video_steps"]) for r in report["rows"]] == [
        ("brainwam", 0),
        ("brainwam", 1),
        ("human", None),
    ]
    assert report["rows"][1]["scenes"] == 1 and report["rows"][0]["scenes"] == 3
    assert report["rows"][1]["v2_ec"] is None  # only NaN there -> null
    text = json.dumps(report, allow_nan=False)
    assert json.loads(text)["scenes"] == 3
    assert json_safe([float("inf"), 1.0]) == [None, 1.0]
    tables = paper_tables(report)
    # v2 table (v2 NC 100): one scene, so the interval is the mean itself; no reference rows, no Δ
    assert "| BrainWAM | 1 | 100.0 | 20.0 | 20.0 | 20.0 | 20.0 | 20.0 | 20.0 | 20.0 | – | 20.0 [20.0, 20.0] |" in tables
    # no constant-velocity row: the filter cannot judge any scene
    assert report["filtered"]["counts"] == {
        "total": 3,
        "kept": 0,
        "dropped_trivial": 0,
        "dropped_unsolvable": 0,
        "dropped_unscored": 3,
    }
    assert pct(None) == "–" and pct(0.8951) == "89.5"


def test_frames_link_to_their_predecessor_within_a_log():
    scenes = link_previous(
        [("c", "L1", 11.0), ("a", "L1", 10.0), ("b", "L1", 10.5), ("d", "L2", 10.5), ("e", "L2", 12.0)]
    )
    assert [(s.token, s.previous) for s in scenes] == [("a", None), ("b", "a"), ("c", "b"), ("d", None), ("e", None)]


def test_batches_and_plot_picks():
    assert [list(b) for b in batches(7, 3)] == [[0, 1, 2], [3, 4, 5], [6]]
    assert pick_plot_scenes(10, 3) == [0, 4, 9] or pick_plot_scenes(10, 3) == [0, 5, 9]
    assert pick_plot_scenes(2, 5) == [0, 1] and pick_plot_scenes(5, 0) == [] and pick_plot_scenes(5, 1) == [0]


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda d: d.update(format="x"), "not a brainwam-eval-report"),
        (lambda d: d.update(rows=[]), "'rows' missing or empty"),
        (lambda d: d.update(scenes=0), "'scenes' must be a positive integer"),
        (lambda d: d["rows"][1].pop("epdms"), r"rows\[1\]: missing key 'epdms'"),
        (lambda d: d["rows"][0].update(pdms="high"), r"rows\[0\].pdms: expected a number"),
        (lambda d: d["rows"][0].update(video_steps=1.5), r"rows\[0\].video_steps"),
    ],
)
def test_a_malformed_report_is_refused_naming_the_key(eval_report, tmp_path, edit, message):
    data = json.loads((eval_report[0] / "report.json").read_text())
    edit(data)
    (tmp_path / "report.json").write_text(json.dumps(data))
    with pytest.raises(UserError, match=message):
        read_report(tmp_path)
    (tmp_path / "report.json").write_text("{")
    with pytest.raises(UserError, match="not valid JSON"):
        read_report(tmp_path / "report.json")


def test_compare_reports_builds_one_table(eval_report, tmp_path):
    report_dir, _ = eval_report
    inputs = {
        "brainwam": artifact("eval_brainwam", "report", report_dir),
        "vla_only": artifact("eval_vla", "report", report_dir),
    }
    summary = cr.main(make_ctx(cr.PROGRAM, {"video_steps": 2}, inputs, tmp_path / "out"))
    comp = json.loads((tmp_path / "out" / "comparison.json").read_text())
    labels = [r["label"] for r in comp["rows"]]
    assert labels == ["VLA-only", "BrainWAM (stage 3 frozen)", "constant_velocity", "human", "pdm_closed"]
    src = read_report(report_dir)
    k2 = next(r for r in src["rows"] if r["method"] == "brainwam" and r["video_steps"] == 2)
    assert comp["rows"][0]["pdms"] == pytest.approx(k2["pdms"]) and comp["rows"][0]["paper_pdms"] == 86.1
    assert summary["vla_only/pdms"] == pytest.approx(k2["pdms"])
    md = (tmp_path / "out" / "comparison.md").read_text()
    assert "| VLA-only | 86.1 |" in md and "| Human (expert) | – |" in md


def test_compare_reports_refuses_incomparable_inputs(eval_report, tmp_path):
    report_dir, _ = eval_report
    other = tmp_path / "other"
    shutil.copytree(report_dir, other)
    data = json.loads((other / "report.json").read_text())
    data["inputs"]["metric_cache"]["id"] = "another-cache"
    (other / "report.json").write_text(json.dumps(data))
    good = artifact("eval_a", "report", report_dir)
    with pytest.raises(UserError, match="input brainwam .* scored other scenes than input cab_only"):
        cr.main(
            make_ctx(
                cr.PROGRAM, {}, {"brainwam": good, "cab_only": artifact("eval_b", "report", other)}, tmp_path / "o1"
            )
        )
    with pytest.raises(UserError, match=r"no model row at 1 video steps \(has \[0, 2, 3\]\)"):
        cr.main(make_ctx(cr.PROGRAM, {"video_steps": 1}, {"brainwam": good}, tmp_path / "o2"))
    with pytest.raises(UserError, match="no report inputs"):
        cr.main(make_ctx(cr.PROGRAM, {}, {}, tmp_path / "o3"))


# -- compare_reports over several seeds, on crafted reports ------------------------------

TOKENS = [f"tok{i}" for i in range(6)]


def crafted_report(
    root,
    name: str,
    model: dict,
    *,
    cache: str = "mc-1",
    variant: str = "brainwam",
    seed: int = 0,
    flags=None,
    logs=None,
):
    """A report folder: report.json rows that are the means of the scenes.json records.
    `model` maps (method, video_steps) -> per-scene PDMS list (None: no plan for that scene);
    every other score of a scene is derived from its PDMS, EC is missing on the first scene.
    `flags`: per scene (kept by the NAVSIM filter, events), written into every record;
    `logs`: per scene its log (default: one log, "L")."""
    records, rows = [], []
    for (method, k), pdms in model.items():
        per_scene = []
        for token, p in zip(TOKENS, pdms):
            if p is None:
                continue
            rec = {key: p for key in SCORE_KEYS} | {"epdms": p / 2, "ep": 1 - p, "progress_m": 10 * p}
            rec["v2_ec"] = None if token == TOKENS[0] else p / 4
            per_scene.append(rec)
            log = "L" if logs is None else logs[TOKENS.index(token)]
            where = {"token": token, "log": log, "timestamp_s": 0.0, "method": method, "video_steps": k}
            if flags is not None:
                kept, events = flags[TOKENS.index(token)]
                where |= {"navsim_filter": kept, "events": list(events)}
            records.append(where | rec)
        row = mean_rows([{key: float("nan") if r[key] is None else r[key] for key in SCORE_KEYS} for r in per_scene])
        rows.append({"method": method, "video_steps": k, "scenes": len(per_scene), **row})
    out = root / name
    out.mkdir(parents=True)
    report = {
        "format": "brainwam-eval-report",
        "version": 1,
        "scenes": len(TOKENS),
        "rows": rows,
        "variant": variant,
        "seed": seed,
        "inputs": {"metric_cache": {"id": cache}},
    }
    (out / "report.json").write_text(json.dumps(json_safe(report)))
    (out / "scenes.json").write_text(json.dumps(json_safe({"columns": ["token", "method"], "records": records})))
    return out


CV = [0.9, 0.8, 0.95, 0.7, 0.85, 0.6]
HUMAN = [1.0, 0.9, 1.0, 0.8, 0.95, 0.9]
MODEL = {  # seed -> per-scene PDMS of the model at 2 video steps
    0: [0.7, 0.9, 0.6, 0.8, 0.75, 0.5],
    1: [0.8, 0.85, 0.7, 0.9, 0.6, 0.55],
    2: [0.65, 0.95, 0.8, 0.7, 0.9, 0.45],
}


def seeds_of_a_row(tmp_path, row: str = "brainwam", **kw) -> dict:
    """Three seed reports of one row, given in an order other than the seeds'."""
    return {
        f"{row}@{s}": artifact(
            f"eval_{row}@{s}",
            "report",
            crafted_report(
                tmp_path,
                f"{row}{s}",
                {("brainwam", 2): MODEL[s], ("constant_velocity", None): CV, ("human", None): HUMAN},
                seed=s,
                **kw,
            ),
        )
        for s in (2, 0, 1)
    }


def test_compare_reports_gives_each_row_the_mean_over_seeds_with_its_interval(tmp_path):
    import numpy as np

    from drive.report.stats import bootstrap, fmt_interval, paired_difference

    inputs = seeds_of_a_row(tmp_path)
    single = crafted_report(
        tmp_path,
        "vla",
        {("brainwam", 2): MODEL[0], ("constant_velocity", None): CV, ("human", None): HUMAN},
        variant="vla-only",
    )
    inputs["vla_only"] = artifact("eval_vla_only", "report", single)
    summary = cr.main(make_ctx(cr.PROGRAM, {"video_steps": 2}, inputs, tmp_path / "out"))
    comp = json.loads((tmp_path / "out" / "comparison.json").read_text())
    rows = {r["label"]: r for r in comp["rows"]}
    assert list(rows) == ["VLA-only", "BrainWAM (stage 3 frozen)", "constant_velocity", "human"]

    row = rows["BrainWAM (stage 3 frozen)"]
    model = np.array([MODEL[s] for s in (0, 1, 2)])
    assert row["inputs"] == ["brainwam@0", "brainwam@1", "brainwam@2"] and row["seeds"] == ["0", "1", "2"]
    assert row["report_seeds"] == [0, 1, 2]
    assert row["pdms"] == pytest.approx(model.mean(), abs=1e-12)
    assert row["epdms"] == pytest.approx(model.mean() / 2, abs=1e-12)
    assert row["v2_ec"] == pytest.approx((model[:, 1:] / 4).mean(), abs=1e-12)  # the first scene has no EC
    assert row["per_seed"]["pdms"] == pytest.approx(model.mean(axis=1).tolist(), abs=1e-12)
    iv = bootstrap(model).to_json()
    assert row["intervals"]["pdms"] == pytest.approx(iv, abs=1e-12)
    assert (iv["n"], iv["seeds"]) == (6, 3) and iv["lo"] < iv["mean"] < iv["hi"]
    assert row["intervals"]["epdms"] == pytest.approx(bootstrap(model / 2).to_json(), abs=1e-12)
    diff = paired_difference(model, np.array([CV] * 3)).to_json()
    assert row["vs_constant_velocity"]["pdms"] == pytest.approx(diff, abs=1e-12)
    assert diff["mean"] == pytest.approx(model.mean() - np.mean(CV), abs=1e-12)
    assert diff["lo"] < diff["mean"] < diff["hi"] and (diff["n"], diff["seeds"]) == (6, 3)

    one = rows["VLA-only"]
    assert one["seeds"] == [""] and one["intervals"]["pdms"] == pytest.approx(bootstrap(MODEL[0]).to_json())
    assert rows["constant_velocity"]["vs_constant_velocity"] is None
    assert rows["human"]["vs_constant_velocity"]["pdms"] == pytest.approx(paired_difference(HUMAN, CV).to_json())
    assert summary["brainwam/pdms"] == pytest.approx(model.mean()) and summary["brainwam/pdms_lo"] == iv["lo"]

    md = (tmp_path / "out" / "comparison.md").read_text()
    assert (
        f"| BrainWAM (stage 3 frozen) | 89.5 | {fmt_interval(iv)} | {fmt_interval(row['intervals']['epdms'])} |" in md
    )
    per_seed = ", ".join(f"{s}: {100 * v:.1f}" for s, v in zip("012", model.mean(axis=1)))
    assert f"| BrainWAM (stage 3 frozen) | 3 | {per_seed} |" in md
    assert f"| {fmt_interval(diff, signed=True)} |" in md and "| Constant velocity | 1 |" in md


def test_the_ego_mlp_row_takes_the_baseline_row_of_its_reports(tmp_path):
    from drive.report.stats import bootstrap

    mlp = {0: [0.5, 0.6, 0.4, 0.7, 0.5, 0.3], 1: [0.55, 0.6, 0.45, 0.65, 0.5, 0.35]}
    inputs = {
        f"ego_mlp@{s}": artifact(
            f"eval_vla@{s}",
            "report",
            crafted_report(
                tmp_path,
                f"v{s}",
                {
                    ("brainwam", 2): MODEL[s],
                    ("constant_velocity", None): CV,
                    ("ego_status_mlp", None): mlp[s],
                },
                variant="vla-only",
            ),
        )
        for s in (0, 1)
    }
    cr.main(make_ctx(cr.PROGRAM, {}, inputs, tmp_path / "out"))
    rows = json.loads((tmp_path / "out" / "comparison.json").read_text())["rows"]
    assert [r["label"] for r in rows] == ["Ego-status MLP", "constant_velocity"]  # not again as a planner
    assert rows[0]["video_steps"] is None and rows[0]["seeds"] == ["0", "1"]
    assert rows[0]["intervals"]["pdms"] == pytest.approx(bootstrap([mlp[0], mlp[1]]).to_json())
    plain = {"ego_mlp": artifact("eval_x", "report", crafted_report(tmp_path, "x", {("brainwam", 2): MODEL[0]}))}
    with pytest.raises(UserError, match="input ego_mlp .* has no ego_status_mlp row"):
        cr.main(make_ctx(cr.PROGRAM, {}, plain, tmp_path / "o"))


def test_a_spec_labels_an_extra_row_and_a_bad_label_is_one_line(tmp_path):
    inputs = {
        "other_1": artifact(
            "eval_l",
            "report",
            crafted_report(tmp_path, "l", {("brainwam", 2): MODEL[0], ("constant_velocity", None): CV}),
        ),
    }
    cr.main(make_ctx(cr.PROGRAM, {"labels": ["other_1=BrainWAM, λ = 0.5"]}, inputs, tmp_path / "out"))
    rows = json.loads((tmp_path / "out" / "comparison.json").read_text())["rows"]
    assert rows[0]["label"] == "BrainWAM, λ = 0.5"
    cr.main(make_ctx(cr.PROGRAM, {}, inputs, tmp_path / "plain"))
    plain = json.loads((tmp_path / "plain" / "comparison.json").read_text())["rows"]
    assert plain[0]["label"] == "BrainWAM"  # no label given: its variant's name
    for bad in (["other_9=x"], ["other_1"], ["other_1="]):
        with pytest.raises(UserError, match='labels: .* is not "ROW=LABEL"'):
            cr.main(make_ctx(cr.PROGRAM, {"labels": bad}, inputs, tmp_path / "bad"))


def test_compare_reports_refuses_seeds_it_cannot_pair(tmp_path):
    def run(inputs, out):
        cr.main(make_ctx(cr.PROGRAM, {}, inputs, tmp_path / out))

    inputs = seeds_of_a_row(tmp_path / "a")
    other = crafted_report(tmp_path, "other", {("brainwam", 2): MODEL[0][:5] + [None]}, seed=3)
    data = json.loads((other / "scenes.json").read_text())
    data["records"] = [r for r in data["records"] if r["token"] != TOKENS[-1]]
    with pytest.raises(UserError, match=r"input brainwam@3 \(eval_b:v1\) scored other scenes than input brainwam@0"):
        run({**inputs, "brainwam@3": artifact("eval_b", "report", other)}, "o1")
    (tmp_path / "a" / "brainwam1" / "scenes.json").unlink()
    with pytest.raises(UserError, match=r"input brainwam@1 .*scenes.json: missing"):
        run(inputs, "o2")
    bad = seeds_of_a_row(tmp_path / "b")
    scenes = tmp_path / "b" / "brainwam2" / "scenes.json"
    data = json.loads(scenes.read_text())
    data["records"][3]["pdms"] += 0.1
    scenes.write_text(json.dumps(data))
    with pytest.raises(UserError, match="input brainwam@2 .*: scenes.json gives brainwam pdms .*, report.json"):
        run(bad, "o3")
    data["records"][3]["pdms"] = "high"
    scenes.write_text(json.dumps(data))
    with pytest.raises(UserError, match=r"scenes.json: records\[3\].pdms: expected a number or null, got 'high'"):
        run(bad, "o4")
    with pytest.raises(UserError, match="input zz@0: no row 'zz'"):
        run({"zz@0": next(iter(inputs.values()))}, "o5")


FLAGS = [  # per scene of TOKENS: (kept by the NAVSIM filter, events)
    (True, ["red_light"]),
    (False, []),
    (True, ["curve"]),
    (True, ["braking_lead", "stop_and_go"]),
    (False, ["pedestrian_crossing"]),
    (True, []),
]
MLP = {0: [0.5, 0.6, 0.4, 0.7, 0.5, 0.3], 1: [0.55, 0.6, 0.45, 0.65, 0.5, 0.35], 2: [0.6, 0.7, 0.5, 0.6, 0.4, 0.5]}


def test_every_row_is_paired_with_the_ego_mlp_over_all_scenes_and_each_subset(tmp_path):
    import numpy as np

    from drive.report.stats import bootstrap, fmt_interval, paired_difference

    def report(name, s, **kw):
        scores = {("brainwam", 2): MODEL[s], ("constant_velocity", None): CV, ("human", None): HUMAN}
        return crafted_report(tmp_path, name, scores | kw.pop("extra", {}), flags=FLAGS, seed=s, **kw)

    inputs = {f"brainwam@{s}": artifact(f"eval_b@{s}", "report", report(f"b{s}", s)) for s in (0, 1, 2)}
    inputs |= {
        f"ego_mlp@{s}": artifact(f"eval_v@{s}", "report", report(f"v{s}", s, extra={("ego_status_mlp", None): MLP[s]}))
        for s in (0, 1, 2)
    }
    inputs["vla_only"] = artifact("eval_vla", "report", report("one", 0, variant="vla-only"))
    cr.main(make_ctx(cr.PROGRAM, {"video_steps": 2}, inputs, tmp_path / "out"))
    comp = json.loads((tmp_path / "out" / "comparison.json").read_text())
    rows = {r["label"]: r for r in comp["rows"]}
    model = np.array([MODEL[s] for s in (0, 1, 2)])
    mlp = np.array([MLP[s] for s in (0, 1, 2)])

    # seed s against the MLP's seed s, not any other pairing
    by_seed = paired_difference(model, mlp).to_json()
    assert rows["BrainWAM (stage 3 frozen)"]["vs_ego_mlp"]["pdms"] == pytest.approx(by_seed, abs=1e-12)
    assert by_seed != pytest.approx(paired_difference(model, mlp[[1, 2, 0]]).to_json())
    # a one-seed row and a planner against every seed of the MLP; the MLP row against none
    assert rows["VLA-only"]["vs_ego_mlp"]["pdms"] == pytest.approx(
        paired_difference([MODEL[0]] * 3, mlp).to_json(), abs=1e-12
    )
    assert rows["constant_velocity"]["vs_ego_mlp"]["epdms"] == pytest.approx(
        paired_difference(np.array([CV] * 3) / 2, mlp / 2).to_json(), abs=1e-12
    )
    assert rows["Ego-status MLP"]["vs_ego_mlp"] is None
    assert rows["Ego-status MLP"]["vs_constant_velocity"]["pdms"]["mean"] == pytest.approx(mlp.mean() - np.mean(CV))

    # the subsets: the same statistics over the flagged scenes only
    kept = [i for i, (k, _) in enumerate(FLAGS) if k]
    camera = [0, 3, 4]  # red light, braking lead, pedestrian crossing; not curve or stop-and-go alone
    for name, idx in (("filtered", kept), ("camera_events", camera)):
        sub = comp["subsets"][name]
        assert sub["scenes"] == len(idx)
        got = {r["label"]: r for r in sub["rows"]}
        assert list(got) == list(rows)
        brainwam = got["BrainWAM (stage 3 frozen)"]
        assert brainwam["intervals"]["pdms"] == pytest.approx(bootstrap(model[:, idx]).to_json(), abs=1e-12)
        assert brainwam["vs_ego_mlp"]["pdms"] == pytest.approx(
            paired_difference(model[:, idx], mlp[:, idx]).to_json(), abs=1e-12
        )
        assert got["Ego-status MLP"]["vs_constant_velocity"]["pdms"] == pytest.approx(
            paired_difference(mlp[:, idx], np.array([CV] * 3)[:, idx]).to_json(), abs=1e-12
        )
    md = (tmp_path / "out" / "comparison.md").read_text()
    assert "ΔPDMS vs MLP" in md and f"| {fmt_interval(by_seed, signed=True)} |" in md
    assert "## The 4 of 6 scenes kept by the NAVSIM filter" in md
    assert "## The 3 of 6 scenes with a camera event (red_light ∪ pedestrian_crossing ∪ braking_lead)" in md


def test_reports_that_disagree_on_a_subset_or_pair_no_seeds_are_refused_or_shown_unpaired(tmp_path):
    def report(name, s, flags, extra=None):
        scores = {("brainwam", 2): MODEL[s], ("constant_velocity", None): CV} | (extra or {})
        return crafted_report(tmp_path, name, scores, flags=flags, seed=s)

    other = [(not k, e) for k, e in FLAGS]
    inputs = {"brainwam@0": artifact("e0", "report", report("a", 0, FLAGS))}
    inputs["brainwam@1"] = artifact("e1", "report", report("b", 1, other))
    with pytest.raises(UserError, match=r"input brainwam@1 \(e1:v1\) puts other scenes in its filtered subset"):
        cr.main(make_ctx(cr.PROGRAM, {}, inputs, tmp_path / "o1"))
    mixed = report("c", 2, FLAGS)
    data = json.loads((mixed / "scenes.json").read_text())
    data["records"][-1]["navsim_filter"] = not data["records"][-1]["navsim_filter"]
    (mixed / "scenes.json").write_text(json.dumps(data))
    with pytest.raises(UserError, match=r"records\[\d+\]\.navsim_filter: scene tok5 is False here and True"):
        cr.main(make_ctx(cr.PROGRAM, {}, {"brainwam": artifact("e2", "report", mixed)}, tmp_path / "o2"))
    # two seeds of a row against three differently named MLP seeds: no pairing, said so as "–"
    inputs = {f"brainwam@{s}": artifact(f"b{s}", "report", report(f"d{s}", s, FLAGS)) for s in (0, 1)}
    inputs |= {
        f"ego_mlp@{t}": artifact(f"m{t}", "report", report(f"m{t}", 0, FLAGS, {("ego_status_mlp", None): MLP[t]}))
        for t in (0, 1, 2)
    }
    cr.main(make_ctx(cr.PROGRAM, {}, inputs, tmp_path / "o3"))
    rows = json.loads((tmp_path / "o3" / "comparison.json").read_text())["rows"]
    assert rows[0]["seeds"] == ["0", "1"] and rows[0]["vs_ego_mlp"] is None
    md = (tmp_path / "o3" / "comparison.md").read_text()
    assert "No Δ vs MLP for BrainWAM (stage 3 frozen): their seeds are not the MLP's" in md


LOGS = ["A", "A", "B", "B", "B", "C"]


def test_the_differences_are_given_again_with_whole_logs_resampled(tmp_path):
    import numpy as np

    from drive.report.stats import fmt_interval, paired_difference

    def report(name, s, logs=LOGS, extra=None):
        scores = {("brainwam", 2): MODEL[s], ("constant_velocity", None): CV} | (extra or {})
        return crafted_report(tmp_path, name, scores, flags=FLAGS, seed=s, logs=logs)

    inputs = {f"brainwam@{s}": artifact(f"b{s}", "report", report(f"b{s}", s)) for s in (0, 1, 2)}
    inputs |= {
        f"ego_mlp@{s}": artifact(f"m{s}", "report", report(f"m{s}", s, extra={("ego_status_mlp", None): MLP[s]}))
        for s in (0, 1, 2)
    }
    cr.main(make_ctx(cr.PROGRAM, {"video_steps": 2}, inputs, tmp_path / "out"))
    comp = json.loads((tmp_path / "out" / "comparison.json").read_text())
    assert comp["version"] == 4 and comp["logs"] == 3
    rows = {r["label"]: r for r in comp["rows"]}
    model = np.array([MODEL[s] for s in (0, 1, 2)])
    mlp = np.array([MLP[s] for s in (0, 1, 2)])
    brainwam = rows["BrainWAM (stage 3 frozen)"]
    by_log = paired_difference(model, mlp, logs=LOGS).to_json()
    assert brainwam["vs_ego_mlp_by_log"]["pdms"] == pytest.approx(by_log, abs=1e-12)
    assert brainwam["vs_ego_mlp"]["pdms"] == pytest.approx(paired_difference(model, mlp).to_json(), abs=1e-12)
    assert by_log["mean"] == pytest.approx(brainwam["vs_ego_mlp"]["pdms"]["mean"], abs=1e-12)
    assert (by_log["lo"], by_log["hi"]) != pytest.approx(
        (brainwam["vs_ego_mlp"]["pdms"]["lo"], brainwam["vs_ego_mlp"]["pdms"]["hi"])
    )
    kept = [i for i, (k, _) in enumerate(FLAGS) if k]
    sub = {r["label"]: r for r in comp["subsets"]["filtered"]["rows"]}
    assert sub["BrainWAM (stage 3 frozen)"]["vs_ego_mlp_by_log"]["pdms"] == pytest.approx(
        paired_difference(model[:, kept], mlp[:, kept], logs=[LOGS[i] for i in kept]).to_json(), abs=1e-12
    )
    md = (tmp_path / "out" / "comparison.md").read_text()
    assert "## The paired differences with whole logs resampled (3 logs)" in md
    assert "| Δ PDMS vs MLP, filtered (4) |" in md and fmt_interval(by_log, signed=True) in md
    # reports that name other logs for the same scenes are not comparable
    other = {
        "brainwam@0": inputs["brainwam@0"],
        "brainwam@1": artifact("x", "report", report("x", 1, logs=list("ABCDEF"))),
    }
    with pytest.raises(UserError, match=r"input brainwam@1 \(x:v1\) names other logs for its scenes"):
        cr.main(make_ctx(cr.PROGRAM, {}, other, tmp_path / "o2"))
