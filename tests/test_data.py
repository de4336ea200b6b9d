"""Tests of znsac.data on tiny hand-made D4RL-format files (see tests/d4rl_factory.py)."""

from __future__ import annotations

import os
import re
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

import d4rl_factory as fac
from znsac import data
from znsac.errors import DataError, RunError


def _raises(label: str, problem: str):
    """pytest.raises(DataError) whose message names `label` and then matches `problem`."""
    return pytest.raises(DataError, match=re.escape(label) + r".*" + problem)


def qlearning_dataset_loop(arrays):
    """NumPy reference: d4rl.qlearning_dataset's loop (terminate_on_end=False, with timeouts)."""
    obs_, next_obs_, act_, rew_, done_ = [], [], [], [], []
    n = arrays["rewards"].shape[0]
    for i in range(n - 1):
        if arrays["timeouts"][i]:
            continue  # d4rl: "Skip this transition and don't apply terminals on the last step"
        obs_.append(arrays["observations"][i].astype(np.float32))
        next_obs_.append(arrays["observations"][i + 1].astype(np.float32))
        act_.append(arrays["actions"][i].astype(np.float32))
        rew_.append(arrays["rewards"][i].astype(np.float32))
        done_.append(bool(arrays["terminals"][i]))
    return (np.array(obs_), np.array(act_), np.array(rew_), np.array(next_obs_),
            np.array(done_))


@pytest.fixture
def tiny(tmp_path):
    return fac.write_tiny(tmp_path / "tiny.hdf5")


@pytest.fixture
def isolated_dirs(tmp_path, monkeypatch):
    """search_dirs() pointing at three empty temp dirs: repo, $D4RL_DATASET_DIR, ~/.d4rl."""
    repo = tmp_path / "repo"
    monkeypatch.setattr(data, "__file__", str(repo / "znsac" / "data.py"))
    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path / "d4rl_dir"))
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    dirs = [repo / "data" / "datasets", tmp_path / "d4rl_dir", tmp_path / "home/.d4rl/datasets"]
    for d in dirs:
        d.mkdir(parents=True)
    return dirs


# ---------------------------------------------------------------------------------------------
class TestTasks:
    def test_table(self):
        got = {k: (t.gym_id, t.obs_dim, t.act_dim, t.d4rl_obs_dim) for k, t in data.TASKS.items()}
        assert got == {
            "hopper": ("Hopper-v5", 11, 3, 11),
            "halfcheetah": ("HalfCheetah-v5", 17, 6, 17),
            "walker2d": ("Walker2d-v5", 17, 6, 17),
            "ant": ("Ant-v5", 105, 8, 111),
        }
        assert data.KINDS == ("random", "medium", "medium-replay", "medium-expert", "expert")


# ---------------------------------------------------------------------------------------------
class TestParseDatasetName:
    @pytest.mark.parametrize(
        "text, expected",
        [
            ("hopper-medium-v2", ("hopper", "medium", "d4rl", "v2", "hopper-medium-v2",
                                  "hopper_medium-v2.hdf5")),
            ("halfcheetah-medium-replay-v2",
             ("halfcheetah", "medium-replay", "d4rl", "v2", "halfcheetah-medium-replay-v2",
              "halfcheetah_medium_replay-v2.hdf5")),
            ("halfcheetah_medium_replay-v2.hdf5",
             ("halfcheetah", "medium-replay", "d4rl", "v2", "halfcheetah-medium-replay-v2",
              "halfcheetah_medium_replay-v2.hdf5")),
            ("/x/y/walker2d_medium_expert-v1.hdf5",
             ("walker2d", "medium-expert", "d4rl", "v1", "walker2d-medium-expert-v1",
              "walker2d_medium_expert-v1.hdf5")),
            # v0 file names carry no version; medium-replay was "mixed" (d4rl/infos.py).
            ("hopper-medium-v0", ("hopper", "medium", "d4rl", "v0", "hopper-medium-v0",
                                  "hopper_medium.hdf5")),
            ("walker2d-medium-replay-v0",
             ("walker2d", "medium-replay", "d4rl", "v0", "walker2d-medium-replay-v0",
              "walker_mixed.hdf5")),
            ("walker_mixed.hdf5",
             ("walker2d", "medium-replay", "d4rl", "v0", "walker2d-medium-replay-v0",
              "walker_mixed.hdf5")),
            ("ant_mixed.hdf5", ("ant", "medium-replay", "d4rl", "v0", "ant-medium-replay-v0",
                                "ant_mixed.hdf5")),
            # The project's own datasets.
            ("znsac-hopper-medium-v5", ("hopper", "medium", "znsac", "v5",
                                        "znsac-hopper-medium-v5", "znsac_hopper_medium-v5.hdf5")),
            ("znsac_ant_medium_expert-v5.hdf5",
             ("ant", "medium-expert", "znsac", "v5", "znsac-ant-medium-expert-v5",
              "znsac_ant_medium_expert-v5.hdf5")),
            ("hopper-medium", ("hopper", "medium", "znsac", "v5", "znsac-hopper-medium-v5",
                               "znsac_hopper_medium-v5.hdf5")),
            ("walker2d-medium-replay",
             ("walker2d", "medium-replay", "znsac", "v5", "znsac-walker2d-medium-replay-v5",
              "znsac_walker2d_medium_replay-v5.hdf5")),
        ],
    )
    def test_parses(self, text, expected):
        n = data.parse_dataset_name(text)
        assert (n.env, n.kind, n.source, n.version, n.name, n.filename) == expected

    def test_canonical_name_round_trips(self):
        for text in ["hopper-medium-v2", "znsac-ant-expert-v5", "walker2d-medium-replay-v0"]:
            n = data.parse_dataset_name(text)
            assert data.parse_dataset_name(n.name) == n
            assert data.parse_dataset_name(n.filename) == n

    @pytest.mark.parametrize(
        "text, problem",
        [
            ("humanoid-medium-v2", "unknown env 'humanoid'; allowed: hopper, halfcheetah, "
                                   "walker2d, ant"),
            ("hopper-mediocre-v2", "unknown kind 'mediocre'; allowed: random, medium, "
                                   "medium-replay, medium-expert, expert"),
            ("hopper-v2", "unknown kind ''"),
            # A D4RL-looking name on v5 is neither: D4RL has no v5, ours carry the prefix.
            ("hopper-medium-v5", "D4RL versions are v0, v1, v2, got v5.*znsac-hopper-medium-v5"),
            ("znsac-hopper-medium-v2", "the project's datasets are v5 only"),
            ("", "empty name"),
        ],
    )
    def test_bad_names(self, text, problem):
        with pytest.raises(DataError, match=re.escape(repr(text)) + ".*" + problem):
            data.parse_dataset_name(text)


# ---------------------------------------------------------------------------------------------
class TestFindDataset:
    def test_search_dirs_default(self, monkeypatch, tmp_path):
        monkeypatch.delenv("D4RL_DATASET_DIR", raising=False)
        monkeypatch.setenv("HOME", str(tmp_path))
        repo = Path(data.__file__).resolve().parents[1]
        assert data.search_dirs() == [repo / "data" / "datasets", tmp_path / ".d4rl/datasets"]

    def test_search_dirs_with_env(self, isolated_dirs):
        assert data.search_dirs() == isolated_dirs

    @pytest.mark.parametrize("where", [0, 1, 2])
    def test_finds_d4rl_name_in_each_dir(self, isolated_dirs, where):
        path = fac.write_h5(isolated_dirs[where] / "hopper_medium-v2.hdf5", {})
        assert data.find_dataset("hopper-medium-v2") == path
        assert data.find_dataset("hopper_medium-v2.hdf5") == path

    def test_first_dir_wins(self, isolated_dirs):
        first = fac.write_h5(isolated_dirs[0] / "hopper_medium-v2.hdf5", {})
        fac.write_h5(isolated_dirs[2] / "hopper_medium-v2.hdf5", {})
        assert data.find_dataset("hopper-medium-v2") == first

    def test_alias_means_ours_not_d4rl(self, isolated_dirs):
        # A D4RL file with the same env and kind must not be picked for the alias.
        fac.write_h5(isolated_dirs[1] / "hopper_medium-v2.hdf5", {})
        with pytest.raises(DataError, match="znsac_hopper_medium-v5.hdf5"):
            data.find_dataset("hopper-medium")
        ours = fac.write_h5(isolated_dirs[0] / "znsac_hopper_medium-v5.hdf5", {})
        assert data.find_dataset("hopper-medium") == ours
        assert data.find_dataset("znsac-hopper-medium-v5") == ours

    def test_not_found_lists_every_place(self, isolated_dirs):
        with pytest.raises(DataError) as err:
            data.find_dataset("walker2d-expert-v2")
        message = str(err.value)
        assert "\n" not in message
        assert "'walker2d-expert-v2' not found: no walker2d_expert-v2.hdf5" in message
        for d in isolated_dirs:
            assert str(d) in message

    def test_existing_path_used_as_is(self, tmp_path):
        path = fac.write_h5(tmp_path / "anything.h5", {})
        assert data.find_dataset(path) == path
        assert data.find_dataset(str(path)) == path

    def test_directory_and_missing_path(self, tmp_path):
        with _raises(str(tmp_path), "is a directory"):
            data.find_dataset(tmp_path)
        with _raises(str(tmp_path / "nope.hdf5"), "no such file"):
            data.find_dataset(tmp_path / "nope.hdf5")

    def test_unparseable_name(self, isolated_dirs):
        with pytest.raises(DataError, match="unknown env 'pong'"):
            data.find_dataset("pong-medium-v2")
        with pytest.raises(DataError, match="'other.hdf5' not found: no other.hdf5"):
            data.find_dataset("other.hdf5")

    def test_load_by_name(self, isolated_dirs):
        fac.write_h5(isolated_dirs[1] / "hopper_medium-v2.hdf5", fac.task_arrays(11, 3))
        raw = data.load_d4rl("hopper-medium-v2")
        assert raw.env == "hopper" and raw.name.source == "d4rl"


# ---------------------------------------------------------------------------------------------
class TestLoadD4rl:
    @pytest.mark.parametrize("dtype", [np.float32, np.float64])
    def test_reads_as_stored(self, tmp_path, dtype):
        path = fac.write_tiny(tmp_path / "tiny.hdf5", dtype=dtype)
        raw = data.load_d4rl(path)
        expected = fac.tiny_arrays(dtype)
        assert set(raw.arrays) == set(expected)
        for key, value in expected.items():
            assert raw.arrays[key].dtype == value.dtype, key
            np.testing.assert_array_equal(raw.arrays[key], value)
        assert raw.path == path and raw.n_samples == 7
        assert raw.obs_dim == 2 and raw.act_dim == 2
        assert raw.env is None and raw.name is None  # "tiny" is not a dataset name
        assert raw.notes == [] and raw.env_kwargs == {}

    def test_infos_and_metadata(self, tiny):
        raw = data.load_d4rl(tiny)
        assert sorted(raw.infos) == ["action_log_probs", "qpos"]
        assert raw.infos["qpos"].shape == (7, 3)
        assert raw.metadata["algorithm"] == "SAC"  # stored as bytes, decoded
        assert raw.metadata["iteration"] == 42 and isinstance(raw.metadata["iteration"], int)
        np.testing.assert_array_equal(raw.metadata["policy/fc0/bias"], np.zeros(3))

    def test_training_reads_leave_out_infos_and_next_observations(self, tiny):
        full = data.load_d4rl(tiny)
        lean = data.load_d4rl(tiny, infos=False, next_observations=False)
        assert lean.infos == {} and "next_observations" not in lean.arrays
        assert lean.metadata.keys() == full.metadata.keys() and lean.metadata["algorithm"] == "SAC"
        a, b = data.to_transitions(full), data.to_transitions(lean)  # qlearning: the same transitions
        for field in ("observations", "actions", "rewards", "next_observations", "dones"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
        with pytest.raises(DataError, match="mode 'stored' needs 'next_observations'"):
            data.to_transitions(lean, mode="stored")

    def test_without_next_observations(self, tmp_path):
        raw = data.load_d4rl(fac.write_tiny(tmp_path / "t.hdf5", next_observations=False))
        assert "next_observations" not in raw.arrays

    def test_float_flags_become_bool(self, tmp_path):
        arrays = fac.tiny_arrays()
        arrays["terminals"] = arrays["terminals"].astype(np.float32)
        raw = data.load_d4rl(fac.write_h5(tmp_path / "t.hdf5", arrays))
        assert raw.arrays["terminals"].dtype == np.bool_
        assert raw.arrays["terminals"].tolist() == [0, 0, 1, 0, 0, 0, 0]

    # The file itself --------------------------------------------------------------------------
    def test_not_hdf5(self, tmp_path):
        path = tmp_path / "hopper_medium-v2.hdf5"
        path.write_text("observations,actions\n1,2\n")
        with _raises("hopper_medium-v2.hdf5", "not an HDF5 file"):
            data.load_d4rl(path)

    def test_empty_file(self, tmp_path):
        path = tmp_path / "empty.hdf5"
        path.write_bytes(b"")
        with _raises("empty.hdf5", r"empty file \(0 bytes\)"):
            data.load_d4rl(path)

    def test_truncated_file(self, tmp_path, tiny):
        whole = tiny.read_bytes()
        path = tmp_path / "cut.hdf5"
        path.write_bytes(whole[: len(whole) // 2])
        with _raises("cut.hdf5", "unreadable HDF5 file"):
            data.load_d4rl(path)

    def test_zero_samples(self, tmp_path):
        arrays = {k: v[:0] for k, v in fac.tiny_arrays().items()}
        with _raises("zero.hdf5", "zero samples"):
            data.load_d4rl(fac.write_h5(tmp_path / "zero.hdf5", arrays))

    @pytest.mark.parametrize("key", data.REQUIRED_KEYS)
    def test_missing_key(self, tmp_path, key):
        arrays = fac.tiny_arrays()
        del arrays[key]
        with _raises("t.hdf5", f"key '{key}' is missing"):
            data.load_d4rl(fac.write_h5(tmp_path / "t.hdf5", arrays))

    def test_missing_keys(self, tmp_path):
        arrays = fac.tiny_arrays()
        del arrays["actions"], arrays["timeouts"]
        with _raises("t.hdf5", "keys 'actions', 'timeouts' are missing"):
            data.load_d4rl(fac.write_h5(tmp_path / "t.hdf5", arrays))

    def test_key_is_a_group(self, tmp_path):
        arrays = fac.tiny_arrays()
        del arrays["actions"]
        arrays["actions/x"] = np.zeros(7)
        with _raises("t.hdf5", "'actions' is a group"):
            data.load_d4rl(fac.write_h5(tmp_path / "t.hdf5", arrays))

    def test_lengths_disagree(self, tmp_path):
        arrays = fac.tiny_arrays()
        arrays["rewards"] = arrays["rewards"][:6]
        problem = ("lengths disagree: observations 7, actions 7, rewards 6, terminals 7, "
                   "timeouts 7, next_observations 7")
        with _raises("t.hdf5", re.escape(problem)):
            data.load_d4rl(fac.write_h5(tmp_path / "t.hdf5", arrays))

    def test_next_observations_shape(self, tmp_path):
        arrays = fac.tiny_arrays()
        arrays["next_observations"] = arrays["next_observations"][:, :1]
        with _raises("t.hdf5", r"'next_observations' has shape \(7, 1\)"):
            data.load_d4rl(fac.write_h5(tmp_path / "t.hdf5", arrays))

    @pytest.mark.parametrize("key", ["rewards", "terminals", "timeouts"])
    def test_vectors_must_be_1d(self, tmp_path, key):
        arrays = fac.tiny_arrays()
        arrays[key] = arrays[key][:, None]  # [7, 1]: d4rl would squeeze it, we refuse
        with _raises("t.hdf5", rf"'{key}' must be 1-D \[N\], has shape \(7, 1\)"):
            data.load_d4rl(fac.write_h5(tmp_path / "t.hdf5", arrays))

    def test_observations_must_be_2d(self, tmp_path):
        arrays = fac.tiny_arrays()
        arrays["observations"] = arrays["observations"][:, 0]
        with _raises("t.hdf5", r"'observations' must be 2-D"):
            data.load_d4rl(fac.write_h5(tmp_path / "t.hdf5", arrays))

    def test_non_finite(self, tmp_path):
        arrays = fac.tiny_arrays()
        arrays["observations"][1, 0] = np.nan
        arrays["observations"][2, 1] = np.inf
        arrays["rewards"][0] = -np.inf
        problem = "'observations' has 2 non-finite values; 'rewards' has 1 non-finite values"
        with _raises("t.hdf5", re.escape(problem)):
            data.load_d4rl(fac.write_h5(tmp_path / "t.hdf5", arrays))

    def test_actions_outside_range(self, tmp_path):
        arrays = fac.tiny_arrays(np.float64)
        arrays["actions"][3, 0] = 1 + 2e-6
        arrays["actions"][4, 1] = -1.5
        with _raises("t.hdf5", re.escape("2 actions outside [-1, 1] (tolerance 1e-06)")):
            data.load_d4rl(fac.write_h5(tmp_path / "t.hdf5", arrays))

    def test_actions_within_tolerance(self, tmp_path):
        arrays = fac.tiny_arrays(np.float64)
        arrays["actions"][3, 0] = 1 + 5e-7  # rounding, not a bug: accepted
        arrays["actions"][4, 0] = -1.0
        data.load_d4rl(fac.write_h5(tmp_path / "t.hdf5", arrays))

    def test_flags_must_be_0_or_1(self, tmp_path):
        arrays = fac.tiny_arrays()
        arrays["timeouts"] = arrays["timeouts"] * 0.5
        with _raises("t.hdf5", r"'timeouts' must hold only 0/1"):
            data.load_d4rl(fac.write_h5(tmp_path / "t.hdf5", arrays))

    # The task --------------------------------------------------------------------------------
    def test_task_from_file_name(self, tmp_path):
        raw = data.load_d4rl(fac.write_h5(tmp_path / "hopper_medium-v2.hdf5",
                                          fac.task_arrays(11, 3)))
        assert raw.env == "hopper"
        assert raw.name == data.parse_dataset_name("hopper-medium-v2")

    def test_obs_dim_mismatch_from_name(self, tmp_path):
        path = fac.write_h5(tmp_path / "hopper_medium-v2.hdf5", fac.task_arrays(12, 3))
        with _raises("hopper_medium-v2.hdf5", re.escape("observations have 12 dims, hopper "
                                                        "(Hopper-v5) has 11")):
            data.load_d4rl(path)

    def test_act_dim_mismatch_from_name(self, tmp_path):
        path = fac.write_h5(tmp_path / "znsac_walker2d_expert-v5.hdf5", fac.task_arrays(17, 3))
        with _raises("znsac_walker2d_expert-v5.hdf5",
                     re.escape("actions have 3 dims, walker2d (Walker2d-v5) has 6")):
            data.load_d4rl(path)

    def test_dims_from_task_argument(self, tiny):
        with _raises("tiny.hdf5", "observations have 2 dims, hopper"):
            data.load_d4rl(tiny, task="hopper")
        with _raises("tiny.hdf5", "observations have 2 dims, halfcheetah"):
            data.load_d4rl(tiny, task="HalfCheetah-v5")

    def test_task_argument_fills_in(self, tmp_path):
        raw = data.load_d4rl(fac.write_h5(tmp_path / "mine.hdf5", fac.task_arrays(11, 3)),
                             task="Hopper-v5")
        assert raw.env == "hopper"

    def test_unknown_task_argument(self, tiny):
        with _raises("tiny.hdf5", "unknown task 'pong'; allowed: hopper, halfcheetah"):
            data.load_d4rl(tiny, task="pong")

    @pytest.mark.parametrize("key, value", [("env_name", "Walker2d-v5"), ("env_id", "walker2d"),
                                            ("env_name", "znsac-walker2d-medium-v5")])
    def test_task_from_metadata(self, tmp_path, key, value):
        path = fac.write_h5(tmp_path / "mine.hdf5", fac.task_arrays(17, 6), metadata={key: value})
        assert data.load_d4rl(path).env == "walker2d"

    def test_sources_disagree(self, tmp_path):
        path = fac.write_h5(tmp_path / "hopper_medium-v2.hdf5", fac.task_arrays(11, 3),
                            metadata={"env_name": "Walker2d-v5"})
        with _raises("hopper_medium-v2.hdf5", "file name says hopper but metadata env_name "
                                              "'Walker2d-v5' says walker2d"):
            data.load_d4rl(path)
        path = fac.write_h5(tmp_path / "hopper_medium-v2.hdf5", fac.task_arrays(11, 3))
        with _raises("hopper_medium-v2.hdf5", "file name says hopper but task='walker2d'"):
            data.load_d4rl(path, task="walker2d")


# ---------------------------------------------------------------------------------------------
class TestAntMapping:
    def test_zero_contacts_keep_27(self):
        obs = fac.ant_observations("zero")
        mapped, kwargs = data.map_d4rl_ant_observations(obs)
        assert kwargs == {"include_cfrc_ext_in_observation": False}
        np.testing.assert_array_equal(mapped, obs[:, :27])

    def test_world_body_zero_drop_6(self):
        obs = fac.ant_observations("no_world")
        mapped, kwargs = data.map_d4rl_ant_observations(obs)
        assert kwargs == {} and mapped.shape == (4, 105)
        np.testing.assert_array_equal(mapped[:, :27], obs[:, :27])  # qpos[2:], qvel
        np.testing.assert_array_equal(mapped[:, 27:], obs[:, 33:])  # 13 bodies x 6 forces

    def test_world_body_nonzero_refused(self):
        with pytest.raises(DataError, match="ant observations: .*would not be exact"):
            data.map_d4rl_ant_observations(fac.ant_observations("world"))

    def test_wrong_width(self):
        with pytest.raises(DataError, match=r"111 dims, got shape \(4, 105\)"):
            data.map_d4rl_ant_observations(np.zeros((4, 105)))

    def _ant_arrays(self, contacts):
        arrays = fac.task_arrays(27, 8)
        n = arrays["rewards"].shape[0]
        for key in ("observations", "next_observations"):
            full = fac.ant_observations(contacts, n).astype(np.float32)
            full[:, :27] = arrays[key]
            arrays[key] = full
        return arrays

    def test_load_111_to_105(self, tmp_path):
        arrays = self._ant_arrays("no_world")
        raw = data.load_d4rl(fac.write_h5(tmp_path / "ant_medium-v2.hdf5", arrays))
        assert raw.obs_dim == 105 and raw.env_kwargs == {}
        assert raw.arrays["next_observations"].shape == (7, 105)
        np.testing.assert_array_equal(raw.arrays["observations"][:, 27:], 0.5)
        assert len(raw.notes) == 1 and "111 -> 105" in raw.notes[0]
        assert data.to_transitions(raw).obs_dim == 105

    def test_load_111_to_27(self, tmp_path):
        raw = data.load_d4rl(fac.write_h5(tmp_path / "ant_medium-v2.hdf5",
                                          self._ant_arrays("zero")))
        assert raw.obs_dim == 27
        assert raw.env_kwargs == {"include_cfrc_ext_in_observation": False}
        assert "include_cfrc_ext_in_observation=False" in raw.notes[0]
        assert data.to_transitions(raw).env_kwargs == raw.env_kwargs

    def test_load_111_refused(self, tmp_path):
        path = fac.write_h5(tmp_path / "ant_expert-v2.hdf5", self._ant_arrays("world"))
        with _raises("ant_expert-v2.hdf5 observations", "would not be exact"):
            data.load_d4rl(path)

    def test_load_mixed_mappings_refused(self, tmp_path):
        arrays = self._ant_arrays("zero")
        arrays["next_observations"][:, 33:] = 0.5  # contact forces only in next_observations
        with _raises("ant_medium-v2.hdf5", "need different ant mappings"):
            data.load_d4rl(fac.write_h5(tmp_path / "ant_medium-v2.hdf5", arrays))

    def test_load_105_unchanged(self, tmp_path):
        raw = data.load_d4rl(fac.write_h5(tmp_path / "znsac_ant_medium-v5.hdf5",
                                          fac.task_arrays(105, 8)))
        assert raw.obs_dim == 105 and raw.notes == [] and raw.env_kwargs == {}


# ---------------------------------------------------------------------------------------------
class TestToTransitions:
    @pytest.mark.parametrize("dtype", [np.float32, np.float64])
    def test_qlearning_by_hand(self, tmp_path, dtype):
        raw = data.load_d4rl(fac.write_tiny(tmp_path / "t.hdf5", dtype=dtype))
        t = data.to_transitions(raw)  # default mode is "qlearning"
        # i = 0..5 (row 6, the last, is never used); row 4 is a timeout: dropped.
        # Kept rows 0, 1, 2, 3, 5; next obs = observations[i + 1] (rows 1, 2, 3, 4, 6).
        # Row 2 is terminal: its next obs (row 3 = 100) is the next episode's, masked by done.
        assert t.mode == "qlearning" and len(t) == 5
        np.testing.assert_array_equal(t.observations[:, 0], [0, 1, 2, 100, 200])
        np.testing.assert_array_equal(t.observations[:, 1], [0, -1, -2, -100, -200])
        np.testing.assert_array_equal(t.next_observations[:, 0], [1, 2, 100, 101, 201])
        np.testing.assert_allclose(t.actions[:, 0], [0.0, 0.1, 0.2, 0.3, 0.5], rtol=1e-6)
        np.testing.assert_array_equal(t.rewards, [1, 2, 3, 4, 6])
        np.testing.assert_array_equal(t.dones, [0, 0, 1, 0, 0])
        for a in (t.observations, t.actions, t.rewards, t.next_observations, t.dones):
            assert a.dtype == np.float32 and a.flags.c_contiguous
        assert t.source == raw.path and t.env is None

    def test_stored_by_hand(self, tiny):
        t = data.to_transitions(data.load_d4rl(tiny), mode="stored")
        # All 7 rows; next obs as stored (the same episode's next state); the timeout (row 4)
        # is kept and not terminal; the unfinished row 6 is kept too.
        assert t.mode == "stored" and len(t) == 7
        np.testing.assert_array_equal(t.observations[:, 0], [0, 1, 2, 100, 101, 200, 201])
        np.testing.assert_array_equal(t.next_observations[:, 0], [1, 2, 3, 101, 102, 201, 202])
        np.testing.assert_array_equal(t.rewards, [1, 2, 3, 4, 5, 6, 7])
        np.testing.assert_array_equal(t.dones, [0, 0, 1, 0, 0, 0, 0])

    def test_stored_terminal_and_timeout_is_done(self, tmp_path):
        arrays = fac.tiny_arrays()
        arrays["timeouts"][2] = True  # row 2: terminal and timeout at once
        raw = data.load_d4rl(fac.write_h5(tmp_path / "t.hdf5", arrays))
        assert data.to_transitions(raw, "stored").dones[2] == 1
        # qlearning drops it (timeout), as d4rl does: rows 0, 1, 3, 5 remain.
        np.testing.assert_array_equal(data.to_transitions(raw).observations[:, 0],
                                      [0, 1, 100, 200])

    def test_qlearning_equals_d4rl_loop(self, tmp_path):
        spec = ((5, "timeout"), (1, "terminal"), (4, "terminal"), (3, "timeout"), (6, "timeout"),
                (2, "open"))
        arrays = fac.episode_arrays(spec, obs_dim=3, act_dim=2, dtype=np.float64)
        raw = data.load_d4rl(fac.write_h5(tmp_path / "t.hdf5", arrays))
        t = data.to_transitions(raw)
        for got, want in zip((t.observations, t.actions, t.rewards, t.next_observations, t.dones),
                             qlearning_dataset_loop(arrays)):
            np.testing.assert_array_equal(got, want.astype(np.float32))

    def test_stored_needs_next_observations(self, tmp_path):
        raw = data.load_d4rl(fac.write_tiny(tmp_path / "t.hdf5", next_observations=False))
        assert len(data.to_transitions(raw)) == 5  # qlearning does not need them
        with _raises("t.hdf5", "mode 'stored' needs 'next_observations'"):
            data.to_transitions(raw, mode="stored")

    def test_unknown_mode(self, tiny):
        with _raises("tiny.hdf5", "unknown mode='sarsa'; allowed: qlearning, stored"):
            data.to_transitions(data.load_d4rl(tiny), mode="sarsa")

    def test_zero_transitions(self, tmp_path):
        # One sample: qlearning uses range(N - 1) = nothing.
        one = {k: v[:1] for k, v in fac.tiny_arrays().items()}
        raw = data.load_d4rl(fac.write_h5(tmp_path / "one.hdf5", one))
        with _raises("one.hdf5", "no transitions left under mode 'qlearning'"):
            data.to_transitions(raw)
        assert len(data.to_transitions(raw, "stored")) == 1
        # Two samples, the first a timeout: dropped, nothing left.
        two = fac.episode_arrays(((1, "timeout"), (1, "open")))
        raw = data.load_d4rl(fac.write_h5(tmp_path / "two.hdf5", two))
        with _raises("two.hdf5", "no transitions left"):
            data.to_transitions(raw)


# ---------------------------------------------------------------------------------------------
class TestEpisodes:
    def test_split_by_hand(self, tiny):
        raw = data.load_d4rl(tiny)
        # Ends at row 2 (terminal) and row 4 (timeout); rows 5-6 are unfinished.
        assert data.episodes(raw) == [(0, 3, True), (3, 5, True), (5, 7, False)]
        ep = data.episodes(raw)[1]
        assert (ep.start, ep.end, ep.complete) == (3, 5, True)

    def test_returns_by_hand(self, tiny):
        raw = data.load_d4rl(tiny)
        # rewards 1..7: 1 + 2 + 3 = 6, 4 + 5 = 9, unfinished 6 + 7 = 13.
        np.testing.assert_array_equal(data.episode_returns(raw), [6.0, 9.0])
        np.testing.assert_array_equal(data.episode_returns(raw, include_incomplete=True),
                                      [6.0, 9.0, 13.0])
        assert data.episode_returns(raw).dtype == np.float64

    def test_all_complete(self, tmp_path):
        arrays = fac.episode_arrays(((2, "terminal"), (3, "timeout")))
        raw = data.load_d4rl(fac.write_h5(tmp_path / "t.hdf5", arrays))
        assert data.episodes(raw) == [(0, 2, True), (2, 5, True)]

    def test_no_end_at_all(self, tmp_path):
        raw = data.load_d4rl(fac.write_h5(tmp_path / "t.hdf5", fac.episode_arrays(((4, "open"),))))
        assert data.episodes(raw) == [(0, 4, False)]
        assert data.episode_returns(raw).shape == (0,)


# ---------------------------------------------------------------------------------------------
class TestWriteD4rl:
    META = {"algorithm": "SAC", "iteration": 7, "score": 1.5, "policy": {"w": np.eye(2)},
            "behaviour": "sac-seed0", "seed/list": np.arange(3)}

    def test_round_trip(self, tmp_path):
        arrays = fac.tiny_arrays(np.float64)
        infos = {"qpos": np.arange(21.0).reshape(7, 3)}
        path = data.write_d4rl(tmp_path / "rt.hdf5", arrays, self.META, infos)
        raw = data.load_d4rl(path)
        for key, value in arrays.items():
            assert raw.arrays[key].dtype == value.dtype
            np.testing.assert_array_equal(raw.arrays[key], value)
        np.testing.assert_array_equal(raw.infos["qpos"], infos["qpos"])
        assert raw.metadata["algorithm"] == "SAC" and raw.metadata["iteration"] == 7
        assert raw.metadata["score"] == 1.5 and raw.metadata["behaviour"] == "sac-seed0"
        np.testing.assert_array_equal(raw.metadata["policy/w"], np.eye(2))
        np.testing.assert_array_equal(raw.metadata["seed/list"], [0, 1, 2])
        assert data.array_hash(raw.arrays) == data.array_hash(arrays)

    def test_plain_h5py_reads_it(self, tmp_path):
        path = data.write_d4rl(tmp_path / "p.hdf5", fac.tiny_arrays(), self.META)
        with h5py.File(path, "r") as f:
            assert set(f.keys()) == {"observations", "actions", "rewards", "terminals",
                                     "timeouts", "next_observations", "metadata"}
            assert f["terminals"].dtype == np.bool_ and f["observations"].dtype == np.float32
            assert f["metadata/algorithm"][()] == b"SAC"

    def test_same_inputs_same_bytes(self, tmp_path):
        a = data.write_d4rl(tmp_path / "a.hdf5", fac.tiny_arrays(), self.META, {"q": np.ones(7)})
        time.sleep(1.1)  # HDF5 timestamps have 1 s resolution: any left would now differ
        b = data.write_d4rl(tmp_path / "b.hdf5", fac.tiny_arrays(), self.META, {"q": np.ones(7)})
        assert a.read_bytes() == b.read_bytes()
        again = data.write_d4rl(tmp_path / "a.hdf5", fac.tiny_arrays(), self.META,
                                {"q": np.ones(7)})
        assert again.read_bytes() == b.read_bytes()

    def test_array_hash(self):
        arrays = fac.tiny_arrays()
        h = data.array_hash(arrays)
        assert re.fullmatch("[0-9a-f]{64}", h)
        assert data.array_hash(fac.tiny_arrays()) == h
        # Flags hash as bool: 0/1 floats give the same hash.
        floats = dict(arrays, terminals=arrays["terminals"].astype(np.float64))
        assert data.array_hash(floats) == h
        # Byte order does not matter, dtype, shape and content do.
        big = dict(arrays, rewards=arrays["rewards"].astype(">f4"))
        assert data.array_hash(big) == h
        assert data.array_hash(dict(arrays, rewards=arrays["rewards"].astype(np.float64))) != h
        changed = dict(arrays, rewards=arrays["rewards"].copy())
        changed["rewards"][3] += 1
        assert data.array_hash(changed) != h
        # Keys outside the main ones are ignored.
        assert data.array_hash(dict(arrays, extra=np.ones(3))) == h

    def _assert_only(self, directory, names):
        assert sorted(p.name for p in directory.iterdir()) == sorted(names)

    def test_failed_write_keeps_old_file(self, tmp_path):
        path = data.write_d4rl(tmp_path / "d.hdf5", fac.tiny_arrays())
        before = path.read_bytes()
        # Fails mid-write: the main arrays are in the temporary file when metadata is refused.
        with _raises("d.hdf5", "metadata 'bad' has type object"):
            data.write_d4rl(path, fac.tiny_arrays(np.float64), metadata={"bad": object()})
        assert path.read_bytes() == before
        self._assert_only(tmp_path, ["d.hdf5"])

    def test_failed_replace_keeps_old_file(self, tmp_path, monkeypatch):
        path = data.write_d4rl(tmp_path / "d.hdf5", fac.tiny_arrays())
        before = path.read_bytes()

        def broken_replace(src, dst):
            raise OSError(28, "No space left on device")

        monkeypatch.setattr(os, "replace", broken_replace)
        with pytest.raises(RunError, match="d.hdf5: cannot write: .*No space left"):
            data.write_d4rl(path, fac.tiny_arrays(np.float64))
        assert path.read_bytes() == before
        self._assert_only(tmp_path, ["d.hdf5"])

    def test_unwritable_directory(self, tmp_path):
        blocker = tmp_path / "file"
        blocker.write_text("")
        with pytest.raises(RunError, match="cannot write"):
            data.write_d4rl(blocker / "d.hdf5", fac.tiny_arrays())

    def test_refuses_bad_arrays(self, tmp_path):
        arrays = fac.tiny_arrays()
        del arrays["timeouts"]
        with _raises("w.hdf5", "key 'timeouts' is missing"):
            data.write_d4rl(tmp_path / "w.hdf5", arrays)
        with _raises("w.hdf5", "unknown array keys"):
            data.write_d4rl(tmp_path / "w.hdf5", dict(fac.tiny_arrays(), extra=np.ones(7)))
        # Sizes are checked against the task the file name or metadata names, as on reading.
        with _raises("hopper_medium-v2.hdf5", "observations have 2 dims, hopper"):
            data.write_d4rl(tmp_path / "hopper_medium-v2.hdf5", fac.tiny_arrays())
        with _raises("w.hdf5", "observations have 2 dims, hopper"):
            data.write_d4rl(tmp_path / "w.hdf5", fac.tiny_arrays(), {"env_id": "Hopper-v5"})
        self._assert_only(tmp_path, [])

    def test_file_mode_follows_umask(self, tmp_path):
        path = data.write_d4rl(tmp_path / "m.hdf5", fac.tiny_arrays())
        umask = os.umask(0)
        os.umask(umask)
        assert path.stat().st_mode & 0o777 == 0o666 & ~umask


# ---------------------------------------------------------------------------------------------
class TestInfo:
    def test_tiny_by_hand(self, tiny):
        d = data.info(tiny)
        assert d["path"] == str(tiny) and d["name"] == "tiny" and d["source"] == "unknown"
        assert d["env"] is None and d["mode"] == "qlearning"
        assert (d["samples"], d["transitions"]) == (7, 5)
        assert (d["episodes"], d["incomplete_episodes"]) == (2, 1)
        assert (d["obs_dim"], d["act_dim"], d["terminals"], d["timeouts"]) == (2, 2, 1, 1)
        # complete returns 6 and 9: mean 7.5, population std 1.5.
        assert (d["return_mean"], d["return_std"], d["return_min"], d["return_max"]) == (
            7.5, 1.5, 6.0, 9.0)
        assert d["dtype"] == "float32"
        assert d["hash"] == data.array_hash(fac.tiny_arrays())
        assert d["metadata"] == {"algorithm": "SAC", "iteration": 42,
                                 "policy/fc0/bias": [0.0, 0.0, 0.0]}
        assert data.info(tiny, mode="stored")["transitions"] == 7

    def test_named_file(self, tmp_path):
        path = data.write_d4rl(tmp_path / "znsac_hopper_medium-v5.hdf5", fac.task_arrays(11, 3),
                               {"policy": {"w": np.zeros((64, 11))}})
        d = data.info(path)
        assert (d["name"], d["source"], d["env"], d["gym_id"]) == (
            "znsac-hopper-medium-v5", "znsac", "hopper", "Hopper-v5")
        assert d["metadata"] == {"policy/w": "array float64 (64, 11)"}

    def test_format_info(self, tiny):
        text = data.format_info(data.info(tiny))
        lines = text.splitlines()
        assert lines[0].split() == ["dataset", "tiny", "(unknown)"]
        assert "transitions  5 (mode qlearning)" in text
        assert "episodes     2 complete, 1 incomplete" in text
        assert "mean 7.50, std 1.50, min 6.00, max 9.00" in text
        assert "  algorithm = SAC" in text and not text.endswith("\n")

    def test_no_complete_episode(self, tmp_path):
        path = fac.write_h5(tmp_path / "t.hdf5", fac.episode_arrays(((3, "open"),)))
        d = data.info(path)
        assert d["episodes"] == 0 and np.isnan(d["return_mean"])
        assert "mean nan" in data.format_info(d)


def test_no_torch_import():
    """data.py knows nothing of learning."""
    source = Path(data.__file__).read_text()
    assert not re.search(r"^\s*(import|from)\s+torch", source, re.M)
