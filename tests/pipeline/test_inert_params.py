"""Params that cannot change a stage's result (checkpoint cadence, retention, validation
and log cadence) stay out of the fingerprint: changing one keeps a cached artifact and
resumes an interrupted run, to the bytes an uninterrupted run gives."""

from __future__ import annotations

import json
import signal

import pytest

from pipeline.program import load_program
from tests.pipeline.test_resume import HOLD, brainwam, final, hold, plan_json, wait_for_hold

# smoke_train through its fault-injection wrapper (tests.plugins.bwfault), for the hold.
SPEC = """
[pipeline]
name = "inert"
seed = 5

[stages.train]
program = "t_fault_smoke"
params = {{ steps = 24, save_every = {save_every}, batch_size = 16{hold} }}
"""


def test_training_programs_declare_their_cadence_params_inert():
    for name in ("train_wam", "train_vla", "train_coord", "train_ego_mlp"):
        params = load_program(name, "test").program.params
        inert = {k for k, p in params.items() if not p.affects_result}
        assert inert == {"save_every", "keep_last", "log_every", "progress_every_s"}, name
    params = load_program("smoke_train", "test").program.params
    assert {k for k, p in params.items() if not p.affects_result} == {"save_every", "keep_last", "progress_every_s"}


@pytest.mark.process
def test_preempted_run_resumes_after_save_every_changes(tmp_path):
    first, held, second = tmp_path / "first.toml", tmp_path / "held.toml", tmp_path / "second.toml"
    events = tmp_path / "events"
    first.write_text(SPEC.format(save_every=8, hold=""))
    held.write_text(SPEC.format(save_every=8, hold=hold(events)))
    # The same hold (never reached: the rerun starts at step 10), so save_every is the one change.
    second.write_text(SPEC.format(save_every=4, hold=hold(events)))
    clean, stopped = tmp_path / "clean", tmp_path / "stopped"

    ref = brainwam("run", first, "--store", clean, "--json")
    polite = brainwam("run", held, "--store", stopped, "--json")
    wait_for_hold(events, polite, ranks=1)  # in step 9, step 8 committed (one rank: no resources)
    polite.send_signal(signal.SIGTERM)  # a preemption: save at the end of the step, stop
    out, err = polite.communicate(timeout=120)
    assert polite.returncode == 75, err  # stopped on a signal, not failed
    stage = json.loads(out)["stages"]["train"]
    assert (stage["status"], stage["reason"]) == ("stopped", f"stopped at step {HOLD} (SIGTERM); rerun to resume")
    out, err = ref.communicate(timeout=240)
    assert ref.returncode == 0, err

    plan = plan_json(second, stopped)
    step = plan["resume_step"]
    assert plan["action"] == "run" and step == HOLD, plan
    assert "save_every 8 -> 4: does not change the result" in plan["reasons"], plan["reasons"]

    rerun = brainwam("run", second, "--store", stopped, "--json")
    out, err = rerun.communicate(timeout=240)
    assert rerun.returncode == 0, err
    result = json.loads(out)["stages"]["train"]
    assert result["status"] == "resumed" and result["resumed_from_step"] == step, result
    a, b = final(clean), final(stopped)
    assert a["fingerprint"] == b["fingerprint"] and a["digest"] == b["digest"]
    assert b["params"]["save_every"] == 4  # the manifest records how it was run

    # Complete now: save_every 8 again finds it cached, and says why.
    again = plan_json(held, stopped)
    assert again["action"] == "cached", again
    assert "save_every 4 -> 8: does not change the result" in again["reasons"], again["reasons"]
