"""Driving data: logs, the synthetic world, NAVSIM data, the latent cache, PDM scoring
and evaluation reports.

Import-light on purpose (no torch): planning imports stage declarations that name this
package.  Subpackages, one concern each:

    drive.logs     the MCAP log contract, its reader and writer, and the scenes cut from logs
    drive.world    the procedural synthetic world that writes logs
    drive.navsim   NAVSIM / OpenScene data (log pickles, sensor blobs, maps) in as MCAP logs
    drive.cache    the latent cache: training samples encoded once, memory-mapped
    drive.pdm      NAVSIM PDM scoring (PDMS v1.1, EPDMS v2) of planned trajectories
    drive.report   evaluation reports: scores of several methods, tables, plots, report.json
"""
