"""Tests of znsac.generate: online SAC runs and resumes, policy selection, D4RL-style datasets.

Everything runs on a tiny behaviour run (hidden 8, 1000 env steps) made once per module.
"""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

import znsac.generate as gen
from znsac import train
from znsac.config import Config
from znsac.data import array_hash, load_d4rl
from znsac.errors import ConfigError, DataError, OtherDrawError, RunError
from znsac.networks import TanhGaussianActor, make_generators

torch.set_num_threads(1)

TINY = Config(algo="sac", seed=0, hidden=8, batch_size=32)
RUN = dict(start_steps=100, eval_every=250, checkpoint_every=300, eval_episodes=2, config=TINY,
           progress=False, threads=1)
SIZE = 1500
KINDS = ("random", "medium", "expert", "medium-replay", "medium-expert")


class Killed(Exception):
    pass


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A straight 1000-step run, and one killed at step 750 (last checkpoint 600) then resumed."""
    root = tmp_path_factory.mktemp("runs")
    straight = gen.train_behaviour("hopper", root / "straight", env_steps=1000, seed=0, **RUN)

    real_save = gen.save_policy

    def dying_save(path, actor, member=0):
        if "step_0000750" in str(path):
            raise Killed
        return real_save(path, actor, member)

    gen.save_policy = dying_save
    try:
        with pytest.raises(Killed):
            gen.train_behaviour("hopper", root / "killed", env_steps=1000, seed=0, **RUN)
    finally:
        gen.save_policy = real_save
    resumed = gen.train_behaviour("hopper", root / "killed", env_steps=1000, seed=0, **RUN)
    return {"root": root, "straight": straight, "resumed": resumed}


@pytest.fixture(scope="module")
def behaviour(runs):
    bdir = runs["root"] / "behaviour"
    manifest = gen.select_policies("hopper", runs["root"] / "straight", bdir, candidates=2, episodes=2,
                                   reference_episodes=3, progress=False)
    return {"dir": bdir, "manifest": manifest}


@pytest.fixture(scope="module")
def datasets(behaviour, tmp_path_factory):
    out = tmp_path_factory.mktemp("datasets")
    manifest = out / "manifest.json"
    paths = {kind: gen.make_dataset(f"hopper-{kind}", out, size=SIZE, seed=0, progress=False,
                                    behaviour_dir=behaviour["dir"], manifest=manifest, n_envs=3)
             for kind in KINDS}
    return {"paths": paths, "raw": {k: load_d4rl(p) for k, p in paths.items()}, "manifest": manifest,
            "out": out}


def _checkpoint(run_dir):
    return torch.load(run_dir / gen.CHECKPOINT_FILE, weights_only=False)


def _flat(tree, prefix=""):
    """(key, tensor-or-value) pairs of a nested state dict, for an exact comparison."""
    if isinstance(tree, dict):
        for k in sorted(tree, key=str):
            yield from _flat(tree[k], f"{prefix}/{k}")
    elif isinstance(tree, (list, tuple)):
        for i, v in enumerate(tree):
            yield from _flat(v, f"{prefix}/{i}")
    else:
        yield prefix, tree


def _same(a, b):
    if isinstance(a, torch.Tensor):
        return torch.equal(a, b)
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b)
    return a == b or (a != a and b != b)  # NaN == NaN here


def _assert_same_run(da, db):
    """Two behaviour runs' checkpoints and progress.csv are identical (wall_s aside)."""
    a, b = _checkpoint(da), _checkpoint(db)
    for key in ("env_step", "updates", "episode", "episode_start", "episodes", "rng"):
        assert a[key] == b[key], key
    for name in ("obs", "action", "reward", "next_obs", "terminal"):
        assert torch.equal(a["buffer"][name], b["buffer"][name]), name
    fa, fb = dict(_flat(a["agent"])), dict(_flat(b["agent"]))
    assert fa.keys() == fb.keys()
    different = [k for k in fa if not _same(fa[k], fb[k])]
    assert not different
    strip = lambda rows: [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]  # noqa: E731
    assert strip(gen._read_progress(da / gen.PROGRESS_FILE)) == strip(gen._read_progress(db / gen.PROGRESS_FILE))


# ------------------------------------------------------------------------------- online SAC


class TestTrainBehaviour:
    def test_runs_and_records(self, runs):
        d = runs["root"] / "straight"
        s = runs["straight"]
        assert s["env_step"] == 1000 and s["updates"] == 1000 - 100 + 1 and s["resumed_from"] is None
        rows = gen._read_progress(d / gen.PROGRESS_FILE)
        assert [int(r["env_step"]) for r in rows] == [250, 500, 750, 1000]
        for r in rows:
            assert (d / r["snapshot"]).is_file()
            float(r["return_sampled"]), float(r["return_det"])
        run = json.loads((d / gen.RUN_FILE).read_text())
        assert run["task"] == "hopper" and run["config"]["hidden"] == 8

    def test_killed_run_resumes_bit_identically(self, runs):
        assert runs["resumed"]["resumed_from"] == 600
        _assert_same_run(runs["root"] / "straight", runs["root"] / "killed")

    def test_finished_run_extends(self, runs, tmp_path):
        d = tmp_path / "ext"
        shutil.copytree(runs["root"] / "straight", d)
        out = gen.train_behaviour("hopper", d, env_steps=1100, seed=0, **{**RUN, "eval_every": 50})
        assert out["resumed_from"] == 1000 and out["env_step"] == 1100
        rows = gen._read_progress(d / gen.PROGRESS_FILE)
        assert [int(r["env_step"]) for r in rows][-3:] == [1000, 1050, 1100]

    def test_refuses_a_different_run_in_the_same_dir(self, runs, tmp_path):
        d = tmp_path / "other"
        shutil.copytree(runs["root"] / "straight", d)
        with pytest.raises(ConfigError, match="different run"):
            gen.train_behaviour("hopper", d, env_steps=1000, seed=1, **RUN)
        with pytest.raises(ConfigError, match="online SAC"):
            gen.train_behaviour("hopper", tmp_path / "x", config=Config(algo="td3_bc"), progress=False)

    def test_refuses_a_run_another_process_is_training(self, runs, tmp_path):
        d = tmp_path / "busy"
        shutil.copytree(runs["root"] / "straight", d)
        files = lambda: {p.name: p.read_bytes() for p in d.iterdir()  # noqa: E731
                         if p.is_file() and p.name != gen.BEHAVIOUR_LOCK_FILE}
        before = files()
        holder = subprocess.Popen([sys.executable, "-c", (
            "import sys, time; from znsac.results import try_lock; "
            f"f = try_lock({str(d / gen.BEHAVIOUR_LOCK_FILE)!r}); print('held', flush=True); time.sleep(60)")],
            stdout=subprocess.PIPE, text=True)
        try:
            assert holder.stdout.readline().strip() == "held"
            with pytest.raises(RunError, match="another process is training"):
                gen.train_behaviour("hopper", d, env_steps=1100, seed=0, **RUN)
        finally:
            holder.kill()
            holder.wait()
        assert files() == before  # nothing of the run was touched
        out = gen.train_behaviour("hopper", d, env_steps=1000, seed=0, **RUN)  # the holder died: free again
        assert out["resumed_from"] == 1000


@pytest.fixture(scope="module")
def packed(tmp_path_factory):
    """A run to step 600 (its checkpoint), packed with actions files of 250 steps."""
    root = tmp_path_factory.mktemp("pack")
    gen.train_behaviour("hopper", root / "src", env_steps=600, seed=0, **RUN)
    real = gen.PACK_CHUNK
    gen.PACK_CHUNK = 250
    try:
        meta = gen.pack_run(root / "src", root / "pack")
    finally:
        gen.PACK_CHUNK = real
    return {"root": root, "meta": meta}


class TestPackRun:
    """pack_run / unpack_run: a run carried to another machine as its actions, resumed there."""

    def test_unpacked_run_resumes_bit_identically(self, runs, packed, tmp_path):
        root = packed["root"]
        state = torch.load(root / "pack" / gen.PACK_STATE_FILE, weights_only=False)
        assert state["episode_start"] < 600  # the episode in progress is re-simulated too
        assert set(state["buffer"]) == {"capacity", "total"}  # no observations in the pack
        out = gen.unpack_run(root / "pack", tmp_path / "run")
        assert out == {"env_step": 600, "unpacked": True, "run_dir": str(tmp_path / "run")}
        _assert_same_run(root / "src", tmp_path / "run")
        resumed = gen.train_behaviour("hopper", tmp_path / "run", env_steps=1000, seed=0, **RUN)
        assert resumed["resumed_from"] == 600
        _assert_same_run(runs["root"] / "straight", tmp_path / "run")
        assert gen.unpack_run(root / "pack", tmp_path / "run")["unpacked"] is False  # ahead: untouched

    def test_files_chunks_and_repack(self, runs, packed, tmp_path, monkeypatch):
        pack, meta = packed["root"] / "pack", packed["meta"]
        assert sorted(p.name for p in (pack / "actions").iterdir()) == [
            "actions_0000000.npz", "actions_0000250.npz", "actions_0000500.npz"]
        assert set(meta["files"]) == {p.relative_to(pack).as_posix() for p in gen._pack_files(pack)}
        assert meta["snapshots"]["kept"] == ["snapshots/step_0000250.npz", "snapshots/step_0000500.npz"]
        # brought up to date from the finished run: the full chunks keep their bytes
        repack = tmp_path / "pack"
        shutil.copytree(pack, repack)
        before = {p.name: p.read_bytes() for p in (repack / "actions").iterdir()}
        monkeypatch.setattr(gen, "PACK_CHUNK", 250)
        later = gen.pack_run(runs["root"] / "straight", repack)
        assert later["env_step"] == 1000
        after = {p.name: p.read_bytes() for p in (repack / "actions").iterdir()}
        assert sorted(after) == ["actions_0000000.npz", "actions_0000250.npz", "actions_0000500.npz",
                                 "actions_0000750.npz"]
        assert after["actions_0000000.npz"] == before["actions_0000000.npz"]
        assert after["actions_0000250.npz"] == before["actions_0000250.npz"]
        assert after["actions_0000500.npz"] != before["actions_0000500.npz"]  # was 500..599, now 500..749
        # an older checkpoint never overwrites a later pack
        with pytest.raises(RunError, match="later than"):
            gen.pack_run(packed["root"] / "src", repack)
        assert gen.pack_run(runs["root"] / "straight", repack)["files"] == later["files"]  # same state: same files

    def test_keeps_the_band_and_the_best_snapshots(self, runs, tmp_path):
        rows = gen._read_progress(runs["root"] / "straight" / gen.PROGRESS_FILE)
        best = max(rows, key=lambda r: (float(r["return_sampled"]), -int(r["env_step"])))
        meta = gen.pack_run(runs["root"] / "straight", tmp_path / "p", keep_band=(1e9, 1e9), keep_best=1)
        assert meta["snapshots"]["kept"] == [best["snapshot"]]
        assert [p.name for p in (tmp_path / "p" / "snapshots").iterdir()] == [best["snapshot"].split("/")[1]]
        gen.unpack_run(tmp_path / "p", tmp_path / "run")
        # selection needs only the snapshots it re-evaluates; a missing one is named
        with pytest.raises(DataError, match="snapshot .*not found"):
            gen.select_policies("hopper", tmp_path / "run", tmp_path / "b", candidates=2, episodes=1,
                                reference_episodes=1, progress=False)
        # the carried run trains on and is packed again: the snapshots it lacks are not asked for
        gen.train_behaviour("hopper", tmp_path / "run", env_steps=1250, seed=0, **RUN)
        again = gen.pack_run(tmp_path / "run", tmp_path / "p", keep_band=(1e9, 1e9), keep_best=2)
        present = {r["snapshot"] for r in gen._read_progress(tmp_path / "run" / gen.PROGRESS_FILE)
                   if (tmp_path / "run" / r["snapshot"]).is_file()}
        assert set(again["snapshots"]["kept"]) <= present
        assert "snapshots/step_0001250.npz" in present and len(again["snapshots"]["kept"]) == 2
        assert again["env_step"] == 1250 and again["snapshots"]["evaluations"] == 5

    def test_bad_packs_and_run_dirs(self, runs, packed, tmp_path):
        bad = tmp_path / "bad"
        shutil.copytree(packed["root"] / "pack", bad)
        victim = bad / "actions" / "actions_0000250.npz"
        victim.write_bytes(victim.read_bytes()[:-1] + b"x")
        with pytest.raises(DataError, match="actions_0000250.npz differs from the sha256"):
            gen.unpack_run(bad, tmp_path / "r1")
        victim.unlink()
        with pytest.raises(DataError, match="actions_0000250.npz not found"):
            gen.unpack_run(bad, tmp_path / "r1")
        with pytest.raises(DataError, match="pack.json not found"):
            gen.unpack_run(tmp_path / "nothing", tmp_path / "r1")
        other = tmp_path / "other"
        gen.train_behaviour("hopper", other, env_steps=260, seed=1, **RUN)
        with pytest.raises(ConfigError, match="different run"):
            gen.unpack_run(packed["root"] / "pack", other)
        with pytest.raises(RunError, match="another run"):
            gen.pack_run(other, packed["root"] / "pack")


# ------------------------------------------------------------------------------- selection


class TestSelectPolicies:
    def test_artefacts_and_json(self, behaviour):
        m, folder = behaviour["manifest"], behaviour["dir"] / "hopper"
        for role in ("expert", "medium", "medium_replay"):
            assert gen.sha256_file(folder / m[role]["file"]) == m[role]["sha256"]
        assert m["medium"]["env_step"] <= m["expert"]["env_step"]
        expert_cands = m["selection"]["expert_candidates"]
        assert m["expert"]["selection_return"] == max(c["mean"] for c in expert_cands)
        refs = m["references"]
        assert refs["expert_is"] == "expert_sampled" and refs["random"]["episodes"] == 3
        assert "normalized_d4rl" in refs["random"]
        assert gen.load_behaviour("hopper", behaviour["dir"])["task"] == "hopper"
        curve = (folder / m["run"]["progress"]).read_text().splitlines()
        assert curve[0].split(",") == list(gen.PROGRESS_COLUMNS) and len(curve) - 1 == m["run"]["evaluations"]

    def test_medium_is_the_first_to_reach_the_band(self, behaviour, runs, tmp_path):
        sel = behaviour["manifest"]["selection"]
        target, band = sel["target"], sel["medium_tolerance"] * abs(sel["target"])
        medium = behaviour["manifest"]["medium"]
        if sel["medium_rule"] == "earliest snapshot in the band":
            confirmed = [c["env_step"] for c in sel["medium_candidates"] if abs(c["mean"] - target) <= band]
            assert medium["env_step"] == min(confirmed)
        else:
            assert sel["medium_rule"].startswith("none in the band")
        explicit = gen.select_policies("hopper", runs["root"] / "straight", tmp_path, candidates=1, episodes=1,
                                       reference_episodes=1, medium_step=250, progress=False)
        assert explicit["medium"]["env_step"] == 250 and explicit["medium_replay"]["env_step"] == 250
        with pytest.raises(DataError, match="no snapshot at env step 123"):
            gen.select_policies("hopper", runs["root"] / "straight", tmp_path, candidates=1, episodes=1,
                                reference_episodes=1, medium_step=123, progress=False)

    def test_medium_replay_is_the_buffer_up_to_the_medium_step(self, runs, behaviour):
        m = behaviour["manifest"]["medium_replay"]
        with np.load(behaviour["dir"] / "hopper" / m["file"]) as z:
            actions, seeds, lengths = z["actions"], z["seeds"], z["lengths"]
        assert lengths.sum() == m["samples"] <= m["env_step"]
        assert seeds.tolist() == [gen.train_episode_seed(0, e) for e in range(len(seeds))]
        buf = _checkpoint(runs["root"] / "straight")["buffer"]
        n = m["samples"]
        np.testing.assert_array_equal(actions, buf["action"][:n].numpy())
        replayed = gen.replay_episodes("hopper", seeds, lengths, actions)
        np.testing.assert_array_equal(replayed["rewards"], buf["reward"][:n].numpy())
        np.testing.assert_array_equal(replayed["observations"], buf["obs"][:n].numpy())
        np.testing.assert_array_equal(replayed["next_observations"], buf["next_obs"][:n].numpy())

    def test_missing_behaviour_names_the_path(self, tmp_path):
        with pytest.raises(DataError, match=str(tmp_path / "walker2d")):
            gen.load_behaviour("walker2d", tmp_path)
        with pytest.raises(DataError, match="not found"):
            gen.make_dataset("walker2d-medium", tmp_path, size=100, behaviour_dir=tmp_path, manifest=None,
                             progress=False)


def test_policy_file_round_trip(tmp_path):
    actor = TanhGaussianActor(make_generators([3]), 11, 3, hidden=(8, 8))
    gen.save_policy(tmp_path / "a.npz", actor)
    gen.save_policy(tmp_path / "b.npz", actor)
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    back = gen.load_policy(tmp_path / "a.npz")
    obs = torch.randn(1, 5, 11)
    assert torch.equal(back(obs, deterministic=True)[0], actor(obs, deterministic=True)[0])
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(DataError, match="not a policy file"):
        gen.load_policy(tmp_path / "bad.npz")


# ------------------------------------------------------------------------------- datasets


def check_d4rl_rules(raw, size):
    a = raw.arrays
    n = a["rewards"].shape[0]
    assert 0 < n <= size
    for key in ("observations", "actions", "rewards", "next_observations"):
        assert a[key].dtype == np.float32, key
    ends = a["terminals"] | a["timeouts"]
    assert ends[-1], "whole episodes only"
    assert not (a["terminals"] & a["timeouts"]).any()
    inside = ~ends[:-1]
    np.testing.assert_array_equal(a["next_observations"][:-1][inside], a["observations"][1:][inside])
    assert not np.array_equal(a["next_observations"][:-1][~inside], a["observations"][1:][~inside])
    starts = np.concatenate([[0], np.flatnonzero(ends)[:-1] + 1])
    lengths = np.diff(np.concatenate([starts, [n]]))
    assert (lengths <= 1000).all()
    assert (a["timeouts"][np.flatnonzero(ends)] == (lengths == 1000)).all()
    assert raw.infos["qpos"].shape == (n, 6) and raw.infos["qvel"].shape == (n, 6)
    assert np.abs(a["actions"]).max() <= 1.0
    return starts, lengths


class TestMakeDataset:
    @pytest.mark.parametrize("kind", KINDS)
    def test_d4rl_rules(self, datasets, kind):
        raw = datasets["raw"][kind]
        check_d4rl_rules(raw, 2 * SIZE if kind == "medium-expert" else SIZE)
        md = raw.metadata
        assert md["env_id"] == "Hopper-v5" and md["kind"] == kind and md["seed"] == 0
        assert md["array_hash"] == array_hash(raw.arrays)
        assert json.loads(md["env_kwargs_json"]) == {}
        assert ("action_log_probs" in raw.infos) == (kind in ("medium", "expert", "medium-expert"))
        if kind != "random":
            assert len(md["behaviour_policy_sha256"]) >= 64

    def test_a_dataset_that_does_not_reproduce_its_manifest_entry_is_refused_and_nothing_written(self, tmp_path):
        """Another machine's draw of a committed dataset (session 10: the AMD EPYC's) must not replace it."""
        manifest = tmp_path / "manifest.json"
        path = gen.make_dataset("hopper-random", out_dir=tmp_path, size=500, progress=False, manifest=manifest)
        entry = gen.manifest_datasets(manifest)["znsac-hopper-random-v5"]
        assert gen.reproductions(manifest) == []  # a first making reproduces nothing
        gen.update_manifest(manifest, datasets={"znsac-hopper-random-v5": {**entry, "generation_s": 123.4}})
        committed = manifest.read_bytes()
        assert gen.make_dataset("hopper-random", out_dir=tmp_path, size=500, progress=False, manifest=manifest) == path
        assert manifest.read_bytes() == committed  # the same file: its entry keeps the first making's time
        (same,) = gen.reproductions(manifest)
        assert same["arrays_reproduced"] and same["file_reproduced"] and same["array_hash"] == entry["array_hash"]
        assert same["dataset"] == "znsac-hopper-random-v5" and same["arithmetic"] == "native"
        assert same["cpu"] == train.cpu_description() and "commit" in same["code"]
        # as if the committed arrays had been made on a machine that draws otherwise
        gen.update_manifest(manifest, datasets={"znsac-hopper-random-v5": {**entry, "array_hash": "0" * 64}})
        before = (path.read_bytes(), manifest.read_bytes())
        with pytest.raises(OtherDrawError, match=r"made here with array hash [0-9a-f]{12}, but .*manifest.json holds "
                                            r"000000000000 for the same recipe .* does not reproduce the committed "
                                            r"dataset; nothing was written"):
            gen.make_dataset("hopper-random", out_dir=tmp_path, size=500, progress=False, manifest=manifest)
        assert (path.read_bytes(), manifest.read_bytes()) == before
        # the refusal is recorded too: which machine did not reproduce which hash
        refused = gen.reproductions(manifest)[-1]  # the newest, though both were written in the same second
        assert not refused["arrays_reproduced"] and refused["file_reproduced"] is None
        assert (refused["array_hash"], refused["manifest_array_hash"]) == (entry["array_hash"], "0" * 64)
        # another recipe is another dataset, made on purpose: its entry replaces the old one, unrecorded
        gen.make_dataset("hopper-random", out_dir=tmp_path, size=400, progress=False, manifest=manifest)
        assert gen.manifest_datasets(manifest)["znsac-hopper-random-v5"]["size_requested"] == 400
        assert len(gen.reproductions(manifest)) == 2
        # and without a manifest there is nothing to compare with
        gen.make_dataset("hopper-random", out_dir=tmp_path / "free", size=500, progress=False, manifest=None)
        assert len(gen.reproductions(manifest)) == 2

    def test_verify_records_its_re_making_and_a_file_that_is_not_a_record_is_named(self, tmp_path):
        manifest = tmp_path / "manifest.json"
        gen.make_dataset("hopper-random", out_dir=tmp_path, size=300, progress=False, manifest=manifest)
        assert gen.verify("hopper-random", manifest=manifest, progress=False)["ok"]
        (rec,) = gen.reproductions(manifest)
        assert rec["arrays_reproduced"] and rec["file_sha256"] is None and rec["file_reproduced"] is None
        reproduced = [rec["path"]]
        assert gen.refused_here(manifest) == [] and [r["path"] for r in gen.reproduced_here(manifest)] == reproduced
        # refusals: on this machine (returned), on another CPU, in another environment, against an old hash
        entry = gen.manifest_datasets(manifest)["znsac-hopper-random-v5"]
        meta = {"array_hash": "b" * 64}
        here = gen.reproduction_record("znsac-hopper-random-v5", meta, entry)
        for rec in (here, {**here, "cpu": {**here["cpu"], "model": "other"}},
                    {**here, "environment": {**here["environment"], "MKL_CBWR": "AVX2"}},
                    {**here, "manifest_array_hash": "e" * 64}):
            gen.write_reproduction(rec, manifest)
        (refused,) = gen.refused_here(manifest)
        assert {k: refused[k] for k in here} == here
        assert [r["path"] for r in gen.reproduced_here(manifest)] == reproduced  # the refusals are not among them
        bad = gen.reproductions_dir(manifest) / "znsac-hopper-random-v5" / "x.json"
        bad.write_text("{}")
        with pytest.raises(DataError, match=r"x.json: not a reproduction record \(KeyError"):
            gen.reproductions(manifest)

    def test_timeouts_at_the_time_limit(self, tmp_path):
        arrays, meta = gen.generate_arrays("halfcheetah-random", size=2500, seed=1, n_envs=2)
        assert arrays["rewards"].shape[0] == 2000 and meta["episodes"] == 2
        np.testing.assert_array_equal(np.flatnonzero(arrays["timeouts"]), [999, 1999])
        assert not arrays["terminals"].any()

    def test_only_the_sampled_kinds_evaluate_a_policy(self, behaviour, datasets, monkeypatch):
        """``SAMPLED_KINDS`` is what the data job trusts on a machine whose matmuls differ (the AMD EPYC of
        session 10): the other kinds must make the same arrays with no policy evaluated at all."""
        def no_policy(*args, **kwargs):
            raise AssertionError("a policy was evaluated")

        monkeypatch.setattr(TanhGaussianActor, "distribution", no_policy)
        monkeypatch.setattr(TanhGaussianActor, "forward", no_policy)
        for kind in KINDS:
            make = lambda: gen.generate_arrays(f"hopper-{kind}", size=SIZE, seed=0,  # noqa: E731
                                               behaviour_dir=behaviour["dir"], n_envs=3)
            if kind in gen.SAMPLED_KINDS:
                with pytest.raises(AssertionError, match="a policy was evaluated"):
                    make()
            else:
                assert make()[1]["array_hash"] == datasets["raw"][kind].metadata["array_hash"]

    def test_qpos_is_the_state_before_the_action(self, datasets):
        raw = datasets["raw"]["random"]
        env = gen.LockstepEnvs("Hopper-v5", 1)
        obs = env.reset(0, gen.dataset_episode_seeds("random", 0, 0)[0])
        np.testing.assert_array_equal(obs.astype(np.float32), raw.arrays["observations"][0])
        qpos, qvel = env.state(0)
        np.testing.assert_array_equal(qpos.astype(np.float32), raw.infos["qpos"][0])
        np.testing.assert_array_equal(qvel.astype(np.float32), raw.infos["qvel"][0])
        nobs, reward, *_ = env.step(0, raw.arrays["actions"][0])
        assert np.float32(reward) == raw.arrays["rewards"][0]
        np.testing.assert_array_equal(nobs.astype(np.float32), raw.arrays["next_observations"][0])

    def test_medium_expert_is_medium_then_expert(self, datasets):
        me, m, e = (datasets["raw"][k].arrays for k in ("medium-expert", "medium", "expert"))
        for key in me:
            np.testing.assert_array_equal(me[key], np.concatenate([m[key], e[key]]))

    def test_medium_replay_reproduces_the_buffer(self, runs, datasets):
        a = datasets["raw"]["medium-replay"].arrays
        buf = _checkpoint(runs["root"] / "straight")["buffer"]
        n = a["rewards"].shape[0]
        np.testing.assert_array_equal(a["rewards"], buf["reward"][:n].numpy())
        np.testing.assert_array_equal(a["observations"], buf["obs"][:n].numpy())
        np.testing.assert_array_equal(a["terminals"], buf["terminal"][:n].numpy().astype(bool))

    def test_deterministic(self, behaviour, datasets, tmp_path):
        again = gen.make_dataset("hopper-expert", tmp_path, size=SIZE, seed=0, progress=False,
                                 behaviour_dir=behaviour["dir"], manifest=None, n_envs=3)
        assert gen.sha256_file(again) == gen.sha256_file(datasets["paths"]["expert"])
        other, _ = gen.generate_arrays("hopper-expert", size=SIZE, seed=1, behaviour_dir=behaviour["dir"], n_envs=3)
        assert array_hash(other) != datasets["raw"]["expert"].metadata["array_hash"]

    def test_episodes_do_not_depend_on_the_lane(self, behaviour):
        # per-episode seeds and noise: with one or three lanes, episode j is the same episode
        one, _ = gen.generate_arrays("hopper-random", size=300, seed=2, n_envs=1)
        three, _ = gen.generate_arrays("hopper-random", size=300, seed=2, n_envs=3)
        assert array_hash(one) == array_hash(three)

    @pytest.mark.parametrize("kind", ["random", "expert", "medium-expert"])
    def test_workers_make_the_same_file(self, behaviour, datasets, tmp_path, kind):
        # blocks of consecutive episodes in two processes: the same episodes, so the same bytes
        two = gen.make_dataset(f"hopper-{kind}", tmp_path, size=SIZE, seed=0, progress=False,
                               behaviour_dir=behaviour["dir"], manifest=None, n_envs=3, workers=2)
        assert gen.sha256_file(two) == gen.sha256_file(datasets["paths"][kind])

    def test_workers_simulate_no_episode_beyond_the_need_when_lengths_are_fixed(self):
        # every episode 40 steps (no termination, a 40-step limit): 10 episodes make 400 steps, and the
        # blocks handed out stop at episode 10 (the last block cut to what is still needed)
        kwargs = {"terminate_when_unhealthy": False, "max_episode_steps": 40}
        done = gen._collect_parallel("hopper", "random", 400, 0, None, 3, kwargs, 2, None)
        assert sorted(done) == list(range(10))
        assert all(e.length == 40 for e in done.values())
        one = gen.collect("hopper", "random", 400, n_envs=3, env_kwargs=kwargs)
        two = gen.collect("hopper", "random", 400, n_envs=3, env_kwargs=kwargs, workers=2)
        assert all(np.array_equal(one[k], two[k]) for k in one) and one["rewards"].shape == (400,)

    def test_workers_must_be_positive(self):
        with pytest.raises(ConfigError, match="workers: must be an integer >= 1, got 0"):
            gen.collect("hopper", "random", 100, workers=0)

    def test_manifest_updates_from_two_processes_keep_every_entry(self, tmp_path):
        # read-modify-write under the manifest's lock: without it, one process's write drops entries
        # the other added between its read and its write
        manifest = tmp_path / "manifest.json"
        code = ("import sys, time; from pathlib import Path; from znsac.generate import update_manifest\n"
                "m, tag = Path(sys.argv[1]), sys.argv[2]\n"
                "(m.parent / f'ready-{tag}').touch()\n"
                "while len(list(m.parent.glob('ready-*'))) < 2: time.sleep(0.01)\n"  # both imported: start together
                "for i in range(150): update_manifest(m, datasets={f'{tag}-{i}': {'i': i}})")
        procs = [subprocess.Popen([sys.executable, "-c", code, str(manifest), tag]) for tag in ("a", "b")]
        assert [p.wait() for p in procs] == [0, 0]
        names = set(json.loads(manifest.read_text())["datasets"])
        assert names == {f"{t}-{i}" for t in ("a", "b") for i in range(150)}

    def test_manifest_and_verify(self, behaviour, datasets):
        manifest = json.loads(datasets["manifest"].read_text())
        for kind in KINDS:
            entry = manifest["datasets"][f"znsac-hopper-{kind}-v5"]
            assert entry["array_hash"] == datasets["raw"][kind].metadata["array_hash"]
            assert entry["samples"] == datasets["raw"][kind].n_samples
            assert entry["file_sha256"] == gen.sha256_file(datasets["paths"][kind])
        assert set(gen.manifest_datasets(datasets["manifest"])) == {f"znsac-hopper-{k}-v5" for k in KINDS}
        assert gen.manifest_datasets(datasets["out"] / "no_such_manifest.json") == {}
        assert gen.verify("hopper-medium", datasets["manifest"], behaviour["dir"], progress=False)["ok"]
        bad = dict(manifest)
        bad["datasets"] = {k: dict(v) for k, v in manifest["datasets"].items()}
        bad["datasets"]["znsac-hopper-random-v5"]["array_hash"] = "0" * 64
        bad_path = datasets["out"] / "bad_manifest.json"
        bad_path.write_text(json.dumps(bad))
        with pytest.raises(DataError, match="differs"):
            gen.verify("hopper-random", bad_path, behaviour["dir"], progress=False)
        with pytest.raises(DataError, match="not in"):
            gen.verify("ant-random", bad_path, behaviour["dir"], progress=False)

    def test_make_all_skips_tasks_without_behaviour(self, behaviour, tmp_path, capsys):
        out = gen.make_all(tmp_path, size=200, behaviour_dir=behaviour["dir"], manifest=tmp_path / "m.json",
                           tasks=["hopper", "walker2d"], kinds=["random", "medium"], n_envs=2, progress=False)
        assert out["made"] == ["znsac-hopper-random-v5", "znsac-hopper-medium-v5", "znsac-walker2d-random-v5"]
        assert out["skipped"] == ["znsac-walker2d-medium-v5"]
        assert "skipping znsac-walker2d-medium-v5" in capsys.readouterr().out
        m = json.loads((tmp_path / "m.json").read_text())
        assert set(m["tasks"]) == {"hopper"} and "random" in m["tasks"]["hopper"]

    def test_bad_names(self, tmp_path):
        with pytest.raises(DataError, match="unknown env"):
            gen.make_dataset("pogo-medium", tmp_path, progress=False, manifest=None)
        with pytest.raises(DataError, match="unknown kind"):
            gen.make_dataset("hopper-great", tmp_path, progress=False, manifest=None)
        with pytest.raises(DataError, match="not generated"):
            gen.make_dataset("hopper-medium-v2", tmp_path, progress=False, manifest=None)
        with pytest.raises(ConfigError, match="size"):
            gen.make_dataset("hopper-random", tmp_path, size=0, progress=False, manifest=None)
        with pytest.raises(DataError, match="no whole episode"):
            gen.generate_arrays("halfcheetah-random", size=999)


# =============================================================================== the portable arithmetic

#: In a fresh process (MKL reads its environment once): a tiny sampled collection's array hash.
_COLLECT_PROBE = """
import sys
from znsac import generate as gen
from znsac.data import array_hash
actor = gen.load_policy(sys.argv[1])
print(array_hash(gen.collect("hopper", "medium", 1000, 0, actor, n_envs=4, arithmetic=sys.argv[2])))
"""


def _mkl_other_code_path(tmp_path) -> dict[str, str] | None:
    """An environment that makes torch's MKL run other code on this CPU than it picks itself: fewer
    instructions (``MKL_ENABLE_INSTRUCTIONS``), and on an AMD CPU, where MKL ignores that, its Intel code
    through study/mkl_intel_cpu.c preloaded (None: no gcc to build it)."""
    from znsac.train import cpu_vendor

    env = {"MKL_ENABLE_INSTRUCTIONS": "SSE4_2"}
    if cpu_vendor() == "AuthenticAMD":
        if shutil.which("gcc") is None:
            return None
        lib = tmp_path / "mkl_intel_cpu.so"
        subprocess.run(["gcc", "-shared", "-fPIC", "-O2", "-o", str(lib),
                        str(gen.ROOT / "study" / "mkl_intel_cpu.c")], check=True)
        env["LD_PRELOAD"] = str(lib)
    return env


def test_the_portable_arithmetic_does_not_depend_on_mkls_code_path(tmp_path):
    """What makes a portable dataset regenerate on another CPU: MKL's code path (the cause of the native
    datasets' other draws on the AMD EPYC) does not reach its arrays. The native hashes are the witness that
    the two environments do run different code."""
    other = _mkl_other_code_path(tmp_path)
    if other is None:
        pytest.skip("no gcc to build study/mkl_intel_cpu.c: MKL's code path cannot be changed on this AMD CPU")
    policy = gen.save_policy(tmp_path / "policy.npz", TanhGaussianActor(make_generators([3]), 11, 3))
    base = {k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", "MKL_ENABLE_INSTRUCTIONS")}

    def probe(arithmetic, extra):
        out = subprocess.run([sys.executable, "-c", _COLLECT_PROBE, str(policy), arithmetic], check=True,
                             capture_output=True, text=True, env={**base, **extra, "OMP_NUM_THREADS": "1"})
        return out.stdout.strip()

    native = {probe("native", {}), probe("native", other)}
    portable = {probe("portable", {}), probe("portable", other)}
    if len(native) == 1:
        pytest.skip("the two environments drew the same native arrays here: comparing the portable ones would prove nothing")
    assert len(portable) == 1


def test_a_dataset_keeps_its_entrys_arithmetic_and_another_one_replaces_the_entry(behaviour, tmp_path):
    manifest = tmp_path / "manifest.json"
    kw = dict(out_dir=tmp_path, size=SIZE, seed=0, progress=False, behaviour_dir=behaviour["dir"], n_envs=3,
              manifest=manifest)
    assert gen.dataset_arithmetic("hopper-expert", manifest) == "portable"  # new: portable
    assert not gen.sampled_natively("hopper-expert", manifest)
    gen.make_dataset("hopper-expert", arithmetic="native", **kw)
    entry = gen.manifest_datasets(manifest)["znsac-hopper-expert-v5"]
    native_file = load_d4rl(tmp_path / entry["file"])
    assert "arithmetic" not in entry and "arithmetic" not in native_file.metadata  # as before the field existed
    assert gen.dataset_arithmetic("znsac-hopper-expert-v5", manifest) == "native"
    assert gen.sampled_natively("znsac-hopper-expert-v5", manifest) and gen.sampled_natively("hopper-expert", manifest)
    gen.make_dataset("hopper-expert", **kw)  # the entry's: native again, the same dataset (not refused)
    assert gen.manifest_datasets(manifest)["znsac-hopper-expert-v5"]["array_hash"] == entry["array_hash"]
    gen.make_dataset("hopper-expert", arithmetic="portable", **kw)  # another recipe: it replaces the entry
    portable = gen.manifest_datasets(manifest)["znsac-hopper-expert-v5"]
    assert portable["arithmetic"] == "portable" and load_d4rl(tmp_path / portable["file"]).metadata["arithmetic"] == "portable"
    assert gen.verify("hopper-expert", manifest, behaviour["dir"], progress=False)["ok"]  # in the entry's arithmetic
    gen.make_dataset("hopper-random", arithmetic="portable", **kw)  # no forward pass: nothing to record
    assert "arithmetic" not in gen.manifest_datasets(manifest)["znsac-hopper-random-v5"]
    # an entry without the field reads native, but a random dataset takes no forward pass
    assert gen.dataset_arithmetic("hopper-random", manifest) == "native" and not gen.sampled_natively("hopper-random", manifest)
    assert not gen.sampled_natively("hopper-expert", manifest)  # portable now
    with pytest.raises(ConfigError, match="arithmetic: must be one of native, portable, got 'exact'"):
        gen.make_dataset("hopper-expert", arithmetic="exact", **kw)
    assert gen.manifest_datasets(manifest)["znsac-hopper-expert-v5"] == portable  # nothing lost
