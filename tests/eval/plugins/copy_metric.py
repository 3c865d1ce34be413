from tests.eval.plugins import copy_main as main  # noqa: F401
from tests.eval.plugins import copy_program

PROGRAM = copy_program("t_copy_metric", "metric-cache")
