"""Reliability: the catalogue of bad inputs, kill-and-resume trials, failed writes, a fuzzed reader."""

import errno
import multiprocessing
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pandas as pd
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from znsac import data, results
from znsac.cli import main
from znsac.config import Config
from znsac.errors import DataError, RunError
from znsac.reliability import CATALOGUE, catalogue_table
from znsac.train import train


def test_catalogue_has_at_least_15_cases():
    assert len(CATALOGUE) >= 15 and len({c.name for c in CATALOGUE}) == len(CATALOGUE)
    assert len(catalogue_table()) == len(CATALOGUE)


@pytest.mark.parametrize("case", CATALOGUE, ids=[c.name for c in CATALOGUE])
def test_catalogue_case(case, tmp_path, monkeypatch, capsys):
    argv, env = case.make(tmp_path)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    assert main(argv) == 2
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert len(err) == 1, captured.err
    assert err[0].startswith("znsac: error: ") and case.expect.lower() in err[0].lower(), err[0]
    assert not (tmp_path / "run" / results.DONE_FILE).exists()


def test_no_traceback_without_debug_and_traceback_with_it(tmp_path):
    argv, _ = CATALOGUE[0].make(tmp_path)
    cmd = [sys.executable, "-m", "znsac.cli"]
    plain = subprocess.run(cmd + argv, capture_output=True, text=True)
    assert plain.returncode == 2 and "Traceback" not in plain.stderr
    debug = subprocess.run(cmd + ["--debug"] + argv, capture_output=True, text=True)
    assert debug.returncode != 0 and "Traceback" in debug.stderr


# --------------------------------------------------------------------------- kill and resume

TINY = ["--algo", "sac_bc", "--steps", "240", "--eval-every", "80", "--eval-episodes", "1", "--log-every", "20",
        "--diagnostics-every", "80", "--checkpoint-every", "40", "--hidden", "16", "--batch-size", "32",
        "--threads", "1", "--no-progress"]


def _numbers(run: Path) -> list[pd.DataFrame]:
    return [pd.read_csv(run / f).drop(columns=["wall_s"], errors="ignore")
            for f in (results.EVALS_FILE, results.METRICS_FILE)]


def _train_quietly(argv: list[str]) -> None:
    """A forked child's body: the CLI's train, its output dropped, its exit status the CLI's."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    os.dup2(devnull, 2)
    os._exit(main(argv))


def test_sigkill_at_random_points_always_resumes_identically(hopper_random, tmp_path):
    """20 runs killed with SIGKILL at random moments (also mid-write), each rerun to the end,
    every one bit-identical to the uninterrupted run.

    Each killed run is a forked child of this process, which has torch imported already: the kill
    lands on a process of its own writing the run's files, as a killed ``znsac train`` would, without
    paying torch's import (about 3 s on a loaded 2-core machine) twenty times.
    (``test_train.py::test_resume_after_kill_is_identical`` kills the real command.)"""
    args = TINY + ["--dataset", str(hopper_random)]
    ref = tmp_path / "ref"
    assert main(["train", *args, "--out", str(ref)]) == 0
    expected = _numbers(ref)
    fork = multiprocessing.get_context("fork")

    def start(out: Path):
        """A forked run, once it has begun to write (its config.json), and the time it began."""
        proc = fork.Process(target=_train_quietly, args=(["train", *args, "--out", str(out)],))
        proc.start()
        deadline = time.time() + 60
        while not (out / results.CONFIG_FILE).exists() and proc.is_alive() and time.time() < deadline:
            time.sleep(0.01)
        return proc, time.time()

    # how long a forked run writes, uninterrupted: the kills are drawn within it (a fixed window let
    # most runs finish first on a quiet machine, where a forked run takes about a second)
    proc, began = start(tmp_path / "timed")
    proc.join()
    assert proc.exitcode == 0
    span = time.time() - began
    rng = random.Random(0)
    killed_before_done = 0
    for trial in range(20):
        out = tmp_path / f"t{trial}"
        proc, _ = start(out)
        time.sleep(rng.uniform(0.0, 0.9 * span))
        proc.kill()
        proc.join()
        assert proc.exitcode in (0, -signal.SIGKILL), f"trial {trial}: the run failed (exit {proc.exitcode})"
        killed_before_done += not (out / results.DONE_FILE).exists()
        assert main(["train", *args, "--out", str(out)]) == 0
        for got, exp in zip(_numbers(out), expected):
            pd.testing.assert_frame_equal(got, exp, check_exact=True)
        assert not list(out.glob(".*.tmp")), "a temporary file was left behind"
    assert killed_before_done >= 10, "most kills must land before the run finished"


def test_failed_checkpoint_write_says_so_and_keeps_last_good(hopper_random, tmp_path, monkeypatch):
    cfg = Config(algo="td3_bc", dataset=str(hopper_random), steps=200, eval_every=0, eval_episodes=1, log_every=50,
                 checkpoint_every=50, hidden=16, batch_size=32, threads=1)
    real_replace = os.replace
    calls = {"n": 0}

    def replace(src, dst):
        if str(dst).endswith(results.CHECKPOINT_FILE):
            calls["n"] += 1
            if calls["n"] >= 2:  # the first checkpoint lands, the second hits a full disk
                raise OSError(errno.ENOSPC, "No space left on device")
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    out = tmp_path / "run"
    with pytest.raises(RunError, match=r"checkpoint.pt: could not write \(No space left on device\)"):
        train(cfg, out, progress=False)
    assert torch.load(out / results.CHECKPOINT_FILE, weights_only=False)["step"] == 50
    assert not list(out.glob(".*.tmp"))
    monkeypatch.setattr(os, "replace", real_replace)
    rec = train(cfg, out, progress=False)  # and the run resumes from it once the disk has room
    assert rec.status == "done"


def test_cli_reports_a_failed_write_in_one_line(hopper_random, tmp_path, monkeypatch, capsys):
    real_replace = os.replace

    def replace(src, dst):
        if str(dst).endswith(results.CONFIG_FILE):
            raise PermissionError(errno.EACCES, "Permission denied")
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    assert main(["train", *TINY, "--dataset", str(hopper_random), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "config.json: could not write (Permission denied)" in err[0]


# --------------------------------------------------------------------------- the fuzzed reader

KEYS = ["observations", "actions", "rewards", "terminals", "timeouts", "next_observations", "extra"]
DTYPES = [np.float32, np.float64, np.int32, np.bool_, np.uint8]


@st.composite
def h5_contents(draw):
    n = draw(st.integers(0, 6))
    contents = {}
    for key in draw(st.lists(st.sampled_from(KEYS), unique=True, max_size=len(KEYS))):
        shape = draw(st.sampled_from([(n,), (n, 11), (n, 3), (n, 1), (n + 1, 3), (), (n, 2, 2)]))
        dtype = draw(st.sampled_from(DTYPES))
        values = draw(st.lists(st.sampled_from([0.0, 1.0, -1.0, 0.5, 2.0, np.nan, np.inf]),
                               min_size=int(np.prod(shape)), max_size=int(np.prod(shape))))
        with np.errstate(invalid="ignore", over="ignore"):
            contents[key] = np.array(values, dtype=np.float64).reshape(shape).astype(dtype)
    return contents


def _check_reader(path: Path) -> None:
    try:
        raw = data.load_d4rl(path)
        for mode in ("qlearning", "stored"):
            try:
                tr = data.to_transitions(raw, mode=mode)
            except DataError:
                continue
            n = len(tr.observations)
            assert n > 0
            for arr in (tr.actions, tr.rewards, tr.next_observations, tr.dones):
                assert len(arr) == n and np.isfinite(arr).all()
    except DataError:
        pass


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(contents=h5_contents(), name=st.sampled_from(["hopper_medium-v2.hdf5", "any.hdf5"]))
def test_fuzzed_hdf5_reader_returns_valid_transitions_or_data_error(contents, name, tmp_path_factory):
    path = tmp_path_factory.mktemp("fuzz") / name
    with h5py.File(path, "w") as f:
        for key, value in contents.items():
            f.create_dataset(key, data=value)
    _check_reader(path)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(blob=st.binary(min_size=0, max_size=2048), cut=st.floats(0, 1))
def test_fuzzed_bytes_and_truncations_raise_data_error(blob, cut, tmp_path_factory, hopper_random):
    d = tmp_path_factory.mktemp("bytes")
    (d / "random.hdf5").write_bytes(blob)
    _check_reader(d / "random.hdf5")
    whole = Path(hopper_random).read_bytes()
    (d / "cut.hdf5").write_bytes(whole[: int(cut * len(whole))])
    _check_reader(d / "cut.hdf5")
