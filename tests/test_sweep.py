"""Sweeps: grids and budgets, grouping, status, failures, and a smoke grid killed mid-way and resumed
on the local backend and on a local 2-CPU Ray instance, with nothing lost or run twice."""

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from znsac import results, sweep
from znsac.cli import main
from znsac.config import Config
from znsac.errors import ConfigError
from znsac.train import cpu_label

#: The smoke grid of the tests: 2 datasets x 2 algorithms x 2 seeds, small networks.
SMOKE = ["table1", "--budget", "smoke", "--datasets", "hopper-random,walker2d-random", "--algos", "td3_bc,sac_bc",
         "--set", "hidden=32", "--set", "batch_size=64", "--workers", "2"]
N_SMOKE = 8


@pytest.fixture(scope="module")
def data_dir(hopper_random, tmp_path_factory):
    """hopper-random (the shared fixture) and a 3,000-sample walker2d-random under their standard names."""
    from znsac import generate

    d = tmp_path_factory.mktemp("sweep_data")
    (d / hopper_random.name).symlink_to(hopper_random)
    generate.make_dataset("walker2d-random", out_dir=d, size=3000, progress=False, manifest=d / "manifest.json")
    return d


def sweep_cli(*args, **popen):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", "znsac.cli", "sweep", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=env, start_new_session=True, **popen)


def run_dirs(root: Path) -> list[Path]:
    return sorted(p.parent for p in root.rglob(results.CONFIG_FILE))


# --------------------------------------------------------------------------- budgets and grids


def test_full_budget_is_the_papers_protocol():
    full, reduced, smoke = sweep.BUDGETS["full"], sweep.BUDGETS["reduced"], sweep.BUDGETS["smoke"]
    paper = Config(algo="td3_bc")
    assert (full.steps, full.eval_every, full.eval_episodes, full.final_evals) == (1_000_000, 5_000, 10, 10)
    assert {k: getattr(paper, k) for k in full.config_fields()} == full.config_fields()
    assert full.seeds == (0, 1, 2, 3, 4)
    assert (reduced.steps, reduced.eval_every, reduced.eval_episodes, reduced.final_evals, reduced.seeds) == (
        100_000, 5_000, 10, 10, (0, 1, 2))
    assert smoke.steps < 1000 and smoke.eval_every < smoke.steps and len(smoke.seeds) == 2


def test_grid_sizes_and_run_directories(tmp_path):
    algos = sweep.offline_algos()
    assert "sac" not in algos and {"td3_bc", "sac_bc", "znsac_bc"} <= set(algos)
    t1 = sweep.expand("table1", "full", tmp_path)
    assert len(t1) == len(algos) * 20 * 5
    assert len({r.out for r in t1}) == len(t1)
    assert all(r.out.parent == tmp_path.resolve() / "table1" / "full" for r in t1)
    assert all(r.config.threads == 1 and r.config.steps == 1_000_000 for r in t1)
    zn = [r for r in t1 if r.config.algo == "znsac_bc"]
    assert {r.config.q_normalization for r in zn} == {"zscore"}  # each algorithm's own settings
    ab = sweep.expand("ablation", "reduced", tmp_path)
    assert len(ab) == 2 * 3 * 2 * 1 * 3 == 36  # the study's part 2: 2 algorithms x 3 datasets x 2 normalizations
    assert {r.dataset for r in ab} == {"hopper-medium", "halfcheetah-medium-replay", "walker2d-medium-expert"}
    assert {(r.config.algo, r.config.q_normalization) for r in ab} == {  # SAC-BC + z-score is ZNSAC-BC
        ("td3_bc", "mean_abs"), ("td3_bc", "zscore"), ("sac_bc", "mean_abs"), ("znsac_bc", "zscore")}
    assert {r.config.rho for r in ab} == set(sweep.ABLATION_RHOS)
    rs = sweep.expand("rho_sweep", "smoke", tmp_path)
    assert len(rs) == 3 * 2 * 5 * 2 and {r.config.algo for r in rs} == {"sac_bc", "znsac_bc"}  # smoke: 2 seeds
    assert {r.config.rho for r in rs} == {0.5, 1.0, 2.5, 5.0, 10.0}


def test_narrowing_from_the_command_line(tmp_path, data_dir):
    runs = sweep.expand("table1", "reduced", tmp_path, datasets="hopper-*", algos="td3_bc,sac_bc", seeds="0-1")
    assert {r.dataset for r in runs} == {f"hopper-{k}" for k in ("random", "medium", "medium-replay",
                                                                  "medium-expert", "expert")}
    assert len(runs) == 5 * 2 * 2 and {r.config.seed for r in runs} == {0, 1}
    d4rl = sweep.expand("table1", "smoke", tmp_path, datasets=["hopper-medium-v2"], algos=["td3_bc"], seeds=[3])
    assert [r.name for r in d4rl] == ["td3_bc__hopper-medium-v2__mean_abs__rho2.5__seed3"]
    # --data-dir: the config reads the file, the run directory keeps the dataset's name
    (r,) = sweep.expand("table1", "smoke", tmp_path, datasets="walker2d-random", algos="sac_bc", seeds="0",
                        data_dir=data_dir, overrides={"hidden": 32})
    assert Path(r.config.dataset) == data_dir.resolve() / "znsac_walker2d_random-v5.hdf5"
    assert r.name == "sac_bc__walker2d-random__mean_abs__rho2.5__seed0" and r.config.hidden == 32
    with pytest.raises(ConfigError, match=r"algos: iqn not in grid ablation \(td3_bc, sac_bc, znsac_bc\)"):
        sweep.expand("ablation", "smoke", tmp_path, algos="iqn")
    with pytest.raises(ConfigError, match="matches none"):
        sweep.expand("ablation", "smoke", tmp_path, datasets="hopper-exp*")
    with pytest.raises(ConfigError, match="grid's own axes"):
        sweep.expand("ablation", "smoke", tmp_path, overrides={"rho": 1.0})
    with pytest.raises(ConfigError, match="unknown grid"):
        sweep.expand("table2", "smoke", tmp_path)
    with pytest.raises(ConfigError, match="seeds"):
        sweep.parse_seeds("0,x")
    assert sweep.parse_seeds("0-2,7") == (0, 1, 2, 7)


def test_expand_algos_name_the_runs_so_one_normalisation_arm_can_be_picked(tmp_path):
    """In a grid with both normalisations, ``znsac_bc`` is SAC-BC's z-score arm and ``sac_bc`` its
    mean-abs arm (as the run directories name them): a queue line can send one arm to bf16."""
    def arms(algos):
        return {(r.config.algo, r.config.q_normalization)
                for r in sweep.expand("rho_sweep", "smoke", tmp_path, datasets="hopper-medium", algos=algos)}
    every = sweep.expand("rho_sweep", "smoke", tmp_path, datasets="hopper-medium")
    assert arms(None) == {("sac_bc", "mean_abs"), ("znsac_bc", "zscore")}
    assert arms("znsac_bc") == {("znsac_bc", "zscore")}
    assert arms("sac_bc") == {("sac_bc", "mean_abs")}
    picked = sweep.expand("rho_sweep", "smoke", tmp_path, datasets="hopper-medium", algos="znsac_bc,sac_bc")
    assert [r.name for r in picked] == [r.name for r in every]  # grid order, whatever the order asked
    z = sweep.expand("rho_sweep_bf16", "smoke", tmp_path, datasets="hopper-medium", algos="znsac_bc")
    assert len(z) == len(every) // 2 and {r.config.precision for r in z} == {"bf16"}
    # TD3-BC keeps its name with the z-score: the ablation's td3_bc is both of its arms
    assert {r.config.q_normalization for r in sweep.expand("ablation", "smoke", tmp_path, algos="td3_bc")} == {
        "mean_abs", "zscore"}
    with pytest.raises(ConfigError, match="algos: iql not in grid rho_sweep"):
        sweep.expand("rho_sweep", "smoke", tmp_path, algos="iql")
    # the compute table by algorithm counts both arms, each under its runs' name
    t = sweep.grid_table(budgets=("smoke",), by_algo=True, results=tmp_path)
    rho = t[t.grid == "rho_sweep"].set_index("algo")["runs"]
    assert rho.to_dict() == {"sac_bc": 30, "znsac_bc": 30}  # 3 datasets x 5 rhos x 2 smoke seeds, per arm


def test_grouping_stacks_one_task_and_balances_workers(tmp_path):
    runs = sweep.expand("table1", "full", tmp_path, algos="td3_bc,sac_bc")
    groups = sweep.group_runs(runs, group_size=8, workers=2)
    assert sorted(r.name for g in groups for r in g.runs) == sorted(r.name for r in runs)
    for g in groups:
        assert len(g.runs) <= 8 and len({(r.task, r.config.algo) for r in g.runs}) == 1
    # 5 datasets x 5 seeds = 25 runs of one (algo, task): 4 groups of 6-7
    assert sorted(len(g.runs) for g in groups if g.runs[0].config.algo == "td3_bc"
                  and g.runs[0].task == "hopper") == [6, 6, 6, 7]
    one = [r for r in runs if r.task == "hopper" and r.config.algo == "td3_bc"][:4]
    assert [len(g.runs) for g in sweep.group_runs(one, 8, workers=2)] == [2, 2]  # every worker gets one
    split = sweep.group_runs(one, 8, workers=1, start_steps={one[0].name: 5000})
    assert sorted(len(g.runs) for g in split) == [1, 3]  # runs resuming from another step train apart
    assert sweep.group_memory_bytes(split[0]) >= sweep.BASE_MEMORY


def test_list_shows_grids_budgets_and_compute(capsys):
    assert main(["sweep", "--list"]) == 0
    out = capsys.readouterr().out
    for name in ("table1", "ablation", "rho_sweep", "smoke", "reduced", "full", "CPU-hours"):
        assert name in out
    n_full = len(sweep.offline_algos()) * 100
    assert f"{n_full} runs x 1,000,000 steps (5 seeds)" in out
    table = sweep.grid_table()
    row = table[(table.grid == "table1") & (table.budget == "full")].iloc[0]
    expected = sum(sweep.DEFAULT_CORE_S_PER_STEP[a] for a in sweep.offline_algos()) * 100 * 1e6 / 3600
    assert row["CPU-hours"] == pytest.approx(expected)


def test_status_of_states_and_compute_left(tmp_path):
    runs = sweep.expand("ablation", "smoke", tmp_path, datasets="hopper-medium", algos="td3_bc", seeds="0,1")
    sweep.write_manifest(runs, "ablation", "smoke")
    done, failed, running = runs[0].out, runs[1].out, runs[2].out
    done.mkdir(parents=True)
    results.atomic_write_json(done / results.DONE_FILE, {"status": "done", "steps": 300})
    failed.mkdir(parents=True)
    sweep._write_error(failed, 2, "RunError: boom")
    lock = sweep._try_lock(running)
    try:
        assert sweep.is_running(running)
        (st,) = sweep.sweep_status(tmp_path)
        counts = st.counts()
        assert counts == {"done": 1, "diverged": 0, "running": 1, "failed": 1, "incomplete": 0,
                          "not started": len(runs) - 3}
        rate = sweep.DEFAULT_CORE_S_PER_STEP["td3_bc"]
        assert st.cpu_hours_left == pytest.approx((len(runs) - 1) * 300 * rate / 3600)
        text = sweep.format_status([st])
        assert "RunError: boom" in text and "ablation" in text
    finally:
        lock.close()
    assert not sweep.is_running(running)


def _fake_finished(run_dir: Path, config: Config) -> None:
    run_dir.mkdir(parents=True)
    results.atomic_write_json(run_dir / results.CONFIG_FILE, {"config": config.to_dict(), "meta": {}})
    results.atomic_write_json(run_dir / results.DONE_FILE, {"status": "done", "steps": config.steps})


def test_grids_share_their_common_runs(tmp_path):
    ab = sweep.expand("ablation", "smoke", tmp_path, datasets="hopper-medium", seeds="0")
    # SAC-BC with the z-score is ZNSAC-BC, under Table 1's name
    assert {r.name.split("__")[0] for r in ab if r.config.q_normalization == "zscore"} == {"td3_bc", "znsac_bc"}
    (t1,) = sweep.expand("table1", "smoke", tmp_path, datasets="hopper-medium", algos="td3_bc", seeds="0")
    same = next(r for r in ab if r.name == t1.name)
    assert same.config == t1.config and same.out != t1.out
    assert sweep.same_run_elsewhere(same.out, same.config) is None  # not finished anywhere yet
    _fake_finished(t1.out, t1.config)
    assert sweep.same_run_elsewhere(same.out, same.config) == t1.out
    assert sweep.same_run_elsewhere(same.out, same.config.replace(hidden=32)) is None  # another config
    for r in ab:
        if r is not same:
            _fake_finished(r.out, r.config)
    report = sweep.run_sweep(ab, grid="ablation", budget="smoke", log=lambda _: None)
    assert len(report.skipped) == len(ab) and report.elsewhere == {same.name: str(t1.out)}
    assert not same.out.exists()  # read from where it is, not copied
    (st,) = [s for s in sweep.sweep_status(tmp_path) if s.grid == "ablation"]
    assert st.counts()["done"] == len(ab)


def test_a_finished_run_on_other_arrays_than_the_manifests_is_named_and_not_trained_again(tmp_path):
    """After a dataset is re-made in another recipe its old runs still count as finished (nothing already
    written is lost), and the sweep says which, so that they are superseded before the grid is read."""
    from znsac import generate

    entry = generate.manifest_datasets(generate.DEFAULT_MANIFEST)["znsac-hopper-medium-v5"]
    runs = sweep.expand("table1", "smoke", tmp_path, datasets="hopper-medium", algos="td3_bc", seeds="0,1,2")
    for r, arrays in zip(runs, (entry["array_hash"], "f" * 64, None), strict=True):
        _fake_finished(r.out, r.config)
        if arrays:
            stored = json.loads((r.out / results.CONFIG_FILE).read_text())
            stored["meta"] = {"dataset": {"metadata": {"array_hash": arrays}}}
            results.atomic_write_json(r.out / results.CONFIG_FILE, stored)
    entries = generate.manifest_datasets(generate.DEFAULT_MANIFEST)
    assert [sweep.finished_on_other_arrays(r.out, entries) for r in runs] == [False, True, False]
    assert not sweep.finished_on_other_arrays(tmp_path / "absent", entries)
    said = []
    report = sweep.run_sweep(runs, grid="table1", budget="smoke", log=said.append)
    assert report.skipped == [r.name for r in runs] and report.other_arrays == [runs[1].name]
    assert any("1 of the finished runs trained on other arrays" in m and str(runs[1].out) in m for m in said)


def test_a_bf16_twin_grid_shares_the_check_runs_and_never_trains_where_fp32_is_made(tmp_path):
    assert {"table1_bf16", "ablation_bf16", "rho_sweep_bf16"} <= set(sweep.GRIDS)
    twins = sweep.expand("table1_bf16", "smoke", tmp_path, datasets="hopper-medium,hopper-expert",
                         algos="td3_bc", seeds="0")
    assert {r.config.precision for r in twins} == {"bf16"}
    fp32 = sweep.expand("table1", "smoke", tmp_path, datasets="hopper-medium,hopper-expert", algos="td3_bc", seeds="0")
    assert [r.name for r in twins] == [r.name for r in fp32]
    assert [r.config.replace(precision="fp32") for r in twins] == [r.config for r in fp32]
    (check,) = sweep.expand("bf16_check", "smoke", tmp_path, datasets="hopper-medium", algos="td3_bc", seeds="0")
    medium, expert = twins
    _fake_finished(check.out, check.config)            # the side-by-side's bf16 run: the same run
    assert sweep.same_run_elsewhere(medium.out, medium.config) == check.out
    assert sweep.same_run_elsewhere(expert.out, expert.config) is None
    _fake_finished(fp32[1].out, fp32[1].config)        # hopper-expert's fp32 run stands
    assert sweep.same_run_elsewhere(expert.out, expert.config) == fp32[1].out
    # ... in the twin grids only: the side-by-side trains its bf16 run beside the fp32 one
    assert sweep.same_run_elsewhere(check.out.parent / fp32[1].name, expert.config) is None
    report = sweep.run_sweep(twins, grid="table1_bf16", budget="smoke", log=lambda _: None)
    assert report.elsewhere == {medium.name: str(check.out), expert.name: str(fp32[1].out)}
    assert not medium.out.exists() and not expert.out.exists()


def test_process_gone_sees_a_running_a_zombie_and_a_reaped_process():
    assert not sweep._process_gone(os.getpid())
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    deadline = time.monotonic() + 30
    while not sweep._process_gone(child.pid):  # exited, not yet reaped: a zombie counts as gone
        assert time.monotonic() < deadline
        time.sleep(0.01)
    assert child.poll() == 0 and sweep._process_gone(child.pid)


def test_a_ray_worker_on_the_drivers_machine_exits_when_the_driver_dies(tmp_path):
    # the watcher of a Ray task (run here in a plain process, Ray aside): its driver dies, it exits 1
    driver = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    code = ("import time, socket; from znsac import sweep; "
            f"sweep._watch_driver({{'pid': {driver.pid}, 'host': socket.gethostname()}}, every=0.01); "
            "time.sleep(60)")
    worker = subprocess.Popen([sys.executable, "-c", code])
    try:
        time.sleep(1.0)
        assert worker.poll() is None  # the driver lives: the worker works on
        driver.kill()
        driver.wait()
        assert worker.wait(timeout=10) == 1
    finally:
        driver.kill()
        worker.kill()
    other = subprocess.Popen([sys.executable, "-c", code.replace("socket.gethostname()", "'another-host'")])
    try:  # a driver on another machine: Ray's business, no watcher
        time.sleep(0.5)
        assert other.poll() is None
    finally:
        other.kill()
        other.wait()


def test_compute_left_uses_the_measured_speed_of_long_attempts(tmp_path):
    runs = sweep.expand("table1", "reduced", tmp_path, datasets="hopper-medium", algos="sac_bc", seeds="0-2")
    sweep.write_manifest(runs, "table1", "reduced")
    measured, short = runs[0].out, runs[1].out
    for out, steps, rate in ((measured, 100_000, 0.02), (short, 300, 1.0)):
        out.mkdir(parents=True)
        results.atomic_write_json(out / results.CONFIG_FILE, {"config": runs[0].config.to_dict()})
        results.atomic_write_json(out / results.DONE_FILE, {"status": "done", "steps": steps})
        sweep._append_attempt(out, {"event": "end", "status": "done", "steps_trained": steps, "core_s_per_step": rate})
    rates = sweep.measured_rates(tmp_path)
    assert set(rates.values()) == {0.02}  # the 300-step attempt is no measure of speed (pooled, and hopper's)
    assert sweep.core_s_per_step(runs[2].config, rates) == (0.02, "measured")
    assert sweep.core_s_per_step(runs[2].config) == (sweep.DEFAULT_CORE_S_PER_STEP["sac_bc"], "default")
    (st,) = sweep.sweep_status(tmp_path)
    assert st.rate_source == "measured" and st.cpu_hours_left == pytest.approx(0.02 * 100_000 / 3600)


def test_measured_rates_take_each_keys_latest_end_lines(tmp_path):
    """More old end lines at 0.03 core-s per step than RECENT_END_LINES newer ones at 0.01 (the code got faster):
    the median of all would be 0.03; the latest lines alone give 0.01."""
    (run,) = sweep.expand("table1", "reduced", tmp_path, datasets="hopper-medium", algos="sac_bc", seeds="0")
    run.out.mkdir(parents=True)
    results.atomic_write_json(run.out / results.CONFIG_FILE, {"config": run.config.to_dict()})
    lines = [("2026-12-10", 0.03)] * (sweep.RECENT_END_LINES + 1) + [("2026-12-20", 0.01)] * sweep.RECENT_END_LINES
    for day, rate in lines[::-1]:  # written out of order: the time decides, not the position
        sweep._append_attempt(run.out, {"event": "end", "status": "done", "steps_trained": 100_000,
                                        "core_s_per_step": rate, "time": f"{day}T00:00:00+0000"})
    assert set(sweep.measured_rates(tmp_path).values()) == {0.01}
    sweep._append_attempt(run.out, {"event": "end", "status": "done", "steps_trained": 100_000,
                                    "core_s_per_step": 0.02, "time": "2026-12-21T00:00:00+0000"})
    assert set(sweep.measured_rates(tmp_path).values()) == {0.01}  # one slow line among the latest: the median holds


def test_znsac_bc_is_timed_with_sac_bcs_end_lines(tmp_path):
    """ZNSAC-BC is SAC-BC with another normalisation of the same networks' Q values: one old slow ZNSAC-BC line
    does not decide its estimate alone, and a ZNSAC-BC run with no line of its own takes SAC-BC's measure."""
    runs = sweep.expand("table1", "reduced", tmp_path, datasets="halfcheetah-medium-replay",
                        algos="sac_bc,znsac_bc", seeds="0-2")
    for run, rate in zip(runs, (0.012, 0.012, 0.012, 0.022)):  # three SAC-BC seeds, one ZNSAC-BC
        run.out.mkdir(parents=True)
        results.atomic_write_json(run.out / results.CONFIG_FILE, {"config": run.config.to_dict()})
        sweep._append_attempt(run.out, {"event": "end", "status": "done", "steps_trained": 100_000,
                                        "core_s_per_step": rate, "group_size": 1})
    assert [r.config.algo for r in runs[2:4]] == ["sac_bc", "znsac_bc"]
    rates = sweep.measured_rates(tmp_path)
    assert {k.algo for k in rates} == {"sac_bc"}
    for run in runs[3:]:  # ZNSAC-BC's: the median of the four lines, not its own 0.022
        assert sweep.core_s_per_step(run.config, rates, group_size=1) == (0.012, "measured")


def test_an_attempt_records_a_preload_that_changes_its_numbers(tmp_path, monkeypatch):
    """study/mkl_intel_cpu.c, preloaded by the queue on an AMD CPU, changes MKL's sums: the attempt says so."""
    (run,) = sweep.expand("table1", "smoke", tmp_path, datasets="hopper-random", algos="td3_bc", seeds="0")
    cfg = Config.from_dict({**run.config.to_dict(), "dataset": str(tmp_path / "missing.hdf5")})
    payload = {"runs": [{"name": run.name, "out": str(run.out), "config": cfg.to_dict()}], "backend": "local"}
    monkeypatch.delenv("LD_PRELOAD", raising=False)
    assert [o["status"] for o in sweep.run_group(payload)] == ["failed"]  # no such dataset: fails at once
    monkeypatch.setenv("LD_PRELOAD", "/root/znsac_runs/lib/mkl_intel_cpu.so")
    sweep.run_group(payload)
    starts = [a for a in sweep.read_attempts(run.out) if a["event"] == "start"]
    assert [a.get("ld_preload") for a in starts] == [None, "/root/znsac_runs/lib/mkl_intel_cpu.so"]


def test_measured_rates_for_one_cpu_take_its_own_and_scale_the_others_by_its_ratio(tmp_path):
    """A deadline on a slower machine must not be estimated at a faster machine's speed."""
    runs = sweep.expand("table1", "reduced", tmp_path, datasets="hopper-medium", algos="sac_bc,td3_bc,bcq",
                        seeds="0-1")
    attempts = {  # algo -> [(cpu of the end line, or None for a line older than the field, rate)]
        "sac_bc": [(None, 0.010), ("slow", 0.020)],  # measured on both: slow is 2x
        "td3_bc": [("fast", 0.008), (None, 0.012)],  # measured elsewhere only (median 0.010)
        "bcq": [("slow", 0.070)],                    # measured here only
    }
    for algo, rows in attempts.items():
        mine = [r for r in runs if r.config.algo == algo]
        for run, (cpu, rate) in zip(mine, rows):
            run.out.mkdir(parents=True)
            results.atomic_write_json(run.out / results.CONFIG_FILE, {"config": run.config.to_dict()})
            line = {"event": "end", "status": "done", "steps_trained": 100_000, "core_s_per_step": rate}
            sweep._append_attempt(run.out, line if cpu is None else {**line, "cpu": cpu})
    by_algo = lambda rates: {k.algo: v for k, v in rates.items() if k.is_pooled}  # noqa: E731
    assert by_algo(sweep.measured_rates(tmp_path)) == pytest.approx({"sac_bc": 0.015, "td3_bc": 0.010, "bcq": 0.070})
    assert by_algo(sweep.measured_rates(tmp_path, cpu="slow")) == pytest.approx(
        {"sac_bc": 0.020, "td3_bc": 0.020, "bcq": 0.070})  # td3_bc's 0.010 elsewhere, times 2
    # a CPU with no attempt of its own: no ratio to scale by, so each key takes the slowest of the
    # others' estimates, each CPU's made as above (the lines without a cpu count as one CPU):
    # slow's {sac_bc 0.020, td3_bc 0.010 x 2, bcq 0.070} is the slowest in every key (None's gives
    # 0.010 / 0.012 / 0.070, fast's 0.010 / 0.008 / 0.047)
    assert by_algo(sweep.measured_rates(tmp_path, cpu="new")) == pytest.approx(
        {"sac_bc": 0.020, "td3_bc": 0.020, "bcq": 0.070})
    # one attempt of its own is enough for a ratio: here bcq at 0.140 against slow's 0.070 (2x)
    bcq_here = [r for r in runs if r.config.algo == "bcq"][1]
    bcq_here.out.mkdir(parents=True)
    results.atomic_write_json(bcq_here.out / results.CONFIG_FILE, {"config": bcq_here.config.to_dict()})
    sweep._append_attempt(bcq_here.out, {"event": "end", "status": "done", "steps_trained": 100_000,
                                         "core_s_per_step": 0.140, "cpu": "new"})
    assert by_algo(sweep.measured_rates(tmp_path, cpu="new")) == pytest.approx(
        {"sac_bc": 0.030, "td3_bc": 0.020, "bcq": 0.140})  # the pooled medians 0.015 and 0.010, times 2


def test_a_cpu_with_no_end_line_takes_its_probe_and_scales_the_others_by_it(tmp_path):
    """Session 31: an AMD EPYC twice as slow as every CPU in the records. Its probe (one stack's measured
    speed) gives it a ratio to the others, where the slowest of their estimates would have been half its
    speed; its first end line then replaces the probe."""
    runs = sweep.expand("table1", "reduced", tmp_path, datasets="halfcheetah-medium", algos="iql,td3_bc", seeds="0")
    runs = sorted(runs, key=lambda r: r.config.algo)  # iql, td3_bc
    for run, rate in zip(runs, (0.016, 0.008)):  # on a fast CPU
        run.out.mkdir(parents=True)
        results.atomic_write_json(run.out / results.CONFIG_FILE, {"config": run.config.to_dict()})
        sweep._append_attempt(run.out, {"event": "end", "status": "done", "steps_trained": 100_000,
                                        "core_s_per_step": rate, "group_size": 4, "cpu": "fast"})
    pooled = lambda rates: {k.algo: v for k, v in rates.items() if k.is_pooled}  # noqa: E731
    assert pooled(sweep.measured_rates(tmp_path, cpu="slow")) == pytest.approx({"iql": 0.016, "td3_bc": 0.008})
    assert not sweep.cpu_measured(tmp_path, "slow")
    iql = runs[0].config.to_dict()
    (tmp_path / sweep.PROBES_FILE).write_text(json.dumps({"cpu": "slow", "config": iql, "group_size": 4,
                                                         "core_s_per_step": 0.032}) + "\n")
    assert sweep.cpu_measured(tmp_path, "slow") and not sweep.cpu_measured(tmp_path, "other")
    assert pooled(sweep.measured_rates(tmp_path, cpu="slow")) == pytest.approx({"iql": 0.032, "td3_bc": 0.016})
    assert pooled(sweep.measured_rates(tmp_path, cpu="fast")) == pytest.approx({"iql": 0.016, "td3_bc": 0.008})
    assert pooled(sweep.measured_rates(tmp_path)) == pytest.approx({"iql": 0.016, "td3_bc": 0.008})  # no cpu: no probes
    sweep._append_attempt(runs[0].out, {"event": "end", "status": "done", "steps_trained": 100_000,
                                        "core_s_per_step": 0.024, "group_size": 4, "cpu": "slow"})
    assert pooled(sweep.measured_rates(tmp_path, cpu="slow")) == pytest.approx({"iql": 0.024, "td3_bc": 0.012})


# --------------------------------------------------------------------------- a deadline


def test_parse_until_reads_iso_times_in_utc_and_times_from_now():
    assert sweep.parse_until("2026-12-16T16:50") == 1797439800.0  # 16:50 UTC
    assert sweep.parse_until("2026-12-16T17:50+01:00") == 1797439800.0
    assert sweep.parse_until("+90m", now=1000.0) == 1000.0 + 5400
    assert sweep.parse_until("+2.5h", now=1000.0) == 1000.0 + 9000
    for bad in ("16:50:99", "+m", "+-5m", "+nanm", "tomorrow", "+5s"):
        with pytest.raises(ConfigError, match=r"until: expected an ISO time .* got"):
            sweep.parse_until(bad)


def test_runs_that_fit_takes_the_stacks_runs_in_order_with_the_margin():
    # a stack of K runs takes about the sum of their times at the stack's rate; 1.2 x that must fit
    same = lambda m: [100] * m  # noqa: E731
    assert sweep.runs_that_fit(same, 3, 361) == 3
    assert sweep.runs_that_fit(same, 3, 359) == 2
    assert sweep.runs_that_fit(same, 3, 240) == 2
    assert sweep.runs_that_fit(same, 3, 119) == 0
    assert sweep.runs_that_fit(lambda m: [100, 50][:m], 2, 180, margin=1.0) == 2
    assert sweep.runs_that_fit(same, 0, 10) == 0
    # a run alone at 1.5x a stacked one's time: 2 stacked (2 x 70 s) fit in 170 s, 1 alone (105 s) would too,
    # but in 120 s one alone does not (1.2 x 105 = 126) though one at the stacked rate would (84)
    alone = lambda m: [105.0] if m == 1 else [70.0] * m  # noqa: E731
    assert sweep.runs_that_fit(alone, 3, 170) == 2
    assert sweep.runs_that_fit(alone, 3, 130) == 1
    assert sweep.runs_that_fit(alone, 3, 120) == 0


def test_measured_rates_keep_single_runs_apart_from_stacked_ones(tmp_path):
    """A run alone costs more per run-step than one of a stack: the deadline's estimate of a single run
    takes the single runs' rate, a stack's the stacked runs', and either falls back on the pooled one."""
    runs = sweep.expand("table1", "reduced", tmp_path, datasets="hopper-medium", algos="sac_bc,td3_bc",
                        seeds="0-2")
    rows = {"sac_bc": [(1, 0.030), (3, 0.020), (3, 0.020)], "td3_bc": [(None, 0.010), (2, 0.012), (2, 0.012)]}
    for algo, lines in rows.items():
        for run, (size, rate) in zip([r for r in runs if r.config.algo == algo], lines):
            run.out.mkdir(parents=True)
            results.atomic_write_json(run.out / results.CONFIG_FILE, {"config": run.config.to_dict()})
            line = {"event": "end", "status": "done", "steps_trained": 100_000, "core_s_per_step": rate}
            sweep._append_attempt(run.out, line if size is None else {**line, "group_size": size})
    rates = sweep.measured_rates(tmp_path)
    sac, td3 = ([r for r in runs if r.config.algo == a][0].config for a in ("sac_bc", "td3_bc"))
    assert sweep.core_s_per_step(sac, rates) == (0.020, "measured")  # pooled: the median of all three
    assert sweep.core_s_per_step(sac, rates, group_size=1) == (0.030, "measured")
    assert sweep.core_s_per_step(sac, rates, group_size=4) == (0.020, "measured")
    # td3_bc has no single run with a recorded size (the older line has none): the pooled rate
    assert sweep.core_s_per_step(td3, rates, group_size=1) == (0.012, "measured")
    assert sweep.core_s_per_step(td3, rates, group_size=2) == (0.012, "measured")
    assert sweep.core_s_per_step(td3, {}, group_size=1) == (sweep.DEFAULT_CORE_S_PER_STEP["td3_bc"], "default")


def test_measured_rates_keep_each_task_apart(tmp_path):
    """An ant run costs more per step than a hopper one (Ant-v5's larger observations and slower simulation):
    a task's runs are estimated at that task's rate where it has one, the most specific measured key first."""
    runs = sweep.expand("table1", "reduced", tmp_path, datasets="hopper-medium,ant-medium,walker2d-medium",
                        algos="td3_bc", seeds="0-1")
    lines = {"hopper-medium": [(3, 0.008), (3, 0.008)], "ant-medium": [(3, 0.016), (1, 0.020)]}
    for run in runs:
        for i, (size, rate) in enumerate(lines.get(run.config.dataset, [])):
            if i == run.config.seed:
                run.out.mkdir(parents=True)
                results.atomic_write_json(run.out / results.CONFIG_FILE, {"config": run.config.to_dict()})
                sweep._append_attempt(run.out, {"event": "end", "status": "done", "steps_trained": 100_000,
                                                "core_s_per_step": rate, "group_size": size})
    rates = sweep.measured_rates(tmp_path)
    hopper, ant, walker = ([r for r in runs if r.config.dataset == d][0].config
                           for d in ("hopper-medium", "ant-medium", "walker2d-medium"))
    assert sweep.core_s_per_step(ant, rates, group_size=3)[0] == pytest.approx(0.016)
    assert sweep.core_s_per_step(ant, rates, group_size=1)[0] == pytest.approx(0.020)
    assert sweep.core_s_per_step(ant, rates)[0] == pytest.approx(0.018)  # ant's two, pooled over the classes
    assert sweep.core_s_per_step(hopper, rates, group_size=1)[0] == pytest.approx(0.008)  # hopper's, no single
    # walker2d has no run: its class over the tasks (stacked: 0.008, 0.008, 0.016), else the pooled median
    assert sweep.core_s_per_step(walker, rates, group_size=2)[0] == pytest.approx(0.008)
    assert sweep.core_s_per_step(walker, rates, group_size=1)[0] == pytest.approx(0.020)
    assert sweep.core_s_per_step(walker, rates)[0] == pytest.approx(0.012)
    # an algorithm with no ant run: its own rate times ant's factor, the median over the algorithms measured
    # there of their ant rate over their pooled one (td3_bc's only: 0.018 / 0.012 = 1.5)
    (sac,) = sweep.expand("table1", "reduced", tmp_path, datasets="hopper-medium", algos="sac_bc", seeds="0")
    sac.out.mkdir(parents=True)
    results.atomic_write_json(sac.out / results.CONFIG_FILE, {"config": sac.config.to_dict()})
    sweep._append_attempt(sac.out, {"event": "end", "status": "done", "steps_trained": 100_000,
                                    "core_s_per_step": 0.010, "group_size": 3})
    rates = sweep.measured_rates(tmp_path)
    sac_ant = sac.config.replace(dataset="ant-medium")
    assert sweep.core_s_per_step(sac_ant, rates, group_size=3)[0] == pytest.approx(0.015)
    assert sweep.core_s_per_step(sac_ant, rates)[0] == pytest.approx(0.015)
    assert sweep.core_s_per_step(sac.config, rates)[0] == pytest.approx(0.010)  # measured on hopper: its own
    assert sweep.RateKey("sac_bc", 256, 2, 256, "fp32", None, "ant") in rates  # filled in by the factor


def test_rate_key_fields_and_pooling():
    config = {"algo": "sac_bc", "hidden": 256, "depth": 2, "batch_size": 256, "precision": "bf16",
              "dataset": "znsac-ant-medium-v5"}
    (stacked_ant, ant, stacked, pooled) = sweep._rate_keys(config, group_size=3)
    assert (stacked_ant.stack_class, stacked_ant.task) == ("stacked", "ant")
    assert (ant.stack_class, ant.task, stacked.stack_class, stacked.task) == (None, "ant", "stacked", None)
    assert stacked_ant.pooled == pooled == ("sac_bc", 256, 2, 256, "bf16", None, None)  # a plain tuple is the key
    assert pooled.is_pooled and not ant.is_pooled and not stacked.is_pooled
    assert sweep._rate_keys(config, group_size=1)[0].stack_class == "single"
    assert sweep._rate_keys({**config, "dataset": "not-a-dataset"}) == [pooled]  # no task read: the pooled key only


def test_until_defers_what_would_end_too_late_and_splits_a_stack_that_does_not_fit(tmp_path, data_dir):
    runs = sweep.expand("table1", "smoke", tmp_path, datasets="hopper-random", algos="td3_bc", seeds="0,1",
                        data_dir=data_dir, overrides={"hidden": 32, "batch_size": 64, "steps": 60, "eval_every": 0})
    key = sweep._rate_key(runs[0].config.to_dict())
    # each run: 60 steps x 10 s = 600 s by estimate, 720 s with the margin (a run takes seconds: the estimate
    # is large so that the first run may take up to 280 s, on a loaded machine, and the second still fit)
    past = sweep.run_sweep(runs, workers=1, until=time.time() - 1, rates={key: 10.0}, log=lambda m: None)
    assert sorted(past.deferred) == sorted(r.name for r in runs) and past.done == [] and past.ok
    assert all(not sweep.read_attempts(r.out) for r in runs)  # never started
    logs = []
    split = sweep.run_sweep(runs, workers=1, until=time.time() + 1000, rates={key: 10.0}, log=logs.append)
    # the stack of 2 (1,440 s) does not fit in 1,000 s: one run starts, the other after it, when 720 s still fit
    assert sorted(split.done) == sorted(r.name for r in runs) and split.deferred == []
    assert [len(a["group"]) for r in runs for a in sweep.read_attempts(r.out) if a["event"] == "start"] == [1, 1]
    assert any("1 of a stack of 2 would end after --until" in m for m in logs)
    with pytest.raises(ConfigError, match="until: only the local backend"):
        sweep.run_sweep(runs, backend="ray", until=time.time())


def test_until_measures_the_speed_again_before_each_start(tmp_path, data_dir, monkeypatch):
    """A stack split by the deadline: its second part is admitted at the speed measured after the first
    ended (here 10x slower), and so deferred."""
    runs = sweep.expand("table1", "smoke", tmp_path, datasets="hopper-random", algos="td3_bc", seeds="0,1",
                        data_dir=data_dir, overrides={"hidden": 32, "batch_size": 64, "steps": 60, "eval_every": 0})
    key = sweep._rate_key(runs[0].config.to_dict())
    speeds = []

    def measured(roots, cpu=None):
        speeds.append(1.0 if not speeds else 10.0)
        return {key: speeds[-1]}

    monkeypatch.setattr(sweep, "measured_rates", measured)
    report = sweep.run_sweep(runs, workers=1, until=time.time() + 100, log=lambda m: None)
    assert report.done == [runs[0].name] and report.deferred == [runs[1].name] and speeds == [1.0, 10.0]


def test_until_on_a_cpu_new_to_the_records_probes_it_once_before_the_first_start(tmp_path, data_dir, monkeypatch):
    """No speed measured on this CPU: the first stack is probed (trained briefly in a scratch directory) and the
    probe recorded under the CPU's label, where the deadline's estimates then find it. A later sweep on the same
    results root finds the probe and does not probe again."""
    runs = sweep.expand("table1", "smoke", tmp_path, datasets="hopper-random", algos="td3_bc", seeds="0-3",
                        data_dir=data_dir, overrides={"hidden": 32, "batch_size": 64, "steps": 60, "eval_every": 0})
    label = "test CPU (family 0, model 0)"
    monkeypatch.setattr("znsac.train.cpu_label", lambda cpuinfo=None: label)
    logs = []
    report = sweep.run_sweep(runs[:2], workers=1, group_size=2, until=time.time() + 3600, log=logs.append)
    assert sorted(report.done) == sorted(r.name for r in runs[:2])
    (line,) = sweep._read_jsonl(tmp_path / sweep.PROBES_FILE)
    assert line["cpu"] == label and line["group_size"] == 2 and line["steps"] == 60
    assert line["eval_episodes"] == 2 and line["core_s_per_step"] > 0  # the smoke budget's 2 at the end
    assert line["config"]["algo"] == "td3_bc" and line["runs"] == [r.name for r in runs[:2]]
    assert any(f"no speed measured on this CPU ({label})" in m for m in logs)
    assert not any(p.name.startswith("znsac-probe-") for p in tmp_path.iterdir())
    key = sweep._rate_key(runs[0].config.to_dict())
    assert sweep.measured_rates(tmp_path, cpu=label)[key] == line["core_s_per_step"]
    logs.clear()
    report = sweep.run_sweep(runs[2:], workers=1, group_size=2, until=time.time() + 3600, log=logs.append)
    assert sorted(report.done) == sorted(r.name for r in runs[2:])
    assert not any("probe" in m for m in logs) and len(sweep._read_jsonl(tmp_path / sweep.PROBES_FILE)) == 1


def test_runs_another_process_holds_are_left_to_it_and_the_rest_stack_together(tmp_path, data_dir):
    """Two sweeps on one grid: a run held when the sweep starts is never grouped, and one taken after the
    stacks were made (here, as the sweep logs them) is dropped from its stack before the deadline trims
    it, so that the stack's free runs still train together rather than one by one."""
    runs = sweep.expand("table1", "smoke", tmp_path, datasets="hopper-random", algos="td3_bc", seeds="0,1,2,3",
                        data_dir=data_dir, overrides={"hidden": 32, "batch_size": 64, "steps": 60, "eval_every": 0})
    key = sweep._rate_key(runs[0].config.to_dict())
    locks = [sweep._try_lock(runs[3].out)]
    logs = []

    def log(message):
        logs.append(message)
        if "stacked runs" in message:  # the groups are made: another process takes seed 0 now
            locks.append(sweep._try_lock(runs[0].out))

    # each run: 720 s by estimate with the margin, so 2 of a stack fit in 1,800 s and 3 do not
    try:
        report = sweep.run_sweep(runs, workers=1, group_size=4, until=time.time() + 1800, rates={key: 10.0},
                                 log=log)
    finally:
        for lock in locks:
            lock.close()
    assert sorted(report.busy) == sorted([runs[0].name, runs[3].name]) and not report.ok
    assert sorted(report.done) == sorted([runs[1].name, runs[2].name]) and report.deferred == []
    for r in (runs[1], runs[2]):  # one stack of the two free runs, not each alone
        assert [a["group"] for a in sweep.read_attempts(r.out) if a["event"] == "start"] == [
            [runs[1].name, runs[2].name]]
    assert not sweep.read_attempts(runs[0].out) and not sweep.read_attempts(runs[3].out)
    assert "1 held by another process (left to it), 3 to train" in logs[0]
    assert f"znsac sweep: {runs[0].name}: held by another process; left to it" in logs


# --------------------------------------------------------------------------- failures


def test_a_failed_run_is_reported_retried_once_and_does_not_stop_the_rest(tmp_path, data_dir):
    runs = sweep.expand("table1", "smoke", tmp_path, datasets="hopper-random,walker2d-medium", algos="td3_bc",
                        seeds="0,1", data_dir=data_dir,
                        overrides={"hidden": 32, "batch_size": 64, "steps": 60, "eval_every": 0})
    bad, good, *no_data = runs  # walker2d-medium: no such file in data_dir
    bad.out.mkdir(parents=True)  # the directory of another run: train_many refuses it, every time
    results.atomic_write_json(bad.out / results.CONFIG_FILE, {"config": bad.config.replace(rho=5.0).to_dict()})
    logs = []
    report = sweep.run_sweep(runs, backend="local", workers=1, grid="table1", budget="smoke", log=logs.append)
    assert report.done == [good.name] and sorted(report.failed) == sorted([bad.name, *(r.name for r in no_data)])
    assert "another config" in report.failed[bad.name] and not report.ok
    for r in no_data:  # reported, never trained
        assert "no such file" in report.failed[r.name] and not sweep.read_attempts(r.out)
        assert "no such file" in json.loads((r.out / sweep.ERROR_FILE).read_text())["error"]
    assert results.read_run(good.out).status == "done" and not (good.out / sweep.ERROR_FILE).exists()
    ends = [a for a in sweep.read_attempts(bad.out) if a["event"] == "end"]
    assert [a["status"] for a in ends] == ["failed", "failed"]  # the group's try, then one retry alone
    starts = [a for a in sweep.read_attempts(bad.out) if a["event"] == "start"]
    assert [len(a["group"]) for a in starts] == [2, 1]
    assert json.loads((bad.out / sweep.ERROR_FILE).read_text())["attempt"] == 2
    assert sum("retrying alone" in line for line in logs) == 2  # both runs of the failed group
    (st,) = sweep.sweep_status(tmp_path)
    assert st.counts()["failed"] == 3 and st.counts()["done"] == 1


# --------------------------------------------------------------------------- kill and resume


def kill_midway(proc, root: Path, group: bool, timeout: float = 150.0) -> None:
    """SIGKILL the sweep (its driver, or its whole process group) as soon as a run has a checkpoint."""
    t0 = time.monotonic()
    while not any(root.rglob(results.CHECKPOINT_FILE)):
        if proc.poll() is not None:
            pytest.fail(f"the sweep ended before it could be killed:\n{proc.stdout.read()}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            pytest.fail("no checkpoint appeared")
        time.sleep(0.01)
    if group:
        os.killpg(proc.pid, signal.SIGKILL)
    else:
        proc.kill()
    proc.wait()
    # nothing of the killed sweep may train on: every run's lock is free within seconds
    deadline = time.monotonic() + 30
    while any(sweep.is_running(d) for d in root.rglob("*") if (d / sweep.LOCK_FILE).exists()):
        assert time.monotonic() < deadline, "a worker of the killed sweep is still training"
        time.sleep(0.2)


def check_complete_once(root: Path) -> dict[str, list[dict]]:
    """Every run finished exactly once, its evaluations complete and unique; returns the attempt logs."""
    dirs = run_dirs(root)
    assert len(dirs) == N_SMOKE
    budget = sweep.BUDGETS["smoke"]
    logs = {}
    for d in dirs:
        rec = results.read_run(d)
        assert rec.status == "done" and rec.done["steps"] == budget.steps
        assert list(rec.evals["step"]) == list(range(budget.eval_every, budget.steps + 1, budget.eval_every))
        assert rec.metrics["step"].is_unique and pd.Series(rec.evals["step"]).is_unique
        assert not (d / results.CHECKPOINT_FILE).exists()
        attempts = sweep.read_attempts(d)
        starts = [a for a in attempts if a["event"] == "start"]
        ends = [a for a in attempts if a["event"] == "end"]
        assert [e["status"] for e in ends] == ["done"], d.name  # finished once, never failed
        assert ends[0]["id"] == starts[-1]["id"]  # ... by its last attempt: none started after it
        froms = [a["from_step"] for a in starts]
        assert froms == sorted(froms) and all(f < budget.steps for f in froms)
        assert ends[0]["steps_trained"] == budget.steps - froms[-1]
        assert ends[0]["cpu"] == cpu_label()  # the machine its speed was measured on
        logs[d.name] = attempts
    return logs


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["local", "ray"])
def test_smoke_sweep_killed_midway_finishes_the_grid_once(backend, tmp_path, data_dir):
    root = tmp_path / "results"
    args = [*SMOKE, "--backend", backend, "--data-dir", str(data_dir), "--results", str(root)]
    proc = sweep_cli(*args)
    try:
        # local: kill the driver alone (its workers must die with it); ray: the driver and the Ray
        # instance it started, as a terminal's kill or a lost node would
        kill_midway(proc, root, group=(backend == "ray"))
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
    killed = {d.name: (d / results.CHECKPOINT_FILE).exists() and not (d / results.DONE_FILE).exists()
              for d in run_dirs(root)}
    assert any(killed.values()), "the kill should leave a half-finished run"
    assert sum(1 for d in run_dirs(root) if (d / results.DONE_FILE).exists()) < N_SMOKE

    proc = sweep_cli(*args)
    out, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0, out
    assert f"{N_SMOKE} done, 0 diverged, 0 failed" in out
    logs = check_complete_once(root)
    for name, was_half in killed.items():
        starts = [a for a in logs[name] if a["event"] == "start"]
        if was_half:  # resumed from its checkpoint, not from scratch
            assert len(starts) == 2 and starts[1]["from_step"] > 0, name

    # a third time: nothing to do, nothing rewritten
    stamps = {d: (d / results.DONE_FILE).stat().st_mtime_ns for d in run_dirs(root)}
    runs = sweep.expand("table1", "smoke", root, datasets="hopper-random,walker2d-random", algos="td3_bc,sac_bc",
                        data_dir=data_dir, overrides={"hidden": 32, "batch_size": 64})
    report = sweep.run_sweep(runs, backend=backend, workers=2, log=lambda _: None)
    assert len(report.skipped) == N_SMOKE and report.ok
    assert {d: (d / results.DONE_FILE).stat().st_mtime_ns for d in run_dirs(root)} == stamps
    assert check_complete_once(root) == logs
    (st,) = sweep.sweep_status(root)
    assert st.counts()["done"] == N_SMOKE and st.cpu_hours_left == 0
