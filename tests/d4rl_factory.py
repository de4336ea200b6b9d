"""Small hand-made D4RL-format files for the tests, written with plain h5py as D4RL's scripts do.

The files are written here without ``znsac.data.write_d4rl`` so that reading tests do not depend
on the writer under test.

The standard tiny dataset (``tiny_arrays``), N = 7 samples in three episodes:

    row  episode  obs[:, 0]  stored next_obs[:, 0]  reward  terminal  timeout
     0     0          0            1                  1        0         0
     1     0          1            2                  2        0         0
     2     0          2            3                  3        1         0    <- task ended
     3     1        100          101                  4        0         0
     4     1        101          102                  5        0         1    <- time limit
     5     2        200          201                  6        0         0
     6     2        201          202                  7        0         0    <- unfinished

obs[:, 1] is minus obs[:, 0]; actions are [row / 10, -row / 10] (inside [-1, 1]).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import h5py
import numpy as np

# (length, how it ends): "terminal", "timeout" or "open" (no flag: an unfinished episode).
TINY_EPISODES: tuple[tuple[int, str], ...] = ((3, "terminal"), (2, "timeout"), (2, "open"))


def episode_arrays(
    spec: tuple[tuple[int, str], ...] = TINY_EPISODES,
    obs_dim: int = 2,
    act_dim: int = 2,
    dtype: Any = np.float32,
    next_observations: bool = True,
) -> dict[str, np.ndarray]:
    """Main arrays for episodes given as (length, end); observation k of episode e is 100 e + k.

    Column 0 of the observations is 100 * episode + step, column 1 its negative, further columns
    (if obs_dim > 2) are column 0 times the column index. Rewards are row + 1. Actions column j
    is (-1)^j row / 10 scaled to stay inside [-1, 1]. Stored next observation = the same
    episode's next state (step + 1), also at terminals and timeouts.
    """
    obs, nxt, ends = [], [], []
    for e, (length, end) in enumerate(spec):
        for k in range(length):
            obs.append(100.0 * e + k)
            nxt.append(100.0 * e + k + 1)
            last = k == length - 1
            ends.append(end if last else "open")
    n = len(obs)
    base, base_next = np.array(obs), np.array(nxt)
    cols = [base, -base] + [base * j for j in range(2, obs_dim)]
    cols_next = [base_next, -base_next] + [base_next * j for j in range(2, obs_dim)]
    rows = np.arange(n, dtype=np.float64)
    scale = max(n, 10)
    actions = np.stack([(-1.0) ** j * rows / scale for j in range(act_dim)], axis=1)
    arrays = {
        "observations": np.stack(cols[:obs_dim], axis=1).astype(dtype),
        "actions": actions.astype(dtype),
        "rewards": (rows + 1).astype(dtype),
        "terminals": np.array([x == "terminal" for x in ends]),
        "timeouts": np.array([x == "timeout" for x in ends]),
    }
    if next_observations:
        arrays["next_observations"] = np.stack(cols_next[:obs_dim], axis=1).astype(dtype)
    return arrays


def tiny_arrays(dtype: Any = np.float32, next_observations: bool = True) -> dict[str, np.ndarray]:
    """The 7-row dataset of the module docstring."""
    return episode_arrays(TINY_EPISODES, 2, 2, dtype, next_observations)


def task_arrays(obs_dim: int, act_dim: int, dtype: Any = np.float32) -> dict[str, np.ndarray]:
    """The tiny episodes with a task's observation and action sizes."""
    return episode_arrays(TINY_EPISODES, obs_dim, act_dim, dtype)


def write_h5(
    path: Path,
    arrays: Mapping[str, Any],
    metadata: Mapping[str, Any] | None = None,
    infos: Mapping[str, Any] | None = None,
) -> Path:
    """Write arrays as given (any shape or dtype, missing keys allowed) with plain h5py."""
    path = Path(path)
    with h5py.File(path, "w") as f:
        for key, value in arrays.items():
            f.create_dataset(key, data=value)
        for key, value in (infos or {}).items():
            f.create_dataset(f"infos/{key}", data=value)
        for key, value in (metadata or {}).items():
            f.create_dataset(f"metadata/{key}", data=value)
    return path


def write_tiny(path: Path, dtype: Any = np.float32, next_observations: bool = True) -> Path:
    """The tiny dataset with D4RL-like metadata and infos."""
    arrays = tiny_arrays(dtype, next_observations)
    n = arrays["rewards"].shape[0]
    return write_h5(
        path,
        arrays,
        metadata={"algorithm": "SAC", "iteration": np.int64(42), "policy/fc0/bias": np.zeros(3)},
        infos={"qpos": np.zeros((n, 3)), "action_log_probs": np.zeros(n)},
    )


def ant_observations(contacts: str, n: int = 4) -> np.ndarray:
    """[n, 111] D4RL-ant-like observations; columns 0:27 are 1 + row + col / 100.

    contacts: "zero" (all 84 contact columns 0, as mujoco-py 2.0 gave), "no_world" (world body
    columns 27:33 zero, the rest 0.5), or "world" (world body columns non-zero too).
    """
    obs = np.zeros((n, 111))
    obs[:, :27] = 1 + np.arange(n)[:, None] + np.arange(27)[None, :] / 100
    if contacts in ("no_world", "world"):
        obs[:, 33:] = 0.5
    if contacts == "world":
        obs[:, 27:33] = 0.25
    return obs
