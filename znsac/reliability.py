"""The catalogue of bad inputs: each one, how to make it, and the one-line error it must get.

The tests run every case through the command line (exit status 2, one line naming the file or
parameter, no traceback) and the book's reproducing chapter shows the table (``catalogue_table``).
Each case's ``make(tmp_dir)`` writes whatever bad file it needs with plain h5py (the project's
own writer refuses bad data) and returns the ``znsac`` arguments and environment overrides.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np


def _arrays(n: int = 40, obs_dim: int = 11, act_dim: int = 3, episode: int = 20) -> dict[str, np.ndarray]:
    """A valid hopper-shaped D4RL-style array set: ``n`` samples in episodes of ``episode`` steps."""
    rng = np.random.default_rng(0)
    timeouts = np.zeros(n, bool)
    timeouts[episode - 1::episode] = True
    return {
        "observations": rng.normal(size=(n, obs_dim)).astype(np.float32),
        "actions": rng.uniform(-1, 1, size=(n, act_dim)).astype(np.float32),
        "rewards": rng.normal(size=n).astype(np.float32),
        "terminals": np.zeros(n, bool),
        "timeouts": timeouts,
    }


def _write(path: Path, arrays: dict[str, np.ndarray]) -> Path:
    import h5py

    with h5py.File(path, "w") as f:
        for key, value in arrays.items():
            f.create_dataset(key, data=value)
    return path


def _file_case(filename: str, change: Callable[[dict], dict]) -> Callable[[Path], tuple[list[str], dict]]:
    def make(tmp: Path):
        path = _write(tmp / filename, change(_arrays()))
        return ["data", "info", str(path)], {}
    return make


def _not_hdf5(tmp: Path):
    path = tmp / "hopper_medium-v2.hdf5"
    path.write_text("observations,actions\n0,1\n")
    return ["data", "info", str(path)], {}


def _truncated(tmp: Path):
    path = _write(tmp / "hopper_medium-v2.hdf5", _arrays(n=2000))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return ["data", "info", str(path)], {}


def _not_found(tmp: Path):
    empty = tmp / "d4rl"
    empty.mkdir()
    return ["data", "info", "hopper-medium-v2"], {"D4RL_DATASET_DIR": str(empty), "HOME": str(tmp)}


def _train_case(*flags: str, dataset: bool = True):
    def make(tmp: Path):
        args = ["train", *flags, "--no-progress", "--out", str(tmp / "run")]
        if dataset:
            path = _write(tmp / "small.hdf5", _arrays())
            args += ["--dataset", str(path), "--env", "hopper"]
        return args, {}
    return make


def _drop(key):
    return lambda a: {k: v for k, v in a.items() if k != key}


def _with(key, fn):
    return lambda a: {**a, key: fn(a[key])}


def _nan(x):
    x = x.copy()
    x[3, 0] = np.nan
    return x


def _inf(x):
    x = x.copy()
    x[5] = np.inf
    return x


def _big_actions(x):
    x = x.copy()
    x[2, 1] = 1.5
    return x


@dataclass(frozen=True)
class Case:
    """One bad input: ``make(tmp_dir) -> (argv, env overrides)``; the error must contain ``expect``."""

    name: str
    what: str
    make: Callable[[Path], tuple[list[str], dict]] = field(repr=False)
    expect: str


#: Every bad input the project answers with a one-line error (exit status 2 from the command line).
CATALOGUE: tuple[Case, ...] = (
    Case("not_hdf5", "a text file with an .hdf5 name", _not_hdf5, "not an HDF5 file"),
    Case("truncated", "an HDF5 file cut in half", _truncated, "hopper_medium-v2.hdf5"),
    Case("missing_key", "no 'actions' key", _file_case("hopper_medium-v2.hdf5", _drop("actions")), "'actions'"),
    Case("length_mismatch", "39 rewards for 40 observations",
         _file_case("hopper_medium-v2.hdf5", _with("rewards", lambda r: r[:-1])), "rewards"),
    Case("obs_dims", "12-dim observations in a hopper file (11)",
         _file_case("hopper_medium-v2.hdf5", _with("observations", lambda o: np.hstack([o, o[:, :1]]))), "11"),
    Case("nan", "a NaN observation", _file_case("hopper_medium-v2.hdf5", _with("observations", _nan)), "observations"),
    Case("inf", "an infinite reward", _file_case("hopper_medium-v2.hdf5", _with("rewards", _inf)), "rewards"),
    Case("actions_range", "an action of 1.5", _file_case("hopper_medium-v2.hdf5", _with("actions", _big_actions)),
         "[-1, 1]"),
    Case("empty", "zero samples", _file_case("hopper_medium-v2.hdf5", lambda a: {k: v[:0] for k, v in a.items()}),
         "hopper_medium-v2.hdf5"),
    Case("all_timeouts", "every sample a timeout: zero transitions under the qlearning rules",
         _file_case("hopper_medium-v2.hdf5", _with("timeouts", lambda t: np.ones_like(t))), "transitions"),
    Case("d4rl_not_found", "a D4RL name found nowhere (the places searched are listed)", _not_found, "d4rl"),
    Case("unknown_algo", "--algo foo", _train_case("--algo", "foo", dataset=False), "algo: unknown algorithm"),
    Case("unknown_dataset", "--dataset hopper-mediocre", _train_case("--dataset", "hopper-mediocre", dataset=False),
         "hopper-mediocre"),
    Case("negative_rho", "--rho -1", _train_case("--rho", "-1", dataset=False), "rho: must be a finite number"),
    Case("nonfinite_rho", "--rho inf", _train_case("--rho", "inf", dataset=False), "rho: must be a finite number"),
    Case("tau_range", "--tau 1.5", _train_case("--tau", "1.5", dataset=False), "tau: must be in [0, 1]"),
    Case("gamma_range", "--gamma 1", _train_case("--gamma", "1", dataset=False), "gamma: must be in [0, 1)"),
    Case("batch_too_big", "--batch-size 1000 on 38 transitions", _train_case("--batch-size", "1000"),
         "batch_size: 1000 is larger"),
    Case("zero_steps", "--steps 0", _train_case("--steps", "0", dataset=False), "steps: must be an integer >= 1"),
    Case("negative_eval", "--eval-every -5", _train_case("--eval-every", "-5", dataset=False),
         "eval_every: must be an integer >= 0"),
    Case("notebook_param", "znsac notebook ablation -p rhoo 2.5 (a misspelt papermill parameter)",
         lambda tmp: (["notebook", "ablation", str(tmp / "out.ipynb"), "-p", "rhoo", "2.5"], {}),
         "rhoo: not a parameter of ablation.ipynb"),
    Case("bad_bool", "--normalize-states False-ish", _train_case("--normalize-states", "False-ish", dataset=False),
         "normalize_states: cannot read"),
)


def catalogue_table() -> list[dict[str, str]]:
    """The catalogue as rows (case, bad input, what the error names), for the book."""
    return [{"case": c.name, "bad input": c.what, "the one-line error contains": c.expect} for c in CATALOGUE]
