"""The latency table joined with eval scores, and the latency-vs-score plot.

Table ("video steps / latency / PDMS / EPDMS"): one line per async video-step count and
one for the joint schedule; latency is the p50 per sample with feature caching, beside
the p50 when every backbone is recomputed each step and the speed-up between the two.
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


def table_lines(bench: dict, report: dict | None) -> list[dict]:
    """The joined lines: schedule, video steps, cached / recomputed p50, speed-up, scores."""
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
        lines.append({
            "schedule": schedule,
            "video_steps": k if schedule == "async" else (cached or recomputed)["video_steps"],
            "cached_p50_ms": c, "recomputed_p50_ms": r,
            "speedup": r / c if c > 0 and not math.isnan(r) else float("nan"),
            "pdms": score["pdms"] if score else float("nan"),
            "epdms": score["epdms"] if score else float("nan"),
        })
    return lines


def latency_markdown(bench: dict, report: dict | None) -> str:
    header = ["Schedule", "Video steps", "Latency (ms, p50, cached)", "Recomputed (ms, p50)", "Caching speed-up",
              "PDMS", "EPDMS"]
    body = []
    for ln in table_lines(bench, report):
        body.append([ln["schedule"], str(ln["video_steps"]), _ms(ln["cached_p50_ms"]), _ms(ln["recomputed_p50_ms"]),
                     "–" if math.isnan(ln["speedup"]) else f"{ln['speedup']:.2f}x", pct(ln["pdms"]),
                     pct(ln["epdms"])])
    facts = (f"{bench['config']} / {bench['variant']}, {bench['device_name']}, {bench['dtype']}, "
             f"{bench['threads']} threads, batch {bench['batch_size']}, {bench['action_steps']} action steps, "
             f"{bench['warmup']} warm-up + {bench['repeats']} timed runs, per-sample latency"
             + (f", load average {bench['load_avg_1min']:.1f}" if bench.get("load_avg_1min") is not None else ""))
    return f"# Planning latency\n\n{facts}\n\n{markdown_table(header, body)}"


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
            ax.annotate(f"k={ln['video_steps']}", (ln["cached_p50_ms"], 100 * ln["pdms"]), fontsize=7,
                        textcoords="offset points", xytext=(4, 4))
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
