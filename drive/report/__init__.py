"""Evaluation reports: scoring plans of several methods on metric-cache scenes, the paper's
tables, per-scene CSV/JSON, BEV plots, and the machine-readable `report.json`.

Modules: `metrics` (score keys and the flat row layout), `score` (scenes x methods ->
per-scene rows), `summary` (report.json: write, read, validate), `tables` (markdown in
the paper's layout), `scenes` (per-scene CSV/JSON), `filter` (NAVSIM's trivial/unsolvable scene filter),
`stats` (bootstrap intervals and paired differences), `bev` and `latency` (plots), and
`learning` (a training stage's validation table and learning-curve plot).
Kept import-light: numpy and matplotlib are imported by the modules that need them.
"""
