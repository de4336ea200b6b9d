"""The training runner end to end: CLI runs, run records, resume, refusal, divergence, stacking."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

import znsac.train as trainer
from znsac import results
from znsac.cli import main
from znsac.config import Config
from znsac.errors import ConfigError, DataError, RunError
from znsac.train import run_name, train, train_many

SMALL = dict(steps=600, eval_every=300, eval_episodes=2, log_every=100, diagnostics_every=300,
             checkpoint_every=200, hidden=32, batch_size=64, threads=1)


def small_config(dataset, **kw):
    return Config(**{**SMALL, "dataset": str(dataset), **kw})


def records_equal(a: Path, b: Path, exact: bool = True) -> None:
    """Two run directories hold the same numbers (wall-clock columns aside), bit for bit or to
    float tolerance (stacked matmuls may take other kernels than single ones)."""
    for name in (results.EVALS_FILE, results.METRICS_FILE):
        x, y = pd.read_csv(a / name), pd.read_csv(b / name)
        x, y = x.drop(columns=["wall_s"], errors="ignore"), y.drop(columns=["wall_s"], errors="ignore")
        if exact:
            pd.testing.assert_frame_equal(x, y, check_exact=True)
        else:
            pd.testing.assert_frame_equal(x, y, check_exact=False, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("algo", ["td3_bc", "sac_bc", "znsac_bc"])
def test_cli_run_of_each_algorithm(algo, hopper_random, tmp_path, capsys):
    # 1,000 steps with two evaluations, through the command line
    out = tmp_path / algo
    rc = main(["train", "--algo", algo, "--dataset", str(hopper_random), "--steps", "1000", "--eval-every", "500",
               "--eval-episodes", "2", "--log-every", "250", "--diagnostics-every", "500", "--hidden", "64",
               "--threads", "1", "--out", str(out), "--no-progress"])
    assert rc == 0
    rec = results.read_run(out)
    assert rec.status == "done" and rec.config["algo"] == algo
    assert list(rec.evals["step"]) == [500, 1000]
    assert np.isfinite(rec.evals["score"]).all() and np.isfinite(rec.score)
    assert rec.score == pytest.approx(rec.evals["score"].mean())
    assert set(rec.evals.columns) >= {"return_0", "return_1", "return_mean", "wall_s", "length_0", "length_1"}
    assert rec.evals[["length_0", "length_1"]].isin(range(1, 1001)).all().all()  # steps each episode lasted
    diag = rec.metrics[rec.metrics["diagnostics"] == 1]
    assert len(diag) == 2 and diag["sign_agree_exact"].between(0, 1).all()
    assert np.isfinite(rec.metrics[["critic_loss", "actor_loss", "bc_mse", "rl_weight"]].to_numpy()).all()
    meta = rec.meta
    assert meta["dataset"]["hash"] and meta["env"] == "hopper" and meta["eval_env_id"] == "Hopper-v5"
    assert meta["code"]["commit"] and "torch" in meta["packages"]
    assert not (out / results.CHECKPOINT_FILE).exists()  # removed once done
    assert "score" in capsys.readouterr().out


def test_finished_run_is_skipped_and_other_config_refused(hopper_random, tmp_path, capsys):
    out = tmp_path / "run"
    cfg = small_config(hopper_random, algo="sac_bc", steps=200, eval_every=0, checkpoint_every=0)
    first = train(cfg, out, progress=False)
    mtime = (out / results.DONE_FILE).stat().st_mtime_ns
    again = train(cfg.replace(threads=2), out, progress=False)  # runtime fields may change
    assert (out / results.DONE_FILE).stat().st_mtime_ns == mtime
    assert again.score == first.score
    with pytest.raises(RunError, match="another config.*rho"):
        train(cfg.replace(rho=5.0), out, progress=False)
    rc = main(["train", "--algo", "td3_bc", "--dataset", str(hopper_random), "--out", str(out), "--no-progress"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "refusing to overwrite" in err[0]


def test_resume_after_kill_is_identical(hopper_random, tmp_path):
    # an uninterrupted run, and one killed with SIGKILL after its first checkpoint and rerun
    args = ["--algo", "znsac_bc", "--dataset", str(hopper_random), *sum(
        ([f"--{k.replace('_', '-')}", str(v)] for k, v in SMALL.items()), []), "--no-progress"]
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    assert main(["train", *args, "--out", str(whole)]) == 0
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "znsac.cli", "train", *args, "--out", str(killed)]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not (killed / results.CHECKPOINT_FILE).exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (killed / results.DONE_FILE).exists(), "the run finished before it could be killed"
    ckpt_step = torch.load(killed / results.CHECKPOINT_FILE, weights_only=False)["step"]
    assert 0 < ckpt_step < SMALL["steps"]
    assert main(["train", *args, "--out", str(killed)]) == 0
    records_equal(whole, killed)


def test_stacked_seeds_equal_separate_runs(hopper_random, tmp_path):
    cfgs = [small_config(hopper_random, algo="znsac_bc", seed=s, steps=300, checkpoint_every=0) for s in (0, 1)]
    train_many(cfgs, [tmp_path / "s0", tmp_path / "s1"], progress=False)
    train(cfgs[1], tmp_path / "alone", progress=False)
    records_equal(tmp_path / "s1", tmp_path / "alone", exact=False)
    a, b = results.read_run(tmp_path / "s0"), results.read_run(tmp_path / "s1")
    assert not a.metrics["critic_loss"].equals(b.metrics["critic_loss"])  # the seeds really differ


def test_iql_run_logs_bc_mse_at_every_logged_step(hopper_random, tmp_path, monkeypatch):
    # the trainer asks for the metrics that cost a pass of their own (logged=True) at log and
    # diagnostics steps only, and every row of metrics.csv has them
    from znsac.agents import IQLAgent
    calls, update = [], IQLAgent.update
    monkeypatch.setattr(IQLAgent, "update", lambda self, batch, diagnostics=False, logged=True: calls.append(
        logged) or update(self, batch, diagnostics=diagnostics, logged=logged))
    cfg = small_config(hopper_random, algo="iql", steps=300, log_every=100, diagnostics_every=150, checkpoint_every=0)
    train(cfg, tmp_path / "iql", progress=False)
    assert [i + 1 for i, x in enumerate(calls) if x] == [100, 150, 200, 300]
    rec = results.read_run(tmp_path / "iql")
    assert list(rec.metrics["step"]) == [100, 150, 200, 300]
    assert np.isfinite(rec.metrics["bc_mse"]).all() and (rec.metrics["bc_mse"] > 0).all()


def test_stack_rejects_configs_that_differ(hopper_random, tmp_path):
    a = small_config(hopper_random, algo="znsac_bc")
    with pytest.raises(ConfigError, match="tau"):
        train_many([a, a.replace(seed=1, tau=0.01)], [tmp_path / "a", tmp_path / "b"], progress=False)
    with pytest.raises(ConfigError, match="share one output"):
        train_many([a, a.replace(seed=1)], [tmp_path / "a", tmp_path / "a"], progress=False)


def test_non_finite_loss_stops_and_keeps_last_good_checkpoint(hopper_random, tmp_path, monkeypatch, capsys):
    from znsac import agents

    real = agents.SACBCAgent.update

    def update(self, batch, diagnostics=False, logged=True):
        m = real(self, batch, diagnostics, logged)
        if self.steps >= 250:
            m["critic_loss"] = m["critic_loss"] * float("nan")
        return m

    monkeypatch.setattr(agents.SACBCAgent, "update", update)
    out = tmp_path / "nan"
    rec = train(small_config(hopper_random, algo="sac_bc"), out, progress=False)
    assert rec.status == "diverged"
    assert rec.done["diverged_at"] == 250 and rec.done["diverged_loss"] == "critic_loss"
    assert torch.load(out / results.CHECKPOINT_FILE, weights_only=False)["step"] == 200
    assert "non-finite critic_loss at step 250" in capsys.readouterr().out
    t = results.table1(results.load_runs(tmp_path))
    assert t["diverged"].iloc[0] == 1  # shown, not dropped


def test_batch_larger_than_dataset(hopper_random, tmp_path):
    with pytest.raises(ConfigError, match="batch_size: 100000 is larger"):
        train(small_config(hopper_random, batch_size=100_000), tmp_path / "x", progress=False)


def test_run_name_is_unique_per_variant():
    a = Config(algo="sac_bc", q_normalization="zscore")
    assert run_name(a) != run_name(a.replace(q_normalization="mean_abs")) != run_name(a.replace(seed=1))


def test_iql_rewards_scaled_by_return_range(hopper_random):
    from znsac import data
    from znsac.equations import iql_reward_scale, trajectory_returns
    from znsac.train import load_training_data

    iql = load_training_data(small_config(hopper_random, algo="iql"))
    plain = load_training_data(small_config(hopper_random, algo="td3_bc"))
    tr = data.to_transitions(data.load_d4rl(hopper_random))
    expected = float(iql_reward_scale(trajectory_returns(*(torch.as_tensor(x) for x in (
        tr.rewards, tr.dones, tr.observations, tr.next_observations)))))
    assert plain.provenance["reward_scale"] == 1.0 and iql.provenance["reward_scale"] == expected != 1.0
    # the mean reward of the transitions is recorded as stored, before the scale (book.reward_per_step applies it)
    assert iql.provenance["reward_mean"] == plain.provenance["reward_mean"] == pytest.approx(float(tr.rewards.mean()))
    torch.testing.assert_close(iql.reward, plain.reward * expected)


def test_record_from_before_a_new_field_is_the_same_run():
    from znsac.train import same_run

    now = Config(algo="sac_bc").to_dict()
    old = {k: v for k, v in now.items() if k not in ("expectile", "vae_lr")}  # written before these existed
    assert same_run(old, now)
    assert not same_run({**old, "rho": 1.0}, now)


CPUINFO = """processor\t: 0
vendor_id\t: GenuineIntel
model name\t: Intel(R) Xeon(R) Processor @ 2.00GHz
flags\t\t: fpu sse2 avx2 fma avx512f avx512bw avx512vl{extra} arch_capabilities
"""


def test_native_bf16_reads_the_cpu_flags_and_the_model_name():
    assert not trainer.native_bf16("cpu", CPUINFO.format(extra=""))
    assert trainer.native_bf16("cpu", CPUINFO.format(extra=" avx512_bf16"))
    assert trainer.native_bf16("cpu", CPUINFO.format(extra=" amx_tile amx_bf16 amx_int8"))
    assert not trainer.native_bf16("cpu", CPUINFO.format(extra=" avx512_bf16x"))  # whole flags only
    assert not trainer.native_bf16("cpu", "")  # nothing to read: not native
    assert trainer.cpu_model(CPUINFO.format(extra="")) == "Intel(R) Xeon(R) Processor @ 2.00GHz"
    assert trainer.cpu_model("") == "unknown"
    assert trainer.cpu_vendor(CPUINFO.format(extra="")) == "GenuineIntel"
    assert trainer.cpu_vendor("vendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC\n") == "AuthenticAMD"
    assert trainer.cpu_vendor("") == "unknown"


def test_cpu_description_tells_two_epycs_apart_by_family_model_and_isa():
    zen3 = ("vendor_id\t: AuthenticAMD\ncpu family\t: 25\nmodel\t\t: 1\nmodel name\t: AMD EPYC\nstepping\t: 1\n"
            "flags\t\t: fpu sse2 avx2 fma\n")
    zen4 = zen3.replace(": 25", ": 25").replace("model\t\t: 1", "model\t\t: 17").replace("fma", "fma avx512f avx512_bf16")
    a, b = trainer.cpu_description(zen3), trainer.cpu_description(zen4)
    assert a == {"model_name": "AMD EPYC", "vendor": "AuthenticAMD", "family": "25", "model": "1", "stepping": "1",
                 "isa": ["avx2"]}
    assert a["model_name"] == b["model_name"] and (b["model"], b["isa"]) == ("17", ["avx2", "avx512f", "avx512_bf16"])
    assert trainer.cpu_description("")["model"] == "unknown" and trainer.cpu_description("")["isa"] == []
    # the label the sweep's speeds go by tells them apart too
    assert (trainer.cpu_label(zen3), trainer.cpu_label(zen4)) == ("AMD EPYC (family 25, model 1)",
                                                                 "AMD EPYC (family 25, model 17)")
    assert trainer.cpu_label("") == "unknown (family unknown, model unknown)"


def test_mkl_intel_preloaded_reads_ld_preload_paths_not_substrings():
    assert trainer.mkl_intel_preloaded("/root/znsac_runs/lib/mkl_intel_cpu.so")
    assert trainer.mkl_intel_preloaded("/usr/lib/libfoo.so:/x/mkl_intel_cpu.so") and trainer.mkl_intel_preloaded(
        "libfoo.so mkl_intel_cpu.so")
    assert not trainer.mkl_intel_preloaded("/x/mkl_intel_cpu.c") and not trainer.mkl_intel_preloaded("/x/mkl_intel_cpu.so.bak")
    assert not trainer.mkl_intel_preloaded("/x/not_mkl_intel_cpu.so/libfoo.so") and not trainer.mkl_intel_preloaded(None)


def test_a_bf16_run_on_a_cpu_without_native_bf16_warns_that_it_is_slower(monkeypatch, tmp_path):
    monkeypatch.setattr(trainer, "native_bf16", lambda device="cpu", cpuinfo=None: False)
    with pytest.raises(DataError), pytest.warns(UserWarning, match="bf16 is emulated on this device"):
        train_many([Config(algo="td3_bc", precision="bf16", dataset=str(tmp_path / "missing.hdf5"))], [tmp_path / "run"])
