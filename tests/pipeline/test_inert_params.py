"""Params that cannot change a stage's result (checkpoint cadence, retention, validation
and log cadence) stay out of the fingerprint: changing one keeps a cached artifact and
resumes an interrupted run, to the bytes an uninterrupted run gives."""

from __future__ import annotations

import json
import signal
import subprocess
import sys

from pipeline.program import load_program
from tests.conftest import REPO
from tests.pipeline.test_resume import brainwam, final, wait_for_checkpoint

SPEC = """
[pipeline]
name = "inert"
seed = 5

[stages.train]
program = "smoke_train"
params = {{ steps = 24, save_every = {save_every}, sleep_per_step = 0.15, batch_size = 16 }}
"""


def plan_json(spec, store) -> dict:
    out = subprocess.run([sys.executable, "-m", "pipeline.cli", "plan", str(spec), "--store", str(store), "--json"],
                         capture_output=True, text=True, cwd=REPO)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)["stages"]["train"]


def test_training_programs_declare_their_cadence_params_inert():
    for name in ("train_wam", "train_vla", "train_coord"):
        params = load_program(name, "test").program.params
        inert = {k for k, p in params.items() if not p.affects_result}
        assert inert == {"save_every", "keep_last", "val_every", "val_samples", "log_every"}, name


def test_preempted_run_resumes_after_save_every_changes(tmp_path):
    first, second = tmp_path / "first.toml", tmp_path / "second.toml"
    first.write_text(SPEC.format(save_every=8))
    second.write_text(SPEC.format(save_every=4))
    clean, stopped = tmp_path / "clean", tmp_path / "stopped"

    ref = brainwam("run", first, "--store", clean, "--json")
    polite = brainwam("run", first, "--store", stopped, "--json")
    wait_for_checkpoint(stopped, polite)
    polite.send_signal(signal.SIGTERM)       # a preemption: save at the next step, stop
    out, err = polite.communicate(timeout=120)
    assert polite.returncode == 1 and "preempted" in json.loads(out)["stages"]["train"]["reason"], err
    out, err = ref.communicate(timeout=240)
    assert ref.returncode == 0, err

    plan = plan_json(second, stopped)
    step = plan["resume_step"]
    assert plan["action"] == "run" and step is not None and step >= 8, plan
    assert "save_every 8 -> 4: does not change the result" in plan["reasons"], plan["reasons"]

    rerun = brainwam("run", second, "--store", stopped, "--json")
    out, err = rerun.communicate(timeout=240)
    assert rerun.returncode == 0, err
    result = json.loads(out)["stages"]["train"]
    assert result["status"] == "resumed" and result["resumed_from_step"] == step, result
    a, b = final(clean), final(stopped)
    assert a["fingerprint"] == b["fingerprint"] and a["digest"] == b["digest"]
    assert b["params"]["save_every"] == 4          # the manifest records how it was run

    # Complete now: the first spec (save_every 8) finds it cached, and says why.
    again = plan_json(first, stopped)
    assert again["action"] == "cached", again
    assert "save_every 4 -> 8: does not change the result" in again["reasons"], again["reasons"]
