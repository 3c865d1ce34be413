"""Which scores a report holds and how a (v1, v2) pair of scene scores becomes one flat row.

A row's unprefixed sub-metrics are NAVSIM v1's (the PDMS table); NAVSIM v2's carry a
`v2_` prefix (the EPDMS table), because NC, DAC, DDC, TTC and EP are computed differently
by the two versions. `pdms` and `epdms` are the two headline scores.
"""

from __future__ import annotations

import math

V1_KEYS: tuple[str, ...] = ("nc", "dac", "ddc", "ttc", "ep", "c", "pdms", "progress_m")
V2_KEYS: tuple[str, ...] = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc", "ec", "epdms", "progress_m")

# Beside NAVSIM's scores: the RMS difference of each signal EC compares with its bound
# (drive.pdm.comfort.ExtendedComfortBounds), NaN where EC is not scored.  They say which
# bound an EC failure crossed.
EC_SIGNALS: tuple[str, ...] = ("acceleration", "jerk", "yaw_rate", "yaw_accel")
EC_DETAIL_KEYS: tuple[str, ...] = tuple(f"v2_ec_{signal}" for signal in EC_SIGNALS)

# Flat row keys, in report order.
SCORE_KEYS: tuple[str, ...] = (
    "pdms",
    "epdms",
    "nc",
    "dac",
    "ddc",
    "ttc",
    "c",
    "ep",
    "progress_m",
    "v2_nc",
    "v2_dac",
    "v2_ddc",
    "v2_tlc",
    "v2_ep",
    "v2_ttc",
    "v2_lk",
    "v2_hc",
    "v2_ec",
    "v2_progress_m",
    *EC_DETAIL_KEYS,
)

# The headline scores: each report row carries their intervals and paired differences.
HEADLINE_KEYS: tuple[str, ...] = ("pdms", "epdms")

# The paper's table layouts: (column title, row key).
V1_TABLE: tuple[tuple[str, str], ...] = (
    ("NC", "nc"),
    ("DAC", "dac"),
    ("TTC", "ttc"),
    ("C", "c"),
    ("EP", "ep"),
    ("PDMS", "pdms"),
)
V2_TABLE: tuple[tuple[str, str], ...] = (
    ("NC", "v2_nc"),
    ("DAC", "v2_dac"),
    ("DDC", "v2_ddc"),
    ("TLC", "v2_tlc"),
    ("EP", "v2_ep"),
    ("TTC", "v2_ttc"),
    ("LK", "v2_lk"),
    ("HC", "v2_hc"),
    ("EC", "v2_ec"),
    ("EPDMS", "epdms"),
)


def flat_row(v1: dict[str, float], v2: dict[str, float], ec: dict[str, float] | None = None) -> dict[str, float]:
    """One scene's v1 and v2 scores as a flat row with every key of SCORE_KEYS; `ec`: the
    RMS difference of each EC signal (`extended_comfort`), None where EC is not scored."""
    row: dict[str, float] = {}
    for key in V1_KEYS:
        row[key] = float(v1[key])
    for key in V2_KEYS:
        row["epdms" if key == "epdms" else f"v2_{key}"] = float(v2[key])
    for signal, key in zip(EC_SIGNALS, EC_DETAIL_KEYS):
        row[key] = float("nan") if ec is None else float(ec[signal])
    return {k: row[k] for k in SCORE_KEYS}


def mean_rows(rows: list[dict[str, float]]) -> dict[str, float]:
    """Per-key mean over scenes; NaN entries (EC without an earlier frame) are skipped."""
    out: dict[str, float] = {}
    for key in SCORE_KEYS:
        vals = [float(r[key]) for r in rows if not math.isnan(float(r[key]))]
        out[key] = sum(vals) / len(vals) if vals else float("nan")
    return out
