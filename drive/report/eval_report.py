"""An evaluation's report folder, from its scores: report.json, tables.md, scenes.csv and
scenes.json, plots/<token>.png; and the run's throughput (a run record, kept out of it).

Scores are [N, M, S]: scene, method, score key (`metrics.SCORE_KEYS`), NaN where a method
had no plan.  The model's methods are ("brainwam", k) for each video-step count k.
"""

from __future__ import annotations

import numpy as np

from artifacts.atomic import write_json, write_text
from drive.report.bev import write_scene_plot
from drive.report.metrics import SCORE_KEYS
from drive.report.scenes import scene_records, write_scene_tables
from drive.report.score import baseline_plans, method_label
from drive.report.summary import REPORT_JSON, build_report, scene_filter
from drive.report.tables import paper_tables


def pick_plot_scenes(n: int, count: int) -> list[int]:
    """`count` scene positions spread evenly over the evaluated scenes."""
    if count <= 0 or n == 0:
        return []
    if count >= n:
        return list(range(n))
    return sorted({round(i * (n - 1) / (count - 1)) for i in range(count)}) if count > 1 else [0]


def write_report(out_dir, metric, scenes, plans, scores, ks, methods, facts: dict, plots: int) -> dict:
    """report.json, tables.md, scenes.csv/json and `plots` BEV plots in `out_dir`, from
    scores [N, M, S] and the model's plans [N, K, H, 3].  NAVSIM's filter is judged on the
    report's own constant-velocity and human rows; events come from the metric cache when
    it has them."""
    per_method: dict = {}
    for m, method in enumerate(methods):
        vals = np.asarray(scores[:, m], dtype=np.float64)
        if not np.isnan(vals).all():  # a method with no plan anywhere has no row
            per_method[method] = vals
    navsim = scene_filter(per_method, len(scenes))
    events = [metric.events(s.token) for s in scenes] if metric.events_tagged else None
    records = []
    for method, vals in per_method.items():
        for i, s in enumerate(scenes):
            if np.isnan(vals[i]).all():
                continue  # the method had no plan here (no human future)
            records.append(
                {
                    "token": s.token,
                    "log": s.log,
                    "timestamp_s": s.timestamp_s,
                    "method": method[0],
                    "video_steps": method[1],
                    "navsim_filter": bool(navsim.keep[i]),
                    "filter_reason": navsim.reasons[i],
                    "stratum": metric.stratum(s.token),
                    "events": list(events[i]) if events is not None else [],
                    **dict(zip(SCORE_KEYS, map(float, vals[i]))),
                }
            )
    report = build_report(
        per_method,
        len(scenes),
        facts,
        navsim=navsim,
        events=events,
        logs=[s.log for s in scenes],
        strata=[metric.stratum(s.token) for s in scenes],
    )
    write_json(out_dir / REPORT_JSON, report)
    tables = paper_tables(report)
    write_text(out_dir / "tables.md", tables)
    write_scene_tables(out_dir, scene_records(records))
    plotted = []
    for i in pick_plot_scenes(len(scenes), plots):
        s = scenes[i]
        inputs = metric.load(s.token)
        base = baseline_plans(inputs)
        shown = {name: base[(name, None)] for name in ("human", "constant_velocity") if (name, None) in base}
        for j, k in enumerate(ks):
            shown[method_label(("brainwam", k))] = plans[i, j]
        try:
            front = metric.front_jpeg(s.token)
        except (OSError, KeyError):
            front = None
        b = methods.index(("brainwam", ks[-1]))
        title = f"{s.token}  PDMS@{ks[-1]} {100 * scores[i, b, 0]:.1f}  EPDMS@{ks[-1]} {100 * scores[i, b, 1]:.1f}"
        write_scene_plot(out_dir / "plots" / f"{s.token}.png", inputs, shown, front, title)
        plotted.append(s.token)
    report["plots"] = plotted
    write_json(out_dir / REPORT_JSON, report)
    print(tables, flush=True)
    return report


def _rate(items: float, seconds: float) -> float:
    return round(items / seconds, 3) if seconds > 0 else 0.0


def throughput(scenes: int, plan_s: float, score_s: float, per_rank) -> dict:
    """Scenes per second of planning and of scoring: the stage's (every scene over the
    phase's wall time on rank 0) and each rank's (its scenes over its own busy time);
    `per_rank` rows are (scenes, plan seconds, score seconds)."""
    return {
        "plan_scenes_per_s": _rate(scenes, plan_s),
        "score_scenes_per_s": _rate(scenes, score_s),
        "plan_s": round(plan_s, 6),
        "score_s": round(score_s, 6),
        "per_rank": [
            {
                "rank": r,
                "scenes": int(n),
                "plan_s": round(float(tp), 6),
                "score_s": round(float(ts), 6),
                "plan_scenes_per_s": _rate(n, tp),
                "score_scenes_per_s": _rate(n, ts),
            }
            for r, (n, tp, ts) in enumerate(per_rank)
        ],
    }
