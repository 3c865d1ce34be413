"""The ground floor: what every layer may import (errors, rank agreement); imports nothing of the project."""
