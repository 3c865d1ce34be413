"""Exit words mean one thing each: a stage stopped on a signal is "stopped at step N
(SIGINT); rerun to resume", named by the signal the run got (not the SIGTERM the engine
forwards to the ranks), never "failed"; a stage's error names the stage once."""

from __future__ import annotations

import io
import json
import threading

from pipeline import entry
from pipeline.cli import EXIT_INTERRUPTED, EXIT_STOPPED
from pipeline.engine import Engine, StageResult
from pipeline.program import EXIT_BAD_INPUT, EXIT_HALTED, EXIT_PREEMPTED, StageContext
from pipeline.report import Reporter

PREEMPTED = "preempted: preempted by SIGTERM at step 9; saved step-000009; rerun to resume"


def fresh() -> Engine:
    """An engine with only its stop state: all `_as_stopped` and `request_stop` read."""
    e = Engine.__new__(Engine)
    e.stop, e.stop_signal = threading.Event(), None
    return e


def test_the_exit_codes_are_distinct():
    assert len({0, 1, EXIT_BAD_INPUT, EXIT_STOPPED, EXIT_INTERRUPTED}) == 5
    assert EXIT_STOPPED == EXIT_PREEMPTED == 75 and EXIT_INTERRUPTED == 130


def test_ctrl_c_is_named_sigint_not_the_forwarded_sigterm():
    e = fresh()
    e.request_stop("SIGINT")
    e.request_stop("SIGTERM")  # a second signal does not rename the first
    saved = StageResult("failed", reason=PREEMPTED, exit_code=EXIT_PREEMPTED, stop_step=9)
    r = e._as_stopped(saved)
    assert (r.status, r.reason) == ("stopped", "stopped at step 9 (SIGINT); rerun to resume")
    assert r.to_json()["stopped_at_step"] == 9 and r.exit_code == EXIT_PREEMPTED


def test_sigterm_to_the_run_is_named_sigterm():
    e = fresh()
    e.request_stop("SIGTERM")
    r = e._as_stopped(StageResult("failed", reason=PREEMPTED, exit_code=EXIT_PREEMPTED, stop_step=9))
    assert r.reason == "stopped at step 9 (SIGTERM); rerun to resume"


def test_ranks_signalled_directly_are_named_by_their_progress_record():
    # Not the engine's stop (a SIGUSR2 sent to the ranks): the signal the stage's progress
    # record names counts, not words in its message.
    said = "preempted: saved step-000004; rerun to resume"
    r = fresh()._as_stopped(
        StageResult("failed", reason=said, exit_code=EXIT_PREEMPTED, stop_step=4, stop_signal="SIGUSR2")
    )
    assert r.reason == "stopped at step 4 (SIGUSR2); rerun to resume"
    unnamed = fresh()._as_stopped(StageResult("failed", reason=said, exit_code=EXIT_PREEMPTED, stop_step=4))
    assert unnamed.reason == "stopped at step 4 (a signal); rerun to resume"


def test_a_stage_without_steps_stopped_by_the_run():
    e = fresh()
    e.request_stop("SIGINT")
    killed = StageResult("failed", reason="exit code -15: rank 0: killed by SIGTERM", exit_code=-15, stop_step=None)
    r = e._as_stopped(killed)
    assert (r.status, r.reason) == ("stopped", "stopped (SIGINT) before it finished; rerun to run it again")


def test_failures_stay_failures():
    e = fresh()
    assert e._as_stopped(StageResult("failed", reason="boom", exit_code=1)).status == "failed"  # no stop asked
    e.request_stop("SIGINT")
    for r in (
        StageResult("failed", reason="bad", exit_code=EXIT_BAD_INPUT, bad_input=True),
        StageResult("failed", reason="nan", exit_code=EXIT_HALTED),
        StageResult("failed", reason="disk full"),  # the commit's RunError: no exit code
        StageResult("ran", "x:1"),
    ):
        assert e._as_stopped(r) is r


def test_the_done_line_says_stopped_once():
    out = io.StringIO()
    Reporter(stream=out).done("train", StageResult("stopped", reason="stopped at step 9 (SIGINT); rerun to resume"))
    assert out.getvalue().strip() == "● train: stopped at step 9 (SIGINT); rerun to resume"
    out = io.StringIO()
    Reporter(stream=out).done("train", StageResult("failed", reason="exit code 1: boom"))
    assert out.getvalue().strip() == "● train: failed (exit code 1: boom)"


def test_a_stage_error_names_the_stage_once(tmp_path, capsys):
    # import_logs says "stage logs: params.path: ..." itself; the entry point used to
    # put "stage logs: " in front again.
    ctx = StageContext(
        "logs", "import_logs", {"path": str(tmp_path / "nowhere")}, 0, {}, tmp_path, tmp_path / "out", tmp_path / "c"
    )
    (tmp_path / "context.json").write_text(json.dumps(ctx.to_json()))
    assert entry.run(tmp_path / "context.json") == EXIT_BAD_INPUT
    said = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error:")]
    assert said == [f"error: stage logs: params.path: {str(tmp_path / 'nowhere')!r} is not a folder of logs"], said
    assert entry.stage_said("train", ValueError("stage train.params.x: bad")) == "stage train.params.x: bad"
    assert entry.stage_said("train", ValueError("disk full")) == "stage train: disk full"
    assert entry.stage_said("train", ValueError("stage trainer: x")) == "stage train: stage trainer: x"
