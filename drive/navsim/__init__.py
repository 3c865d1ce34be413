"""NAVSIM / OpenScene data in: log pickles, sensor blobs and nuPlan GPKG maps become
MCAP logs in the contract of docs/logs.md (docs/navsim.md says what maps to what)."""
