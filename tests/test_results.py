"""Run records: atomic writes, the loader, Table 1's statistic on hand-made evaluations."""

import json
import math
import os

import numpy as np
import pandas as pd
import pytest

from znsac import results
from znsac.config import Config
from znsac.errors import RunError


def make_run(root, name, algo, dataset, seed, scores, status="done", final_evals=10):
    run = root / name
    run.mkdir(parents=True)
    cfg = Config(algo=algo, dataset=dataset, seed=seed, final_evals=final_evals, steps=5000 * len(scores))
    results.atomic_write_json(run / results.CONFIG_FILE, {"config": cfg.to_dict(), "meta": {"env": "hopper"}})
    rows = [{"step": 5000 * (i + 1), "wall_s": float(i), "return_mean": 10.0 * s, "score": s}
            for i, s in enumerate(scores)]
    results.atomic_write_text(run / results.EVALS_FILE, results.rows_to_csv(rows))
    if status:
        results.atomic_write_json(run / results.DONE_FILE, {"status": status})
    return run


class TestAtomicWrites:
    def test_replaces_whole_file(self, tmp_path):
        p = tmp_path / "a.json"
        results.atomic_write_json(p, {"x": 1})
        results.atomic_write_json(p, {"x": 2})
        assert json.loads(p.read_text()) == {"x": 2}
        assert os.listdir(tmp_path) == ["a.json"]  # no temporary file left

    def test_error_keeps_old_file_and_names_it(self, tmp_path):
        p = tmp_path / "a.txt"
        results.atomic_write_text(p, "old")
        os.chmod(tmp_path, 0o500)
        try:
            if os.access(tmp_path, os.W_OK):  # root ignores permissions: simulate with a missing dir
                target = tmp_path / "missing" / "a.txt"
            else:
                target = p
            with pytest.raises(RunError, match="a.txt"):
                results.atomic_write_text(target, "new")
        finally:
            os.chmod(tmp_path, 0o700)
        assert p.read_text() == "old"

    def test_csv_keeps_full_precision_and_nan(self):
        text = results.rows_to_csv([{"a": 0.1 + 0.2, "b": float("nan")}])
        df = pd.read_csv(pd.io.common.StringIO(text))
        assert df["a"][0] == 0.1 + 0.2
        assert math.isnan(df["b"][0])


class TestRunScore:
    def test_final_evals(self):
        # 12 evaluations 1..12; the final 10 are 3..12 -> mean 7.5
        ev = pd.DataFrame({"step": range(12), "score": np.arange(1.0, 13.0)})
        assert results.run_score(ev, 10) == 7.5

    def test_fewer_than_final(self):
        ev = pd.DataFrame({"step": [2, 1], "score": [4.0, 2.0]})
        assert results.run_score(ev, 10) == 3.0

    def test_order_by_step(self):
        # the last evaluation by step is 1.0, whatever the row order
        ev = pd.DataFrame({"step": [3, 1, 2], "score": [1.0, 100.0, 50.0]})
        assert results.run_score(ev, 1) == 1.0


class TestTable1:
    def test_cells(self, tmp_path):
        # td3_bc on hopper-medium: seeds score 10 and 20 (single evaluation each) -> mean 15,
        # std (ddof 1) = sqrt(((10-15)^2 + (20-15)^2) / 1) = 7.0711
        make_run(tmp_path, "a", "td3_bc", "hopper-medium", 0, [10.0], final_evals=1)
        make_run(tmp_path, "b", "td3_bc", "hopper-medium", 1, [20.0], final_evals=1)
        # znsac_bc: final 2 of (0, 4, 6) -> 5
        make_run(tmp_path, "c", "znsac_bc", "hopper-medium", 0, [0.0, 4.0, 6.0], final_evals=2)
        t = results.table1(results.load_runs(tmp_path)).set_index("algo")
        assert t.loc["td3_bc", "mean"] == 15.0
        assert t.loc["td3_bc", "std"] == pytest.approx(math.sqrt(50))
        assert t.loc["td3_bc", "n_seeds"] == 2
        assert 10.0 <= t.loc["td3_bc", "ci_low"] <= 15.0 <= t.loc["td3_bc", "ci_high"] <= 20.0
        assert t.loc["znsac_bc", "mean"] == 5.0
        assert math.isnan(t.loc["znsac_bc", "std"])
        assert t.loc["znsac_bc", "ci_low"] == t.loc["znsac_bc", "ci_high"] == 5.0

    def test_diverged_counted_not_dropped(self, tmp_path):
        make_run(tmp_path, "a", "sac_bc", "hopper-medium", 0, [1.0], status="diverged")
        make_run(tmp_path, "b", "sac_bc", "hopper-medium", 1, [3.0])
        t = results.table1(results.load_runs(tmp_path))
        assert t["diverged"].iloc[0] == 1 and t["n_seeds"].iloc[0] == 2

    def test_mean_episode_length_where_the_evals_have_lengths(self, tmp_path):
        make_run(tmp_path, "old", "td3_bc", "hopper-medium", 0, [1.0])  # trained before lengths were recorded
        new = make_run(tmp_path, "new", "td3_bc", "hopper-medium", 1, [1.0, 2.0])
        rows = [{"step": 5000 * (i + 1), "wall_s": 0.0, "return_mean": 1.0, "score": s, "return_0": 1.0,
                 "return_1": 1.0, "length_0": 1000, "length_1": n}
                for i, (s, n) in enumerate([(1.0, 1000), (2.0, 250)])]
        results.atomic_write_text(new / results.EVALS_FILE, results.rows_to_csv(rows))
        ev = results.load_runs(tmp_path).set_index(["run", "step"])["length_mean"]
        assert ev[str(new), 5000] == 1000.0 and ev[str(new), 10000] == 625.0  # (1000 + 250) / 2: one fell
        assert math.isnan(ev[str(tmp_path / "old"), 5000])
        early = results.load_runs(tmp_path).set_index(["run", "step"])["ended_early"]
        assert early[str(new), 5000] == 0.0 and early[str(new), 10000] == 0.5  # the 250-step episode ended early
        assert math.isnan(early[str(tmp_path / "old"), 5000])
        everything = results.load_runs(tmp_path)
        new_evals = everything[everything["run"] == str(new)]
        assert results.run_score(new_evals, 10, "ended_early") == 0.25  # over both evaluations
        assert results.run_score(new_evals, 1, "length_mean") == 625.0
        assert {"length_mean", "ended_early"} <= set(results.load_runs(tmp_path / "none").columns)

    def test_finished_only(self, tmp_path):
        make_run(tmp_path, "a", "sac_bc", "hopper-medium", 0, [1.0], status=None)
        assert results.load_runs(tmp_path, finished_only=True).empty
        assert results.read_run(tmp_path / "a").status == "incomplete"

    def test_bootstrap_ci_reproducible(self):
        v = np.array([1.0, 5.0, 9.0])
        assert results.bootstrap_ci(v) == results.bootstrap_ci(v)
        lo, hi = results.bootstrap_ci(v)
        assert 1.0 <= lo < 5.0 < hi <= 9.0

    def test_bootstrap_ci_of_three_seeds_is_their_range(self):
        # 3 values: a resample of one value three times has probability 1/27 > 2.5%, so the 95%
        # percentile interval's ends are the smallest and largest value; with 5 values (1/3125) it is not
        assert results.bootstrap_ci(np.array([12.8, 17.0, 5.8])) == (5.8, 17.0)
        lo, hi = results.bootstrap_ci(np.array([5.8, 12.8, 17.0, 9.0, 11.0]))
        assert 5.8 < lo < hi < 17.0


def test_read_run_needs_config(tmp_path):
    with pytest.raises(RunError, match="not a run directory"):
        results.read_run(tmp_path)


def test_stale_temp_files_of_a_killed_write_are_removed(tmp_path):
    # what atomic_write_bytes leaves when killed between mkstemp and os.replace
    stale = tmp_path / ".evals.csv.k2j4x9.tmp"
    stale.write_text("half a table")
    keep = tmp_path / "evals.csv"
    results.atomic_write_text(keep, "step,score\n")
    assert results.remove_stale_temp_files(tmp_path) == [stale]
    assert not stale.exists() and keep.read_text() == "step,score\n"
    assert results.remove_stale_temp_files(tmp_path / "missing") == []


def test_code_version_is_the_code_this_process_loaded(monkeypatch):
    """A worker runs group after group with the modules it imported first: a commit made since (a merge while a
    sweep runs) must not be recorded on its later runs. The first answer holds for the process."""
    first = results.code_version()
    assert set(first) == {"commit", "dirty"} and first["commit"]

    def moved(*args, **kwargs):  # HEAD and the work tree have changed since: git now says otherwise
        raise AssertionError("git read again")

    monkeypatch.setattr(results.subprocess, "run", moved)
    assert results.code_version() == first
    results.code_version()["commit"] = "changed by a caller"
    assert results.code_version() == first  # each caller gets its own copy
