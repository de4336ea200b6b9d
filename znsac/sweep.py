"""Sweeps: the Table 1 grid and the ablation grids as resumable sweeps, on local cores or a Ray cluster.

A *grid* (:data:`GRIDS`) names algorithms x datasets x Q normalisations x rho values; a *budget*
(:data:`BUDGETS`) sets steps, seeds and the evaluation cadence (``full`` is the paper's protocol,
the defaults of :class:`znsac.config.Config`). ``expand`` turns both into runs, one directory each
under ``<results>/<grid>/<budget>/<run_name>``; ``run_sweep`` trains them; ``sweep_status`` reads
where they stand. The results directory is the whole state:

- a run with ``done.json`` is finished and never submitted again;
- a run with ``checkpoint.pt`` resumes from it (``znsac.train.train_many``);
- ``sweep_attempts.jsonl`` (append-only) records every attempt at a run: a ``start`` line (host,
  pid, the step it started from, the runs it was stacked with) and, unless the process was killed,
  an ``end`` line (status, steps, the measured compute per step, the error). A killed sweep,
  started again, finishes the same grid: finished runs are skipped, killed ones resume from their
  last checkpoint, and the log shows each run finished exactly once;
- ``sweep_error.json`` holds a failed run's last error (removed when the run later finishes);
- ``.sweep.lock`` is held (``flock``) by the process training the run, so two sweeps over one
  results directory never train one run at once, and ``sweep_status`` can tell a running run from
  an interrupted one. A sweep leaves the runs another process holds to it (``busy`` in its report)
  and stacks only the rest: when it starts, and again as each of its groups starts, so that the
  runs of a stack the other took do not leave the stack's remaining runs to train alone;
- ``<results>/<grid>/<budget>/sweep.json`` lists the grid's runs (every run ever asked for there).

A failed run (an exception, or its worker process died) is reported with its error and retried
once, alone; it never stops the rest of the sweep.

A deadline (``until``, ``znsac sweep --until``; local backend): a group starts only if it is expected
to finish before it, at the measured speed of earlier runs (:func:`core_s_per_step`, measured again
before each start) times :data:`UNTIL_MARGIN`; a group that does not fit starts with as many of its
runs as fit, and the rest waits for the next free worker, where it is measured against the time then
left. What fits nowhere is *deferred*: reported, never started, its directory untouched. For sessions
that end at a known time on a machine that may not come back: a run killed at the end loses everything
since its last checkpoint when the checkpoint does not survive, and a smaller stack costs little (K = 4
and 8 train at about the same core-seconds per run-step, ``make bench``).

Backends. ``local``: ``workers`` processes (one torch thread each), each training one group of runs
at a time; runs that differ only in seed, dataset of one task and rho (``train.STACKABLE_FIELDS``) and
resume from the same step train together on stacked networks, up to ``group_size`` per process
(less compute per run-step than one run per process: 10-15 % less measured here on shared cores,
about 2x in NOTES.md on a quiet machine; see :data:`DEFAULT_CORE_S_PER_STEP`).
``ray``: the same groups as Ray tasks, each declaring 1 CPU and its memory
(:func:`group_memory_bytes`) so that the cluster packs them; ``address=None`` (and no
``$RAY_ADDRESS``) starts a new local Ray instance with ``workers`` CPUs; ``"auto"`` (the cluster
``ray start`` runs on this machine), ``"host:6379"`` or ``"ray://host:10001"`` joins a cluster.
On a cluster ``--results`` and the datasets (``--data-dir``) must be on a path every node sees, and
``znsac`` must be installed on every node.
"""

from __future__ import annotations

import contextlib
import fnmatch
import json
import math
import os
import socket
import sys
import time
import traceback
import uuid
from collections import deque
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, NamedTuple, Sequence

from znsac.config import Config, canonical_algo, offline_algos
from znsac.errors import ConfigError

ATTEMPTS_FILE = "sweep_attempts.jsonl"
ERROR_FILE = "sweep_error.json"
LOCK_FILE = ".sweep.lock"
MANIFEST_FILE = "sweep.json"
#: Tries per run in one sweep invocation: the first, and one retry alone.
TRIES = 2
#: Runs stacked in one process by default (NOTES: K = 8 per 1-thread process is about the best).
GROUP_SIZE = 8

# Fields the grid itself sets: an override may not change them.
_AXES = ("algo", "dataset", "seed", "q_normalization", "rho")
# Config fields that are a budget's business.
_BUDGET_FIELDS = ("steps", "eval_every", "eval_episodes", "final_evals", "checkpoint_every", "log_every",
                  "diagnostics_every")


# --------------------------------------------------------------------------- budgets and grids


@dataclass(frozen=True)
class Budget:
    """Steps, seeds and evaluation cadence of every run of a sweep."""

    name: str
    description: str
    steps: int
    eval_every: int
    eval_episodes: int
    final_evals: int
    seeds: tuple[int, ...]
    checkpoint_every: int = 10_000
    log_every: int = 1_000
    diagnostics_every: int = 5_000

    def config_fields(self) -> dict[str, int]:
        return {name: getattr(self, name) for name in _BUDGET_FIELDS}


_PAPER = Config(algo="td3_bc")
BUDGETS: dict[str, Budget] = {
    "smoke": Budget("smoke", "a few hundred steps, two tiny evaluations: checks that the sweep runs end to end",
                    steps=300, eval_every=150, eval_episodes=2, final_evals=2, seeds=(0, 1),
                    checkpoint_every=50, log_every=50, diagnostics_every=150),
    "reduced": Budget("reduced", "the study's budget here: 100k steps, 10 episodes every 5,000 steps, "
                      "the final 10 evaluations, 3 seeds",
                      steps=100_000, eval_every=5_000, eval_episodes=10, final_evals=10, seeds=(0, 1, 2)),
    # The paper's protocol exactly: the Config defaults, and TD3-BC's 5 seeds.
    "full": Budget("full", "the paper's protocol: 1M steps, 10 episodes every 5,000 steps, the final 10 "
                   "evaluations, 5 seeds",
                   steps=_PAPER.steps, eval_every=_PAPER.eval_every, eval_episodes=_PAPER.eval_episodes,
                   final_evals=_PAPER.final_evals, seeds=(0, 1, 2, 3, 4),
                   checkpoint_every=_PAPER.checkpoint_every, log_every=_PAPER.log_every,
                   diagnostics_every=_PAPER.diagnostics_every),
}


def _datasets(kinds: Sequence[str] | None = None) -> tuple[str, ...]:
    from znsac.data import KINDS, TASKS

    return tuple(f"{task}-{kind}" for task in TASKS for kind in (kinds or KINDS))


@dataclass(frozen=True)
class Grid:
    """Algorithms x datasets x Q normalisations x rho values (None: the algorithm's own, ``auto``)."""

    name: str
    description: str
    algos: tuple[str, ...]
    datasets: tuple[str, ...]
    q_normalizations: tuple[str | None, ...] = (None,)
    rhos: tuple[float | None, ...] = (None,)
    fixed: tuple[tuple[str, Any], ...] = ()  # other Config fields every run of the grid has

    @property
    def cells(self) -> int:
        return len(self.algos) * len(self.datasets) * len(self.q_normalizations) * len(self.rhos)


#: The datasets of the ablations: three that span the data's quality (the study's part 2).
ABLATION_DATASETS = ("hopper-medium", "halfcheetah-medium-replay", "walker2d-medium-expert")
#: The rho values of the ablations. The paper uses rho = 2.5 only and reports no sweep; the sweep spans
#: TD3-BC's alpha study (sfujim/TD3_BC, alpha in 1..4) and an order of magnitude around 2.5.
ABLATION_RHOS = (2.5,)
RHO_SWEEP_RHOS = (0.5, 1.0, 2.5, 5.0, 10.0)
#: The dataset of the rho_expert grid: ZNSAC-BC fails on our halfcheetah-expert at rho = 2.5, where its weight
#: rho / sigma is several times SAC-BC's rho / mean|Q| (the ablation page's side study on the weight).
RHO_EXPERT_DATASET = "halfcheetah-expert"
#: The rho values of the rho_expert grid, ZNSAC-BC's only: they bring its weight down to SAC-BC's order there.
RHO_EXPERT_RHOS = (0.5, 1.0)
#: The rho of the rho_expert_sac_bc grid, SAC-BC's only: 2.5 times the ratio of the two weights measured there at
#: rho = 2.5 (the ablation page's weight table), rounded, so that SAC-BC's weight rho / mean|Q| starts near ZNSAC-BC's.
RHO_EXPERT_SAC_BC_RHOS = (16.0,)
#: The datasets of the bc_reference grid: our ant datasets with an expert's data, where TD3-BC, SAC-BC and ZNSAC-BC
#: score near a policy that stands still (Ant-v5 pays ``healthy_reward`` a step for staying up) although the expert
#: behind the data scores far higher (the Table 1 page's section on ant gives both, from the records and the manifest).
BC_REFERENCE_DATASETS = ("ant-expert", "ant-medium-expert")
#: The dataset of the rho_ant grid: our ant-expert, where behaviour cloning (rho = 0, grid bc_reference) scores far
#: above TD3-BC at the paper's rho = 2.5 (the Table 1 page's section on ant).
RHO_ANT_DATASET = "ant-expert"
#: The rho values of the rho_ant grid, TD3-BC's only: between behaviour cloning (0) and the paper's 2.5, the first
#: two of the rho sweep's values. Does the score fall with rho from 0 on, or is there a rho above 0 that beats BC?
RHO_ANT_RHOS = RHO_SWEEP_RHOS[:2]
#: The rho values of the ant_falls grid, TD3-BC's only, on RHO_ANT_DATASET: behaviour cloning (0) and the paper's 2.5.
ANT_FALLS_RHOS = (0.0, 2.5)
#: The evaluation episodes of the ant_falls grid's runs: twice the study's 10, so that a run's final evaluations hold 200
#: episodes to count the falls in; it also keeps them apart from Table 1's and bc_reference's runs of the same rho
#: (``eval_episodes`` is one of the book's ``SIDE_STUDY_FIELDS``).
ANT_FALLS_EPISODES = 20
#: The temperature of the alpha_fixed grid: Spinning Up's SAC default (a fixed alpha = 0.2), of the order of
#: the 0.42 at which SAC-BC's automatic tuning settles on our hopper-medium.
FIXED_ALPHA = 0.2

GRIDS: dict[str, Grid] = {
    "table1": Grid("table1", "Table 1: every offline algorithm on every dataset, each with its own settings",
                   algos=offline_algos(), datasets=_datasets()),
    "ablation": Grid("ablation", "SAC-BC and TD3-BC with the fixed lambda (mean_abs, eqs 2/7) or the z-score "
                     "(eq 8), rho = 2.5, on hopper-medium, halfcheetah-medium-replay and walker2d-medium-expert",
                     algos=("td3_bc", "sac_bc"), datasets=ABLATION_DATASETS,
                     q_normalizations=("mean_abs", "zscore"), rhos=ABLATION_RHOS),
    "rho_sweep": Grid("rho_sweep", "SAC-BC's final score against rho, with either normalisation "
                      "(SAC-BC with the z-score is ZNSAC-BC), on the ablation's three datasets",
                      algos=("sac_bc",), datasets=ABLATION_DATASETS,
                      q_normalizations=("mean_abs", "zscore"), rhos=RHO_SWEEP_RHOS),
    "alpha_fixed": Grid("alpha_fixed", "SAC-BC and ZNSAC-BC with the temperature held at alpha = 0.2 (no automatic "
                        "tuning), rho = 2.5, on the ablation's three datasets: is the temperature's run-away what "
                        "breaks ZNSAC-BC? (not in the paper)",
                        algos=("sac_bc",), datasets=ABLATION_DATASETS, q_normalizations=("mean_abs", "zscore"),
                        rhos=ABLATION_RHOS, fixed=(("auto_alpha", False), ("alpha_init", FIXED_ALPHA))),
    "rho_expert": Grid("rho_expert", "ZNSAC-BC (SAC-BC with the z-score) with a smaller rho on halfcheetah-expert, "
                       "where it fails at rho = 2.5: is its larger weight of the RL term, rho / sigma, what breaks it? "
                       "(not in the paper)",
                       algos=("sac_bc",), datasets=(RHO_EXPERT_DATASET,), q_normalizations=("zscore",),
                       rhos=RHO_EXPERT_RHOS),
    "rho_expert_sac_bc": Grid("rho_expert_sac_bc", "SAC-BC with a larger rho on halfcheetah-expert, the mirror of "
                              "rho_expert: does SAC-BC with a weight of ZNSAC-BC's size fail too? (not in the paper)",
                              algos=("sac_bc",), datasets=(RHO_EXPERT_DATASET,), q_normalizations=("mean_abs",),
                              rhos=RHO_EXPERT_SAC_BC_RHOS),
    "bc_reference": Grid("bc_reference", "TD3-BC with rho = 0 on ant-expert and ant-medium-expert: lambda = 0, so its "
                         "actor loss is the BC term alone (behaviour cloning; the critic is trained beside it and not "
                         "used): what do our ant datasets give without the RL term? (not in the paper)",
                         algos=("td3_bc",), datasets=BC_REFERENCE_DATASETS, rhos=(0.0,)),
    "rho_ant": Grid("rho_ant", f"TD3-BC with a smaller rho ({', '.join(f'{r:g}' for r in RHO_ANT_RHOS)}) on "
                    f"{RHO_ANT_DATASET}, between behaviour cloning (rho = 0, grid bc_reference) and the paper's "
                    "rho = 2.5: how does the score fall as the RL term grows? (not in the paper)",
                    algos=("td3_bc",), datasets=(RHO_ANT_DATASET,), rhos=RHO_ANT_RHOS),
    "ant_falls": Grid("ant_falls", f"TD3-BC at rho = 0 (behaviour cloning) and 2.5 on {RHO_ANT_DATASET}, "
                      f"{ANT_FALLS_EPISODES} episodes an evaluation, each episode's length recorded: does the RL term "
                      "make the ant fall? (not in the paper; the runs of bc_reference and Table 1 there predate the "
                      "episode lengths)",
                      algos=("td3_bc",), datasets=(RHO_ANT_DATASET,), rhos=ANT_FALLS_RHOS,
                      fixed=(("eval_episodes", ANT_FALLS_EPISODES),)),
    "bf16_check": Grid("bf16_check", "every offline algorithm with bf16 autocast on the ablation's three datasets: "
                       "the side-by-side with Table 1's fp32 runs (same seeds) that bf16 must pass, algorithm by "
                       "algorithm, before it is used for that algorithm's study numbers (BCQ, whose step is its "
                       "VAE decoder and critics on 10 samples of every next state, gains the most)",
                       algos=offline_algos(), datasets=ABLATION_DATASETS, fixed=(("precision", "bf16"),)),
}

#: The study grids that have a bf16 twin, ``<grid>_bf16``: the same runs with ``precision = bf16``, in
#: their own directories. An algorithm's runs go there only once ``bf16_check`` passes for it; the
#: book reads them for such an algorithm where the fp32 run does not exist (``znsac.book.find_study_runs``).
#: A bf16 twin of a run that ``bf16_check`` made already is that run, and one whose fp32 run is made is
#: never trained (``same_run_elsewhere``).
BF16_TWINS = ("table1", "ablation", "rho_sweep")
for _name in BF16_TWINS:
    _g = GRIDS[_name]
    GRIDS[f"{_name}_bf16"] = replace(
        _g, name=f"{_name}_bf16", fixed=_g.fixed + (("precision", "bf16"),),
        description=f"{_name} in bf16 autocast, for the algorithms whose bf16_check has passed: {_g.description}")
del _name, _g
BF16_TWIN_GRIDS = frozenset(f"{n}_bf16" for n in BF16_TWINS)


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: its config and directory."""

    name: str        # the run directory's name (train.run_name of the config with the dataset's name)
    dataset: str     # the dataset's name in the grid (hopper-medium), whatever file it is read from
    config: Config
    out: Path

    @property
    def task(self) -> str:
        from znsac.data import parse_dataset_name

        return parse_dataset_name(self.dataset).env


def parse_seeds(text: str) -> tuple[int, ...]:
    """``"0,1,2"``, ``"0-4"`` or a mix (``"0-2,7"``) as a tuple of seeds."""
    seeds: list[int] = []
    try:
        for part in (p.strip() for p in text.split(",") if p.strip()):
            if "-" in part[1:]:
                lo, hi = part.split("-", 1)
                seeds.extend(range(int(lo), int(hi) + 1))
            else:
                seeds.append(int(part))
    except ValueError:
        raise ConfigError(f"seeds: cannot read {text!r}; give e.g. 0,1,2 or 0-4") from None
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise ConfigError(f"seeds: {text!r} must name distinct seeds >= 0")
    return tuple(seeds)


def _split_list(value: str | Sequence[str] | None) -> list[str] | None:
    if value is None:
        return None
    items = value.split(",") if isinstance(value, str) else list(value)
    items = [str(x).strip() for x in items if str(x).strip()]
    return items or None


def _narrow_datasets(grid: Grid, wanted: list[str] | None) -> tuple[str, ...]:
    from znsac.data import parse_dataset_name

    if wanted is None:
        return grid.datasets
    out: list[str] = []
    for item in wanted:
        if any(ch in item for ch in "*?["):
            hits = [d for d in grid.datasets if fnmatch.fnmatchcase(d, item)]
            if not hits:
                raise ConfigError(f"datasets: {item!r} matches none of grid {grid.name}'s datasets "
                                  f"({', '.join(grid.datasets)})")
            out.extend(hits)
        else:
            parse_dataset_name(item)  # a D4RL name (hopper-medium-v2) is welcome too
            out.append(item)
    return tuple(dict.fromkeys(out))


def _run_algo(algo: str, q_normalization: str | None) -> str:
    """The ``Config.algo`` of a grid's run of ``algo`` with ``q_normalization`` (``None``: the algorithm's own)."""
    return algo if q_normalization is None else canonical_algo(algo, q_normalization)


def run_algos(grid: Grid) -> tuple[str, ...]:
    """The algorithm names of ``grid``'s runs (``Config.algo``, as their directories give them), in
    grid order: SAC-BC with the z-score is ``znsac_bc`` (``canonical_algo``), TD3-BC with it stays
    ``td3_bc``. ``expand``'s ``algos`` picks from these."""
    return tuple(dict.fromkeys(_run_algo(a, q) for a in grid.algos for q in grid.q_normalizations))


def check_algos(grid: Grid, algos: Sequence[str]) -> None:
    """Refuse (``ConfigError``, naming the grid's own) any of ``algos`` that is not in ``run_algos(grid)``."""
    named = run_algos(grid)
    unknown = [a for a in algos if a not in named]
    if unknown:
        raise ConfigError(f"algos: {', '.join(unknown)} not in grid {grid.name} ({', '.join(named)})")


def expand(grid: str | Grid, budget: str | Budget, results: str | os.PathLike, *,
           datasets: str | Sequence[str] | None = None, algos: str | Sequence[str] | None = None,
           seeds: str | Sequence[int] | None = None, data_dir: str | os.PathLike | None = None,
           overrides: dict[str, Any] | None = None) -> list[RunSpec]:
    """The runs of ``grid`` at ``budget``, narrowed, each with its directory under ``results``.

    Args:
      grid, budget: names in :data:`GRIDS`, :data:`BUDGETS` (or the objects).
      results: the results root; runs go to ``<results>/<grid>/<budget>/<run_name>``.
      datasets: names (``hopper-medium``; a D4RL name such as ``hopper-medium-v2`` too) or glob
        patterns over the grid's datasets (``hopper-*``); comma-separated or a list.
      algos: a subset of the grid's algorithms, named as its runs are (:func:`run_algos`): in a grid
        with both normalisations, ``znsac_bc`` is SAC-BC's z-score arm and ``sac_bc`` its mean-abs arm.
      seeds: ``"0-4"``, ``"0,1"`` or a list; default the budget's.
      data_dir: read dataset ``hopper-medium`` from ``<data_dir>/znsac_hopper_medium-v5.hdf5``
        (its standard file name) instead of the usual search directories.
      overrides: other Config fields for every run (``{"device": "cuda"}``); the grid's own axes
        (algo, dataset, seed, q_normalization, rho) are refused.
    Returns:
      The runs, in grid order (algorithm, dataset, normalisation, rho, seed).
    """
    from znsac.data import parse_dataset_name
    from znsac.train import run_name

    g = GRIDS[grid] if isinstance(grid, str) and grid in GRIDS else grid
    if not isinstance(g, Grid):
        raise ConfigError(f"grid: unknown grid {grid!r}; choose one of {', '.join(GRIDS)}")
    b = BUDGETS[budget] if isinstance(budget, str) and budget in BUDGETS else budget
    if not isinstance(b, Budget):
        raise ConfigError(f"budget: unknown budget {budget!r}; choose one of {', '.join(BUDGETS)}")
    overrides = dict(overrides or {})
    clash = sorted(set(overrides) & set(_AXES))
    if clash:
        raise ConfigError(f"overrides: {', '.join(clash)} are the grid's own axes; narrow the grid instead "
                          f"(--datasets, --algos, --seeds)")
    chosen_algos = _split_list(algos)
    if chosen_algos is not None:
        check_algos(g, chosen_algos)
    dataset_list = _narrow_datasets(g, _split_list(datasets))
    if seeds is None:
        seed_list = b.seeds
    elif isinstance(seeds, str):
        seed_list = parse_seeds(seeds)
    else:
        seed_list = parse_seeds(",".join(str(int(s)) for s in seeds))
    root = Path(results).expanduser().resolve() / g.name / b.name
    clash = sorted(set(overrides) & {k for k, _ in g.fixed})
    if clash:
        raise ConfigError(f"overrides: {', '.join(clash)} fixed by grid {g.name}")
    base = {**b.config_fields(), "threads": 1, **dict(g.fixed), **overrides}

    runs: list[RunSpec] = []
    for algo in g.algos:
        for ds in dataset_list:
            source = ds
            if data_dir is not None:
                source = str(Path(data_dir).expanduser().resolve() / parse_dataset_name(ds).filename)
            for q in g.q_normalizations:
                if chosen_algos and _run_algo(algo, q) not in chosen_algos:
                    continue
                for rho in g.rhos:
                    for seed in seed_list:
                        # SAC-BC with the z-score is ZNSAC-BC: one name in every grid
                        axes: dict[str, Any] = {"algo": _run_algo(algo, q), "dataset": source, "seed": int(seed)}
                        if q is not None:
                            axes["q_normalization"] = q
                        if rho is not None:
                            axes["rho"] = float(rho)
                        cfg = Config(**{**base, **axes})
                        name = run_name(cfg.replace(dataset=ds))
                        runs.append(RunSpec(name, ds, cfg, root / name))
    names = [r.name for r in runs]
    if len(set(names)) != len(names):  # e.g. two dataset names for one file
        raise ConfigError("datasets: two runs of the sweep would share one directory; list each dataset once")
    return runs


# --------------------------------------------------------------------------- compute estimates

#: Core-seconds per run-step (training and its evaluations) at the paper's sizes (2 x 256, batch 256
#: (100 for BCQ), fp32, 1 torch thread) for runs stacked K = 8 per process, measured here (2 cores,
#: torch 2.13 CPU, December 2026) as the CPU time of 600 steps of a K = 8 stack on a 3,000-sample
#: hopper dataset (the difference of a 900- and a 300-step run, so start-up is excluded): TD3-BC 5.4
#: ms, SAC-BC 9.2, ZNSAC-BC 9.1, IQL 7.7, BCQ about 38 (from one 300-step run); one run alone (K = 1)
#: took 6.3 ms (TD3-BC) and 10.3 ms (SAC-BC). Two other training processes shared the cores, so these
#: are upper bounds (NOTES.md has 4.1-4.4 ms per stacked agent-step on a quiet machine). About 0.4 ms
#: is added for the evaluations (10 episodes every 5,000 steps), logging and checkpoints. Used until
#: the results directory holds measured runs of the same algorithm and sizes.
DEFAULT_CORE_S_PER_STEP: dict[str, float] = {"td3_bc": 0.0058, "sac_bc": 0.0096, "znsac_bc": 0.0096,
                                             "iql": 0.0081, "bcq": 0.038}
_FALLBACK_CORE_S_PER_STEP = 0.0060
#: Attempts shorter than this are not a measure of speed (start-up and evaluations dominate them).
MIN_MEASURED_STEPS = 5_000
#: ``measured_rates`` takes each key's median over only its latest this many end lines (by their ``time``): the
#: code got faster over the sessions, and the end lines of slower code keep an estimate long, which leaves a core
#: idle before a deadline. (A key with a single old line stays as long: the window does not pool keys;
#: ``RATE_ALGO`` pools the algorithms whose steps cost the same.)
RECENT_END_LINES = 12
#: A deadline's allowance over the estimated time of a group (the machine's load varies; the
#: measured speeds are medians).
UNTIL_MARGIN = 1.2
#: A results root's rate probes (:func:`probe_rate`), one JSON line each.
PROBES_FILE = "rate_probes.jsonl"
#: How many steps a rate probe trains (about a minute for a stack of 4 IQL runs on the slowest CPU seen, at 0.033
#: core-seconds per run-step).
PROBE_STEPS = 500


def parse_until(text: str, now: float | None = None) -> float:
    """``--until`` as epoch seconds: an ISO time (``2026-12-16T16:50``, UTC unless it names an
    offset) or a time from ``now`` (``+170m``, ``+2.5h``). ConfigError otherwise."""
    import datetime as dt

    text = str(text).strip()
    now = time.time() if now is None else now
    if text.startswith("+") and text[-1:] in ("m", "h"):
        with contextlib.suppress(ValueError):
            amount = float(text[1:-1])
            if math.isfinite(amount) and amount >= 0:
                return now + amount * (60 if text[-1] == "m" else 3600)
    else:
        with contextlib.suppress(ValueError):
            when = dt.datetime.fromisoformat(text)
            if when.tzinfo is None:
                when = when.replace(tzinfo=dt.timezone.utc)
            return when.timestamp()
    raise ConfigError(f"until: expected an ISO time (2026-12-16T16:50, UTC) or +MINUTESm / +HOURSh, got {text!r}")


def runs_that_fit(run_seconds: Callable[[int], Sequence[float]], n: int, left_s: float,
                  margin: float = UNTIL_MARGIN) -> int:
    """How many of a stack's ``n`` runs, taken in order, finish within ``left_s`` seconds: the largest ``m``
    with ``margin * sum(run_seconds(m)) <= left_s``, where ``run_seconds(m)`` gives the first ``m`` runs' times
    in a stack of ``m`` (a stack of K runs takes the sum of their times at the stack's rate, core-seconds per
    run-step: :func:`core_s_per_step` with ``group_size``, since a single run costs more per step than one of
    a stack)."""
    return next((m for m in range(n, 0, -1) if margin * sum(run_seconds(m)) <= left_s), 0)


class RateKey(NamedTuple):
    """A key of ``measured_rates``: the run's model (its algorithm as timed: ``RATE_ALGO``) and precision, its
    class (``"single"``, one run in its process, or ``"stacked"``) and its task (``hopper``, ``ant``, ...);
    ``None`` in the last two pools over them. A plain tuple of the same seven fields is the same key."""

    algo: str
    hidden: int
    depth: int
    batch_size: int
    precision: str
    stack_class: str | None = None
    task: str | None = None

    @property
    def pooled(self) -> RateKey:
        """This key over every class and task."""
        return self._replace(stack_class=None, task=None)

    @property
    def is_pooled(self) -> bool:
        return self.stack_class is None and self.task is None


#: Algorithms whose runs are timed under another's key: ZNSAC-BC is SAC-BC with eq. (8)'s z-score of a batch's soft
#: Q values in place of eq. (7)'s weight (rho over their mean magnitude), the same networks and updates, so one step
#: costs the same (the stacked medians on the AMD EPYC in session 28, before the keys were pooled: SAC-BC 0.0145 s per
#: run-step, ZNSAC-BC 0.0140). Apart, a key of one old end line held an estimate long: ZNSAC-BC's single on
#: halfcheetah at 0.0222 (SAC-BC's singles there: 0.0163) deferred twelve rho-sweep runs, 35 minutes before a
#: deadline, that took about 21 minutes each.
RATE_ALGO: dict[str, str] = {"znsac_bc": "sac_bc"}


def _rate_key(config: dict, group_size: int | None = None, task: str | None = None) -> RateKey:
    """The ``measured_rates`` key of a run like ``config``: of its class where ``group_size`` is given, of
    ``task`` where it is. ``_rate_key(config)`` is the pooled key. Its algorithm is the one it is timed as
    (``RATE_ALGO``)."""
    algo = RATE_ALGO.get(config["algo"], config["algo"])
    return RateKey(algo, config["hidden"], config["depth"], config["batch_size"],
                   config.get("precision", "fp32"), None if group_size is None else _STACK_CLASSES[group_size > 1],
                   task)


_STACK_CLASSES = ("single", "stacked")


def _task_of(config: dict) -> str | None:
    """The task of ``config``'s dataset (``data.parse_dataset_name``), or ``None`` for a name it does not read."""
    from znsac.data import parse_dataset_name
    from znsac.errors import DataError

    try:
        return parse_dataset_name(config["dataset"]).env
    except (DataError, KeyError, TypeError):
        return None


def _rate_keys(config: dict, group_size: int | None = None) -> list[RateKey]:
    """The keys a run like ``config`` (in a process of ``group_size`` runs, where given) is measured under and
    looked up by, the most specific first: its class and task, its task, its class, neither."""
    task = _task_of(config)
    keys = [(group_size, task), (None, task), (group_size, None), (None, None)]  # a None twice: one key
    return list(dict.fromkeys(_rate_key(config, g, t) for g, t in keys))


def measured_rates(roots: str | os.PathLike | Iterable[str | os.PathLike],
                   cpu: str | None = None) -> dict[RateKey, float]:
    """Median core-seconds per run-step of the finished attempts under ``roots``, by :class:`RateKey` (algo,
    hidden, depth, batch size, precision, class, task), from the attempt logs' ``end`` lines: the wall-clock time of the
    attempt's process over the run-steps it trained (each process has one core). Attempts of fewer
    than ``MIN_MEASURED_STEPS`` steps are left out, and each key takes its latest ``RECENT_END_LINES`` alone.
    Each end line counts under the pooled key and under the keys
    that name its class (an end line's ``group_size``: single or stacked) and its dataset's task
    (``_rate_keys``); :func:`core_s_per_step` takes the most specific one measured. A SAC-BC or ZNSAC-BC run
    alone costs 1.3-1.5x a stacked one per run-step (the medians of sessions 10-22: SAC-BC on the AMD EPYC
    0.0201 s alone against 0.0155 stacked, ZNSAC-BC 0.0206 against 0.0158, SAC-BC on the Xeon 2.80 GHz 0.021
    against 0.014; TD3-BC about the same either way), and an ant run about 1.6x the pooled rate
    (TD3-BC stacked on the EPYC: ant 0.0169, halfcheetah 0.0097, hopper 0.0085, walker2d 0.0070: Ant-v5's
    observations have 105 dimensions, and its evaluations step a slower simulation, 860 us a step on that EPYC
    against HalfCheetah-v5's 150). The pooled median, mostly stacks
    of the cheaper tasks, put the deadline's single runs short (session 22's last one ended 8 minutes after it)
    and session 23's TD3-BC ant stack at 0.0097 (its end line: 0.0130).

    With ``cpu`` (a label, ``train.cpu_label()``: the model name with its family and model; end lines before
    session 31 name the model alone, and count as another CPU), the rates are this CPU's: a key measured on it
    (an end line's ``cpu``; older lines have none, and count as one CPU) takes the median of those
    attempts alone; a key measured only on other CPUs takes theirs times the median ratio, this CPU
    to the others, over the keys measured on both. A CPU with no end line of its own takes its rate probes
    (:func:`probe_rate`, a root's :data:`PROBES_FILE`) in their place; its first end lines replace them.

    A CPU with no such ratio (new to the records) gets, for each key, the slowest of the other CPUs'
    estimates, each made the same way as if it were this one. A deadline's estimate on a machine of
    unknown speed so errs long: a stack that ends after the session is lost, one that ends early only
    leaves a core idle. Measured in session 10: the pooled median, 9.8 ms per SAC-BC run-step, put a
    6-run stack on a new AMD EPYC at 2 hours; it ran at 26 ms, 4.4 hours. The slowest estimate is no bound
    either (session 31's EPYC ran at twice every other CPU's), so a deadline's sweep probes a CPU new to the
    records before its first start (:func:`run_sweep`)."""
    return _rates_from(*_rate_lines(roots, pooled=cpu is None), cpu)


def measured_rates_by_cpu(roots: str | os.PathLike | Iterable[str | os.PathLike]) -> dict[str, dict[RateKey, float]]:
    """``measured_rates(roots, cpu=c)`` for every CPU ``c`` of :func:`timed_cpus`, the records read once."""
    lines = _rate_lines(roots)
    return {c: _rates_from(*lines, c) for c in _timed(lines[0])}


def _rates_from(by_cpu: dict, probes: dict, cpu: str | None) -> dict[RateKey, float]:
    """:func:`measured_rates` from the speeds :func:`_rate_lines` read."""
    import statistics

    # each key's latest RECENT_END_LINES (a line without a time counts as the oldest)
    by_cpu, probes = ({c: {k: [r for _, r in sorted(v)[-RECENT_END_LINES:]] for k, v in keys.items()}
                       for c, keys in lines.items()} for lines in (by_cpu, probes))
    med = statistics.median

    def estimate(c) -> tuple[dict[RateKey, float], bool]:
        """CPU ``c``'s rates, and whether it had a ratio to scale the others' keys by."""
        others: dict[RateKey, list[float]] = {}
        for other, rates in by_cpu.items():
            if other != c:
                for k, v in rates.items():
                    others.setdefault(k, []).extend(v)
        own = {k: med(v) for k, v in (by_cpu.get(c) or probes.get(c, {})).items()}
        ratios = [own[k] / med(v) for k, v in others.items() if k in own and k.is_pooled]
        out = {k: med(v) * med(ratios) for k, v in others.items()} if ratios else {}
        return {**out, **own}, bool(ratios)

    if cpu is None:
        return _with_task_factors(estimate(None)[0])
    rates, scaled = estimate(cpu)
    if not scaled:
        own = by_cpu.get(cpu) or probes.get(cpu, {})
        for other in by_cpu.keys() - {cpu}:
            for k, v in estimate(other)[0].items():
                if k not in rates or (k not in own and v > rates[k]):
                    rates[k] = v
    return _with_task_factors(rates)


def _rate_lines(roots: str | os.PathLike | Iterable[str | os.PathLike], pooled: bool = False
                ) -> tuple[dict[str | None, dict[RateKey, list[tuple[str, float]]]],
                           dict[str | None, dict[RateKey, list[tuple[str, float]]]]]:
    """The speeds recorded under ``roots``, by CPU (``None`` for lines without one, and for all with ``pooled``)
    and :class:`RateKey`, as (time, core-seconds per run-step): the finished attempts' end lines (each run's
    :data:`ATTEMPTS_FILE`, of at least ``MIN_MEASURED_STEPS`` steps), and apart from them the rate probes (each
    root's :data:`PROBES_FILE`, :func:`probe_rate`)."""
    if isinstance(roots, (str, os.PathLike)):
        roots = [roots]
    by_cpu: dict[str | None, dict[RateKey, list[tuple[str, float]]]] = {}  # cpu -> key -> (time, rate)
    probes: dict[str | None, dict[RateKey, list[tuple[str, float]]]] = {}
    for root in roots:
        root = Path(root)
        if not root.exists():
            continue
        for log in root.rglob(ATTEMPTS_FILE):
            cfg_path = log.parent / "config.json"
            if not cfg_path.exists():
                continue
            try:
                config = json.loads(cfg_path.read_text())["config"]
            except (OSError, ValueError, KeyError):
                continue
            for rec in read_attempts(log.parent):
                rate = rec.get("core_s_per_step")
                long_enough = rec.get("steps_trained", 0) >= MIN_MEASURED_STEPS
                if rec.get("event") == "end" and rec.get("status") == "done" and rate and long_enough:
                    mine = None if pooled else rec.get("cpu")
                    for key in _rate_keys(config, rec.get("group_size")):
                        by_cpu.setdefault(mine, {}).setdefault(key, []).append((str(rec.get("time", "")), float(rate)))
        for rec in _read_jsonl(root / PROBES_FILE):
            if rec.get("core_s_per_step") and isinstance(rec.get("config"), dict):
                mine = None if pooled else rec.get("cpu")
                for key in _rate_keys(rec["config"], rec.get("group_size")):
                    probes.setdefault(mine, {}).setdefault(key, []).append((str(rec.get("time", "")),
                                                                             float(rec["core_s_per_step"])))
    return by_cpu, probes


def cpu_measured(roots: str | os.PathLike | Iterable[str | os.PathLike], cpu: str) -> bool:
    """Whether ``roots`` hold a speed measured on ``cpu`` (a label, ``train.cpu_label``): an end line of a finished
    attempt long enough to count, or a rate probe."""
    by_cpu, probes = _rate_lines(roots)
    return bool(by_cpu.get(cpu) or probes.get(cpu))


def timed_cpus(roots: str | os.PathLike | Iterable[str | os.PathLike]) -> dict[str, int]:
    """The CPU labels (``train.cpu_label``) of the finished attempts timed under ``roots`` (end lines long enough to
    count, :func:`measured_rates`), each with how many, in the order first met; lines without a CPU are left out."""
    return _timed(_rate_lines(roots)[0])


def _timed(by_cpu: dict) -> dict[str, int]:
    """:func:`timed_cpus` from the end lines :func:`_rate_lines` read."""
    return {c: sum(len(v) for k, v in keys.items() if k.is_pooled) for c, keys in by_cpu.items() if c is not None}


def probe_rate(runs: Sequence[RunSpec], root: str | os.PathLike, steps: int = PROBE_STEPS) -> float:
    """Core-seconds per run-step of ``runs`` stacked in one process here, measured, and recorded in ``root``'s
    :data:`PROBES_FILE` under this CPU's label (``train.cpu_label``), where :func:`measured_rates` reads it for
    a CPU with no end lines of its own.

    The runs' configs train together for ``steps`` steps (their own, where fewer) in a scratch directory, on one
    torch thread, with evaluation episodes at their budget's density (the reduced budget's 10 every 5,000 steps:
    one episode per run in a 500-step probe), timed as a run's own ``wall_s``: from the group's first step to the
    end of its evaluation, the data's loading and the networks' making left out. Early policies end some episodes
    sooner than trained ones (hopper, walker2d), so the evaluations' share comes out a little short; a deadline's
    margin (:data:`UNTIL_MARGIN`) covers that. For a deadline on a CPU new to the records (session 31: every
    estimate from the other CPUs was 2x short there, and two stacks of 4 IQL runs were admitted that would have
    ended an hour and a half after the session)."""
    import tempfile

    import torch

    from znsac.results import atomic_write_text
    from znsac.train import cpu_label, train_many

    if not runs:
        raise ConfigError("runs: a rate probe needs at least one run")
    c0 = runs[0].config
    steps = max(1, min(steps, c0.steps))
    evals = -(-c0.steps // c0.eval_every) if c0.eval_every else 1  # a run evaluates at its last step too
    episodes = max(1, round(steps * c0.eval_episodes * evals / c0.steps))
    fields = {"steps": steps, "eval_every": 0, "eval_episodes": episodes, "final_evals": 1,
              "checkpoint_every": 0, "log_every": 0, "diagnostics_every": 0}
    configs = [Config.from_dict({**r.config.to_dict(), **fields}) for r in runs]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with tempfile.TemporaryDirectory(prefix="znsac-probe-") as tmp:
            records = train_many(configs, [Path(tmp) / f"run{k}" for k in range(len(runs))], progress=False)
    finally:
        torch.set_num_threads(threads)
    walls = [float((rec.done or {}).get("wall_s", 0.0)) for rec in records]
    if not all(w > 0 for w in walls) or any(rec.status != "done" for rec in records):
        raise RuntimeError(f"the probe of {runs[0].name} and {len(runs) - 1} more did not finish")
    rate = max(walls) / (steps * len(runs))  # one process, one core: core-s per run-step
    line = {"time": _now(), "cpu": cpu_label(), "config": c0.to_dict(), "group_size": len(runs), "steps": steps,
            "eval_episodes": episodes, "runs": [r.name for r in runs], "core_s_per_step": rate}
    path = Path(root) / PROBES_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    old = path.read_text() if path.exists() else ""
    atomic_write_text(path, old + json.dumps(line, sort_keys=True) + "\n")
    return rate


def _with_task_factors(rates: Mapping[tuple, float]) -> dict[RateKey, float]:
    """``rates`` with the keys of each task that an algorithm has no run on filled in: its rate over the tasks
    (each class's, and pooled) times the task's factor, the median over the algorithms measured on it of their
    rate there over their pooled rate. ZNSAC-BC's first ant runs are so estimated at ant's cost, about 1.6x
    its pooled median, rather than at the cheaper tasks' (a stack admitted at the pooled rate would have
    ended after the session). A key measured is kept; a task no algorithm has a factor for adds nothing."""
    import statistics

    rates = {RateKey(*k): v for k, v in rates.items()}
    pooled = {k: v for k, v in rates.items() if k.is_pooled}
    factors: dict[str, list[float]] = {}
    for k, v in rates.items():
        if k.stack_class is None and k.task is not None and pooled.get(k.pooled):
            factors.setdefault(k.task, []).append(v / pooled[k.pooled])
    out = dict(rates)
    for k, v in rates.items():
        if k.task is None:
            for task, f in factors.items():
                if k.pooled._replace(task=task) not in rates:  # no run of this algorithm on the task
                    out.setdefault(k._replace(task=task), v * statistics.median(f))
    return out


def core_s_per_step(config: Config | dict, rates: Mapping[tuple, float] | None = None,
                    group_size: int | None = None) -> tuple[float, str]:
    """Core-seconds per step of a run like ``config``: measured (``rates``) or the default; and which. The
    measured rate is that of the most specific key ``rates`` has (``_rate_keys``): the run's class (single or
    stacked, with ``group_size``, the runs in its process) and its task, its task, its class, else the pooled one."""
    c = config.to_dict() if isinstance(config, Config) else config
    for key in _rate_keys(c, group_size) if rates else ():
        if key in rates:
            return rates[key], "measured"
    paper_size = c["hidden"] == 256 and c["depth"] == 2
    if paper_size and c["algo"] in DEFAULT_CORE_S_PER_STEP:
        return DEFAULT_CORE_S_PER_STEP[c["algo"]], "default"
    return DEFAULT_CORE_S_PER_STEP.get(c["algo"], _FALLBACK_CORE_S_PER_STEP), "default"


def grid_table(budgets: Sequence[str] = tuple(BUDGETS), rates: Mapping[tuple, float] | None = None,
               results: str | os.PathLike = "runs/sweeps", by_algo: bool = False):
    """Every grid at every budget: runs, steps per run and the CPU-hours (core-hours) they take at
    the measured (``rates``), else default speed; one row per algorithm too with ``by_algo``. A
    DataFrame, for ``znsac sweep --list`` and the book."""
    import pandas as pd

    rows = []
    for gname, g in GRIDS.items():
        for bname in budgets:
            runs = expand(gname, bname, results)
            for algo in (run_algos(g) if by_algo else (None,)):
                mine = [r for r in runs if algo is None or r.config.algo == algo]
                secs = sum(core_s_per_step(r.config, rates)[0] * r.config.steps for r in mine)
                row = {"grid": gname, "budget": bname}
                if by_algo:
                    row["algo"] = algo
                row.update({"runs": len(mine), "steps per run": BUDGETS[bname].steps,
                            "seeds": len(BUDGETS[bname].seeds), "CPU-hours": secs / 3600})
                rows.append(row)
    return pd.DataFrame(rows)


# --------------------------------------------------------------------------- run directories


def read_attempts(run_dir: str | os.PathLike) -> list[dict]:
    """The lines of a run's attempt log (a torn last line, from a kill mid-write, is ignored)."""
    return _read_jsonl(Path(run_dir) / ATTEMPTS_FILE)


def _read_jsonl(path: Path) -> list[dict]:
    """A file's JSON lines, none where it does not exist (a torn last line is ignored)."""
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        with contextlib.suppress(ValueError):
            out.append(json.loads(line))
    return out


def _append_attempt(run_dir: Path, record: dict) -> None:
    """Append one JSON line (one ``write`` on an O_APPEND file, then fsync)."""
    line = (json.dumps(record, sort_keys=True, default=str) + "\n").encode()
    fd = os.open(run_dir / ATTEMPTS_FILE, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        os.write(fd, line)
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_error(run_dir: Path, attempt: int, error: str, tb: str = "") -> None:
    from znsac.results import atomic_write_json

    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(run_dir / ERROR_FILE, {"attempt": attempt, "error": error, "traceback": tb,
                                             "time": _now(), "host": socket.gethostname()})


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


def _try_lock(run_dir: Path, shared: bool = False, tries: int = 5):
    """An open file holding ``flock`` on the run's lock file, or None if another process holds it."""
    from znsac.results import try_lock

    return try_lock(run_dir / LOCK_FILE, shared=shared, tries=tries)


def is_running(run_dir: str | os.PathLike) -> bool:
    """Whether a process holds the run's lock now."""
    run_dir = Path(run_dir)
    if not (run_dir / LOCK_FILE).exists():
        return False
    f = _try_lock(run_dir, shared=True, tries=1)
    if f is None:
        return True
    f.close()
    return False


def checkpoint_step(run_dir: str | os.PathLike) -> int:
    """The step of a run's checkpoint (0 without one, or if it cannot be read)."""
    from znsac.results import CHECKPOINT_FILE

    path = Path(run_dir) / CHECKPOINT_FILE
    if not path.exists():
        return 0
    import torch

    try:
        return int(torch.load(path, map_location="cpu", weights_only=False)["step"])
    except Exception:  # noqa: BLE001 -- train_many reports the broken file when it gets there
        return 0


def is_finished(run_dir: str | os.PathLike) -> bool:
    from znsac.results import DONE_FILE

    return (Path(run_dir) / DONE_FILE).exists()


def same_run_elsewhere(run_dir: str | os.PathLike, config: Config | dict) -> Path | None:
    """A finished run of the same config in another grid of the same budget
    (``<results>/<other grid>/<budget>/<same name>``), or None. The grids share runs (the ablation's
    TD3-BC at rho 2.5 is Table 1's TD3-BC): such a run is trained once and read from where it is.

    In a bf16 twin grid (``<grid>_bf16``, :data:`BF16_TWINS`) the finished fp32 run of the same config
    counts too: where the fp32 run exists it stands (the book reads it, not a bf16 twin), so the
    twin is never trained."""
    from znsac import results

    run_dir = Path(run_dir)
    want = results.run_identity(config.to_dict() if isinstance(config, Config) else config)
    budget, grid_root = run_dir.parent.name, run_dir.parent.parent
    wants = [want]
    if grid_root.name in BF16_TWIN_GRIDS and want.get("precision") == "bf16":
        wants.append(want | {"precision": "fp32"})
    for other in sorted(grid_root.parent.glob(f"*/{budget}/{run_dir.name}")):
        if other.parent.parent == grid_root or not is_finished(other):
            continue
        with contextlib.suppress(OSError, ValueError, KeyError, ConfigError):
            stored = json.loads((other / results.CONFIG_FILE).read_text())["config"]
            if results.run_identity(stored) in wants:
                return other
    return None


def finished_on_other_arrays(run_dir: str | os.PathLike, entries: Mapping[str, Any]) -> bool:
    """Whether the run record in ``run_dir`` trained on other arrays than the manifest ``entries``
    (``generate.manifest_datasets``) hold for its dataset (``generate.other_arrays``): another draw of the entry's
    recipe, or another recipe under the name (a dataset re-made in the portable arithmetic leaves its old runs
    so). False for a record that cannot be read, a dataset the manifest lacks, or a record without an array hash."""
    from znsac import generate, results

    try:
        stored = json.loads((Path(run_dir) / results.CONFIG_FILE).read_text())
        return generate.other_arrays(*generate.run_dataset(stored["config"], stored.get("meta", {}), entries))
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return False


# --------------------------------------------------------------------------- groups


@dataclass
class Group:
    """Runs trained together in one process (one task, configs equal but for STACKABLE_FIELDS)."""

    runs: list[RunSpec]
    attempt: int = 1
    memory_bytes: int = 0

    def payload(self, backend: str) -> dict:
        return {"runs": [{"name": r.name, "out": str(r.out), "config": r.config.to_dict()} for r in self.runs],
                "attempt": self.attempt, "backend": backend}


def group_runs(runs: Sequence[RunSpec], group_size: int = GROUP_SIZE, workers: int = 1,
               start_steps: dict[str, int] | None = None) -> list[Group]:
    """Stack the runs that can train together, ``group_size`` at most per group, sizes balanced.

    Runs share a group when they have one task, the same config apart from
    ``train.STACKABLE_FIELDS`` and ``train.RUNTIME_FIELDS``, and resume from the same step
    (``start_steps``, by run name; default 0). When there are fewer groups than ``workers``, the
    largest groups are split so that every worker has one.
    """
    from znsac.train import RUNTIME_FIELDS, STACKABLE_FIELDS

    if group_size < 1:
        raise ConfigError(f"group_size: must be >= 1, got {group_size}")
    start_steps = start_steps or {}
    buckets: dict[tuple, list[RunSpec]] = {}
    for r in runs:
        rest = tuple(sorted((k, repr(v)) for k, v in r.config.to_dict().items()
                            if k not in STACKABLE_FIELDS and k not in RUNTIME_FIELDS))
        buckets.setdefault((r.task, start_steps.get(r.name, 0), rest), []).append(r)
    chunks: list[list[RunSpec]] = []
    for members in buckets.values():
        n = math.ceil(len(members) / group_size)
        size, extra = divmod(len(members), n)
        i = 0
        for j in range(n):
            k = size + (1 if j < extra else 0)
            chunks.append(members[i:i + k])
            i += k
    while len(chunks) < workers:
        big = max(range(len(chunks)), key=lambda j: len(chunks[j]), default=None)
        if big is None or len(chunks[big]) < 2:
            break
        members = chunks.pop(big)
        half = (len(members) + 1) // 2
        chunks[big:big] = [members[:half], members[half:]]
    return [Group(c) for c in chunks]


#: Memory a training process needs on top of its datasets (torch, MuJoCo, Python) and per run.
BASE_MEMORY = 1 << 30
RUN_MEMORY = 64 << 20
#: Per dataset when its file is not at hand: about a 1M-sample file's tensors.
DEFAULT_DATASET_MEMORY = 768 << 20


def group_memory_bytes(group: Group, dataset_files: dict[str, Path] | None = None) -> int:
    """The memory a group's process declares to Ray: a base, 3x each distinct dataset file's size
    (the file's arrays and the transitions' tensors, states and next states), and a share per run."""
    total = BASE_MEMORY + RUN_MEMORY * len(group.runs)
    for ds in {r.config.dataset for r in group.runs}:
        path = (dataset_files or {}).get(ds)
        total += 3 * path.stat().st_size if path is not None and path.exists() else DEFAULT_DATASET_MEMORY
    return int(total)


# --------------------------------------------------------------------------- one group, in a worker


def run_group(payload: dict) -> list[dict]:
    """Train one group in this process (what a local worker or a Ray task runs). Never raises for a
    run's failure: returns one outcome per run (``name``, ``status``: done, diverged, skipped (done
    before), busy (another process holds it), failed; ``error``)."""
    from znsac import results
    from znsac.train import cpu_label, train_many

    runs = payload["runs"]
    attempt = int(payload.get("attempt", 1))
    outcomes: dict[str, dict] = {}
    locks, todo = [], []
    try:
        for r in runs:
            out = Path(r["out"])
            lock = _try_lock(out)
            if lock is None:
                outcomes[r["name"]] = {"name": r["name"], "status": "busy",
                                       "error": "another process is training this run"}
                continue
            if is_finished(out):  # finished between the driver's look and this lock
                lock.close()
                outcomes[r["name"]] = {"name": r["name"], "status": "skipped"}
                continue
            locks.append(lock)
            todo.append(r)
        if not todo:
            return [outcomes[r["name"]] for r in runs]
        attempt_id = uuid.uuid4().hex[:12]
        from_steps = {r["name"]: checkpoint_step(r["out"]) for r in todo}
        host, pid, machine = socket.gethostname(), os.getpid(), cpu_label()
        for r in todo:
            _append_attempt(Path(r["out"]), {
                "event": "start", "id": attempt_id, "attempt": attempt, "time": _now(), "host": host, "pid": pid,
                "backend": payload.get("backend"), "from_step": from_steps[r["name"]],
                "group": [x["name"] for x in todo],
                # a preload changes the numbers (study/mkl_intel_cpu.c: MKL's Intel kernels on an AMD CPU)
                **({"ld_preload": os.environ["LD_PRELOAD"]} if os.environ.get("LD_PRELOAD") else {})})
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            records = train_many([Config.from_dict(r["config"]) for r in todo], [Path(r["out"]) for r in todo],
                                 progress=False)
        except Exception as err:  # noqa: BLE001 -- reported per run, retried by the driver
            msg, tb = f"{type(err).__name__}: {err}", traceback.format_exc()
            for r in todo:
                _write_error(Path(r["out"]), attempt, msg, tb)
                _append_attempt(Path(r["out"]), {"event": "end", "id": attempt_id, "time": _now(),
                                                 "status": "failed", "error": msg})
                outcomes[r["name"]] = {"name": r["name"], "status": "failed", "error": msg}
            return [outcomes[r["name"]] for r in runs]
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        trained = {r["name"]: max(int((rec.done or {}).get("steps", 0)) - from_steps[r["name"]], 0)
                   for r, rec in zip(todo, records)}
        rate = wall / max(sum(trained.values()), 1)  # one core per process: core-s per run-step
        cpu_rate = cpu / max(sum(trained.values()), 1)
        for r, rec in zip(todo, records):
            out = Path(r["out"])
            status = rec.status if rec.status in ("done", "diverged") else "failed"
            end = {"event": "end", "id": attempt_id, "time": _now(), "status": status, "cpu": machine,
                   "steps": int((rec.done or {}).get("steps", 0)), "from_step": from_steps[r["name"]],
                   "steps_trained": trained[r["name"]], "wall_s": round(wall, 3), "group_size": len(todo),
                   "core_s_per_step": rate, "cpu_s_per_step": cpu_rate, "score": rec.score}
            if status == "failed":
                end["error"] = f"training ended without {results.DONE_FILE}"
                _write_error(out, attempt, end["error"])
            elif (out / ERROR_FILE).exists():
                (out / ERROR_FILE).unlink()
            _append_attempt(out, end)
            outcomes[r["name"]] = {"name": r["name"], "status": status, "error": end.get("error"),
                                   "score": rec.score}
        return [outcomes[r["name"]] for r in runs]
    finally:
        for lock in locks:
            lock.close()


def _worker_main(conn) -> None:
    """A local worker process: dies with its parent, one torch thread, trains the groups it is sent
    until it is sent None (one process for many groups: torch's imports cost seconds)."""
    import signal

    die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the driver's: it stops the workers
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    while True:
        try:
            payload = conn.recv()
        except EOFError:
            return
        if payload is None:
            break
        conn.send(run_group(payload))
    # Every record is written and synced, the results sent: skip the interpreter's teardown, which
    # took seconds per worker (torch, MuJoCo).
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def die_with_parent() -> None:
    """Linux: SIGKILL this process when the process that started it dies (a killed sweep leaves no
    worker behind to race its successor)."""
    import ctypes
    import signal

    with contextlib.suppress(Exception):
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        if os.getppid() == 1:  # the parent died before prctl
            os._exit(1)


def _process_gone(pid: int) -> bool:
    """True when process ``pid`` no longer runs here (gone, or a zombie waiting to be reaped)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except (OSError, IndexError):
        return True


_WATCHED: set[int] = set()


def _watch_driver(driver: dict, every: float = 0.1) -> None:
    """A Ray worker on the driver's own machine: exit at once when the driver dies.

    Ray stops a dead driver's tasks on its own, but only once it notices, and a short run can finish
    (and delete its checkpoint) in that time; a killed sweep should stop where it was, like the local
    backend's workers (``die_with_parent``). Workers on other machines rely on Ray alone.
    """
    import threading

    if driver.get("host") != socket.gethostname() or not os.path.isdir("/proc") or driver["pid"] in _WATCHED:
        return
    _WATCHED.add(driver["pid"])  # a Ray worker process runs many tasks: one watcher each driver

    def watch() -> None:
        while not _process_gone(driver["pid"]):
            time.sleep(every)
        os._exit(1)

    threading.Thread(target=watch, name="znsac-driver-watch", daemon=True).start()


def _ray_run_group(payload: dict) -> list[dict]:
    import torch

    torch.set_num_threads(1)
    if payload.get("driver"):
        _watch_driver(payload["driver"])
    return run_group(payload)


# --------------------------------------------------------------------------- backends


class _LocalBackend:
    """``workers`` worker processes (spawned, each one torch thread), one group at a time each."""

    name = "local"

    def __init__(self, workers: int):
        import multiprocessing as mp

        self.ctx = mp.get_context("spawn")
        self.workers = max(1, workers)
        self.queue: deque[Group] = deque()
        self.idle: list[tuple] = []          # (process, connection)
        self.busy: dict[Any, tuple] = {}     # process sentinel -> (process, connection, group)
        #: ``admit(group) -> (runs to start now, runs left)``, asked when a worker is free (a deadline)
        self.admit: Callable[[Group], tuple[Group | None, Group | None]] | None = None
        self.deferred: list[Group] = []      # groups that admit left with nothing to start

    def submit(self, group: Group) -> None:
        self.queue.append(group)

    def pending(self) -> int:
        self._fill()
        return len(self.queue) + len(self.busy)

    def _start_worker(self) -> tuple:
        parent, child = self.ctx.Pipe(duplex=True)
        proc = self.ctx.Process(target=_worker_main, args=(child,), name="znsac-sweep-worker")
        proc.start()
        child.close()
        return proc, parent

    def _fill(self) -> None:
        while self.queue and len(self.busy) < self.workers:
            group = self.queue.popleft()
            if self.admit is not None:
                group, rest = self.admit(group)
                if rest is not None:
                    # the next free worker measures the rest against the time then left
                    (self.queue.appendleft if group is not None else self.deferred.append)(rest)
                if group is None:
                    continue
            proc, conn = self.idle.pop() if self.idle else self._start_worker()
            conn.send(group.payload(self.name))
            self.busy[proc.sentinel] = (proc, conn, group)

    def wait(self) -> tuple[Group, list[dict] | None, str | None]:
        from multiprocessing.connection import wait

        self._fill()
        conns = {entry[1]: sentinel for sentinel, entry in self.busy.items()}
        ready = wait(list(conns) + list(self.busy))
        for obj in ready:  # a result, if there is one, before a death
            if obj in conns:
                proc, conn, group = self.busy.pop(conns[obj])
                try:
                    result = conn.recv()
                except (EOFError, OSError):
                    result = None
                if result is not None:
                    self.idle.append((proc, conn))
                    return group, result, None
                self.busy[proc.sentinel] = (proc, conn, group)
        sentinel = next(obj for obj in ready if obj in self.busy)
        proc, conn, group = self.busy.pop(sentinel)
        proc.join()
        conn.close()
        code = proc.exitcode
        why = f"killed by signal {-code}" if code is not None and code < 0 else f"exit status {code}"
        return group, None, f"worker process died ({why}) before reporting"

    def close(self) -> None:
        for proc, conn in self.idle:
            with contextlib.suppress(OSError):
                conn.send(None)
        for proc, conn in self.idle:
            proc.join(timeout=10)
            conn.close()
        for proc, conn, _ in self.busy.values():
            if proc.is_alive():
                proc.kill()
            proc.join()
            conn.close()
        for proc, _ in self.idle:
            if proc.is_alive():
                proc.kill()
        self.idle.clear()
        self.busy.clear()


class _RayBackend:
    """Every group as a Ray task declaring 1 CPU and its memory; Ray schedules and packs them."""

    name = "ray"

    def __init__(self, address: str | None, workers: int, log: Callable[[str], None]):
        import ray

        self.ray = ray
        self.started = False
        if not ray.is_initialized():
            address = address or os.environ.get("RAY_ADDRESS") or None
            if address:
                ray.init(address=address)
            else:  # "local": a new instance, even if a `ray start` cluster runs on this machine
                ray.init(address="local", num_cpus=workers, include_dashboard=False,
                         object_store_memory=256 << 20)
            self.started = True
        res = ray.cluster_resources()
        log(f"znsac sweep: Ray cluster with {res.get('CPU', 0):g} CPUs, "
            f"{res.get('memory', 0) / 2**30:.1f} GiB for tasks")
        self.task = ray.remote(_ray_run_group)
        self.driver = {"pid": os.getpid(), "host": socket.gethostname()}
        self.refs: dict[Any, Group] = {}

    def submit(self, group: Group) -> None:
        ref = self.task.options(num_cpus=1, memory=group.memory_bytes, max_retries=0,
                                name=f"znsac:{group.runs[0].name}+{len(group.runs) - 1}").remote({**group.payload(self.name), "driver": self.driver})
        self.refs[ref] = group

    def pending(self) -> int:
        return len(self.refs)

    def wait(self) -> tuple[Group, list[dict] | None, str | None]:
        ready, _ = self.ray.wait(list(self.refs), num_returns=1)
        group = self.refs.pop(ready[0])
        try:
            return group, self.ray.get(ready[0]), None
        except Exception as err:  # noqa: BLE001 -- a crashed worker, an out-of-memory kill, ...
            return group, None, f"Ray task failed: {type(err).__name__}: {str(err).strip().splitlines()[0]}"

    def close(self) -> None:
        for ref in list(self.refs):
            with contextlib.suppress(Exception):
                self.ray.cancel(ref, force=True)
        self.refs.clear()
        if self.started:
            self.ray.shutdown()


# --------------------------------------------------------------------------- the driver


@dataclass
class SweepReport:
    """What one sweep invocation did."""

    total: int
    skipped: list[str] = field(default_factory=list)   # finished before this invocation
    elsewhere: dict[str, str] = field(default_factory=dict)  # of those, the ones finished in another grid: where
    other_arrays: list[str] = field(default_factory=list)  # of those, the ones on other arrays than the manifest's
    done: list[str] = field(default_factory=list)
    diverged: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    busy: list[str] = field(default_factory=list)
    deferred: list[str] = field(default_factory=list)  # not started: they would end after ``until``
    wall_s: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.failed and not self.busy


def write_manifest(runs: Sequence[RunSpec], grid: str, budget: str) -> None:
    """Record the runs asked for in each ``<results>/<grid>/<budget>/sweep.json`` (merged with earlier ones)."""
    from znsac.results import atomic_write_json

    by_dir: dict[Path, list[RunSpec]] = {}
    for r in runs:
        by_dir.setdefault(r.out.parent, []).append(r)
    for root, members in by_dir.items():
        root.mkdir(parents=True, exist_ok=True)
        path = root / MANIFEST_FILE
        old = json.loads(path.read_text()).get("runs", {}) if path.exists() else {}
        new = {**old, **{r.name: {"dataset": r.dataset, "config": r.config.to_dict()} for r in members}}
        if new != old or not path.exists():
            atomic_write_json(path, {"grid": grid, "budget": budget, "runs": new})


def run_sweep(runs: Sequence[RunSpec], *, backend: str = "local", workers: int | None = None,
              address: str | None = None, group_size: int = GROUP_SIZE, grid: str = "custom",
              budget: str = "custom", until: float | None = None, rates: Mapping[tuple, float] | None = None,
              log: Callable[[str], None] = print) -> SweepReport:
    """Train every unfinished run of ``runs``; finished runs are skipped, killed ones resume.

    Args:
      backend: ``local`` (processes on this machine) or ``ray``.
      workers: processes at a time (local), CPUs of the local Ray instance; default all cores.
      address: a Ray cluster's address (``auto``, ``ray://host:10001``); None starts a local instance.
      group_size: most runs stacked in one process (1: one run per process).
      until: a deadline, epoch seconds (:func:`parse_until`; local backend): only what is expected to
        finish before it starts, the rest is ``deferred`` (see the module docstring).
      rates: core-seconds per run-step for ``until``'s estimates (:func:`measured_rates`), by default
        those measured under the runs' results roots.
    Returns:
      A SweepReport; failures are in it (and in each run's sweep_error.json), never raised.
    """
    from znsac import generate
    from znsac.data import find_dataset
    from znsac.train import resolve_dataset

    if backend not in ("local", "ray"):
        raise ConfigError(f"backend: must be local or ray, got {backend!r}")
    if address and backend != "ray":
        raise ConfigError("address: only the ray backend joins a cluster")
    if until is not None and backend != "local":
        raise ConfigError("until: only the local backend starts groups one at a time (a deadline needs that)")
    workers = workers or os.cpu_count() or 1
    t0 = time.perf_counter()
    report = SweepReport(total=len(runs))
    write_manifest(runs, grid, budget)
    todo, shared = [], 0
    for r in runs:
        if is_finished(r.out):
            report.skipped.append(r.name)
        elif not r.out.exists() and (other := same_run_elsewhere(r.out, r.config)) is not None:
            report.skipped.append(r.name)
            report.elsewhere[r.name] = str(other)
            shared += 1
        elif is_running(r.out):  # another sweep trains it now: left out of the stacks made here
            report.busy.append(r.name)
        else:
            todo.append(r)
    log(f"znsac sweep: {len(runs)} runs, {len(report.skipped)} finished before"
        + (f" ({shared} of them in another grid)" if shared else "")
        + (f", {len(report.busy)} held by another process (left to it)" if report.busy else "")
        + f", {len(todo)} to train ({backend} backend)")
    entries = generate.manifest_datasets(generate.DEFAULT_MANIFEST) if report.skipped else {}
    skipped = set(report.skipped)
    found = {r.name: Path(report.elsewhere.get(r.name, r.out)) for r in runs if r.name in skipped}
    report.other_arrays = [name for name, d in found.items() if finished_on_other_arrays(d, entries)]
    if report.other_arrays:
        log(f"znsac sweep: {len(report.other_arrays)} of the finished runs trained on other arrays than "
            f"data/manifest.json holds for their dataset (first: {found[report.other_arrays[0]]}); they count as "
            "finished and are not trained again (where the manifest's dataset was re-made in another recipe, "
            "study/run.sh supersede moves them out of the way, and the sweep then trains them on it)")
    if not todo:
        report.wall_s = time.perf_counter() - t0
        return report

    # Datasets: found, or made (ours, by name) once, here, before any worker needs them. A file
    # path (--data-dir) must exist: it is never made somewhere else.
    files: dict[str, Path] = {}
    bad: dict[str, str] = {}
    for ds in dict.fromkeys(r.config.dataset for r in todo):
        try:
            files[ds] = find_dataset(ds) if len(Path(ds).parts) > 1 else resolve_dataset(ds)
        except Exception as err:  # noqa: BLE001 -- the runs on it fail, the rest go on
            bad[ds] = f"{type(err).__name__}: {err}"
    for r in [r for r in todo if r.config.dataset in bad]:
        report.failed[r.name] = bad[r.config.dataset]
        _write_error(r.out, 1, bad[r.config.dataset])
        log(f"znsac sweep: FAILED {r.name}: {bad[r.config.dataset]}")
    todo = [r for r in todo if r.config.dataset not in bad]
    if not todo:
        report.wall_s = time.perf_counter() - t0
        return report

    starts = {r.name: checkpoint_step(r.out) for r in todo}
    groups = group_runs(todo, group_size, workers, starts)
    for g in groups:
        g.memory_bytes = group_memory_bytes(g, files)
    by_name = {r.name: r for r in todo}
    resumed = sum(1 for s in starts.values() if s > 0)
    log(f"znsac sweep: {len(groups)} processes of up to {max(len(g.runs) for g in groups)} stacked runs"
        + (f"; {resumed} runs resume from a checkpoint" if resumed else ""))

    engine = _LocalBackend(workers) if backend == "local" else _RayBackend(address, workers, log)

    def left_to_other(name: str) -> None:  # a run another process holds: reported busy, never trained here
        report.busy.append(name)
        log(f"znsac sweep: {name}: held by another process; left to it")

    if until is not None:
        fixed_rates = rates
        checked: list[str] = []  # this CPU, once its records were looked at (and it was probed where it needed)

        def admit(group: Group) -> tuple[Group | None, Group | None]:
            # the runs another sweep took since this one began are left to it, so that they do not leave
            # this stack's other runs to start alone after them
            held = [r for r in group.runs if is_running(r.out)]
            for r in held:
                left_to_other(r.name)
            if held:
                group = Group([r for r in group.runs if r not in held], attempt=group.attempt)
                if not group.runs:
                    return None, None
            # measured again at every start: a group that ended in this sweep (the first on a CPU new to
            # the records, say) sets the speed of the next
            if fixed_rates is None:
                from znsac.train import cpu_label

                here, roots = cpu_label(), {r.out.parents[2] for r in todo}
                if not checked and not checked.append(here) and not cpu_measured(roots, here):
                    # no speed of its own: measured, not guessed (once a sweep, whatever comes of it)
                    log(f"znsac sweep: no speed measured on this CPU ({here}) in the records: a probe of the "
                        f"stack of {len(group.runs)}, {min(PROBE_STEPS, group.runs[0].config.steps)} steps")
                    try:
                        rate = probe_rate(group.runs, group.runs[0].out.parents[2])
                        log(f"znsac sweep: the probe: {rate * 1000:.1f} ms per run-step")
                    except Exception as err:  # noqa: BLE001 -- the estimate falls back on the other CPUs'
                        log(f"znsac sweep: the probe failed ({type(err).__name__}: {err}); the other CPUs' "
                            "speeds decide")
                rates = measured_rates(roots, cpu=here)
            else:
                rates = fixed_rates

            def run_s(r: RunSpec, size: int) -> float:  # in a stack of ``size``
                return core_s_per_step(r.config, rates, size)[0] * max(0, r.config.steps - starts[r.name])

            left, n = until - time.time(), len(group.runs)
            m = runs_that_fit(lambda k: [run_s(r, k) for r in group.runs[:k]], n, left)
            if m < n:
                log(f"znsac sweep: {n - m} of a stack of {n} would end after --until "
                    f"(about {sum(run_s(r, n) for r in group.runs) / 60:.0f} min for the stack, {max(left, 0) / 60:.0f} "
                    f"min left)" + (f"; starting {m}" if m else ""))
            start = Group(group.runs[:m], attempt=group.attempt) if m else None
            rest = Group(group.runs[m:], attempt=group.attempt) if m < len(group.runs) else None
            for g in (start, rest):
                if g is not None:
                    g.memory_bytes = group_memory_bytes(g, files)
            return start, rest

        engine.admit = admit
    finished = 0
    try:
        for g in groups:
            engine.submit(g)
        while engine.pending():
            group, outcomes, crash = engine.wait()
            if outcomes is None:  # the whole process died: nobody wrote the runs' errors
                outcomes = []
                for r in group.runs:
                    if is_finished(r.out):
                        outcomes.append({"name": r.name, "status": "done"})
                        continue
                    _write_error(r.out, group.attempt, crash)
                    with contextlib.suppress(OSError):
                        _append_attempt(r.out, {"event": "end", "id": None, "time": _now(), "status": "failed",
                                                "error": crash, "attempt": group.attempt})
                    outcomes.append({"name": r.name, "status": "failed", "error": crash})
            for o in outcomes:
                name, status = o["name"], o["status"]
                if status in ("done", "skipped"):
                    report.done.append(name)
                elif status == "diverged":
                    report.diverged.append(name)
                elif status == "busy":
                    left_to_other(name)
                    continue
                elif group.attempt < TRIES:
                    log(f"znsac sweep: FAILED {name} (try {group.attempt} of {TRIES}): {o['error']}; retrying alone")
                    engine.submit(Group([by_name[name]], attempt=group.attempt + 1,
                                        memory_bytes=group_memory_bytes(Group([by_name[name]]), files)))
                    continue
                else:
                    report.failed[name] = o["error"]
                    log(f"znsac sweep: FAILED {name} (try {group.attempt} of {TRIES}): {o['error']}")
                    continue
                finished += 1
                score = o.get("score")
                log(f"znsac sweep: [{finished}/{len(todo)}] {name}: {status}"
                    + (f", score {score:.1f}" if isinstance(score, float) and math.isfinite(score) else ""))
    finally:
        engine.close()
    report.deferred = [r.name for g in getattr(engine, "deferred", []) for r in g.runs]
    if report.deferred:
        log(f"znsac sweep: {len(report.deferred)} runs deferred: they would end after --until")
    report.wall_s = time.perf_counter() - t0
    return report


# --------------------------------------------------------------------------- status


@dataclass
class RunState:
    name: str
    algo: str
    state: str                 # done | diverged | running | failed | incomplete | not started
    step: int                  # steps done (the checkpoint's for an unfinished run)
    steps: int
    error: str | None = None


@dataclass
class GridStatus:
    grid: str
    budget: str
    path: Path
    runs: list[RunState]
    cpu_hours_left: float
    rate_source: str           # measured | default | measured+default

    def counts(self) -> dict[str, int]:
        out = {s: 0 for s in ("done", "diverged", "running", "failed", "incomplete", "not started")}
        for r in self.runs:
            out[r.state] += 1
        return out


def run_state(run_dir: Path) -> tuple[str, int, str | None]:
    """(state, step, error) of one run directory."""
    from znsac import results

    if is_finished(run_dir):
        done = json.loads((run_dir / results.DONE_FILE).read_text())
        return ("diverged" if done.get("status") == "diverged" else "done"), int(done.get("steps", 0)), None
    step = checkpoint_step(run_dir)
    if is_running(run_dir):
        return "running", step, None
    if (run_dir / ERROR_FILE).exists():
        with contextlib.suppress(OSError, ValueError):
            return "failed", step, json.loads((run_dir / ERROR_FILE).read_text()).get("error")
        return "failed", step, "(unreadable error file)"
    if step > 0 or read_attempts(run_dir):
        return "incomplete", step, None
    return "not started", 0, None


def sweep_status(results: str | os.PathLike) -> list[GridStatus]:
    """Where every sweep under ``results`` stands (one entry per ``<grid>/<budget>`` directory)."""
    root = Path(results).expanduser()
    rates = measured_rates(root)
    out = []
    for manifest in sorted(root.rglob(MANIFEST_FILE)):
        m = json.loads(manifest.read_text())
        states, secs, sources = [], 0.0, set()
        for name, entry in sorted(m["runs"].items()):
            cfg = entry["config"]
            state, step, error = run_state(manifest.parent / name)
            if state == "not started" and (other := same_run_elsewhere(manifest.parent / name, cfg)) is not None:
                state, step = run_state(other)[:2]
            states.append(RunState(name, cfg["algo"], state, step, int(cfg["steps"]), error))
            if state not in ("done", "diverged"):
                rate, source = core_s_per_step(cfg, rates)
                secs += rate * max(int(cfg["steps"]) - step, 0)
                sources.add(source)
        out.append(GridStatus(m.get("grid", manifest.parent.parent.name), m.get("budget", manifest.parent.name),
                              manifest.parent, states, secs / 3600, "+".join(sorted(sources)) or "-"))
    return out


def format_status(statuses: Sequence[GridStatus]) -> str:
    """The text of ``znsac sweep status``."""
    if not statuses:
        return "no sweeps found"
    lines = []
    head = f"{'grid':<10} {'budget':<8} {'runs':>5} {'done':>5} {'diverged':>8} {'running':>7} {'failed':>6} " \
           f"{'incomplete':>10} {'not started':>11} {'CPU-h left':>10}"
    lines.append(head)
    for s in statuses:
        c = s.counts()
        lines.append(f"{s.grid:<10} {s.budget:<8} {len(s.runs):>5} {c['done']:>5} {c['diverged']:>8} "
                     f"{c['running']:>7} {c['failed']:>6} {c['incomplete']:>10} {c['not started']:>11} "
                     f"{s.cpu_hours_left:>10.2f}")
    for s in statuses:
        for r in s.runs:
            if r.state == "failed":
                lines.append(f"  failed: {s.grid}/{s.budget}/{r.name} at step {r.step}: {r.error}")
    sources = {s.rate_source for s in statuses}
    lines.append("CPU-hours left: core-hours to finish at " + (
        "the speed measured in these results" if sources <= {"measured", "-"} else
        "the measured speed where these results have one, else the default of znsac.sweep.DEFAULT_CORE_S_PER_STEP"))
    return "\n".join(lines)


def format_grids(results: str | os.PathLike = "runs/sweeps") -> str:
    """The text of ``znsac sweep --list``: each grid, its axes, and its size at every budget."""
    rates = measured_rates(results)
    table = grid_table(rates=rates, results=results)
    lines = []
    for gname, g in GRIDS.items():
        lines.append(f"{gname}: {g.description}")
        lines.append(f"  algorithms: {', '.join(g.algos)}")
        lines.append(f"  datasets:   {', '.join(g.datasets)}")
        if g.q_normalizations != (None,):
            lines.append(f"  Q normalisation: {', '.join(str(q) for q in g.q_normalizations)}")
        if g.rhos != (None,):
            lines.append(f"  rho: {', '.join(f'{r:g}' for r in g.rhos)}")
        if g.fixed:
            lines.append(f"  fixed: {', '.join(f'{k}={v}' for k, v in g.fixed)}")
        for _, row in table[table["grid"] == gname].iterrows():
            lines.append(f"  --budget {row['budget']:<8} {row['runs']:>4} runs x {row['steps per run']:>9,} steps "
                         f"({row['seeds']} seeds): {row['CPU-hours']:,.1f} CPU-hours")
    lines.append("budgets:")
    for b in BUDGETS.values():
        lines.append(f"  {b.name:<8} {b.description}")
    lines.append("CPU-hours: core-hours at the speed measured under --results, else znsac.sweep.DEFAULT_CORE_S_PER_STEP")
    return "\n".join(lines)
