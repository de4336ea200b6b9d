"""Run records: atomic files of one training run, a loader into tidy DataFrames, Table 1's statistic.

A run directory holds:

- ``config.json``: ``{"config": Config.to_dict(), "meta": {...}}``; ``meta`` has the code's git
  commit and dirty flag, package versions, the dataset's hash and provenance, the evaluation task.
- ``evals.csv``: one row per evaluation: step, wall_s, return_mean, score (D4RL-normalized, with
  D4RL's reference returns), return_0 .. return_{E-1}, and length_0 .. length_{E-1} (each episode's
  steps: below the time limit where the task ended it, a fall; runs trained before commit ``f039222`` have none).
- ``metrics.csv``: the agent's metrics every ``log_every`` steps, the Section-4 diagnostics on
  their own rows (``diagnostics`` = 1).
- ``done.json``: written last; ``status`` is ``done`` or ``diverged``, with the run's score,
  ``wall_s``, ``steps_per_s`` and ``stacked_runs`` (how many runs shared its process, so that
  ``wall_s / stacked_runs`` is its share of the machine).
- ``checkpoint.pt``: while the run is unfinished (not part of the committed record).

Every file is written atomically (a temporary file in the same directory, then ``os.replace``), so
a kill at any moment leaves either the old or the new version of a file, never a broken one.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import functools
import io
import json
import os
import subprocess
import tempfile
import time
from dataclasses import dataclass
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import pandas as pd

from znsac.config import EPISODE_STEPS
from znsac.errors import RunError

CONFIG_FILE, EVALS_FILE, METRICS_FILE, DONE_FILE, CHECKPOINT_FILE = (
    "config.json", "evals.csv", "metrics.csv", "done.json", "checkpoint.pt")

#: Packages whose versions go into every run record.
RECORDED_PACKAGES = ("torch", "numpy", "gymnasium", "mujoco", "h5py", "pandas")


# --------------------------------------------------------------------------- atomic writes


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically; on any error the previous file is untouched.

    Raises RunError naming the file on an OS error (disk full, permission denied).
    """
    path = Path(path)
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        tmp = None
    except OSError as err:
        raise RunError(f"{path}: could not write ({err.strerror or err}); the previous version is kept") from err
    finally:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)


def remove_stale_temp_files(directory: str | os.PathLike) -> list[Path]:
    """Delete the temporary files ``atomic_write_bytes`` leaves when its process is killed between
    creating one and renaming it (``.<name>.<random>.tmp``); returns what was deleted. Call it only
    where no other process writes (a run directory its trainer owns)."""
    removed = []
    d = Path(directory)
    if d.is_dir():
        for p in d.glob(".*.tmp"):
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
                removed.append(p)
    return removed


def try_lock(path: str | os.PathLike, shared: bool = False, tries: int = 5):
    """An open file holding ``flock`` on ``path`` (created, with its directory), or None if another
    process holds it after ``tries`` attempts 0.1 s apart. The lock lasts until the file is closed or
    its process dies (a killed process never leaves a stale lock)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    f = open(path, "a+")
    mode = (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB
    for i in range(tries):
        try:
            fcntl.flock(f, mode)
            return f
        except BlockingIOError:
            if i + 1 < tries:
                time.sleep(0.1)
    f.close()
    return None


@contextlib.contextmanager
def hold_lock(path: str | os.PathLike):
    """Hold an exclusive ``flock`` on ``path`` (created) for the ``with`` block, waiting for it if another
    process holds it: for a read-modify-write of a file that several processes update (the manifest)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        yield


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def run_identity(config: dict) -> dict:
    """What makes two runs the same run: the stored config as the current code reads it, without
    its runtime fields (``train.RUNTIME_FIELDS``: where and with how many threads it ran)."""
    from znsac.config import Config
    from znsac.train import RUNTIME_FIELDS

    return {k: v for k, v in Config.canonical(config).items() if k not in RUNTIME_FIELDS}


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n")


def _json_default(x):
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x)}")


def rows_to_csv(rows: list[dict[str, Any]], columns: list[str] | None = None) -> str:
    """CSV text of ``rows`` (floats written with full precision, NaN as empty); "" for no rows."""
    if not rows:
        return ""
    if columns is None:
        columns = []
        for row in rows:
            columns.extend(k for k in row if k not in columns)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: _fmt(row.get(k)) for k in columns})
    return buf.getvalue()


def _fmt(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return "" if v != v else repr(v)
    return v


# --------------------------------------------------------------------------- provenance


def code_version() -> dict[str, Any]:
    """The git commit of the code and whether the work tree has uncommitted changes to it, as they were at this
    process's first call: the code it loaded. A sweep's worker runs group after group with the modules it
    imported for its first; read again at each run's start, a merge between two groups put the new commit on
    runs of the old code (seen in session 27)."""
    return dict(_code_version_at_load())


@functools.cache
def _code_version_at_load() -> dict[str, Any]:
    root = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                timeout=10).stdout.strip()
        dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", "znsac"],
                                    cwd=root, capture_output=True, text=True, timeout=10).stdout.strip())
    except (OSError, subprocess.SubprocessError):
        commit, dirty = "", True
    return {"commit": commit or "unknown", "dirty": dirty}


def package_versions() -> dict[str, str]:
    out = {}
    for name in RECORDED_PACKAGES:
        try:
            out[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


# --------------------------------------------------------------------------- reading


@dataclass
class RunRecord:
    """One run directory, read back."""

    path: Path
    config: dict[str, Any]
    meta: dict[str, Any]
    evals: pd.DataFrame
    metrics: pd.DataFrame
    done: dict[str, Any] | None

    @property
    def status(self) -> str:
        """``done``, ``diverged`` or ``incomplete``."""
        return self.done["status"] if self.done else "incomplete"

    @property
    def score(self) -> float:
        """Table 1's statistic of this run: the mean score of its final ``final_evals`` evaluations."""
        return run_score(self.evals, self.config["final_evals"])


def read_run(run_dir: str | os.PathLike) -> RunRecord:
    """Read a run directory (finished or not). Raises RunError if it has no config.json."""
    run_dir = Path(run_dir)
    cfg_path = run_dir / CONFIG_FILE
    if not cfg_path.exists():
        raise RunError(f"{run_dir}: not a run directory (no {CONFIG_FILE})")
    with open(cfg_path) as f:
        cfg = json.load(f)
    evals = _read_csv(run_dir / EVALS_FILE)
    metrics = _read_csv(run_dir / METRICS_FILE)
    done = None
    if (run_dir / DONE_FILE).exists():
        with open(run_dir / DONE_FILE) as f:
            done = json.load(f)
    return RunRecord(run_dir, cfg["config"], cfg.get("meta", {}), evals, metrics, done)


def _read_csv(path: Path) -> pd.DataFrame:
    if not path.exists() or path.stat().st_size == 0:
        return pd.DataFrame()
    return pd.read_csv(path)


def find_runs(roots: str | os.PathLike | Iterable[str | os.PathLike]) -> list[Path]:
    """Every run directory (one holding config.json) under ``roots``, sorted."""
    if isinstance(roots, (str, os.PathLike)):
        roots = [roots]
    found = set()
    for root in roots:
        root = Path(root)
        if (root / CONFIG_FILE).exists():
            found.add(root)
        found.update(p.parent for p in root.rglob(CONFIG_FILE))
    return sorted(found)


def load_runs(roots, *, finished_only: bool = False) -> pd.DataFrame:
    """All evaluations of the runs under ``roots`` as one tidy DataFrame.

    One row per (run, evaluation) with columns run, algo, dataset, env, seed, rho,
    q_normalization, steps (the run's budget), status, step, score, return_mean, wall_s, and
    length_mean (the evaluation's mean episode length in steps) and ended_early (the fraction of its episodes
    shorter than ``config.EPISODE_STEPS``, which the task ended: a fall), both NaN for a run whose evals.csv has no
    ``length_i`` columns, one trained before commit ``f039222``.
    """
    frames = []
    for path in find_runs(roots):
        rec = read_run(path)
        if finished_only and rec.done is None:
            continue
        if rec.evals.empty:  # e.g. diverged before its first evaluation: kept, with no score
            ev = pd.DataFrame({"step": [np.nan], "score": [np.nan], "return_mean": [np.nan], "wall_s": [np.nan],
                               "length_mean": [np.nan], "ended_early": [np.nan]})
        else:
            ev = rec.evals[["step", "score", "return_mean", "wall_s"]].copy()
            lengths = [c for c in rec.evals.columns if c.startswith("length_")]
            ev["length_mean"] = rec.evals[lengths].mean(axis=1) if lengths else np.nan
            ev["ended_early"] = (rec.evals[lengths] < EPISODE_STEPS).mean(axis=1) if lengths else np.nan
        c = rec.config
        ev.insert(0, "run", str(path))
        for key in ("algo", "dataset", "seed", "rho", "q_normalization", "steps", "final_evals"):
            ev[key] = c[key]
        ev["env"] = rec.meta.get("env")
        ev["status"] = rec.status
        frames.append(ev)
    if not frames:
        return pd.DataFrame(columns=["run", "algo", "dataset", "env", "seed", "rho", "q_normalization",
                                     "steps", "final_evals", "status", "step", "score", "return_mean", "wall_s",
                                     "length_mean", "ended_early"])
    return pd.concat(frames, ignore_index=True)


# --------------------------------------------------------------------------- Table 1's statistic


def run_score(evals: pd.DataFrame, final_evals: int = 10, column: str = "score") -> float:
    """Mean ``column`` (Table 1's statistic for ``score``) over a run's final ``final_evals`` evaluations (all of
    them if fewer); NaN where those evaluations have no value of it."""
    if evals is None or len(evals) == 0:
        return float("nan")
    evals = evals.dropna(subset=["step"])
    if len(evals) == 0:
        return float("nan")
    return float(evals.sort_values("step")[column].tail(final_evals).mean())


def bootstrap_ci(values: np.ndarray, confidence: float = 0.95, n_boot: int = 10_000,
                 seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap confidence interval of the mean of ``values`` (fixed seed: reproducible).

    With one value the interval is that value; with none, NaN. With three values at 95% it is their
    range, min to max: a resample that repeats one value three times has probability 1/27 > 2.5%.
    """
    values = np.asarray(values, dtype=float)
    if len(values) == 0:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    means = values[rng.integers(0, len(values), size=(n_boot, len(values)))].mean(1)
    lo, hi = np.quantile(means, [(1 - confidence) / 2, (1 + confidence) / 2])
    return float(lo), float(hi)


def table1(evals: pd.DataFrame, final_evals: int | None = None, group: tuple[str, ...] = ("algo", "dataset"),
           confidence: float = 0.95) -> pd.DataFrame:
    """Table 1's statistic per group: each run's mean score over its final evaluations, then the
    mean, standard deviation (ddof=1; NaN for one seed) and bootstrap CI over the runs (seeds).

    Args:
      evals: from ``load_runs``.
      final_evals: override the runs' own ``final_evals``.
      group: the columns that make a cell.
    Returns:
      One row per cell: the group columns, n_seeds (runs in the cell), n_scored (runs with at
      least one evaluation: a run that diverged before its first has no score and is counted in
      n_seeds and diverged, not in the statistics), steps, mean, std, ci_low, ci_high, diverged.
    """
    if evals.empty:
        return pd.DataFrame(columns=[*group, "n_seeds", "n_scored", "steps", "mean", "std", "ci_low", "ci_high",
                                     "diverged"])
    per_run = []
    for run, ev in evals.groupby("run", sort=True):
        n = final_evals if final_evals is not None else int(ev["final_evals"].iloc[0])
        row = {g: ev[g].iloc[0] for g in group}
        row.update(run=run, score=run_score(ev, n), steps=int(ev["steps"].iloc[0]),
                   diverged=ev["status"].iloc[0] == "diverged")
        per_run.append(row)
    runs = pd.DataFrame(per_run)
    out = []
    for key, cell in runs.groupby(list(group), sort=True):
        all_scores = cell["score"].to_numpy()
        scores = all_scores[np.isfinite(all_scores)]
        lo, hi = bootstrap_ci(scores, confidence)
        row = dict(zip(group, key if isinstance(key, tuple) else (key,)))
        row.update(n_seeds=len(all_scores), n_scored=len(scores), steps=int(cell["steps"].max()),
                   mean=float(scores.mean()) if len(scores) else float("nan"),
                   std=float(scores.std(ddof=1)) if len(scores) > 1 else float("nan"),
                   ci_low=lo, ci_high=hi, diverged=int(cell["diverged"].sum()))
        out.append(row)
    return pd.DataFrame(out)
