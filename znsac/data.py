"""D4RL-format datasets: names, finding, reading with checks, transitions, writing, summaries.

This module reads and writes HDF5 files in the layout of D4RL's Gym-MuJoCo datasets and turns
them into the transition arrays an offline agent trains on. It knows nothing of learning: numpy
and h5py only.

Two families of datasets share the format and must never be confused:

* D4RL's own (Fu et al., 2020), e.g. ``hopper-medium-v2`` in ``hopper_medium-v2.hdf5``;
* the project's, made on Gymnasium MuJoCo v5 by ``znsac.generate``, e.g. ``znsac-hopper-medium-v5``
  in ``znsac_hopper_medium-v5.hdf5``. The short alias ``hopper-medium`` (no version) means ours.

Every problem with a file or a name raises :class:`znsac.errors.DataError` with one line that
names the file (or dataset) and what is wrong.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import re
import tempfile
from pathlib import Path
from typing import Any, Mapping, NamedTuple

import h5py
import numpy as np

from znsac.errors import DataError, RunError

# --------------------------------------------------------------------------------------------
# Tasks and names
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TaskInfo:
    """One locomotion task: its Gymnasium id and the observation/action sizes we train on."""

    env: str
    gym_id: str
    obs_dim: int
    act_dim: int
    d4rl_obs_dim: int


TASKS: dict[str, TaskInfo] = {
    "hopper": TaskInfo("hopper", "Hopper-v5", 11, 3, 11),
    "halfcheetah": TaskInfo("halfcheetah", "HalfCheetah-v5", 17, 6, 17),
    "walker2d": TaskInfo("walker2d", "Walker2d-v5", 17, 6, 17),
    # D4RL's ant (gym Ant-v2, mujoco-py) observes 111 dims; Gymnasium Ant-v5 105 by default.
    # See map_d4rl_ant_observations.
    "ant": TaskInfo("ant", "Ant-v5", 105, 8, 111),
}

KINDS: tuple[str, ...] = ("random", "medium", "medium-replay", "medium-expert", "expert")

D4RL_VERSIONS: tuple[str, ...] = ("v0", "v1", "v2")
ZNSAC_VERSION = "v5"

# D4RL v0 files have no version in their name and medium-replay was called "mixed"
# (d4rl/infos.py, DATASET_URLS): hopper_mixed.hdf5, walker_mixed.hdf5, ...
_V0_KIND_STEM = {"medium-replay": "mixed"}
_V0_ENV_STEM = {("walker2d", "medium-replay"): "walker"}

# Keys of the main arrays, in the fixed order used for writing and hashing.
REQUIRED_KEYS: tuple[str, ...] = ("observations", "actions", "rewards", "terminals", "timeouts")
OPTIONAL_KEYS: tuple[str, ...] = ("next_observations",)
MAIN_KEYS: tuple[str, ...] = REQUIRED_KEYS + OPTIONAL_KEYS
_FLAG_KEYS = ("terminals", "timeouts")
_VECTOR_KEYS = ("rewards", "terminals", "timeouts")

#: Actions must lie in [-1 - ACTION_TOLERANCE, 1 + ACTION_TOLERANCE]. All four tasks have the
#: action space [-1, 1]; D4RL's policies are tanh-squashed, so values are inside up to rounding.
#: 1e-6 is ~17 float32 ulps at 1.0: it admits rounding, never a real clipping bug.
ACTION_TOLERANCE = 1e-6

#: Ant-v5 keyword arguments that give the 27-dim observation (no contact forces).
ANT_NO_CONTACT_KWARGS: dict[str, Any] = {"include_cfrc_ext_in_observation": False}


@dataclasses.dataclass(frozen=True)
class DatasetName:
    """A parsed dataset name.

    Attributes:
      env: task key of ``TASKS`` (``"hopper"``, ...).
      kind: one of ``KINDS``.
      source: ``"d4rl"`` (D4RL's files) or ``"znsac"`` (made by this project on Gymnasium v5).
      version: ``"v0"``, ``"v1"``, ``"v2"`` for D4RL, ``"v5"`` for ours.
      name: canonical name, ``hopper-medium-v2`` or ``znsac-hopper-medium-v5``.
      filename: the file it lives in, ``hopper_medium-v2.hdf5`` or ``znsac_hopper_medium-v5.hdf5``.
    """

    env: str
    kind: str
    source: str
    version: str
    name: str
    filename: str

    @property
    def task(self) -> TaskInfo:
        """The task's ``TaskInfo``."""
        return TASKS[self.env]


def _d4rl_filename(env: str, kind: str, version: str) -> str:
    if version == "v0":
        env_stem = _V0_ENV_STEM.get((env, kind), env)
        kind_stem = _V0_KIND_STEM.get(kind, kind.replace("-", "_"))
        return f"{env_stem}_{kind_stem}.hdf5"
    return f"{env}_{kind.replace('-', '_')}-{version}.hdf5"


def parse_dataset_name(name: str | os.PathLike) -> DatasetName:
    """Parse a dataset name or file name into a ``DatasetName``.

    Accepted forms (``-`` and ``_`` are interchangeable inside the name):

    * D4RL: ``hopper-medium-v2``, ``halfcheetah-medium-replay-v1``, and their file names
      ``hopper_medium-v2.hdf5``; v0 file names have no version (``hopper_medium.hdf5``,
      ``hopper_mixed.hdf5`` for medium-replay, ``walker_mixed.hdf5``), as in d4rl/infos.py.
    * ours: ``znsac-hopper-medium-v5``, ``znsac_hopper_medium-v5.hdf5``, and the alias
      ``hopper-medium`` (a name without a version and without ``.hdf5`` means ours).

    Args:
      name: a dataset name, or a file name or path (only its last part is read).

    Returns:
      The parsed ``DatasetName``.

    Raises:
      DataError: unknown env, unknown kind, or a version that does not fit the source (D4RL is
        v0/v1/v2, ours is v5 only).
    """
    text = str(name).strip()
    base = Path(text).name if ("/" in text or os.sep in text) else text
    is_file = base.lower().endswith(".hdf5")
    if is_file:
        base = base[: -len(".hdf5")]
    match = re.fullmatch(r"(?P<body>.+?)[-_](?P<version>v\d+)", base)
    body, version = (match["body"], match["version"]) if match else (base, None)

    source = "d4rl"
    prefix = re.match(r"znsac[-_]", body)
    if prefix:
        source = "znsac"
        body = body[prefix.end():]
    tokens = [t for t in re.split(r"[-_]", body) if t]
    if not tokens:
        raise DataError(f"dataset name {text!r}: empty name")
    env, kind = tokens[0].lower(), "-".join(tokens[1:]).lower()
    if is_file and version is None and source == "d4rl":
        # D4RL v0 file names.
        version = "v0"
        if env == "walker" and kind == "mixed":
            env = "walker2d"
        if kind == "mixed":
            kind = "medium-replay"
    if env not in TASKS:
        raise DataError(
            f"dataset name {text!r}: unknown env {env!r}; allowed: {', '.join(TASKS)}"
        )
    if kind not in KINDS:
        raise DataError(
            f"dataset name {text!r}: unknown kind {kind!r}; allowed: {', '.join(KINDS)}"
        )
    if version is None:
        source, version = "znsac", ZNSAC_VERSION
    if source == "znsac":
        if version != ZNSAC_VERSION:
            raise DataError(
                f"dataset name {text!r}: the project's datasets are {ZNSAC_VERSION} only "
                f"(Gymnasium MuJoCo v5), got {version}"
            )
        kind_stem = kind.replace("-", "_")
        return DatasetName(
            env, kind, "znsac", version,
            name=f"znsac-{env}-{kind}-{version}",
            filename=f"znsac_{env}_{kind_stem}-{version}.hdf5",
        )
    if version not in D4RL_VERSIONS:
        raise DataError(
            f"dataset name {text!r}: D4RL versions are {', '.join(D4RL_VERSIONS)}, got {version}; "
            f"the project's own datasets are named znsac-{env}-{kind}-{ZNSAC_VERSION}"
        )
    return DatasetName(
        env, kind, "d4rl", version,
        name=f"{env}-{kind}-{version}",
        filename=_d4rl_filename(env, kind, version),
    )


def canonical_dataset(name: str | os.PathLike) -> str:
    """The canonical name of a dataset (``hopper-medium`` -> ``znsac-hopper-medium-v5``; a path -> the name its
    file name parses to; else the text itself): the key of its manifest entry."""
    try:
        return parse_dataset_name(name).name
    except DataError:
        return str(name)


def _env_from_string(text: str) -> str | None:
    """Task key for an env given as ``hopper``, ``Hopper-v5`` or a dataset name; else None."""
    low = str(text).strip().lower()
    if low in TASKS:
        return low
    for key, task in TASKS.items():
        gym_stem = task.gym_id.split("-")[0].lower()
        if re.fullmatch(rf"{gym_stem}(-v\d+)?", low):
            return key
    try:
        return parse_dataset_name(text).env
    except DataError:
        return None


# --------------------------------------------------------------------------------------------
# Finding files
# --------------------------------------------------------------------------------------------


def search_dirs() -> list[Path]:
    """The directories where dataset names are looked up, in order.

    Returns:
      ``[<repo>/data/datasets, $D4RL_DATASET_DIR (if set), ~/.d4rl/datasets]``, duplicates removed.
      (d4rl itself uses ``$D4RL_DATASET_DIR`` *instead of* ``~/.d4rl/datasets``; we search both.)
    """
    dirs = [Path(__file__).resolve().parents[1] / "data" / "datasets"]
    env_dir = os.environ.get("D4RL_DATASET_DIR")
    if env_dir:
        dirs.append(Path(env_dir).expanduser())
    dirs.append(Path.home() / ".d4rl" / "datasets")
    unique: list[Path] = []
    for d in dirs:
        if d not in unique:
            unique.append(d)
    return unique


def find_dataset(name_or_path: str | os.PathLike) -> Path:
    """Find a dataset file by path or by name.

    Args:
      name_or_path: an existing file path (used as is), a file name such as
        ``hopper_medium-v2.hdf5``, or a dataset name such as ``hopper-medium-v2`` or
        ``hopper-medium`` (ours), looked up in ``search_dirs()``.

    Returns:
      The path of the file.

    Raises:
      DataError: the path is a directory, a path with directories does not exist, the name does
        not parse, or the file is in none of the search directories (all of them are listed).
    """
    path = Path(name_or_path).expanduser()
    if path.exists():
        if path.is_dir():
            raise DataError(f"{path}: is a directory, not a dataset file")
        return path
    if len(path.parts) > 1:
        raise DataError(f"{path}: no such file")
    text = str(name_or_path)
    if text.lower().endswith(".hdf5"):
        try:
            filename, label = parse_dataset_name(text).filename, text
        except DataError:
            filename, label = text, text
    else:
        parsed = parse_dataset_name(text)
        filename, label = parsed.filename, parsed.name
    dirs = search_dirs()
    for d in dirs:
        candidate = d / filename
        if candidate.is_file():
            return candidate
    raise DataError(
        f"dataset {label!r} not found: no {filename} in any of {', '.join(str(d) for d in dirs)}"
    )


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class RawDataset:
    """A D4RL-format file as read and checked by ``load_d4rl``.

    Attributes:
      path: the file.
      arrays: ``observations`` [N, obs_dim], ``actions`` [N, act_dim], ``rewards`` [N],
        ``terminals`` [N] bool, ``timeouts`` [N] bool, and ``next_observations`` [N, obs_dim]
        when stored. Floats keep their stored dtype (float32 or float64).
      infos: ``infos/*`` arrays, keys relative to ``infos`` (``qpos``, ``qvel``, ...).
      metadata: ``metadata/*`` values, keys relative to ``metadata`` (nested groups joined with
        ``/``); strings decoded, 0-d numbers as Python scalars, other arrays as numpy arrays.
      env: task key (``"hopper"``, ...) or None when unknown.
      name: the parsed file name, or None when the file name is not a dataset name.
      env_kwargs: keyword arguments for ``gymnasium.make(TASKS[env].gym_id, **env_kwargs)`` that
        make the environment observe what ``arrays["observations"]`` holds.
      notes: what was changed while reading (e.g. the ant observation mapping).
    """

    path: Path
    arrays: dict[str, np.ndarray]
    infos: dict[str, np.ndarray]
    metadata: dict[str, Any]
    env: str | None = None
    name: DatasetName | None = None
    env_kwargs: dict[str, Any] = dataclasses.field(default_factory=dict)
    notes: list[str] = dataclasses.field(default_factory=list)

    @property
    def n_samples(self) -> int:
        """Number of stored samples N."""
        return int(self.arrays["rewards"].shape[0])

    @property
    def obs_dim(self) -> int:
        """Observation size after any mapping."""
        return int(self.arrays["observations"].shape[1])

    @property
    def act_dim(self) -> int:
        """Action size."""
        return int(self.arrays["actions"].shape[1])


def _decode(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "SO":
            flat = [_decode(v) for v in value.ravel().tolist()]
            return flat[0] if value.ndim == 0 else np.array(flat, dtype=object).reshape(value.shape)
        if value.ndim == 0:
            return value.item()
        return value
    if isinstance(value, np.generic):
        return value.item()
    return value


def _read_group(group: h5py.Group, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key in group:
        item = group[key]
        if isinstance(item, h5py.Group):
            out.update(_read_group(item, f"{prefix}{key}/"))
        else:
            out[f"{prefix}{key}"] = item[()]
    return out


def _read_file(path: Path, infos: bool = True, next_observations: bool = True
               ) -> tuple[dict[str, np.ndarray], dict[str, Any], dict[str, Any]]:
    """Read the main arrays, infos/* and metadata/* of an HDF5 file (no checks on values);
    ``infos=False`` skips infos/*, ``next_observations=False`` that array."""
    label = path.name
    try:
        size = path.stat().st_size
    except OSError as err:
        raise DataError(f"{path}: cannot read: {err.strerror or err}") from err
    if size == 0:
        raise DataError(f"{label}: empty file (0 bytes)")
    if not h5py.is_hdf5(path):
        raise DataError(f"{label}: not an HDF5 file")
    arrays: dict[str, np.ndarray] = {}
    try:
        with h5py.File(path, "r") as f:
            for key in MAIN_KEYS:
                if key not in f or (key == "next_observations" and not next_observations):
                    continue
                if not isinstance(f[key], h5py.Dataset):
                    raise DataError(f"{label}: {key!r} is a group, expected an array")
                arrays[key] = np.asarray(f[key][()])
            infos = _read_group(f["infos"]) if infos and isinstance(f.get("infos"), h5py.Group) else {}
            metadata = (
                _read_group(f["metadata"]) if isinstance(f.get("metadata"), h5py.Group) else {}
            )
    except DataError:
        raise
    except (OSError, KeyError, RuntimeError, ValueError) as err:
        # A truncated or damaged file opens (the signature is intact) and then fails here.
        raise DataError(f"{label}: unreadable HDF5 file (truncated or damaged?): {err}") from err
    metadata = {k: _decode(v) for k, v in metadata.items()}
    return arrays, infos, metadata


def _check_arrays(label: str, arrays: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Check keys, shapes, lengths, finiteness, action range and flags; return checked arrays.

    ``terminals`` and ``timeouts`` come back as bool. Everything else is returned unchanged.
    """
    missing = [k for k in REQUIRED_KEYS if k not in arrays]
    if len(missing) == 1:
        raise DataError(f"{label}: key {missing[0]!r} is missing")
    if missing:
        raise DataError(f"{label}: keys {', '.join(repr(k) for k in missing)} are missing")
    out = {k: np.asarray(arrays[k]) for k in MAIN_KEYS if k in arrays}

    for key in _VECTOR_KEYS:
        if out[key].ndim != 1:
            raise DataError(f"{label}: {key!r} must be 1-D [N], has shape {out[key].shape}")
    for key in ("observations", "actions", "next_observations"):
        if key in out and out[key].ndim != 2:
            raise DataError(f"{label}: {key!r} must be 2-D [N, dim], has shape {out[key].shape}")
    lengths = {k: int(v.shape[0]) for k, v in out.items()}
    if len(set(lengths.values())) > 1:
        listed = ", ".join(f"{k} {n}" for k, n in lengths.items())
        raise DataError(f"{label}: lengths disagree: {listed}")
    if lengths["rewards"] == 0:
        raise DataError(f"{label}: zero samples")
    if "next_observations" in out and out["next_observations"].shape != out["observations"].shape:
        raise DataError(
            f"{label}: 'next_observations' has shape {out['next_observations'].shape}, "
            f"'observations' {out['observations'].shape}"
        )
    for key in ("observations", "actions", "rewards", "next_observations"):
        if key in out and out[key].dtype.kind not in "fiu":
            raise DataError(f"{label}: {key!r} has dtype {out[key].dtype}, expected numbers")

    bad = []
    for key, value in out.items():
        if value.dtype.kind == "f":
            count = int(value.size - np.count_nonzero(np.isfinite(value)))
            if count:
                bad.append(f"{key!r} has {count} non-finite values")
    if bad:
        raise DataError(f"{label}: {'; '.join(bad)}")

    actions = out["actions"]
    outside = int(np.count_nonzero(np.abs(actions) > 1.0 + ACTION_TOLERANCE))
    if outside:
        raise DataError(
            f"{label}: {outside} actions outside [-1, 1] (tolerance {ACTION_TOLERANCE:g}): "
            f"min {actions.min():.6g}, max {actions.max():.6g}"
        )

    for key in _FLAG_KEYS:
        flags = out[key]
        if flags.dtype != np.bool_:
            if flags.dtype.kind not in "fiub" or not np.all((flags == 0) | (flags == 1)):
                raise DataError(f"{label}: {key!r} must hold only 0/1 (or bool) values")
            out[key] = flags != 0
    return out


def map_d4rl_ant_observations(
    obs: np.ndarray, source: str = "ant observations"
) -> tuple[np.ndarray, dict[str, Any]]:
    """Map D4RL's 111-dim ant observations onto what Gymnasium Ant-v5 observes, exactly.

    D4RL's ant (gym Ant-v2 on mujoco-py) observes ``qpos[2:]`` (13) + ``qvel`` (14) + the
    contact forces ``clip(cfrc_ext, -1, 1)`` of all 14 bodies (84, the first body is the world).
    Gymnasium Ant-v5 observes 13 + 14 + 78 = 105 by default: the world body's 6 are dropped.

    Rules, first that applies:

    1. columns 27:111 all zero (mujoco-py 2.0 reported zero contact forces): keep ``obs[:, :27]``
       and return ``{"include_cfrc_ext_in_observation": False}`` (Ant-v5 then observes the same
       27 quantities);
    2. columns 27:33 (the world body) all zero: drop them, giving 105 dims, and return ``{}``;
    3. otherwise the mapping would not be exact: raise.

    Args:
      obs: [..., 111] float array.
      source: what the array is, for the error message (e.g. the file name).

    Returns:
      ``(mapped_obs, env_kwargs)``: [..., 27] or [..., 105] (a copy), and the Ant-v5 keyword
      arguments under which the environment observes the same quantities.

    Raises:
      DataError: the last axis is not 111, or the world body's contact forces are not zero.
    """
    obs = np.asarray(obs)
    if obs.ndim < 1 or obs.shape[-1] != 111:
        raise DataError(f"{source}: D4RL ant observations have 111 dims, got shape {obs.shape}")
    if not np.any(obs[..., 27:111]):
        return obs[..., :27].copy(), dict(ANT_NO_CONTACT_KWARGS)
    if not np.any(obs[..., 27:33]):
        return np.concatenate([obs[..., :27], obs[..., 33:111]], axis=-1), {}
    raise DataError(
        f"{source}: the world body's contact forces (columns 27:33) are not all zero, so mapping "
        f"the 111-dim D4RL ant observations onto Ant-v5's 105 would not be exact"
    )


def _resolve_env(
    label: str, name: DatasetName | None, metadata: Mapping[str, Any], task: str | None
) -> str | None:
    """The task key from (in order) the file name, metadata env_name/env_id, the task argument."""
    candidates: list[tuple[str, str]] = []
    if name is not None:
        candidates.append(("file name", name.env))
    for key in ("env_name", "env_id"):
        value = metadata.get(key)
        if isinstance(value, str):
            env = _env_from_string(value)
            if env is not None:
                candidates.append((f"metadata {key} {value!r}", env))
    if task is not None:
        env = _env_from_string(task)
        if env is None:
            raise DataError(
                f"{label}: unknown task {task!r}; allowed: {', '.join(TASKS)} "
                f"(or their Gymnasium ids)"
            )
        candidates.append((f"task={task!r}", env))
    if not candidates:
        return None
    first_source, first_env = candidates[0]
    for other_source, other_env in candidates[1:]:
        if other_env != first_env:
            raise DataError(
                f"{label}: {first_source} says {first_env} but {other_source} says {other_env}"
            )
    return first_env


def _check_task_dims(label: str, env: str, obs_dim: int, act_dim: int) -> None:
    """Raise unless the sizes fit the task (ant: 105 as in Ant-v5, or D4RL's 111)."""
    task_info = TASKS[env]
    allowed = sorted({task_info.obs_dim, task_info.d4rl_obs_dim})
    if obs_dim not in allowed:
        raise DataError(
            f"{label}: observations have {obs_dim} dims, {env} ({task_info.gym_id}) has "
            f"{' or '.join(str(a) for a in allowed)}"
        )
    if act_dim != task_info.act_dim:
        raise DataError(
            f"{label}: actions have {act_dim} dims, {env} ({task_info.gym_id}) has "
            f"{task_info.act_dim}"
        )


def load_d4rl(path_or_name: str | os.PathLike, task: str | None = None, *, infos: bool = True,
              next_observations: bool = True) -> RawDataset:
    """Read a D4RL-format HDF5 file and check it.

    Checks, each a ``DataError`` naming the file: an HDF5 file that opens and reads (an empty,
    foreign or truncated file fails); the keys ``observations``, ``actions``, ``rewards``,
    ``terminals``, ``timeouts`` present; rewards/terminals/timeouts 1-D and observations/actions
    2-D; all lengths equal and non-zero; observation and action sizes fitting the task when it is
    known; no NaN or inf; actions in [-1, 1] up to ``ACTION_TOLERANCE``; flags 0/1.

    The task comes from the file name when it parses (``hopper_medium-v2.hdf5``), else from
    ``metadata/env_name`` or ``metadata/env_id``, else from ``task``; sources that disagree are an
    error. With no task the size checks are skipped. A 111-dim ant file is mapped with
    ``map_d4rl_ant_observations`` (observations and next_observations alike), recorded in
    ``notes`` and ``env_kwargs``.

    Differences from d4rl's ``get_dataset``: ``timeouts`` is required (d4rl falls back on the
    episode step count for old files without it); [N, 1] rewards or flags are refused rather
    than squeezed; values are checked, which d4rl does not do.

    Args:
      path_or_name: a file path or a dataset name (see ``find_dataset``).
      task: optional task (``"hopper"`` or ``"Hopper-v5"``), used when the file does not say.
      infos: read ``infos/*`` (False: ``infos`` comes back empty; training needs none of it, and
        it is a fifth of a generated file's reading time).
      next_observations: read the stored ``next_observations`` (False: left out, as if the file
        had none; the ``qlearning`` transitions do not use it).

    Returns:
      The checked ``RawDataset``.

    Raises:
      DataError: see above.
    """
    path = find_dataset(path_or_name)
    label = path.name
    try:
        name: DatasetName | None = parse_dataset_name(path.name)
    except DataError:
        name = None
    stored, infos, metadata = _read_file(path, infos=infos, next_observations=next_observations)
    arrays = _check_arrays(label, stored)
    env = _resolve_env(label, name, metadata, task)
    notes: list[str] = []
    env_kwargs: dict[str, Any] = {}
    if env is not None:
        task_info = TASKS[env]
        obs_dim = arrays["observations"].shape[1]
        _check_task_dims(label, env, obs_dim, arrays["actions"].shape[1])
        if env == "ant" and obs_dim == task_info.d4rl_obs_dim:
            arrays["observations"], env_kwargs = map_d4rl_ant_observations(
                arrays["observations"], f"{label} observations"
            )
            if "next_observations" in arrays:
                arrays["next_observations"], next_kwargs = map_d4rl_ant_observations(
                    arrays["next_observations"], f"{label} next_observations"
                )
                if next_kwargs != env_kwargs:
                    raise DataError(
                        f"{label}: observations and next_observations need different ant "
                        f"mappings ({env_kwargs} vs {next_kwargs})"
                    )
            if env_kwargs:
                notes.append(
                    "ant: contact forces (columns 27:111) are all zero; kept the first 27 dims, "
                    "evaluate on Ant-v5 with include_cfrc_ext_in_observation=False"
                )
            else:
                notes.append(
                    "ant: dropped the world body's zero contact forces (columns 27:33), "
                    "111 -> 105 dims as in Ant-v5"
                )
    return RawDataset(path, arrays, infos, metadata, env, name, env_kwargs, notes)


# --------------------------------------------------------------------------------------------
# Transitions and episodes
# --------------------------------------------------------------------------------------------

TRANSITION_MODES: tuple[str, ...] = ("qlearning", "stored")


@dataclasses.dataclass
class Transitions:
    """Transition arrays an offline agent samples from, all float32.

    Attributes:
      observations: [M, obs_dim].
      actions: [M, act_dim].
      rewards: [M].
      next_observations: [M, obs_dim].
      dones: [M], 1.0 where the task ended the episode (the target is not bootstrapped).
      source: the file they come from.
      mode: ``"qlearning"`` or ``"stored"`` (see ``to_transitions``).
      env: task key or None.
      env_kwargs: Gymnasium keyword arguments matching the observations (see ``RawDataset``).
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    dones: np.ndarray
    source: Path | None = None
    mode: str = "qlearning"
    env: str | None = None
    env_kwargs: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.rewards.shape[0])

    @property
    def obs_dim(self) -> int:
        """Observation size."""
        return int(self.observations.shape[1])

    @property
    def act_dim(self) -> int:
        """Action size."""
        return int(self.actions.shape[1])


def to_transitions(raw: RawDataset, mode: str = "qlearning") -> Transitions:
    """Turn a checked dataset into (s, a, r, s', done) transitions.

    ``mode="qlearning"`` (default) is exactly ``d4rl.qlearning_dataset`` (with its default
    ``terminate_on_end=False``), which the published TD3-BC numbers trained on: for i in
    0..N-2, s' = ``observations[i+1]``, done = ``terminals[i]``, and every transition with
    ``timeouts[i]`` true is dropped; the last sample is never used. After a terminal,
    ``observations[i+1]`` is the first state of the next episode, which is wrong as s' but masked
    by done = 1. Vectorised here (no Python loop), same output order.

    ``mode="stored"`` uses the stored ``next_observations`` (required): all N samples, done =
    ``terminals[i]``, and timeout transitions kept as non-terminal (bootstrapped), which is the
    correct treatment of a time limit.

    Args:
      raw: from ``load_d4rl``.
      mode: ``"qlearning"`` or ``"stored"``.

    Returns:
      ``Transitions`` with M rows, float32 (d4rl's ``terminals`` output is bool; our ``dones``
      are float32 0/1).

    Raises:
      DataError: unknown mode, ``"stored"`` without ``next_observations``, or no transitions left.
    """
    label = raw.path.name
    arrays = raw.arrays
    if mode == "qlearning":
        n = arrays["rewards"].shape[0]
        keep = ~arrays["timeouts"][: n - 1].astype(bool)
        obs = arrays["observations"][: n - 1][keep]
        next_obs = arrays["observations"][1:][keep]
        actions = arrays["actions"][: n - 1][keep]
        rewards = arrays["rewards"][: n - 1][keep]
        dones = arrays["terminals"][: n - 1][keep]
    elif mode == "stored":
        if "next_observations" not in arrays:
            raise DataError(f"{label}: mode 'stored' needs 'next_observations', which is absent")
        obs, next_obs = arrays["observations"], arrays["next_observations"]
        actions, rewards, dones = arrays["actions"], arrays["rewards"], arrays["terminals"]
    else:
        raise DataError(
            f"{label}: unknown mode={mode!r}; allowed: {', '.join(TRANSITION_MODES)}"
        )
    if rewards.shape[0] == 0:
        raise DataError(f"{label}: no transitions left under mode {mode!r}")
    f32 = np.float32
    return Transitions(
        observations=np.ascontiguousarray(obs, dtype=f32),
        actions=np.ascontiguousarray(actions, dtype=f32),
        rewards=np.ascontiguousarray(rewards, dtype=f32),
        next_observations=np.ascontiguousarray(next_obs, dtype=f32),
        dones=np.ascontiguousarray(dones, dtype=f32),
        source=raw.path,
        mode=mode,
        env=raw.env,
        env_kwargs=dict(raw.env_kwargs),
    )


class Episode(NamedTuple):
    """Rows ``start:end`` (end exclusive) of one episode; ``complete`` is False for a trailing
    piece that ends in neither a terminal nor a timeout."""

    start: int
    end: int
    complete: bool


def episodes(raw: RawDataset) -> list[Episode]:
    """Split the samples into episodes at ``terminals | timeouts``.

    Args:
      raw: from ``load_d4rl``.

    Returns:
      ``Episode(start, end, complete)`` in file order, ``end`` exclusive. A trailing piece after
      the last terminal/timeout is returned with ``complete=False``.
    """
    ends_flags = raw.arrays["terminals"].astype(bool) | raw.arrays["timeouts"].astype(bool)
    n = ends_flags.shape[0]
    ends = (np.flatnonzero(ends_flags) + 1).tolist()
    starts = [0] + ends[:-1]
    out = [Episode(s, e, True) for s, e in zip(starts, ends)]
    last = ends[-1] if ends else 0
    if last < n:
        out.append(Episode(last, n, False))
    return out


def episode_returns(raw: RawDataset, include_incomplete: bool = False) -> np.ndarray:
    """Undiscounted return of each episode, summed in float64.

    Args:
      raw: from ``load_d4rl``.
      include_incomplete: also return the trailing incomplete piece's sum.

    Returns:
      [E] float64, in file order.
    """
    rewards = raw.arrays["rewards"].astype(np.float64)
    csum = np.concatenate([[0.0], np.cumsum(rewards)])
    eps = [e for e in episodes(raw) if e.complete or include_incomplete]
    return np.array([csum[e.end] - csum[e.start] for e in eps], dtype=np.float64)


# --------------------------------------------------------------------------------------------
# Writing and hashing
# --------------------------------------------------------------------------------------------


def _canonical(key: str, value: Any) -> np.ndarray:
    arr = np.asarray(value)
    if key in _FLAG_KEYS:
        arr = arr.astype(np.bool_)
    if arr.dtype.byteorder == ">":
        arr = arr.astype(arr.dtype.newbyteorder("<"))
    return np.ascontiguousarray(arr)


def array_hash(arrays: Mapping[str, Any]) -> str:
    """SHA-256 of a dataset's main arrays, independent of the HDF5 layout.

    For each present key of ``observations, actions, rewards, terminals, timeouts,
    next_observations`` in that order: its name, dtype (little-endian, e.g. ``<f4``), shape and
    C-order bytes. ``terminals``/``timeouts`` are hashed as bool, so 0/1 floats and bools agree.

    Args:
      arrays: mapping with at least the main keys present (other keys are ignored).

    Returns:
      Hex digest, 64 characters.
    """
    digest = hashlib.sha256()
    for key in MAIN_KEYS:
        if key not in arrays:
            continue
        arr = _canonical(key, arrays[key])
        digest.update(key.encode())
        digest.update(b"\0" + arr.dtype.str.encode() + b"\0")
        digest.update(repr(tuple(arr.shape)).encode() + b"\0")
        digest.update(arr.tobytes())
    return digest.hexdigest()


def _create_group(parent: h5py.Group, name: str) -> h5py.Group:
    """A group without timestamps (h5py's create_group always records them)."""
    if name in parent:
        return parent[name]
    gcpl = h5py.h5p.create(h5py.h5p.GROUP_CREATE)
    gcpl.set_obj_track_times(False)
    return h5py.Group(h5py.h5g.create(parent.id, name.encode(), gcpl=gcpl))


def _write_tree(
    label: str, group: h5py.Group, values: Mapping[str, Any], what: str, compression: str | None
) -> None:
    for key in sorted(values):
        value = values[key]
        parts = [p for p in str(key).split("/") if p]
        if not parts:
            raise DataError(f"{label}: empty {what} key")
        parent = group
        for part in parts[:-1]:
            parent = _create_group(parent, part)
        leaf = parts[-1]
        if isinstance(value, Mapping):
            _write_tree(label, _create_group(parent, leaf), value, what, compression)
            continue
        if isinstance(value, str):
            parent.create_dataset(
                leaf, data=value, dtype=h5py.string_dtype("utf-8"), track_times=False
            )
            continue
        if isinstance(value, bytes):
            parent.create_dataset(leaf, data=np.bytes_(value), track_times=False)
            continue
        if isinstance(value, (bool, int, float, np.generic, np.ndarray)):
            arr = np.asarray(value)
            if arr.dtype.kind in "biuf":
                _write_array(parent, leaf, arr, compression)
                continue
        raise DataError(
            f"{label}: {what} {'/'.join(parts)!r} has type {type(value).__name__}; "
            f"allowed: str, bytes, numbers, numeric numpy arrays, dicts of those"
        )


def _write_array(group: h5py.Group, key: str, arr: np.ndarray, compression: str | None) -> None:
    kwargs: dict[str, Any] = {"track_times": False}
    if compression and arr.ndim >= 1 and arr.size > 0:
        kwargs["compression"] = compression  # h5py then picks chunks from the shape alone
    group.create_dataset(key, data=arr, **kwargs)


def write_d4rl(
    path: str | os.PathLike,
    arrays: Mapping[str, np.ndarray],
    metadata: Mapping[str, Any] | None = None,
    infos: Mapping[str, np.ndarray] | None = None,
    compression: str | None = "gzip",
) -> Path:
    """Write a D4RL-format HDF5 file, deterministically and atomically.

    Layout as in D4RL: top-level ``observations``, ``actions``, ``rewards``, ``terminals``,
    ``timeouts`` (and ``next_observations``), then ``infos/*`` and ``metadata/*`` (keys with
    ``/`` or nested dicts make sub-groups). Any consumer of D4RL files (``h5py``, d4rl's
    ``get_dataset``, ``load_d4rl``) reads it.

    Determinism: fixed key order (main keys in ``MAIN_KEYS`` order, then infos and metadata
    sorted), no timestamps on datasets or groups, fixed compression: the same inputs give the
    same bytes. Atomic: written to a temporary file in the same directory, then ``os.replace``;
    on any failure the temporary file is removed and a previous file at ``path`` is untouched.

    The arrays are checked as ``load_d4rl`` checks them (sizes against the task named by the
    file name or by metadata ``env_name``/``env_id``), so a file that this writes also reads.
    ``terminals``/``timeouts`` are stored as bool, like D4RL's.

    Args:
      path: target file.
      arrays: main arrays (``observations`` [N, obs_dim], ``actions`` [N, act_dim], ``rewards``
        [N], ``terminals`` [N], ``timeouts`` [N], optional ``next_observations`` [N, obs_dim]).
        Floats are written with their dtype.
      metadata: values str, bytes, numbers or numeric numpy arrays (or dicts of those).
      infos: numeric arrays (e.g. ``qpos`` [N, nq]).
      compression: h5py compression filter for the arrays (``"gzip"``, as D4RL's generation
        scripts used, or None).

    Returns:
      The path written.

    Raises:
      DataError: the arrays fail the checks, or a metadata/infos value has an unsupported type.
      RunError: the file cannot be written (directory missing or not writable, disk full, ...).
    """
    path = Path(path)
    label = path.name
    checked = _check_arrays(label, arrays)
    try:
        name: DatasetName | None = parse_dataset_name(path.name)
    except DataError:
        name = None
    env = _resolve_env(label, name, metadata or {}, None)
    if env is not None:
        _check_task_dims(label, env, checked["observations"].shape[1], checked["actions"].shape[1])
    extra = sorted(set(arrays) - set(MAIN_KEYS))
    if extra:
        raise DataError(f"{label}: unknown array keys {extra}; allowed: {', '.join(MAIN_KEYS)}")
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as err:
        raise RunError(f"{path}: cannot write: {err.strerror or err}") from err
    tmp = Path(tmp_name)
    try:
        os.close(fd)
        with h5py.File(tmp, "w") as f:
            for key in MAIN_KEYS:
                if key in checked:
                    _write_array(f, key, _canonical(key, checked[key]), compression)
            if infos:
                _write_tree(label, _create_group(f, "infos"), infos, "infos", compression)
            if metadata:
                _write_tree(label, _create_group(f, "metadata"), metadata, "metadata", None)
        umask = os.umask(0)  # read the umask (process-wide, restored at once)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        tmp.unlink(missing_ok=True)
        if isinstance(err, OSError):
            raise RunError(f"{path}: cannot write: {err}") from err
        raise
    return path


# --------------------------------------------------------------------------------------------
# Summaries
# --------------------------------------------------------------------------------------------


def _metadata_summary(metadata: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key in sorted(metadata):
        value = metadata[key]
        if isinstance(value, np.ndarray):
            out[key] = (
                value.tolist() if value.size <= 8
                else f"array {value.dtype} {tuple(value.shape)}"
            )
        else:
            out[key] = value
    return out


def info(name_or_path: str | os.PathLike, mode: str = "qlearning") -> dict[str, Any]:
    """Summarise a dataset file.

    Args:
      name_or_path: as for ``load_d4rl``.
      mode: transition mode for the ``transitions`` count (see ``to_transitions``).

    Returns:
      A dict with ``path``, ``name``, ``source`` (``d4rl``/``znsac``/``unknown``), ``env``,
      ``gym_id``, ``env_kwargs``, ``notes``, ``mode``, ``transitions``, ``samples``, ``episodes``
      (complete), ``incomplete_episodes``, ``obs_dim``, ``act_dim`` (after any ant mapping),
      ``terminals``, ``timeouts`` (counts), ``has_next_observations``, ``return_mean``,
      ``return_std`` (population), ``return_min``, ``return_max`` over complete episodes (NaN if
      none), ``dtype`` (of observations), ``hash`` (``array_hash`` of the arrays as loaded, i.e.
      after any ant mapping) and ``metadata`` (arrays longer than 8 values summarised as text).

    Raises:
      DataError: as ``load_d4rl`` and ``to_transitions``.
    """
    raw = load_d4rl(name_or_path)
    trans = to_transitions(raw, mode)
    eps = episodes(raw)
    returns = episode_returns(raw)
    has_returns = returns.size > 0
    return {
        "path": str(raw.path),
        "name": raw.name.name if raw.name else raw.path.stem,
        "source": raw.name.source if raw.name else "unknown",
        "env": raw.env,
        "gym_id": TASKS[raw.env].gym_id if raw.env else None,
        "env_kwargs": dict(raw.env_kwargs),
        "notes": list(raw.notes),
        "mode": mode,
        "transitions": len(trans),
        "samples": raw.n_samples,
        "episodes": sum(e.complete for e in eps),
        "incomplete_episodes": sum(not e.complete for e in eps),
        "obs_dim": raw.obs_dim,
        "act_dim": raw.act_dim,
        "terminals": int(np.count_nonzero(raw.arrays["terminals"])),
        "timeouts": int(np.count_nonzero(raw.arrays["timeouts"])),
        "has_next_observations": "next_observations" in raw.arrays,
        "return_mean": float(returns.mean()) if has_returns else float("nan"),
        "return_std": float(returns.std()) if has_returns else float("nan"),
        "return_min": float(returns.min()) if has_returns else float("nan"),
        "return_max": float(returns.max()) if has_returns else float("nan"),
        "dtype": str(raw.arrays["observations"].dtype),
        "hash": array_hash(raw.arrays),
        "metadata": _metadata_summary(raw.metadata),
    }


def format_info(d: Mapping[str, Any]) -> str:
    """Render an ``info`` dict as readable multi-line text.

    Args:
      d: from ``info``.

    Returns:
      Lines of ``label  value``, no trailing newline.
    """
    env = d.get("env") or "unknown"
    if d.get("gym_id"):
        env = f"{env} ({d['gym_id']}{', ' + str(d['env_kwargs']) if d.get('env_kwargs') else ''})"
    lines = [
        ("dataset", f"{d['name']} ({d['source']})"),
        ("path", d["path"]),
        ("env", env),
        ("samples", f"{d['samples']:,} (obs {d['obs_dim']}, act {d['act_dim']}, {d['dtype']})"),
        ("transitions", f"{d['transitions']:,} (mode {d['mode']})"),
        ("episodes", f"{d['episodes']:,} complete, {d['incomplete_episodes']} incomplete"),
        ("ends", f"{d['terminals']:,} terminals, {d['timeouts']:,} timeouts"),
        ("next obs", "stored" if d.get("has_next_observations") else "not stored"),
        (
            "returns",
            f"mean {d['return_mean']:.2f}, std {d['return_std']:.2f}, "
            f"min {d['return_min']:.2f}, max {d['return_max']:.2f} (complete episodes)",
        ),
        ("hash", f"sha256:{d['hash']}"),
    ]
    lines += [("note", n) for n in d.get("notes", [])]
    metadata = d.get("metadata") or {}
    lines.append(("metadata", "" if metadata else "none"))
    width = max(len(label) for label, _ in lines)
    text = [f"{label:<{width}}  {value}".rstrip() for label, value in lines]
    text += [f"  {key} = {value}" for key, value in metadata.items()]
    return "\n".join(text)


__all__ = [
    "ACTION_TOLERANCE", "KINDS", "MAIN_KEYS", "REQUIRED_KEYS", "TASKS", "TRANSITION_MODES",
    "DatasetName", "Episode", "RawDataset", "TaskInfo", "Transitions",
    "array_hash", "episode_returns", "episodes", "find_dataset", "format_info", "info",
    "load_d4rl", "map_d4rl_ant_observations", "parse_dataset_name", "search_dirs",
    "to_transitions", "write_d4rl",
]
