"""Runs that survive: resume after SIGKILL with the uninterrupted numbers, SIGINT/SIGTERM (once or twice), for
smile.py and the baselines, online ones included."""

import json
import re
import signal
import time

import pytest
import torch

from conftest import RESUMABLE, TINY, files_of, n_rows, no_temporary_files, outcome, read_progress, run_cli, start, strict_load, wait_for

torch.set_num_threads(1)


# ---------------------------------------------------------------------------------------------
# Resume
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("script,argv", [
    ("smile.py", RESUMABLE),
    ("baselines", ["--algo", "bc", "--num-samples", "40000", "--eval-every-samples", "2000", "--batch-size", "32",
                      "--eval-episodes", "2", "--max-episode-steps", "15"]),
    ("baselines", ["--algo", "coil", "--num-samples", "40000", "--eval-every-samples", "2000", "--batch-size", "32",
                      "--coil-pretrain", "200", "--coil-updates-per-stage", "20", "--coil-traj-per-stage", "1",
                      "--eval-episodes", "2", "--max-episode-steps", "15"]),
], ids=["smile", "bc", "coil"])
def test_sigkill_then_rerun_ends_with_the_uninterrupted_numbers(tiny_dataset, tmp_path, script, argv):
    argv = ["--dataset", str(tiny_dataset), *argv]
    ref = run_cli(*argv, "--out", str(tmp_path / "ref"), script=script)
    assert ref.returncode == 0, ref.stderr[-2000:]
    out, board = tmp_path / "killed", ["--tensorboard", str(tmp_path / "tb")]  # live curves across the resume
    proc = start(script, *argv, "--out", str(out), *board)
    wait_for(lambda: n_rows(out) >= 4)  # several evaluations (and saves) in
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    assert not (out / "summary.json").exists(), "the run finished before it was killed: make it longer"
    rows_at_kill = n_rows(out)
    res = run_cli(*argv, "--out", str(out), *board, script=script)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "resuming" in res.stderr and rows_at_kill >= 4
    assert outcome(out) == outcome(tmp_path / "ref")
    assert no_temporary_files(out)
    returns = [(int(r["samples"]), float(r["return_mean"])) for r in read_progress(out)]
    assert tensorboard_scalars(tmp_path / "tb", "return/mean") == returns  # each evaluation once, as in progress.csv


def tensorboard_scalars(logdir, tag):
    """(step, value) of one tag over every event file in logdir, in step order."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    points = []
    for f in sorted(logdir.glob("events.out.tfevents.*")):
        acc = EventAccumulator(str(f))
        acc.Reload()
        points += [(e.step, round(e.value, 2)) for e in acc.Scalars(tag)] if tag in acc.Tags()["scalars"] else []
    return sorted(points)


def test_sigterm_during_the_first_evaluation_then_resume(tiny_dataset, tmp_path):
    out = tmp_path / "term"
    argv = ["--dataset", str(tiny_dataset), "--out", str(out), *TINY[:-8], "--eval-episodes", "2",
            "--max-episode-steps", "1000", "--min-trajectories", "2", "--batch-size", "32"]
    proc = start("smile.py", *argv)
    wait_for(lambda: (out / "config.json").exists())
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err[-2000:]
    assert "Traceback" not in err
    summary = strict_load(out / "summary.json")
    assert summary["status"] == "interrupted" and summary["final_return_mean"] is None
    res = run_cli(*argv)
    assert res.returncode == 0, res.stderr[-2000:]
    assert strict_load(out / "summary.json")["status"] == "finished"


def test_a_signal_that_another_thread_takes_while_the_bar_is_built_is_raised_after_it():
    """The case that left half a tqdm bar (and a traceback at exit): SIGTERM reaches a thread other than the main
    one, whose handler then runs in the main thread; inside signals_held it waits for the block's end."""
    import os
    import threading

    import smile

    handlers, reached = smile.stop_on_signals(), False
    try:
        with pytest.raises(smile.Interrupted, match="SIGTERM"):
            with smile.signals_held():
                sender = threading.Thread(target=os.kill, args=(os.getpid(), signal.SIGTERM))
                sender.start()
                sender.join()
                for _ in range(100):  # bytecodes at which the main thread runs the handler
                    time.sleep(0.001)
                reached = True
        assert reached
    finally:
        for s, handler in handlers.items():
            signal.signal(s, handler)


def test_two_signals_in_a_row_stop_the_run_once_and_cleanly(tiny_dataset, tmp_path):
    out = tmp_path / "twice"
    proc = start("smile.py", "--dataset", str(tiny_dataset), "--out", str(out), *RESUMABLE[:1], "100000", *RESUMABLE[2:])
    wait_for(lambda: n_rows(out) >= 2)
    proc.send_signal(signal.SIGTERM)
    time.sleep(0.01)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143 and "Traceback" not in err, err[-2000:]
    assert strict_load(out / "summary.json")["status"] == "interrupted"


def test_sigint_mid_run_keeps_progress_and_weights(tiny_dataset, tmp_path):
    out = tmp_path / "int"
    proc = start("smile.py", "--dataset", str(tiny_dataset), "--out", str(out), "--iterations", "1000000",
                 "--eval-every", "50", "--eval-episodes", "1", "--max-episode-steps", "5", "--no-filter")
    wait_for(lambda: n_rows(out) >= 4)  # progress.csv at 150: state.pt, written after it, holds 100 or later
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err[-2000:]
    assert "interrupted" in err and "Traceback" not in err
    summary = strict_load(out / "summary.json")
    assert summary["status"] == "interrupted" and summary["iterations"] >= 100
    assert len(read_progress(out)) >= 3 and (out / "model.pt").exists() and (out / "state.pt").exists()
    assert no_temporary_files(out)


@pytest.mark.parametrize("algo", ["gail", "rilco"])
def test_online_run_resumes_after_sigkill(tiny_dataset, tmp_path, algo):
    """GAIL / RIL-Co: SIGKILL after a few evaluations, rerun the same command: it resumes from the state saved at
    the rollout after its last evaluation (TRPO, VecNormalize, discriminators, generator) and ends at the budget
    with every evaluation once."""
    argv = ["--algo", algo, "--dataset", str(tiny_dataset), "--out", str(tmp_path / "o"), "--env-steps", "8192",
            "--n-steps", "256", "--eval-every-samples", "512", "--eval-episodes", "1", "--max-episode-steps", "5"]
    proc = start("baselines", *argv)
    wait_for(lambda: n_rows(tmp_path / "o") >= 4, timeout=300)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    assert not (tmp_path / "o" / "summary.json").exists(), "the run finished before it was killed: make it longer"
    res = run_cli(*argv, script="baselines")
    assert res.returncode == 0, res.stderr[-2000:]
    assert "resuming" in res.stderr
    redone = [float(x) for x in re.findall(r"samples ([0-9.e+]+) return", res.stdout)]
    assert redone and min(redone) > 0 and len(redone) < 17  # the rerun evaluated only what followed the resume
    samples = [int(r["samples"]) for r in read_progress(tmp_path / "o")]
    assert samples == list(range(0, 8192 + 1, 512))  # no evaluation lost or repeated
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["status"] == "finished" and summary["samples"] == 8192


def test_baselines_sigterm_is_clean(tiny_dataset, tmp_path):
    out = tmp_path / "b"
    proc = start("baselines", "--algo", "bc", "--dataset", str(tiny_dataset), "--out", str(out), "--num-samples",
                 "1e9", "--eval-every-samples", "3200", "--eval-episodes", "1", "--max-episode-steps", "5")
    wait_for(lambda: n_rows(out) >= 2)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143 and "Traceback" not in err, err[-2000:]
    assert strict_load(out / "summary.json")["status"] == "interrupted" and (out / "state.pt").exists()


@pytest.mark.parametrize("signum", [signal.SIGHUP, signal.SIGQUIT, signal.SIGUSR1])
def test_a_closed_terminal_ctrl_backslash_or_a_schedulers_signal_is_an_interruption(tiny_dataset, tmp_path, signum):
    """SIGHUP (a closed terminal or ssh session), SIGQUIT and SIGUSR1 end a run as SIGINT does: the summary says
    "interrupted", exit 128 + signum, and the same command resumes to the uninterrupted numbers."""
    assert run_cli("--dataset", str(tiny_dataset), "--out", str(tmp_path / "ref"), *RESUMABLE).returncode == 0
    out = tmp_path / "sig"
    proc = start("smile.py", "--dataset", str(tiny_dataset), "--out", str(out), *RESUMABLE)
    wait_for(lambda: n_rows(out) >= 3 or proc.poll() is not None)
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signum and "Traceback" not in err, err[-2000:]
    assert strict_load(out / "summary.json")["status"] == "interrupted"
    res = run_cli("--dataset", str(tiny_dataset), "--out", str(out), *RESUMABLE)
    assert res.returncode == 0 and "resuming" in res.stderr, res.stderr[-2000:]
    assert files_of(out) == files_of(tmp_path / "ref")  # file by file: progress, filter log, returns, weights


def test_a_folder_with_a_runs_files_but_no_state_is_refused_not_started_over(tiny_dataset, tmp_path):
    """Its state.pt deleted (or not copied by a sync tool): the run's files are not overwritten by a silent start;
    exit 2 with one line, and --force starts over."""
    out = tmp_path / "r"
    argv = ["--dataset", str(tiny_dataset), "--out", str(out), *RESUMABLE[:1], "100", *RESUMABLE[2:]]
    proc = start("smile.py", *argv)
    wait_for(lambda: n_rows(out) >= 2 or proc.poll() is not None)
    proc.kill()
    proc.wait()
    (out / "state.pt").unlink()
    before = (out / "progress.csv").read_text()
    res = run_cli(*argv)
    assert res.returncode == 2 and "but no state.pt to resume from" in res.stderr and "--force" in res.stderr
    assert (out / "progress.csv").read_text() == before and "Traceback" not in res.stderr
    assert run_cli(*argv, "--force").returncode == 0


def test_a_resume_with_other_threads_says_it_is_not_bit_exact(tiny_dataset, tmp_path):
    """--threads (and --device) may change at a resume, but not silently: the arithmetic then differs in its low
    digits, and one line says so."""
    out = tmp_path / "r"
    argv = ["--dataset", str(tiny_dataset), "--out", str(out), *RESUMABLE]
    proc = start("smile.py", *argv)
    wait_for(lambda: n_rows(out) >= 2 or proc.poll() is not None)
    proc.kill()
    proc.wait()
    res = run_cli(*argv, "--threads", "2")
    assert res.returncode == 0 and "not be bit-exact" in res.stderr, res.stderr[-1500:]
