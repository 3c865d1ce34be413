"""Driving logs and the scenes cut from them.

Modules: `reader` (the MCAP log contract and its reader; docs/logs.md), `writer` (logs in
that contract), `schemas` (the project's JSON message schemas), `vehicle` (ego geometry),
`scenes` (scene types, splits, `scenes_of_log`), `cutting` (anchors and windows), `logset`
(the log-set artifact and the contract by which caches accept a log).
"""
