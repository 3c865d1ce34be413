"""The latency table joined with eval scores, and the latency-vs-score plot.

Table ("video steps / latency / PDMS / EPDMS"): one line per async video-step count and
one for the joint schedule; latency is the p50 per sample with feature caching, beside
the p50 when every backbone is recomputed each step and the speed-up between the two
(the median of the per-round ratios of a paired run, `base/timing.py`).

A second table sets each cached line against the hardware: the paired ratio cached /
recomputed with its spread, the floor (the schedule's backbone passes and action steps,
each piece timed alone) and latency / floor, GFLOP/s and the fraction of the matmul
peak, each with its goal and whether it is met; on the CPU the same ratios are also
given on the process's CPU time, which leaves out the time spent waiting for a core and
so holds on a loaded machine. Records of version 1 (timed unpaired) have no such
figures: their cells read "–".
"""

from __future__ import annotations

import io
import math
from pathlib import Path

from artifacts.atomic import write_bytes
from drive.report.summary import find_row
from drive.report.tables import markdown_table, pct


def _ms(value: float | None) -> str:
    return "–" if value is None or math.isnan(value) else f"{value:.1f}"


def _find(rows: list[dict], schedule: str, k: int | None, cache: bool) -> dict | None:
    for r in rows:
        if r["schedule"] == schedule and r["cache"] == cache and (schedule == "joint" or r["video_steps"] == k):
            return r
    return None


def _spread(d: dict | None) -> dict | None:
    return d if isinstance(d, dict) and d.get("median") is not None else None


def _num(row: dict | None, key: str) -> float:
    value = None if row is None else row.get(key)
    return float("nan") if value is None else float(value)


def table_lines(bench: dict, report: dict | None) -> list[dict]:
    """The joined lines: schedule, video steps, cached / recomputed p50, speed-up, scores,
    and (paired records) cached / recomputed with its spread, floor, latency / floor,
    GFLOP/s and the fraction of the peak of the cached setting."""
    lines = []
    keys = [("async", r["video_steps"]) for r in bench["rows"] if r["schedule"] == "async" and r["cache"]]
    keys += [("joint", None)] if any(r["schedule"] == "joint" for r in bench["rows"]) else []
    seen = set()
    for schedule, k in keys:
        if (schedule, k) in seen:
            continue
        seen.add((schedule, k))
        cached = _find(bench["rows"], schedule, k, True)
        recomputed = _find(bench["rows"], schedule, k, False)
        score = find_row(report, "brainwam", k) if report is not None and schedule == "async" else None
        c = cached["p50_ms"] if cached else float("nan")
        r = recomputed["p50_ms"] if recomputed else float("nan")
        paired = _spread(cached.get("vs_other_cache")) if cached else None  # cached / recomputed
        if paired is not None:
            speedup = 1.0 / paired["median"] if paired["median"] > 0 else float("nan")
        else:
            speedup = r / c if c > 0 and not math.isnan(r) else float("nan")
        floor = _spread(cached.get("latency_over_floor")) if cached else None
        peak = _spread(cached.get("peak_fraction")) if cached else None
        cpu = cached.get("cpu_time") if cached else None
        lines.append(
            {
                "schedule": schedule,
                "video_steps": k if schedule == "async" else (cached or recomputed)["video_steps"],
                "cached_p50_ms": c,
                "recomputed_p50_ms": r,
                "cached_min_ms": cached["min_ms"] if cached else float("nan"),
                "recomputed_min_ms": recomputed["min_ms"] if recomputed else float("nan"),
                "speedup": speedup,
                "cached_over_recomputed": paired,
                "floor_ms": _num(cached, "floor_ms"),
                "latency_over_floor": floor,
                "gflop_per_s": _num(cached, "gflop_per_s"),
                "peak_fraction": peak,
                "cpu_cached_over_recomputed": _spread(cpu.get("vs_other_cache")) if cpu else None,
                "cpu_latency_over_floor": _spread(cpu.get("latency_over_floor")) if cpu else None,
                "cpu_peak_fraction": _spread(cpu.get("peak_fraction")) if cpu else None,
                "pdms": score["pdms"] if score else float("nan"),
                "epdms": score["epdms"] if score else float("nan"),
            }
        )
    return lines


def _ratio_cell(d: dict | None) -> str:
    if d is None:
        return "–"
    return f"{d['median']:.2f} [{d['q1']:.2f}–{d['q3']:.2f}]"


def _verdict(ok: bool) -> str:
    return "meets" if ok else "MISSES"


def goal_lines(bench: dict, lines: list[dict]) -> list[str]:
    """One sentence per goal: its figure, the goal, met or not (paired records only)."""
    goals = bench.get("goals")
    if not goals:
        return []
    out = []
    cached = [ln for ln in lines if ln["schedule"] == "async" and ln["cached_over_recomputed"] is not None]

    def clocks(key: str, worst_is_max: bool, scale: float = 1.0, fmt: str = "{:.2f}"):
        """Per clock (wall, CPU time) that has the figure: (clock, key, the async line with
        the worst median, that median formatted)."""
        parts = []
        for clock, k in (("wall clock", key), ("CPU time", f"cpu_{key}")):
            have = [ln for ln in cached if ln.get(k) is not None]
            if have:
                worst = (max if worst_is_max else min)(have, key=lambda ln, k=k: ln[k]["median"])
                parts.append((clock, k, worst, fmt.format(scale * worst[k]["median"])))
        return parts

    if cached:
        text = []
        for clock, k, worst, figure in clocks("cached_over_recomputed", True):
            ok = worst[k]["median"] <= 1.0
            text.append(f"{clock}: {'yes' if ok else 'NO'} (highest {figure} at k = {worst['video_steps']})")
        out.append("- cached <= recomputed for every k (paired median): " + "; ".join(text))
    limit = goals["latency_over_floor_max"]
    parts = clocks("latency_over_floor", True)
    if parts:
        text = [
            f"{clock}: {'met' if worst[k]['median'] <= limit else 'NOT met'} (highest {figure} at k = "
            f"{worst['video_steps']})"
            for clock, k, worst, figure in parts
        ]
        out.append(f"- goal latency / floor <= {limit:.2f} for every k: " + "; ".join(text))
    peak_min = goals["peak_fraction_min"]
    parts = clocks("peak_fraction", False, 100.0, "{:.1f} %")
    if parts and peak_min is None:  # no goal at this config and batch
        text = [f"{clock}: lowest {figure} at k = {worst['video_steps']}" for clock, k, worst, figure in parts]
        scope = goals.get("peak_fraction_set_for")
        out.append(
            "- planning, % of the matmul peak: "
            + "; ".join(text)
            + (f" (its goal is set for {scope})" if scope else "")
        )
    elif parts:
        text = [
            f"{clock}: {'met' if worst[k]['median'] >= peak_min else 'NOT met'} (lowest {figure} at k = "
            f"{worst['video_steps']})"
            for clock, k, worst, figure in parts
        ]
        out.append(f"- goal planning >= {100 * peak_min:.0f} % of the matmul peak for every k: " + "; ".join(text))
    return out


def hardware_table(bench: dict, lines: list[dict]) -> str:
    """The cached lines against the floor and the peak (paired records), '' otherwise."""
    goals = bench.get("goals")
    if not goals or not any(ln["latency_over_floor"] is not None for ln in lines):
        return ""
    limit, peak_min = goals["latency_over_floor_max"], goals["peak_fraction_min"]
    header = [
        "Schedule",
        "Video steps",
        "Cached / recomputed (paired, median [IQR])",
        "Floor (ms)",
        f"Latency / floor [IQR] (goal <= {limit:.2f})",
        "GFLOP/s",
        "% of peak [IQR]" if peak_min is None else f"% of peak [IQR] (goal >= {100 * peak_min:.0f} %)",
    ]
    cpu = any(ln["cpu_latency_over_floor"] is not None for ln in lines)
    if cpu:
        header[3:3] = ["CPU time: cached / recomputed"]
        header[6:6] = ["CPU time: latency / floor"]
        header += ["CPU time: % of peak"]

    def floor_cell(fl, schedule):
        if fl is None:
            return "–"
        return f"{_ratio_cell(fl)} {_verdict(fl['median'] <= limit)}" + (
            " (goal for async k)" if schedule == "joint" else ""
        )

    def peak_cell(pk):
        if pk is None:
            return "–"
        cell = f"{100 * pk['median']:.1f} [{100 * pk['q1']:.1f}–{100 * pk['q3']:.1f}]"
        return cell if peak_min is None else f"{cell} {_verdict(pk['median'] >= peak_min)}"

    body = []
    for ln in lines:
        cells = [
            ln["schedule"],
            str(ln["video_steps"]),
            _ratio_cell(ln["cached_over_recomputed"]),
            _ms(ln["floor_ms"]),
            floor_cell(ln["latency_over_floor"], ln["schedule"]),
            "–" if math.isnan(ln["gflop_per_s"]) else f"{ln['gflop_per_s']:.2f}",
            peak_cell(ln["peak_fraction"]),
        ]
        if cpu:
            cells[3:3] = [_ratio_cell(ln["cpu_cached_over_recomputed"])]
            cells[6:6] = [floor_cell(ln["cpu_latency_over_floor"], ln["schedule"])]
            cells += [peak_cell(ln["cpu_peak_fraction"])]
        body.append(cells)
    return markdown_table(header, body)


def _facts(bench: dict) -> str:
    timing = bench.get("timing")
    if timing is None:
        runs = f"{bench['warmup']} warm-up + {bench['repeats']} timed runs"
    else:
        runs = (
            f"paired: {timing['warmup']} warm-up + {timing['pairs']} timed interleaved rounds "
            f"of {len(timing['variants'])} calls (order rotating)"
        )
        if timing["pairs"] < timing.get("min_pairs", 0):
            runs += f" — fewer than the {timing['min_pairs']} rounds a published ratio needs"
    load = ""
    if bench.get("load_avg_1min") is not None:
        load = f", load average {bench['load_avg_1min']:.2f}"
        if bench.get("cores"):
            load += f" on {bench['cores']} cores"
            if bench.get("load_overloaded"):
                load += " — WARNING: load above the core count, single timings are disturbed"
    cpu = ""
    if any(r.get("cpu_time") for r in bench["rows"]):
        cpu = ", wall clock and process CPU time" + (
            " (CPU time adds up the threads: not a latency)" if bench["threads"] > 1 else ""
        )
    return (
        f"{bench['config']} / {bench['variant']}, {bench['device_name']}, {bench['dtype']}, "
        f"{bench['threads']} threads, batch {bench['batch_size']}, {bench['action_steps']} action steps, "
        f"{runs}{cpu}, per-sample latency{load}"
    )


def _pieces_line(bench: dict) -> str:
    pieces, peak = bench.get("pieces"), bench.get("peak")
    if not pieces or not peak:
        return ""
    names = {"wam_pass": "WAM backbone pass", "vlm_prefix": "VLM prefix", "expert_step": "action-expert step"}
    parts = [
        f"{names.get(n, n)} {v['p50_ms']:.2f} ms (min {v['min_ms']:.2f}"
        + (f", CPU time {v['cpu_p50_ms']:.2f}" if v.get("cpu_p50_ms") is not None else "")
        + f", {v['flops'] / 1e6:.1f} MFLOP)"
        for n, v in pieces.items()
    ]
    return (
        f"Floor pieces, each timed alone (p50 per sample): {'; '.join(parts)}. "
        f"Floor = video passes x WAM pass + VLM passes x prefix + action steps x expert step. "
        f"Peak: {peak['what']} {peak['gflop_per_s']:.1f} GFLOP/s (p50; best {peak['best_gflop_per_s']:.1f}"
        + (f"; on CPU time {peak['cpu_gflop_per_s']:.1f}" if peak.get("cpu_gflop_per_s") else "")
        + ").\n\n"
    )


def latency_markdown(bench: dict, report: dict | None) -> str:
    header = [
        "Schedule",
        "Video steps",
        "Latency (ms, p50, cached)",
        "Recomputed (ms, p50)",
        "Caching speed-up",
        "PDMS",
        "EPDMS",
    ]
    body = []
    for ln in table_lines(bench, report):
        body.append(
            [
                ln["schedule"],
                str(ln["video_steps"]),
                _ms(ln["cached_p50_ms"]),
                _ms(ln["recomputed_p50_ms"]),
                "–" if math.isnan(ln["speedup"]) else f"{ln['speedup']:.2f}x",
                pct(ln["pdms"]),
                pct(ln["epdms"]),
            ]
        )
    lines = table_lines(bench, report)
    out = f"# Planning latency\n\n{_facts(bench)}\n\n{markdown_table(header, body)}"
    hw = hardware_table(bench, lines)
    if hw:
        out += f"\n## Against the hardware (cached settings)\n\n{_pieces_line(bench)}{hw}"
        out += "\n" + "\n".join(goal_lines(bench, lines)) + "\n"
    return out


def latency_plot(bench: dict, report: dict | None) -> bytes:
    """PNG: cached latency against PDMS/EPDMS per video-step count (against the step count without scores)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    lines = [ln for ln in table_lines(bench, report) if ln["schedule"] == "async"]
    fig = Figure(figsize=(5.0, 3.6), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.subplots(1, 1)
    lat = [ln["cached_p50_ms"] for ln in lines]
    have_scores = any(not math.isnan(ln["pdms"]) for ln in lines)
    if have_scores:
        for key, marker in (("pdms", "o"), ("epdms", "s")):
            ax.plot(lat, [100 * ln[key] for ln in lines], marker=marker, label=key.upper())
        for ln in lines:
            ax.annotate(
                f"k={ln['video_steps']}",
                (ln["cached_p50_ms"], 100 * ln["pdms"]),
                fontsize=7,
                textcoords="offset points",
                xytext=(4, 4),
            )
        ax.set_ylabel("score")
        ax.legend(fontsize=7)
    else:
        ax.plot([ln["video_steps"] for ln in lines], lat, marker="o")
        ax.set_xlabel("video steps")
    ax.set_xlabel("latency per sample [ms]" if have_scores else "video steps")
    if not have_scores:
        ax.set_ylabel("latency per sample [ms]")
    ax.set_title(f"{bench['config']} / {bench['variant']} on {bench['device_name']}", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def write_latency_plot(path: Path, bench: dict, report: dict | None) -> None:
    write_bytes(path, latency_plot(bench, report))
