"""Statistics over many runs: aggregates across datasets and the verdict on a claim.

The inputs are per-run scores, one row per run (``book.run_scores``: Table 1's statistic of each run, with
its ``variant`` and ``dataset_name``). Everything here resamples **seeds within each (variant, dataset)
cell**, the stratified bootstrap of Agarwal et al. (2021, "Deep RL at the edge of the statistical
precipice", the rliable library): datasets are fixed, the uncertainty is that of the few seeds per cell.

- :func:`interquartile_mean`: the mean of the middle 50% of the scores (rliable's IQM,
  ``scipy.stats.trim_mean(x, 0.25)``).
- :func:`aggregate`: per variant, over the datasets every variant has runs on: mean, IQM, their bootstrap
  CIs, and the mean per-dataset rank.
- :func:`compare`: the effect of a claim "A scores higher than B": the mean over datasets of
  ``mean(A) - mean(B)``, in D4RL-normalized points, its bootstrap CI, the datasets on which A's mean is
  higher, and :func:`verdict`.

All bootstraps use a fixed seed, so that a rebuilt book prints the same intervals.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import pandas as pd

from znsac.errors import ConfigError

SUPPORTED, NOT_SUPPORTED, UNDECIDED = "supported", "not supported", "not decidable at this budget"
#: Fewer seeds than this in a cell leave a claim undecided, whatever the interval says: the bootstrap of
#: two seeds has three possible cell means, too coarse an interval to decide on (the study runs three).
MIN_SEEDS = 3


def interquartile_mean(x: np.ndarray, axis: int = -1) -> np.ndarray | float:
    """The mean of the middle 50%: ``int(0.25 n)`` values cut from each end after sorting (as
    ``scipy.stats.trim_mean(x, 0.25)``; with fewer than 4 values nothing is cut).

    Args:
      x: scores; the statistic is taken along ``axis``.
    Returns:
      A float for a 1-d ``x``, else an array without ``axis``.
    """
    x = np.sort(np.asarray(x, dtype=float), axis=axis)
    n = x.shape[axis]
    if n == 0:
        return float("nan") if x.ndim == 1 else np.full(np.delete(x.shape, axis % x.ndim), np.nan)
    cut = int(0.25 * n)
    out = np.take(x, np.arange(cut, n - cut), axis=axis).mean(axis=axis)
    return float(out) if np.ndim(out) == 0 else out


def _check(per_run: pd.DataFrame, by: str, task: str, score: str) -> pd.DataFrame:
    missing = [c for c in (by, task, score) if c not in per_run.columns]
    if missing:
        raise ConfigError(f"per_run: no column {', '.join(map(repr, missing))}; have {', '.join(per_run.columns)}")
    return per_run[np.isfinite(per_run[score].to_numpy(dtype=float))]


def _cells(per_run: pd.DataFrame, by: str, task: str, score: str) -> dict[tuple, np.ndarray]:
    return {key: g[score].to_numpy(dtype=float) for key, g in per_run.groupby([by, task], sort=True)}


def _resample(cells: dict[tuple, np.ndarray], n_boot: int, seed: int) -> dict[tuple, np.ndarray]:
    """``(n_boot, n)`` resampled seeds of every cell (each cell its own draws; the original values
    on row 0, so that the point estimate is the statistic of the data)."""
    rng = np.random.default_rng(seed)
    out = {}
    for key in sorted(cells):
        v = cells[key]
        draws = v[rng.integers(0, len(v), size=(n_boot, len(v)))]
        draws[0] = v
        out[key] = draws
    return out


def _interval(values: np.ndarray, confidence: float) -> tuple[float, float, float]:
    lo, hi = np.quantile(values[1:], [(1 - confidence) / 2, (1 + confidence) / 2])
    return float(values[0]), float(lo), float(hi)


def common_tasks(per_run: pd.DataFrame, variants: Sequence[str], by: str = "variant",
                 task: str = "dataset_name") -> list[str]:
    """The datasets on which every one of ``variants`` has at least one scored run, sorted."""
    have = per_run.groupby(task)[by].agg(set)
    return sorted(t for t, vs in have.items() if set(variants) <= vs)


def dataset_ranks(per_run: pd.DataFrame, variants: Sequence[str], *, by: str = "variant",
                  task: str = "dataset_name", score: str = "score") -> pd.DataFrame:
    """Each variant's rank by its seed-mean score on every dataset that all ``variants`` have runs on
    (1 = best, ties averaged): one row per dataset, one column per variant."""
    per_run = _check(per_run, by, task, score)
    sub = per_run[per_run[task].isin(common_tasks(per_run, variants, by, task)) & per_run[by].isin(variants)]
    means = sub.groupby([task, by])[score].mean().unstack(by).reindex(columns=list(variants))
    return means.rank(axis=1, ascending=False, method="average")


def aggregate(per_run: pd.DataFrame, *, by: str = "variant", task: str = "dataset_name", score: str = "score",
              variants: Sequence[str] | None = None, confidence: float = 0.95, n_boot: int = 2_000,
              seed: int = 0) -> pd.DataFrame:
    """Per variant, over the datasets that all ``variants`` have runs on (so that each aggregate
    covers the same datasets): mean and IQM of all its run scores, each with a stratified bootstrap
    CI, and the mean rank of its per-dataset mean among the variants (1 = best, ties averaged).

    Args:
      per_run: one row per run, with columns ``by``, ``task``, ``score``.
      variants: those to aggregate (default: every value of ``by``), in the order of the result.
    Returns:
      One row per variant: variant, n_tasks, n_runs, mean, mean_low, mean_high, iqm, iqm_low,
      iqm_high, mean_rank. No rows if the variants share no dataset.
    """
    per_run = _check(per_run, by, task, score)
    variants = list(variants) if variants is not None else sorted(per_run[by].unique())
    tasks = common_tasks(per_run, variants, by, task)
    columns = [by, "n_tasks", "n_runs", "mean", "mean_low", "mean_high", "iqm", "iqm_low", "iqm_high", "mean_rank"]
    if not tasks or not variants:
        return pd.DataFrame(columns=columns)
    sub = per_run[per_run[task].isin(tasks) & per_run[by].isin(variants)]
    draws = _resample(_cells(sub, by, task, score), n_boot, seed)
    ranks = dataset_ranks(sub, variants, by=by, task=task, score=score).mean()
    rows = []
    for v in variants:
        pooled = np.concatenate([draws[(v, t)] for t in tasks], axis=1)  # (n_boot, runs)
        mean = _interval(pooled.mean(1), confidence)
        iqm = _interval(interquartile_mean(pooled, axis=1), confidence)
        rows.append({by: v, "n_tasks": len(tasks), "n_runs": pooled.shape[1], "mean": mean[0], "mean_low": mean[1],
                     "mean_high": mean[2], "iqm": iqm[0], "iqm_low": iqm[1], "iqm_high": iqm[2],
                     "mean_rank": float(ranks[v])})
    return pd.DataFrame(rows, columns=columns)


def verdict(low: float, high: float, enough_seeds: bool = True) -> str:
    """The verdict on a claim "the effect is positive" from its confidence interval: ``supported``
    if the whole interval is above 0, ``not supported`` if it is at or below 0 (the data favour the
    opposite or no effect), else ``not decidable at this budget``; also undecided without
    ``enough_seeds`` or without an interval."""
    if not enough_seeds or not (np.isfinite(low) and np.isfinite(high)):
        return UNDECIDED
    if low > 0:
        return SUPPORTED
    if high <= 0:
        return NOT_SUPPORTED
    return UNDECIDED


@dataclass
class Comparison:
    """The effect of "``a`` scores higher than ``b``" over ``tasks`` (minus the same over
    ``versus_tasks``, when given), in D4RL-normalized points."""

    a: str
    b: str
    tasks: list[str]
    versus_tasks: list[str]
    effect: float
    low: float
    high: float
    wins: int                      # datasets of ``tasks`` where a's mean exceeds b's
    min_seeds: int                 # the fewest seeds of any cell used
    verdict: str
    per_task: pd.DataFrame = field(repr=False)  # task, mean_a, mean_b, diff


def compare(per_run: pd.DataFrame, a: str, b: str, *, by: str = "variant", task: str = "dataset_name",
            score: str = "score", tasks: Sequence[str] | None = None, versus_tasks: Sequence[str] | None = None,
            confidence: float = 0.95, n_boot: int = 2_000, seed: int = 0) -> Comparison:
    """The claim "``a`` scores higher than ``b``", on the datasets where both have runs.

    The effect is :math:`\\frac{1}{|T|}\\sum_{t \\in T} (\\bar s_{a,t} - \\bar s_{b,t})`, the mean over
    datasets of the difference of the seed means; with ``versus_tasks`` :math:`V` it is that over
    :math:`T` minus the same over :math:`V` (the claim that ``a``'s lead is larger on :math:`T`, e.g.
    "especially when the dataset is less expert"). CI: stratified bootstrap over the seeds of every
    cell; the verdict is :func:`verdict` of the CI, undecided if a cell has fewer than
    ``MIN_SEEDS`` seeds or no dataset has both.

    Args:
      tasks, versus_tasks: dataset names to restrict to (default: every dataset both have; no
        ``versus_tasks``); names without runs of both are dropped.
    """
    per_run = _check(per_run, by, task, score)
    both = common_tasks(per_run, [a, b], by, task)
    t_main = [t for t in (tasks if tasks is not None else both) if t in both]
    t_vs = [t for t in (versus_tasks or []) if t in both and t not in t_main]
    nan = float("nan")
    if not t_main or (versus_tasks is not None and not t_vs):
        return Comparison(a, b, t_main, t_vs, nan, nan, nan, 0, 0, UNDECIDED,
                          pd.DataFrame(columns=[task, "mean_a", "mean_b", "diff"]))
    sub = per_run[per_run[task].isin(t_main + t_vs) & per_run[by].isin([a, b])]
    cells = _cells(sub, by, task, score)
    draws = _resample(cells, n_boot, seed)

    def lead(ts: list[str]) -> np.ndarray:
        return np.mean([draws[(a, t)].mean(1) - draws[(b, t)].mean(1) for t in ts], axis=0)

    stat = lead(t_main) - (lead(t_vs) if t_vs else 0.0)
    effect, low, high = _interval(stat, confidence)
    per_task = pd.DataFrame([{task: t, "mean_a": cells[(a, t)].mean(), "mean_b": cells[(b, t)].mean()}
                             for t in t_main + t_vs])
    per_task["diff"] = per_task["mean_a"] - per_task["mean_b"]
    wins = int((per_task.set_index(task).loc[t_main, "diff"] > 0).sum())
    min_seeds = min(len(v) for v in cells.values())
    return Comparison(a, b, t_main, t_vs, effect, low, high, wins, min_seeds,
                      verdict(low, high, min_seeds >= MIN_SEEDS), per_task)


def range_rule_null_rate(n_ref: int = 3, n_new: int = 3, sims: int = 200_000, seed: int = 0) -> float:
    """How often the bf16 side-by-side's rule keeps a dataset inside when there is no effect at all.

    The rule (``book.precision_decision``): the mean of ``n_new`` bf16 seeds lies inside
    ``[min, max]`` of ``n_ref`` fp32 seeds. Here both precisions draw their scores from one normal
    distribution (the rule is scale- and location-free, so a standard normal covers every one), and
    the rate is estimated from ``sims`` simulated side-by-sides with a fixed ``seed``. Its limits, for
    any continuous symmetric distribution: ``(n_ref - 1) / (n_ref + 1)`` for one new seed (the rank of
    a new draw among ``n_ref + 1`` is uniform), and ``1 - 2 ** (1 - n_ref)`` as ``n_new`` grows (the
    new mean tends to the centre, inside unless every reference seed falls on one side of it).
    An algorithm passes only if all of the grid's datasets are inside: ``rate ** datasets`` when
    they are independent.

    Args:
      n_ref, n_new: seeds per precision (the reduced budget's 3 each).
      sims: simulated side-by-sides.
    Returns:
      The fraction of them in which the rule says "inside".
    """
    if n_ref < 2 or n_new < 1 or sims < 1:
        raise ConfigError(f"range_rule_null_rate: needs n_ref >= 2, n_new >= 1, sims >= 1; got {n_ref}, {n_new}, {sims}")
    rng = np.random.default_rng(seed)
    ref = rng.standard_normal((sims, n_ref))
    new = rng.standard_normal((sims, n_new)).mean(axis=1)
    return float(np.mean((new >= ref.min(axis=1)) & (new <= ref.max(axis=1))))
