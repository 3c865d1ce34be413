"""Slurm operations: the stage batch-script template and the local single-node Slurm."""
