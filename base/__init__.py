"""The ground floor: what every layer may import (errors, rank agreement, timing, seeds,
the torch device choice)
and the sample contract model/ and drive/ share (sample.py); imports nothing of the project."""
