"""Stage programs used only by the Slurm tests."""
