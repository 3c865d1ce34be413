"""The seeded fault campaign (issue 23, item 7): `python -m tests.faults.campaign SEED N`."""
