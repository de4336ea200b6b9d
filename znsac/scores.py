"""D4RL normalized scores: 100 * (return - random) / (expert - random), with D4RL's references."""

from __future__ import annotations

import re
from typing import overload

import numpy as np

from znsac.errors import ConfigError, DataError

#: (REF_MIN_SCORE, REF_MAX_SCORE) per environment, from d4rl/infos.py (Farama-Foundation/D4RL):
#: the returns of a random and of an expert policy. All v0/v1/v2 datasets of an environment
#: share them (infos.py copies the ``<env>-random-v0`` entries to every v1/v2 name).
D4RL_REF_SCORES: dict[str, tuple[float, float]] = {
    "hopper": (-20.272305, 3234.3),
    "halfcheetah": (-280.178953, 12135.0),
    "walker2d": (1.629008, 4592.3),
    "ant": (-325.6, 3879.7),
}


@overload
def normalized_score(returns: float, ref_min: float, ref_max: float) -> float: ...
@overload
def normalized_score(returns: np.ndarray, ref_min: float, ref_max: float) -> np.ndarray: ...


def normalized_score(returns, ref_min, ref_max):
    """D4RL's normalized score, 100 * (R - ref_min) / (ref_max - ref_min).

    Same formula as ``d4rl.offline_env.OfflineEnv.get_normalized_score`` times 100 (D4RL's
    method returns the fraction; papers report the percentage, as here).

    Args:
      returns: an undiscounted episode return, or an array of them (any shape).
      ref_min: the reference return scored 0 (D4RL: a random policy).
      ref_max: the reference return scored 100 (D4RL: an expert policy).

    Returns:
      A float for a scalar input, else a float64 array of the input's shape.

    Raises:
      ConfigError: ``ref_max == ref_min`` (or either is not finite).
    """
    if not (np.isfinite(ref_min) and np.isfinite(ref_max)) or ref_max == ref_min:
        raise ConfigError(
            f"ref_min={ref_min!r}, ref_max={ref_max!r}: need two different finite references"
        )
    scores = 100.0 * (np.asarray(returns, dtype=np.float64) - ref_min) / (ref_max - ref_min)
    return float(scores) if scores.ndim == 0 else scores


def _env_key(env: str) -> str:
    """``hopper``, ``Hopper-v5``, ``hopper-medium-v2`` or ``znsac-hopper-medium-v5`` -> hopper."""
    low = re.sub(r"^znsac[-_]", "", str(env).strip().lower())
    return re.split(r"[-_]", low, maxsplit=1)[0]


def d4rl_normalized_score(env: str, returns):
    """Normalized score of returns on a D4RL environment, with D4RL's references.

    The references are ``D4RL_REF_SCORES`` (d4rl/infos.py), measured by D4RL on gym's v2/v3
    tasks under mujoco-py. Scores of the project's Gymnasium v5 runs use the same numbers on a
    different simulator and models: say so wherever such scores are shown.

    Args:
      env: ``"hopper"``, ``"halfcheetah"``, ``"walker2d"``, ``"ant"``; a Gymnasium id
        (``"Hopper-v5"``) or a dataset name (``"hopper-medium-v2"``) is read for its env.
      returns: a return or an array of returns.

    Returns:
      As ``normalized_score``.

    Raises:
      DataError: unknown env (the allowed ones are listed).
    """
    key = _env_key(env)
    if key not in D4RL_REF_SCORES:
        raise DataError(
            f"env {env!r}: no D4RL reference scores; allowed: {', '.join(D4RL_REF_SCORES)}"
        )
    ref_min, ref_max = D4RL_REF_SCORES[key]
    return normalized_score(returns, ref_min, ref_max)
