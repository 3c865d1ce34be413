"""Driving data: the MCAP log contract, the synthetic world, and NAVSIM-style scenes.

Import-light on purpose (no torch): planning imports stage declarations that name this
package.  Submodules: `drive.logs.reader` (contract + reader), `drive.logs.scenes` (scene cutting,
splits), `drive.world` (the procedural world that writes logs).
"""
