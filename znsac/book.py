"""What the notebooks and the book share: where the runs come from, the paper's Table 1, plots.

Every notebook asks for the runs it needs with :func:`get_runs` and one of three answers comes back:

- ``study``: finished run records under ``results_dir`` (default ``data/results``, the committed
  study), read as they are; nothing is trained. This is what the book shows once they exist.
- ``smoke``: when ``results_dir`` holds none of the runs asked for, the same runs at a tiny scale
  (:data:`SMOKE_PRESETS`) on a small dataset of uniform-random Hopper-v5 actions that the build
  makes itself, under ``_build/smoke/<preset>/``. Every page that shows them says so in a banner:
  "smoke run, not study results".
- ``trained``: when a notebook is given an explicit ``steps`` budget (papermill ``-p steps 2000``),
  runs of exactly that protocol are looked up in ``results_dir`` and ``runs_dir`` and the missing
  ones are trained into ``runs_dir`` (default ``runs/notebooks``, ignored by git).

``train_many`` skips finished runs, so asking twice for the same runs trains them once.

Relative paths are relative to the repository root, whatever the notebook's working directory
(papermill runs a kernel in the caller's directory, Jupyter Book in the notebook's).
"""

from __future__ import annotations

import functools
import hashlib
import html
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import pandas as pd

from znsac import results, stats
from znsac.config import BASELINES, Config, canonical_algo, offline_algos  # noqa: F401 -- part of this module's API
from znsac.data import canonical_dataset  # noqa: F401 -- part of this module's API
from znsac.errors import ConfigError, DataError, RunError

#: The repository root; relative paths given to this module are taken from here.
REPO = Path(__file__).resolve().parents[1]
#: Where the committed study's run records live.
DEFAULT_RESULTS = "data/results"
#: Where notebooks given an explicit ``steps`` write the runs they train.
DEFAULT_RUNS = "runs/notebooks"
#: The paper's Table 1, transcribed once from the paper's text (source named in the file).
PAPER_TABLE1_CSV = REPO / "data" / "paper_table1.csv"

#: The three agents of the paper's method (Table 1's rows): TD3-BC, SAC-BC and ZNSAC-BC.
ALGOS = ("td3_bc", "sac_bc", "znsac_bc")
ALGO_LABELS = {"td3_bc": "TD3-BC", "sac_bc": "SAC-BC", "znsac_bc": "ZNSAC-BC", "sac": "SAC", "iql": "IQL",
               "bcq": "BCQ"}
NORM_LABELS = {"mean_abs": "fixed λ = ρ/mean|Q| (eqs 2, 7)", "zscore": "z-score (eq 8)", "none": "λ = ρ"}
NORM_SHORT = {"mean_abs": "mean-abs λ", "zscore": "z-score", "none": "λ = ρ"}
#: Table 1's order of rows (environments) and columns (datasets).
TABLE1_ENVS = ("ant", "halfcheetah", "hopper", "walker2d")
TABLE1_KINDS = ("expert", "medium-expert", "medium-replay", "medium", "random")
ENV_LABELS = {"ant": "Ant", "halfcheetah": "HalfCheetah", "hopper": "Hopper", "walker2d": "Walker2d"}
KIND_LABELS = {"expert": "Expert", "medium-expert": "Medium Expert", "medium-replay": "Medium Replay",
               "medium": "Medium", "random": "Random"}
#: One colour per algorithm, fixed across every figure of the book.
ALGO_COLORS = {"td3_bc": "#1f77b4", "sac_bc": "#ff7f0e", "znsac_bc": "#2ca02c", "iql": "#9467bd", "bcq": "#8c564b"}

SMOKE_LABEL = "smoke run, not study results"
#: The dataset of every smoke set (a small one, under _build/smoke/<preset>/datasets/).
SMOKE_DATASET = "znsac-hopper-random-v5"


# --------------------------------------------------------------------------- paths and names


def repo_path(p: str | os.PathLike) -> Path:
    """``p`` as an absolute path; a relative one is taken from the repository root."""
    p = Path(p).expanduser()
    return p if p.is_absolute() else REPO / p


def dataset_parts(name: str | os.PathLike) -> dict:
    """``{"env", "kind", "source"}`` of a dataset name or path (``None`` where it does not parse)."""
    from znsac.data import parse_dataset_name

    try:
        p = parse_dataset_name(name)
        return {"env": p.env, "kind": p.kind, "source": p.source}
    except DataError:
        return {"env": None, "kind": None, "source": None}


def default_normalization(algo: str) -> str:
    """The normalization of the RL term ``algo`` is defined with (its config's "auto" value)."""
    return Config(algo=algo).q_normalization


def algo_variant(algo: str) -> tuple[str, str]:
    """``(algo, its own normalization)``: the algorithm as the paper defines it."""
    return algo, default_normalization(algo)


def variant_label(algo: str, q_normalization: str) -> str:
    """``TD3-BC``, ``TD3-BC + z-score``, ``SAC-BC``, ``ZNSAC-BC``, ``SAC-BC + λ = ρ``, ..."""
    algo = canonical_algo(algo, q_normalization)
    label = ALGO_LABELS.get(algo, algo)
    if default_normalization(algo) == q_normalization:
        return label
    return f"{label} + {NORM_SHORT.get(q_normalization, q_normalization)}"


def as_seeds(seeds: int | Sequence[int]) -> list[int]:
    """A seed count ``n`` means seeds ``0 .. n-1``; a sequence is taken as is."""
    if isinstance(seeds, (int, np.integer)):
        return list(range(int(seeds)))
    return [int(s) for s in seeds]


def as_list(x) -> list:
    return [x] if isinstance(x, (str, int, float)) else list(x)


# --------------------------------------------------------------------------- the paper's Table 1


def paper_table1() -> pd.DataFrame:
    """The paper's Table 1: columns algo, env, kind, score (TD3-BC and SAC-BC; the paper prints no
    ZNSAC-BC row). Read from ``data/paper_table1.csv``."""
    df = pd.read_csv(PAPER_TABLE1_CSV, comment="#")
    expected = {(a, e, k) for a in ("td3_bc", "sac_bc") for e in TABLE1_ENVS for k in TABLE1_KINDS}
    got = set(zip(df["algo"], df["env"], df["kind"]))
    if got != expected or len(df) != len(expected):
        raise DataError(f"{PAPER_TABLE1_CSV}: expected one row per algo x env x kind of Table 1")
    return df


# --------------------------------------------------------------------------- smoke set


@dataclass(frozen=True)
class SmokePreset:
    """The scale of a smoke set: a dataset of ``dataset_size`` uniform-random Hopper-v5 samples
    and runs of ``steps`` gradient steps, evaluated every ``eval_every`` steps."""

    name: str
    dataset_size: int
    steps: int
    eval_every: int
    eval_episodes: int
    seeds: tuple[int, ...]
    final_evals: int
    log_every: int
    diagnostics_every: int
    batch_size: int = 256


#: The smoke sets: ``book`` for ``make book`` when no study records exist, ``tiny`` for the tests.
SMOKE_PRESETS: dict[str, SmokePreset] = {
    # What `make book` makes when data/results holds no study runs (a few minutes on 2 cores).
    "book": SmokePreset("book", dataset_size=20_000, steps=600, eval_every=150, eval_episodes=3,
                        seeds=(0, 1), final_evals=2, log_every=30, diagnostics_every=60),
    # What the notebook tests run (seconds per notebook).
    "tiny": SmokePreset("tiny", dataset_size=5_000, steps=200, eval_every=100, eval_episodes=2,
                        seeds=(0, 1), final_evals=1, log_every=20, diagnostics_every=50, batch_size=64),
}


def smoke_preset(name: str | None = None) -> SmokePreset:
    """The preset ``name``; None means ``$ZNSAC_SMOKE_PRESET`` or ``book``."""
    name = name or os.environ.get("ZNSAC_SMOKE_PRESET") or "book"
    if name not in SMOKE_PRESETS:
        raise ConfigError(f"smoke_preset: unknown preset {name!r}; choose one of {', '.join(SMOKE_PRESETS)}")
    return SMOKE_PRESETS[name]


def smoke_dir(preset: SmokePreset) -> Path:
    return REPO / "_build" / "smoke" / preset.name


def smoke_dataset(preset: SmokePreset) -> Path:
    """A small ``znsac-hopper-random-v5`` of at most ``dataset_size`` samples, made once per preset
    under ``_build/smoke/<preset>/datasets/`` by ``znsac.generate.make_dataset`` (our recipe for
    the random kind: uniform random actions, whole episodes, seed 0), outside the manifest: the
    first episodes of the study's hopper-random, and no behaviour policy needed."""
    from znsac import generate
    from znsac.data import parse_dataset_name

    out = smoke_dir(preset) / "datasets"
    path = out / parse_dataset_name(SMOKE_DATASET).filename
    if not path.exists():
        generate.make_dataset(SMOKE_DATASET, out_dir=out, size=preset.dataset_size, seed=0, progress=False,
                              manifest=None)
    return path


# --------------------------------------------------------------------------- configs and runs


#: The Config fields that make a run's protocol (what the smoke presets set).
PROTOCOL_FIELDS = ("steps", "eval_every", "eval_episodes", "final_evals", "log_every", "diagnostics_every",
                   "batch_size", "checkpoint_every")


def make_config(algo: str, q_normalization: str, dataset: str | os.PathLike, rho: float, seed: int,
                **protocol) -> Config:
    """The Config of one run of a variant (``algo`` with ``q_normalization``). The baselines (IQL, BCQ)
    have no rho: theirs stays at its placeholder, whatever ``rho`` says."""
    algo = canonical_algo(algo, q_normalization)
    rho_field = {} if algo in BASELINES else {"rho": float(rho)}
    return Config(algo=algo, q_normalization=q_normalization, dataset=str(dataset), seed=int(seed), **rho_field,
                  **protocol)


def _unique(configs: Sequence[Config]) -> list[Config]:
    """``configs`` without repeats, in order (a baseline's config is the same at every rho)."""
    return list({config_key(c): c for c in configs}.values())


def config_key(config: Config | dict) -> str:
    """A short hash of everything in a config that changes a run's numbers."""
    from znsac.train import RUNTIME_FIELDS

    d = config.to_dict() if isinstance(config, Config) else dict(config)
    d = {k: v for k, v in d.items() if k not in RUNTIME_FIELDS}
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:8]


def run_dir_name(config: Config) -> str:
    """``<algo>__<dataset>__<normalization>__rho<rho>__seed<seed>__<hash>``: readable, and unique
    per protocol (two budgets never share a directory)."""
    ds = Path(config.dataset).stem if config.dataset.endswith(".hdf5") else config.dataset
    return (f"{config.algo}__{ds.replace('/', '_')}__{config.q_normalization}__rho{config.rho:g}"
            f"__seed{config.seed}__{config_key(config)}")


def _finished(roots: Iterable[Path]) -> list[results.RunRecord]:
    recs = []
    for root in roots:
        if not Path(root).exists():
            continue
        for path in results.find_runs(root):
            rec = results.read_run(path)
            if rec.done is not None:
                recs.append(rec)
    return recs


def ensure_runs(configs: Sequence[Config], out_root: str | os.PathLike,
                look_in: Iterable[str | os.PathLike] = (), *, quiet: bool = False) -> list[results.RunRecord]:
    """The finished record of every config: one found under ``look_in`` with the same config, or
    the one in ``out_root/run_dir_name(config)``, trained there if missing (resumed if unfinished).

    Configs that differ only in seed and rho train together (``train_many``, stacked networks).
    """
    from znsac.train import same_run

    out_root = repo_path(out_root)
    out_root.mkdir(parents=True, exist_ok=True)
    with results.hold_lock(out_root / ".lock"):  # two builds sharing a checkout never train one run twice at once
        return _ensure_runs(configs, out_root, look_in, quiet, same_run)


def _ensure_runs(configs, out_root: Path, look_in, quiet: bool, same_run) -> list[results.RunRecord]:
    from znsac.train import train_many

    known = _finished([repo_path(p) for p in look_in])
    records: list[results.RunRecord | None] = []
    todo: dict[str, list[tuple[int, Config, Path]]] = {}
    for i, c in enumerate(configs):
        match = next((r for r in known if same_run(r.config, c.to_dict())), None)
        records.append(match)
        if match is None:
            d = {k: v for k, v in c.to_dict().items() if k not in ("seed", "rho")}
            todo.setdefault(json.dumps(d, sort_keys=True, default=str), []).append((i, c, out_root / run_dir_name(c)))
    for group in todo.values():
        missing = [g for g in group if not (g[2] / results.DONE_FILE).exists()]
        if missing and not quiet:
            c = missing[0][1]
            print(f"training {len(missing)} run(s) of {variant_label(c.algo, c.q_normalization)} on "
                  f"{canonical_dataset(c.dataset)}, {c.steps:,} steps, rho "
                  f"{sorted({g[1].rho for g in missing})}, seeds {sorted({g[1].seed for g in missing})} ...",
                  flush=True)
        t0 = time.perf_counter()
        recs = train_many([g[1] for g in group], [g[2] for g in group], progress=False)
        if missing and not quiet:
            print(f"  done in {time.perf_counter() - t0:.0f} s", flush=True)
        for (i, _, _), rec in zip(group, recs):
            records[i] = rec
    return records  # type: ignore[return-value]


#: Config fields that side studies change (``znsac.sweep`` grids ``alpha_fixed``, the temperature, and
#: ``ant_falls``, the evaluation episodes): a study number does not read runs at the values a side grid fixes
#: (``side_study_values``), unless a caller asks for them.
SIDE_STUDY_FIELDS = ("auto_alpha", "alpha_init", "eval_episodes")


def side_study_values() -> dict[str, set]:
    """Per field of ``SIDE_STUDY_FIELDS``, the values that the grids of ``znsac.sweep.GRIDS`` fix it at (their
    ``fixed``): ``auto_alpha`` False and ``alpha_init`` 0.2 (``alpha_fixed``), ``eval_episodes`` 20
    (``ant_falls``). A run at one of them belongs to that side study."""
    from znsac import sweep

    out: dict[str, set] = {}
    for grid in sweep.GRIDS.values():
        for name, value in grid.fixed:
            if name in SIDE_STUDY_FIELDS:
                out.setdefault(name, set()).add(value)
    return out


def _on_other_draw(config: dict, meta: dict, entries: dict) -> bool:
    """Whether a run (its ``config`` and ``meta``) trained on another draw of a dataset of the manifest
    ``entries`` (``generate.other_draw`` of its dataset's metadata against the entry of its dataset's name)."""
    from znsac.generate import other_draw, run_dataset

    return other_draw(*run_dataset(config, meta, entries))


def find_study_runs(results_dir: str | os.PathLike, variants: Sequence[tuple[str, str]],
                    datasets: Sequence[str] | None = None, rhos: Sequence[float] | None = None,
                    precision: str | None = "study", settings: dict | None = None) -> list[results.RunRecord]:
    """The finished runs under ``results_dir`` of the given ``(algo, q_normalization)`` variants,
    on ``datasets`` (canonical names compared; None: any) at ``rhos`` (None: any), trained in
    ``precision``, with ``settings`` (fields and their values; a field of ``SIDE_STUDY_FIELDS`` that
    ``settings`` does not name must not be at a side grid's value, ``side_study_values``, so that the
    fixed-temperature runs and the ant-falls runs stay out of Table 1). Where one variant, dataset and rho
    has runs of several budgets, only the largest budget is kept.

    ``precision``: ``"fp32"``, ``"bf16"``, None (any), or ``"study"`` (the default, what the study's
    pages read): every fp32 run, and a bf16 run only if its algorithm's bf16 side-by-side passes
    (``bf16_passed``) and no fp32 run of the same config exists (so the ``bf16_check`` twins never
    enter, and an fp32 run is always preferred).

    A run trained on another draw of one of our datasets (``generate.other_draw``: the manifest's
    recipe, other arrays, as a machine that does not reproduce the committed dataset makes it) is
    never read: the study's cells hold the committed datasets' runs only. A run on another recipe under
    the name (a size of its own, as the smoke sets') is read: a results directory of one's own is read
    as it is. After the manifest replaces a dataset (a new recipe), ``study/run.sh supersede`` moves its
    old runs out of the study's results (``generate.other_arrays``)."""
    from znsac.config import PRECISIONS
    from znsac.generate import manifest_datasets

    if precision not in (None, "study", *PRECISIONS):
        raise ConfigError(f"precision: {precision!r} is not one of study, {', '.join(PRECISIONS)} or None")
    defaults = Config()
    settings = dict(settings or {})
    side = {name: values for name, values in side_study_values().items() if name not in settings}
    want = {(canonical_algo(a, n), n) for a, n in variants}
    ds = None if datasets is None else {canonical_dataset(d) for d in datasets}
    entries = manifest_datasets(MANIFEST)
    recs = []
    for rec in _finished([repo_path(results_dir)]):
        c = rec.config
        if _on_other_draw(rec.config, rec.meta, entries):
            continue
        if (canonical_algo(c["algo"], c["q_normalization"]), c["q_normalization"]) not in want:
            continue
        if ds is not None and canonical_dataset(c["dataset"]) not in ds:
            continue
        if rhos is not None and c["algo"] not in BASELINES and not any(math.isclose(c["rho"], r) for r in rhos):
            continue
        if precision not in (None, "study") and run_precision(rec) != precision:
            continue
        if any(c.get(name, getattr(defaults, name)) != value for name, value in settings.items()):
            continue
        if any(c.get(name, getattr(defaults, name)) in values for name, values in side.items()):
            continue
        recs.append(rec)
    # one record per run: the grids share runs (znsac.sweep.same_run_elsewhere), and a run copied
    # into two places would count twice
    unique: dict[str, results.RunRecord] = {}
    for rec in sorted(recs, key=lambda r: str(r.path)):
        unique.setdefault(_identity_key(rec.config), rec)
    recs = list(unique.values())
    if precision == "study":
        recs = _study_precision(recs, results_dir)
    best: dict[tuple, int] = {}
    for rec in recs:
        c = rec.config
        key = (c["algo"], c["q_normalization"], canonical_dataset(c["dataset"]), float(c["rho"]))
        best[key] = max(best.get(key, 0), int(c["steps"]))
    return [r for r in recs if int(r.config["steps"]) == best[(r.config["algo"], r.config["q_normalization"],
                                                                 canonical_dataset(r.config["dataset"]),
                                                                 float(r.config["rho"]))]]


def run_precision(rec: results.RunRecord) -> str:
    """A run's ``precision`` (fp32 for records older than the field)."""
    return rec.config.get("precision", "fp32")


def _identity_key(config: dict, *, drop: Sequence[str] = ()) -> str:
    """``results.run_identity`` as a string, the dataset canonical (a run read from two places, or
    under two names of one dataset, has one key), without the fields ``drop``."""
    ident = results.run_identity(config)
    for name in drop:
        ident.pop(name, None)
    ident["dataset"] = canonical_dataset(ident["dataset"])
    return json.dumps(ident, sort_keys=True, default=str)


def _study_precision(recs: list[results.RunRecord], results_dir) -> list[results.RunRecord]:
    """``find_study_runs``' ``"study"`` policy on records of one run each (see there)."""
    keyed = [(r, run_precision(r), _identity_key(r.config, drop=("precision",))) for r in recs]
    fp32 = [r for r, p, _ in keyed if p == "fp32"]
    have = {k for _, p, k in keyed if p == "fp32"}
    bf16 = [r for r, p, k in keyed if p == "bf16" and k not in have]
    if not bf16:
        return fp32
    passed = bf16_passed(results_dir)
    return fp32 + [r for r in bf16 if canonical_algo(r.config["algo"], r.config["q_normalization"]) in passed]


@dataclass
class Runs:
    """The runs a notebook shows, and where they came from (``study``, ``smoke`` or ``trained``)."""

    source: str
    records: list[results.RunRecord]
    preset: SmokePreset | None = None
    dataset: str | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def is_smoke(self) -> bool:
        return self.source == "smoke"

    @property
    def paths(self) -> list[Path]:
        return [r.path for r in self.records]

    def evals(self) -> pd.DataFrame:
        """Every evaluation, one row per (run, evaluation): ``results.load_runs``'s columns plus
        variant, dataset_name (canonical), kind, data_source (d4rl/znsac)."""
        df = results.load_runs(self.paths) if self.records else results.load_runs([])
        return _annotate(df)

    def metrics(self) -> pd.DataFrame:
        """Every metrics.csv row of every run, with run, algo, q_normalization, variant, dataset_name,
        env, seed, rho, gamma (the run's discount), reward_per_step (its data's, ``reward_per_step``), budget
        (the run's step budget); ``step`` is the training step of the row."""
        frames = []
        for rec in self.records:
            m = rec.metrics.copy()
            if m.empty:
                continue
            c = rec.config
            m.insert(0, "run", str(rec.path))
            for key in ("algo", "dataset", "seed", "rho", "q_normalization"):
                m[key] = c[key]
            m["gamma"] = c.get("gamma", Config().gamma)
            m["reward_per_step"] = reward_per_step(rec.meta)
            m["budget"] = c["steps"]
            m["env"] = rec.meta.get("env")
            frames.append(m)
        if not frames:
            return pd.DataFrame(columns=["run", "step", "algo", "dataset", "seed", "rho", "q_normalization",
                                         "gamma", "reward_per_step", "budget", "env", "variant", "dataset_name"])
        return _annotate(pd.concat(frames, ignore_index=True))

    def describe(self) -> str:
        """One line: how many runs, of what, from where."""
        if not self.records:
            return "no runs"
        steps = sorted({int(r.config["steps"]) for r in self.records})
        ds = sorted({canonical_dataset(r.config["dataset"]) for r in self.records})
        where = {"study": "committed run records", "smoke": SMOKE_LABEL,
                 "trained": "runs trained or found for the parameters given"}[self.source]
        text = (f"{len(self.records)} runs ({where}); datasets: {', '.join(ds)}; "
                f"budgets: {', '.join(f'{s:,}' for s in steps)} steps (the paper: {Config().steps:,})")
        bf16 = [r for r in self.records if run_precision(r) == "bf16"]
        if bf16:
            algos = sorted({variant_label(r.config["algo"], r.config["q_normalization"]) for r in bf16})
            text += (f"; precision: {len(self.records) - len(bf16)} fp32, {len(bf16)} in bf16 autocast "
                     f"({', '.join(algos)}: bf16 passed its side-by-side with fp32)")
        return text

    def banner(self):
        """An HTML note saying where the numbers below come from (a warning for a smoke set)."""
        from IPython.display import HTML

        return HTML(banner_html(self))


def banner_html(runs: Runs) -> str:
    if runs.is_smoke:
        p = runs.preset
        body = (f"<b>Smoke run, not study results.</b> No study runs for this page were found in the results "
                f"directory, so the build made a small smoke set: {len(runs.records)} runs of "
                f"{p.steps:,} gradient steps (the paper: 1,000,000), {len(p.seeds)} seed(s), "
                f"{p.eval_episodes} evaluation episodes every {p.eval_every:,} steps, on a "
                f"dataset of at most {p.dataset_size:,} samples of uniform-random Hopper-v5 actions made by the build "
                f"(<code>{html.escape(str(smoke_dataset(p).relative_to(REPO)))}</code>). These numbers test the "
                f"pipeline; they say nothing about the algorithms.")
        kind, title = "warning", "Smoke run, not study results"
    else:
        body = html.escape(runs.describe()) + "."
        if runs.source == "study":
            body += (" Our datasets (<code>znsac-*-v5</code>) are made on Gymnasium MuJoCo v5 by this project; "
                     "numbers on them are not D4RL numbers.")
        kind = "note"
        title = "Committed run records" if runs.source == "study" else "Runs for the parameters given"
    for note in runs.notes:
        body += f"<br>{html.escape(note)}"
    return (f'<div class="admonition {kind}"><p class="admonition-title">{title}</p>'
            f'<p>{body}</p></div>')


def _annotate(df: pd.DataFrame) -> pd.DataFrame:
    df = df.copy()
    if df.empty:
        for col in ("variant", "family", "normalization", "dataset_name", "kind", "data_source"):
            df[col] = pd.Series(dtype=object)
        return df
    df["variant"] = [variant_label(a, n) for a, n in zip(df["algo"], df["q_normalization"])]
    df["family"] = df["algo"].map(lambda a: "TD3-BC" if a == "td3_bc" else ("SAC-BC" if a in ("sac_bc", "znsac_bc")
                                                                            else ALGO_LABELS.get(a, a)))
    df["normalization"] = df["q_normalization"].map(lambda n: NORM_LABELS.get(n, n))
    names = {d: canonical_dataset(d) for d in df["dataset"].unique()}
    parts = {d: dataset_parts(d) for d in df["dataset"].unique()}
    df["dataset_name"] = df["dataset"].map(names)
    df["kind"] = df["dataset"].map(lambda d: parts[d]["kind"])
    df["data_source"] = df["dataset"].map(lambda d: parts[d]["source"])
    if "env" in df:
        df["env"] = df["env"].fillna(df["dataset"].map(lambda d: parts[d]["env"]))
    return df


def get_runs(variants: Sequence[tuple[str, str]], *, dataset: str | Sequence[str] | None, rhos: Sequence[float],
             seeds: int | Sequence[int] = 5, steps: int | None = None, eval_every: int = 5_000,
             eval_episodes: int = 10, final_evals: int = 10, diagnostics_every: int = 5_000,
             results_dir: str = DEFAULT_RESULTS, runs_dir: str = DEFAULT_RUNS, smoke: bool | str = "auto",
             preset: str | None = None, any_rho: bool = False, threads: int = 1,
             smoke_variants: Sequence[tuple[str, str]] | None = None) -> Runs:
    """The runs of ``variants`` (``(algo, q_normalization)`` pairs) on ``dataset`` (one name or a
    list) at each rho.

    - ``steps`` None and ``smoke`` not True: the finished runs under ``results_dir`` (any seeds,
      the largest budget found); if there are none and ``smoke`` is ``"auto"``, a smoke set;
      ``smoke=False`` raises instead.
    - ``smoke`` True: the smoke set of preset ``preset`` (see ``SMOKE_PRESETS``).
    - ``steps`` a number: runs with that protocol and ``seeds``, found under ``results_dir`` or
      ``runs_dir``, the missing ones trained into ``runs_dir``.

    ``dataset`` None means any dataset (Table 1, Figure 2); the smoke set always uses its own one.
    ``any_rho`` reads study runs at any rho (the smoke set still uses ``rhos``). ``smoke_variants``:
    the variants of the smoke set, if not all of ``variants``. ``threads``: torch
    threads of the runs trained for a ``steps`` budget (0: torch's default); smoke runs use one.
    """
    variants = [(canonical_algo(a, n), n) for a, n in variants]
    datasets = None if dataset is None else as_list(dataset)
    for d in datasets or []:  # a name that parses, or a file: a typo must not fall back to a smoke set
        if not Path(d).expanduser().is_file():
            from znsac.data import parse_dataset_name

            try:
                parse_dataset_name(d)
            except DataError as e:
                raise ConfigError(f"dataset: {e}") from None
    label = None if datasets is None else ", ".join(map(str, datasets))
    if smoke not in (True, False, "auto"):
        raise ConfigError(f"smoke: must be True, False or 'auto', got {smoke!r}")
    if steps is None and smoke is not True:
        found = find_study_runs(results_dir, variants, datasets, None if any_rho else rhos)
        if found:
            return Runs("study", found, dataset=label)
        if smoke is False:
            raise RunError(f"{repo_path(results_dir)}: no finished runs of {', '.join(map(str, variants))} on "
                           f"{label or 'any dataset'}; train them, or pass smoke='auto'")
    if steps is None or smoke is True:
        p = smoke_preset(preset)
        ds = smoke_dataset(p)
        # One torch thread: on a shared 2-core machine two threads that wait for each other were
        # measured ~10x slower than one (threads is a runtime field: it does not change a run's identity).
        protocol = dict(steps=p.steps, eval_every=p.eval_every, eval_episodes=p.eval_episodes,
                        final_evals=p.final_evals, log_every=p.log_every, diagnostics_every=p.diagnostics_every,
                        batch_size=p.batch_size, checkpoint_every=0, threads=1)
        sv = [(canonical_algo(a, n), n) for a, n in (smoke_variants or variants)]
        configs = _unique([make_config(a, n, ds, r, s, **protocol) for a, n in sv for r in rhos for s in p.seeds])
        notes = []
        asked = [canonical_dataset(d) for d in datasets or [] if canonical_dataset(d) != canonical_dataset(ds)]
        if asked:
            notes.append(f"The {'datasets' if len(asked) > 1 else 'dataset'} asked for, {', '.join(asked)}, "
                         f"{'are' if len(asked) > 1 else 'is'} replaced by the smoke dataset.")
        return Runs("smoke", ensure_runs(configs, smoke_dir(p) / "runs"), preset=p, dataset=str(ds), notes=notes)
    if not datasets:
        raise ConfigError("dataset: name the dataset(s) to train on when steps is given")
    protocol = dict(steps=int(steps), eval_every=int(eval_every), eval_episodes=int(eval_episodes),
                    final_evals=int(final_evals), diagnostics_every=int(diagnostics_every),
                    log_every=min(1_000, max(1, int(steps) // 20)), threads=int(threads))
    configs = _unique([make_config(a, n, d, r, s, **protocol) for d in datasets for a, n in variants for r in rhos
                       for s in as_seeds(seeds)])
    recs = ensure_runs(configs, runs_dir, look_in=[results_dir, runs_dir])
    return Runs("trained", recs, dataset=label)


# --------------------------------------------------------------------------- statistics


def final_metric(metrics: pd.DataFrame, column: str, fraction: float = 0.1, *, first: bool = False) -> pd.DataFrame:
    """Per run, the mean of ``column`` over the final ``fraction`` of its logged rows (at least one;
    the first ``fraction`` if ``first``), with the run's algo, q_normalization, variant, dataset_name, rho, seed."""
    rows = []
    for run, m in metrics.dropna(subset=[column]).groupby("run", sort=True):
        m = m.sort_values("step")
        n = max(1, int(round(len(m) * fraction)))
        head = m.iloc[0]
        rows.append({"run": run, "algo": head["algo"], "q_normalization": head["q_normalization"],
                     "variant": head["variant"], "dataset_name": head.get("dataset_name"), "rho": float(head["rho"]),
                     "seed": int(head["seed"]),
                     column: float((m[column].head(n) if first else m[column].tail(n)).mean())})
    return pd.DataFrame(rows)


#: ``critic_runaway``: a run's critic "ran away" when its mean Q at the data's actions, over the final 10%
#: of its logged steps, is more than this many times the data's discounted reward scale
#: :math:`|\bar r| / (1 - \gamma)`. A chosen threshold, not a bound (a critic may rightly value a policy
#: above its data's mean reward); the Table 1 page reports the gap around it in the records.
RUNAWAY_RATIO = 10.0


def reward_per_step(meta: dict) -> float:
    r"""The mean reward per transition :math:`\bar r` of the data a run trained on, in the units its critic
    learned (times the reward scale of ``reward_normalization``, e.g. IQL's), from its record's ``meta``
    (``config.json``): the training transitions' ``reward_mean``, which ``train.load_training_data`` records on
    any dataset (older runs have none), else ``return_mean * episodes / samples`` of our dataset's metadata
    (exact: our datasets hold complete episodes only, ``znsac.generate``); NaN for an older run on a D4RL file,
    whose metadata has neither."""
    d = meta.get("dataset", {})
    m = d.get("metadata", {})
    try:
        mean = (float(d["reward_mean"]) if "reward_mean" in d
                else float(m["return_mean"]) * float(m["episodes"]) / float(m["samples"]))
        return mean * float(d.get("reward_scale", 1.0))
    except (KeyError, TypeError, ValueError, ZeroDivisionError):
        return float("nan")


def critic_runaway(metrics: pd.DataFrame, fraction: float = 0.1, ratio: float = RUNAWAY_RATIO) -> pd.DataFrame:
    r"""Per run of ``metrics`` (``Runs.metrics``) that logged ``q_mean``: whether its critic ran away.

    Columns: run, algo, q_normalization, variant, dataset_name, rho, seed; ``q_mean`` and ``alpha`` (the
    temperature; NaN for an algorithm without one), each the mean over the run's final ``fraction`` of logged
    rows (``final_metric``); ``reward_per_step`` (:math:`\bar r`) and ``gamma``, the run's (columns of
    ``Runs.metrics``);
    ``q_ratio`` :math:`= |\bar Q|\,(1 - \gamma) / |\bar r|`, the critic's size in units of the data's
    discounted reward scale; ``ran_away``: ``q_ratio > ratio`` (False where the ratio is NaN, e.g. on a dataset
    whose metadata lacks the data's returns).

    The scale is the discounted value of earning the data's mean reward forever. For the SAC family the critic
    also bootstraps the entropy term :math:`-\alpha \log\pi` (eq 10), so ``alpha`` is shown beside it."""
    cols = ["run", "algo", "q_normalization", "variant", "dataset_name", "rho", "seed", "q_mean", "alpha",
            "reward_per_step", "gamma", "q_ratio", "ran_away"]
    if metrics.empty or "q_mean" not in metrics or metrics["q_mean"].isna().all():
        return pd.DataFrame(columns=cols)
    out = final_metric(metrics, "q_mean", fraction)
    if "alpha" in metrics and metrics["alpha"].notna().any():
        out = out.merge(final_metric(metrics, "alpha", fraction)[["run", "alpha"]], on="run", how="left")
    else:
        out["alpha"] = np.nan
    for col in ("gamma", "reward_per_step"):
        per_run = metrics.groupby("run")[col].first() if col in metrics else pd.Series(dtype=float)
        out[col] = out["run"].map(per_run).astype(float)
    out["q_ratio"] = out["q_mean"].abs() * (1.0 - out["gamma"]) / out["reward_per_step"].abs()
    out["ran_away"] = out["q_ratio"] > ratio
    return out[cols]


def runaway_tally(frame: pd.DataFrame) -> str:
    """"k of n": of ``frame``'s runs (rows with ``critic_runaway``'s ``q_ratio`` and ``ran_away``) that have a
    ratio, how many ran away; with " (m without a ratio)" where m rows have none (NaN, e.g. a run that logged no
    Q, or merged in from the scores). The one "k of n" of the book's pages."""
    measured = frame["q_ratio"].notna()
    text = f"{int(frame.loc[measured, 'ran_away'].eq(True).sum())} of {int(measured.sum())}"
    return text + (f" ({int((~measured).sum())} without a ratio)" if not measured.all() else "")


def run_scores(evals: pd.DataFrame) -> pd.DataFrame:
    """Per run, Table 1's statistic (``results.run_score`` with the run's own ``final_evals``), and over the same
    final evaluations the mean of ``ended_early`` and ``length_mean`` (``results.load_runs``; NaN for a run
    without episode lengths)."""
    rows = []
    for run, ev in evals.groupby("run", sort=True):
        first = ev.iloc[0]
        n = int(first["final_evals"])
        rows.append({"run": run, "algo": first["algo"], "q_normalization": first["q_normalization"],
                     "variant": first["variant"], "dataset_name": first["dataset_name"], "env": first["env"],
                     "kind": first["kind"], "rho": float(first["rho"]), "seed": int(first["seed"]),
                     "steps": int(first["steps"]), "final_evals": n, "score": results.run_score(ev, n)}
                    | {col: results.run_score(ev, n, col) if col in ev else float("nan")
                       for col in ("ended_early", "length_mean")})
    return pd.DataFrame(rows)


def weight_table(evals: pd.DataFrame, metrics: pd.DataFrame, a: str, b: str, column: str = "rl_weight",
                 q_column: str = "q_mean", fraction: float = 0.1) -> pd.DataFrame:
    """Per dataset with runs of both variants ``a`` and ``b`` (values of the ``variant`` column): each's
    weight of the RL term (``column`` of the metrics, per run the mean over its final ``fraction`` of the
    logged rows, ``final_metric``; then the mean over seeds), their ratio b / a, each's score (Table 1's
    statistic, ``run_scores``, mean over seeds) and b - a, and each's ``q_column`` over the same rows (a
    critic that diverged shrinks the weight with it). Sorted by the ratio, largest first.

    For SAC-BC (``a``, weight rho / mean|Q|, eq 7) against ZNSAC-BC (``b``, in effect rho / sigma, eq 8:
    no gradient reaches sigma), the ratio is how many times more the z-score weighs the RL term."""
    cols = ["dataset", f"weight {a}", f"weight {b}", "weight ratio", f"score {a}", f"score {b}", "score difference",
            f"Q {a}", f"Q {b}"]
    if evals.empty or metrics.empty or not {column, q_column} <= set(metrics.columns):
        return pd.DataFrame(columns=cols)

    def per_dataset(col: str) -> pd.DataFrame:
        return final_metric(metrics, col, fraction).groupby(["dataset_name", "variant"])[col].mean().unstack()

    w, q = per_dataset(column), per_dataset(q_column)
    sc = run_scores(evals).groupby(["dataset_name", "variant"])["score"].mean().unstack()
    if not all({a, b} <= set(f.columns) for f in (w, q, sc)):
        return pd.DataFrame(columns=cols)
    t = pd.DataFrame({cols[1]: w[a], cols[2]: w[b], cols[4]: sc[a], cols[5]: sc[b]}).dropna()
    t[cols[3]] = t[cols[2]] / t[cols[1]]
    t[cols[6]] = t[cols[5]] - t[cols[4]]
    t = t.join(pd.DataFrame({cols[7]: q[a], cols[8]: q[b]}))
    return t.rename_axis("dataset").reset_index()[cols].sort_values(cols[3], ascending=False, ignore_index=True)


def verdict_text(c: stats.Comparison, unit: str = "points") -> str:
    """One line for a claim's verdict, as the chapters and the findings print it:
    ``supported: +3.1 [1.2, 5.0] points, 3 datasets, 2 of 3 won``; ``unit`` names what the effect counts."""
    if not c.tasks:
        return f"{c.verdict}: no dataset with runs of both"
    if not math.isfinite(c.effect):  # a contrast whose other side has no dataset with runs of both
        return f"{c.verdict}: no dataset to set against the {len(c.tasks)} with runs of both"
    span = f"{len(c.tasks)} dataset{'s' if len(c.tasks) > 1 else ''}"
    if c.versus_tasks:
        span += f" against {len(c.versus_tasks)}"
    seeds = f", {c.min_seeds} seed{'s' if c.min_seeds != 1 else ''} at least"
    return (f"{c.verdict}: {c.effect:+.1f} [{c.low:+.1f}, {c.high:+.1f}] {unit}, {span}, "
            f"{c.wins} of {len(c.tasks)} won{seeds}")


def verdict_table(claims: Sequence[tuple[str, stats.Comparison]]) -> pd.DataFrame:
    """The verdicts of ``(claim, comparison)`` pairs, one row each: the claim, what is compared, the
    effect (mean over datasets of the difference of seed means, normalized points) with its 95%
    stratified-bootstrap CI, datasets won, the fewest seeds of a cell, the verdict."""
    rows = []
    for claim, c in claims:
        rows.append({"claim": claim, "A − B": f"{c.a} − {c.b}", "datasets": len(c.tasks),
                     "effect": c.effect, "CI low": c.low, "CI high": c.high,
                     # nothing compared (no dataset of both, or none to set a contrast against): no count of wins
                     "won": f"{c.wins} of {len(c.tasks)}" if len(c.per_task) else "–",
                     "min seeds": c.min_seeds, "verdict": c.verdict})
    return pd.DataFrame(rows)


def precision_comparison(results_dir: str | os.PathLike = DEFAULT_RESULTS) -> pd.DataFrame:
    """The bf16 side-by-side (issue: bf16 becomes an option only once its final scores lie inside the
    fp32 runs' seed spread): for every algorithm and dataset of the ``bf16_check`` grid with finished
    bf16 runs at its rho (bf16 study runs elsewhere have no fp32 twin and no row), the fp32 runs of
    the same algorithm, dataset, rho and budget, Table 1's statistic per seed for both, and whether
    the bf16 mean lies inside the fp32 seeds' range ``[min, max]``."""
    from znsac import sweep

    variants = [algo_variant(a) for a in offline_algos()]
    bf16 = find_study_runs(results_dir, variants, datasets=sweep.GRIDS["bf16_check"].datasets,
                           rhos=[Config().rho], precision="bf16")  # the grid's own rho
    if not bf16:
        return pd.DataFrame(columns=["algorithm", "dataset", "steps", "fp32 seeds", "fp32 mean", "fp32 min",
                                     "fp32 max", "bf16 seeds", "bf16 mean", "bf16 - fp32", "inside fp32 range"])
    fp32 = find_study_runs(results_dir, variants, precision="fp32")
    scores = {p: run_scores(_annotate(results.load_runs([r.path for r in recs])))
              for p, recs in (("fp32", fp32), ("bf16", bf16))}
    rows = []
    for (algo, ds, rho, steps), b in scores["bf16"].groupby(["algo", "dataset_name", "rho", "steps"], sort=True):
        f32 = scores["fp32"]
        f = f32[(f32.algo == algo) & (f32.dataset_name == ds) & (f32.rho == rho) & (f32.steps == steps)]
        f = f[f.seed.isin(b.seed)]  # the same seeds
        lo, hi = (f.score.min(), f.score.max()) if len(f) else (float("nan"), float("nan"))
        rows.append({"algorithm": ALGO_LABELS.get(algo, algo), "dataset": ds, "steps": int(steps),
                     "fp32 seeds": len(f), "fp32 mean": f.score.mean() if len(f) else float("nan"),
                     "fp32 min": lo, "fp32 max": hi, "bf16 seeds": len(b), "bf16 mean": b.score.mean(),
                     "bf16 - fp32": b.score.mean() - f.score.mean() if len(f) else float("nan"),
                     "inside fp32 range": bool(len(f) >= 2 and lo <= b.score.mean() <= hi)})
    return pd.DataFrame(rows)


def precision_decision(cmp: pd.DataFrame, algo: str) -> tuple[str, str]:
    """The bf16 side-by-side's decision for one algorithm (``algo``, a ``Config.algo`` of the
    ``bf16_check`` grid) from ``precision_comparison``: ``("passes" | "fails" | "undecided", text)``.
    Only the grid's datasets count, and only rows whose every seed of the reduced budget (3) has
    both its fp32 and its bf16 run (a side-by-side still training decides nothing, and a bf16 study
    run of another dataset has no fp32 twin to be compared with). bf16 passes for the algorithm only when
    each of the grid's datasets has its row and every one lies inside the fp32 range; one row outside
    fails it; otherwise it is undecided. Algorithm by algorithm, because bf16 is worth having where
    it is fast (BCQ) whatever it does to another algorithm."""
    from znsac import sweep

    grid = sweep.GRIDS["bf16_check"]
    if algo not in grid.algos:
        raise ConfigError(f"algo: {algo!r} is not in the bf16_check grid ({', '.join(grid.algos)})")
    label = ALGO_LABELS.get(algo, algo)
    wanted = {canonical_dataset(d) for d in grid.datasets}
    mine = cmp[(cmp["algorithm"] == label) & cmp["dataset"].isin(wanted)] if not cmp.empty else cmp
    seeds = len(sweep.BUDGETS["reduced"].seeds)
    if "fp32 seeds" in mine:  # a row is compared once all the budget's seeds have both their runs
        mine = mine[(mine["fp32 seeds"] >= seeds) & (mine["bf16 seeds"] >= seeds)]
    have = set(mine["dataset"]) if not mine.empty else set()
    outside = int((~mine["inside fp32 range"].astype(bool)).sum()) if not mine.empty else 0
    if outside:
        return "fails", f"{outside} of {len(mine)} rows outside the fp32 range: bf16 does not pass for {label}"
    if mine.empty:
        return "undecided", (f"not decided yet for {label}: no bf16 runs beside their fp32 twins yet, on any of "
                             f"the grid's {len(wanted)} datasets")
    if len(have) < len(wanted):
        return "undecided", (f"not decided yet for {label}: the {len(mine)} rows with runs lie inside the fp32 "
                             f"range; {len(wanted) - len(have)} of the grid's {len(wanted)} datasets not compared yet "
                             f"(each of the {seeds} seeds needs its fp32 and its bf16 run)")
    return "passes", f"every row inside the fp32 range: bf16 passes for {label} on these runs"


def precision_verdict(cmp: pd.DataFrame, algo: str) -> str:
    """``precision_decision``'s text."""
    return precision_decision(cmp, algo)[1]


def bf16_passed(results_dir: str | os.PathLike = DEFAULT_RESULTS) -> set[str]:
    """The algorithms (``Config.algo``) whose bf16 side-by-side passes on the records under
    ``results_dir``: their bf16 runs may stand in the study's pages for fp32 runs not made."""
    from znsac import sweep

    cmp = precision_comparison(results_dir)
    return {a for a in sweep.GRIDS["bf16_check"].algos if precision_decision(cmp, a)[0] == "passes"}


def fmt(x: float, digits: int = 1) -> str:
    """A number as the book prints it: fixed digits, an en dash for NaN."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "–"
    return f"{x:.{digits}f}"


def fmt_steps(n: int) -> str:
    """1000000 -> 1M, 2000 -> 2k, 300 -> 300."""
    n = int(n)
    if n >= 1_000_000 and n % 1_000_000 == 0:
        return f"{n // 1_000_000}M"
    if n >= 1_000 and n % 1_000 == 0:
        return f"{n // 1_000}k"
    return f"{n:,}"


# --------------------------------------------------------------------------- plots


def learning_curves(evals: pd.DataFrame, ax=None, hue: str = "variant", palette=None, title: str | None = None,
                    legend: bool = True):
    """Score against step, one line per ``hue``, mean over seeds with a 95% bootstrap band
    (seaborn, fixed seed). Returns the axes."""
    import matplotlib.pyplot as plt
    import seaborn as sns

    if ax is None:
        _, ax = plt.subplots(figsize=(7, 4))
    if evals.empty:
        ax.text(0.5, 0.5, "no runs", ha="center", va="center", transform=ax.transAxes, color="0.5")
    else:
        sns.lineplot(data=evals, x="step", y="score", hue=hue, palette=palette, errorbar=("ci", 95),
                     n_boot=1000, seed=0, ax=ax, legend=legend, marker="o", markersize=3)
    ax.set_xlabel("gradient step")
    ax.set_ylabel("normalized score")
    if title:
        ax.set_title(title)
    return ax


def styled(df: pd.DataFrame, precision: int = 3, index: bool = False, formatter=None):
    """A DataFrame as the book shows it: fixed precision, an en dash for NaN, padded cells."""
    st = df.style.format(formatter, precision=precision, na_rep="–")
    if not index:
        st = st.hide(axis="index")
    return st.set_table_styles([{"selector": "th, td", "props": "padding: 3px 10px; text-align: right;"},
                                {"selector": "th", "props": "border-bottom: 1px solid #999;"}])


def algo_palette(algos: Iterable[str]) -> dict[str, str]:
    """Label -> colour, the same colour for an algorithm on every figure."""
    return {ALGO_LABELS.get(a, a): ALGO_COLORS[a] for a in algos if a in ALGO_COLORS}


# --------------------------------------------------------------------------- the datasets' manifest


#: D4RL v2's dataset sizes, for the data chapter: 1M samples for random, medium and expert and 2M for
#: medium-expert by D4RL's recipe; medium-replay by task from one secondary copy (NOTES.md: unconfirmed).
D4RL_SIZES: dict[tuple[str | None, str], str] = {
    (None, "random"): "1M", (None, "medium"): "1M", (None, "expert"): "1M", (None, "medium-expert"): "2M",
    ("hopper", "medium-replay"): "402k (unconfirmed)", ("halfcheetah", "medium-replay"): "202k (unconfirmed)",
    ("walker2d", "medium-replay"): "302k (unconfirmed)", ("ant", "medium-replay"): "302k (unconfirmed)",
}

#: The manifest of our datasets, written by ``znsac.generate``.
MANIFEST = REPO / "data" / "manifest.json"


def manifest_tables(path: str | os.PathLike = MANIFEST) -> tuple[pd.DataFrame, pd.DataFrame] | None:
    """The manifest of our datasets (``znsac.generate.update_manifest``) as two tables, or None if
    there is no manifest yet.

    Returns:
      ``(datasets, tasks)``: one row per dataset (task, kind, samples, episodes, the behaviour
      return mean and std, and the same D4RL-normalized, and the arithmetic of its policy's forward pass:
      ``znsac.generate.ARITHMETICS``, "native" for an entry without the field, "none" for the kinds that take
      no forward pass); one row per task (our random and expert reference returns, the D4RL reference returns
      they stand in for).
    """
    from znsac.generate import SAMPLED_KINDS
    from znsac.scores import D4RL_REF_SCORES

    path = repo_path(path)
    if not path.is_file():
        return None
    m = json.loads(path.read_text())
    rows = []
    for name, d in sorted(m.get("datasets", {}).items()):
        parts = dataset_parts(name)
        rows.append({"dataset": name, "task": parts["env"], "kind": parts["kind"], "samples": d.get("samples"),
                     "episodes": d.get("episodes"), "return mean": d.get("return_mean"),
                     "return std": d.get("return_std"), "normalized mean": d.get("normalized_d4rl_mean"),
                     "normalized std": d.get("normalized_d4rl_std"),
                     "forward pass": d.get("arithmetic", "native") if parts["kind"] in SAMPLED_KINDS else "none"})
    datasets = pd.DataFrame(rows)
    if not datasets.empty:
        datasets.insert(datasets.columns.get_loc("samples") + 1, "D4RL v2 samples",
                        [D4RL_SIZES.get((r.task, r.kind), D4RL_SIZES.get((None, r.kind)))
                         for r in datasets.itertuples()])
        datasets["_k"] = datasets["kind"].map({k: i for i, k in enumerate(TABLE1_KINDS)})
        datasets = datasets.sort_values(["task", "_k"]).drop(columns="_k").reset_index(drop=True)
    trows = []
    for task, t in sorted(m.get("tasks", {}).items()):
        ref_min, ref_max = D4RL_REF_SCORES.get(task, (float("nan"), float("nan")))

        def get(role, key="mean"):
            v = t.get(role)
            return v.get(key) if isinstance(v, dict) else float("nan")

        trows.append({"task": task, "env": t.get("env_id"), "our random return": get("random"),
                      "our expert return (sampled)": get("expert_sampled"),
                      "our expert return (deterministic)": get("expert_det"),
                      "our medium return (sampled)": t.get("medium_return_sampled", {}).get("mean", float("nan"))
                      if isinstance(t.get("medium_return_sampled"), dict) else float("nan"),
                      "D4RL random (REF_MIN)": ref_min, "D4RL expert (REF_MAX)": ref_max})
    return datasets, pd.DataFrame(trows)


def reproduction_table(manifest: str | os.PathLike = MANIFEST) -> pd.DataFrame:
    """Which machines re-made which of the manifest's datasets, and whether they reproduced them: the reproduction
    records (``znsac.generate.reproductions``, written by ``make_dataset`` and ``verify`` at every re-making of a
    manifest entry's recipe), one row per dataset, forward pass and machine (CPU model, family and model numbers,
    the ISA flags of ``znsac.train.ISA_CPU_FLAGS``, whether MKL's Intel kernels were preloaded). Columns "arrays
    reproduced" and "file bytes reproduced" count the re-makings that matched the manifest's ``array_hash`` and
    ``file_sha256`` ("n of m"; a ``verify`` writes no file). Empty where there are no records yet."""
    from znsac.generate import SAMPLED_KINDS, reproductions
    from znsac.train import ISA_CPU_FLAGS, mkl_intel_preloaded

    rows = []
    for r in reproductions(repo_path(manifest)):
        cpu, parts = r.get("cpu", {}), dataset_parts(r["dataset"])
        rows.append({
            "dataset": f"{parts['env']}-{parts['kind']}",
            "forward pass": r.get("arithmetic", "native") if parts["kind"] in SAMPLED_KINDS else "none",
            "CPU": f"{cpu.get('model_name', 'unknown')} (family {cpu.get('family', '?')}, model {cpu.get('model', '?')})",
            "ISA": " ".join(cpu.get("isa", [])) or "none of " + ", ".join(ISA_CPU_FLAGS),
            "MKL's Intel kernels": mkl_intel_preloaded(r.get("environment", {}).get("LD_PRELOAD")),
            "arrays": bool(r["arrays_reproduced"]), "file": r.get("file_reproduced"), "date": r["time"][:10]})
    cols = ["dataset", "forward pass", "CPU", "ISA", "MKL's Intel kernels", "re-makings", "arrays reproduced",
            "file bytes reproduced", "last"]
    if not rows:
        return pd.DataFrame(columns=cols)
    df = pd.DataFrame(rows)
    keys = ["dataset", "forward pass", "CPU", "ISA", "MKL's Intel kernels"]
    out = []
    for key, g in df.groupby(keys, sort=True):
        files = g["file"].dropna()
        out.append({**dict(zip(keys, key)), "re-makings": len(g), "arrays reproduced": f"{int(g['arrays'].sum())} of {len(g)}",
                    "file bytes reproduced": f"{int(files.astype(bool).sum())} of {len(files)}" if len(files) else "no file written",
                    "last": g["date"].max()})
    out = pd.DataFrame(out)
    out["MKL's Intel kernels"] = out["MKL's Intel kernels"].map({True: "preloaded", False: "no"})
    return out[cols]


#: Where ``znsac.generate.select_policies`` writes each task's behaviour artefacts.
BEHAVIOUR_DIR = REPO / "data" / "behaviour"


def behaviour_table(behaviour_dir: str | os.PathLike = BEHAVIOUR_DIR) -> pd.DataFrame:
    """One row per task with committed behaviour policies (``behaviour.json``): the SAC run's
    length and time, the expert and medium snapshots chosen, their returns (100 reference
    episodes, actions sampled; raw and D4RL-normalized), and the medium-replay buffer's size."""
    rows = []
    for path in sorted(repo_path(behaviour_dir).glob("*/behaviour.json")):
        b = json.loads(path.read_text())
        run, exp, med, mr = b["run"], b["expert"], b["medium"], b["medium_replay"]
        rows.append({
            "task": b["task"], "env": b["env_id"], "SAC env steps": run["env_steps"],
            "SAC hours": run["wall_s"] / 3600,
            "expert step": exp["env_step"], "expert return": exp["return_sampled"]["mean"],
            "expert normalized": exp["return_sampled"]["normalized_d4rl"],
            "expert return (deterministic)": exp["return_det"]["mean"],
            "medium step": med["env_step"], "medium return": med["return_sampled"]["mean"],
            "medium normalized": med["return_sampled"]["normalized_d4rl"],
            "medium / expert": med["return_sampled"]["mean"] / exp["return_sampled"]["mean"],
            "medium rule": b["selection"]["medium_rule"],
            "medium-replay samples": mr["samples"], "medium-replay episodes": mr["episodes"],
        })
    return pd.DataFrame(rows)


def behaviour_curves(behaviour_dir: str | os.PathLike = BEHAVIOUR_DIR) -> pd.DataFrame:
    """Every committed behaviour run's evaluations over training (``training_progress.csv``): columns
    ``task``, ``env_step``, ``return_sampled``, ``return_det``, and ``role`` (``expert`` / ``medium``
    on the snapshots chosen, else empty)."""
    frames = []
    for path in sorted(repo_path(behaviour_dir).glob("*/behaviour.json")):
        b = json.loads(path.read_text())
        curve = path.parent / b["run"].get("progress", "training_progress.csv")
        if not curve.is_file():
            continue
        df = pd.read_csv(curve)[["env_step", "return_sampled", "return_det"]]
        df.insert(0, "task", b["task"])
        roles = {b["expert"]["env_step"]: "expert", b["medium"]["env_step"]: "medium"}
        df["role"] = df["env_step"].map(roles).fillna("")
        frames.append(df)
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(
        columns=["task", "env_step", "return_sampled", "return_det", "role"])


# --------------------------------------------------------------------------- glue


class GluedText:
    """Plain text whose ``text/plain`` representation is the text itself (no quotes), so that
    ``{glue}`path::key``` on another page shows it as it is."""

    def __init__(self, text: str):
        self.text = str(text)

    def __repr__(self) -> str:
        return self.text


def glue_text(key: str, text: str) -> None:
    """Glue plain ``text`` under ``key``, for ``{glue}`../notebooks/x.ipynb::key``` on any page."""
    from myst_nb import glue

    glue(key, GluedText(text), display=False)


def source_text(runs: Runs) -> str:
    """How a page names where its numbers come from (plain text)."""
    if runs.is_smoke:
        return f"a {SMOKE_LABEL.upper()} ({len(runs.records)} smoke runs of {runs.preset.steps:,} steps)"
    if runs.source == "study":
        steps = sorted({int(r.config['steps']) for r in runs.records})
        return (f"the committed study records ({len(runs.records)} runs; budgets "
                f"{', '.join(fmt_steps(s) for s in steps)} steps, the paper's {fmt_steps(Config().steps)})")
    return f"runs made for the parameters given ({len(runs.records)} runs)"


# --------------------------------------------------------------------------- compute


def all_records(results_dir: str | os.PathLike = DEFAULT_RESULTS, preset: str | None = None
                ) -> tuple[str, list[results.RunRecord]]:
    """Every finished run under ``results_dir`` (``"study"``); if there is none, the smoke runs of
    Table 1 (``"smoke"``, made here if the build has not made them yet: the same runs the Table 1
    notebook uses, so nothing is trained twice and the answer does not depend on page order)."""
    recs = _finished([repo_path(results_dir)])
    if recs:
        return "study", recs
    runs = get_runs([algo_variant(a) for a in ALGOS], dataset=None, rhos=[2.5],
                    results_dir=results_dir, preset=preset)
    return runs.source, runs.records


#: The study's parts at the reduced budget: (part, grid, algorithms or None for the grid's own).
STUDY_PARTS: tuple[tuple[str, str, tuple[str, ...] | None], ...] = (
    ("Table 1: TD3-BC, SAC-BC, ZNSAC-BC on the 20 datasets", "table1", ALGOS),
    ("Baselines: IQL and BCQ on the 20 datasets", "table1", ("iql", "bcq")),
    ("Ablation: fixed lambda against the z-score, TD3-BC and SAC-BC", "ablation", None),
    ("rho sweep: SAC-BC with either normalization", "rho_sweep", None),
    ("Side study: SAC-BC and ZNSAC-BC with the temperature fixed", "alpha_fixed", None),
    ("Side study: ZNSAC-BC with a smaller rho on halfcheetah-expert", "rho_expert", None),
    ("Side study: SAC-BC with a larger rho on halfcheetah-expert", "rho_expert_sac_bc", None),
    ("Side study: behaviour cloning (TD3-BC with rho = 0) on ant-expert and ant-medium-expert", "bc_reference", None),
    ("Side study: TD3-BC with a smaller rho on ant-expert", "rho_ant", None),
    ("Side study: how often the ant falls, TD3-BC at rho 0 and 2.5 on ant-expert", "ant_falls", None),
)


def _read_as_finished(run, entries: dict) -> bool:
    """Whether a sweep's run (``znsac.sweep.RunSpec``) is finished, in its own directory or in another grid's
    (``sweep.same_run_elsewhere``), and not on another draw of its dataset (``generate.other_draw``), as
    ``find_study_runs`` reads runs."""
    from znsac import sweep

    found = Path(run.out) if sweep.is_finished(run.out) else sweep.same_run_elsewhere(run.out, run.config)
    if found is None:
        return False
    stored = json.loads((Path(found) / results.CONFIG_FILE).read_text())
    return not _on_other_draw(stored["config"], stored.get("meta", {}), entries)


def study_progress(results_dir: str | os.PathLike = DEFAULT_RESULTS, budget: str = "reduced",
                   cpu: str | None = None) -> pd.DataFrame:
    """How far each part of the study is: per part, the runs it needs (``znsac.sweep.expand``), how
    many are finished (in their own directory or, shared, in another grid's; or as the bf16 twin of
    the grid ``<grid>_bf16`` for an algorithm whose bf16 side-by-side has passed, as the pages read
    them; not on another draw: ``_read_as_finished``), how many of those are bf16, how many
    datasets have all their runs, and the CPU-hours the
    runs left would take at one CPU's measured speeds (``sweep.core_s_per_step``; at bf16's where the grid
    has a bf16 twin and the algorithm passed, as ``study/queue.txt`` then runs them), and how many of
    those hours are on datasets sampled in the native arithmetic (``generate.sampled_natively``): only a
    CPU that re-makes those datasets can train them (the data chapter). Counts files only: nothing is
    trained.

    The CPU is ``cpu`` (a label, ``train.cpu_label``), else the one the records timed most (``reference_cpu``),
    named in the frame's ``attrs["cpu"]``: the CPUs of the study differ up to 8x in speed, so an estimate pooled
    over them moved with whichever CPU ran last (session 35: the baselines from 140 to 179 hours with no baseline
    run added, as a slow CPU's IQL lines became the latest). :func:`hours_left_by_cpu` gives every CPU's."""
    from znsac import sweep

    root = repo_path(results_dir)
    cpu = cpu or reference_cpu(root)
    left = _study_left(root, budget)
    rates = sweep.measured_rates(root, cpu=cpu) if root.exists() else {}
    frame = pd.DataFrame([{**row, **_hours_left(runs, rates)} for row, runs in left])
    frame.attrs["cpu"] = cpu
    return frame


def reference_cpu(results_dir: str | os.PathLike = DEFAULT_RESULTS) -> str | None:
    """The CPU label (``train.cpu_label``) with the most finished attempts timed under ``results_dir``
    (``sweep.timed_cpus``; the earliest such, on a tie), or ``None`` where none has one."""
    from znsac import sweep

    counts = sweep.timed_cpus(repo_path(results_dir))
    return max(counts, key=counts.get) if counts else None


def hours_left_by_cpu(results_dir: str | os.PathLike = DEFAULT_RESULTS, budget: str = "reduced") -> pd.DataFrame:
    """The study's runs left (``study_progress``'s, over all its parts) costed at each CPU's measured speeds
    (``sweep.measured_rates`` with its label), one row per CPU that the records timed: the attempts timed on it,
    the core-hours left, and of them those on the native datasets, which only some CPUs can train (the data
    chapter's reproduction table says which)."""
    from znsac import sweep

    root = repo_path(results_dir)
    runs = [r for _, part in _study_left(root, budget) for r in part]
    rates = sweep.measured_rates_by_cpu(root)
    rows = [{"CPU": cpu, "attempts timed": n, **_hours_left(runs, rates[cpu])}
            for cpu, n in sweep.timed_cpus(root).items()]
    return pd.DataFrame(rows, columns=["CPU", "attempts timed", "CPU-hours left (estimate)",
                                       "of them on native datasets"])


def _study_left(root: Path, budget: str) -> list[tuple[dict, list]]:
    """Per part of ``STUDY_PARTS``: its row of counts (``study_progress``'s first columns), and its runs left
    (``sweep.RunSpec``s; a bf16 twin in place of the fp32 run where its algorithm passed)."""
    from znsac import sweep
    from znsac.generate import manifest_datasets

    passed = bf16_passed(root) if root.exists() else set()
    entries = manifest_datasets(MANIFEST)
    out = []
    for part, grid, algos in STUDY_PARTS:
        runs = sweep.expand(grid, budget, root, algos=algos)
        done = [r for r in runs if _read_as_finished(r, entries)]
        finished = {r.name for r in done}
        twins: dict[str, sweep.RunSpec] = {}
        in_bf16 = 0
        if f"{grid}_bf16" in sweep.GRIDS:  # a bf16 twin counts where the book reads it (find_study_runs)
            twins = {r.name: r for r in sweep.expand(f"{grid}_bf16", budget, root, algos=algos)
                     if canonical_algo(r.config.algo, r.config.q_normalization) in passed}
            made = {n for n, r in twins.items() if n not in finished and _read_as_finished(r, entries)}
            finished |= made
            in_bf16 = len(made)
        per_ds: dict[str, list[bool]] = {}
        for r in runs:
            per_ds.setdefault(r.dataset, []).append(r.name in finished)
        out.append(({"part": part, "grid": grid, "runs": len(runs), "finished": len(finished),
                     "of them bf16": in_bf16,
                     "datasets complete": f"{sum(all(v) for v in per_ds.values())} of {len(per_ds)}"},
                    [twins.get(r.name, r) for r in runs if r.name not in finished]))
    return out


def _hours_left(runs: Sequence, rates: dict) -> dict[str, float]:
    """The core-hours of ``runs`` (``sweep.RunSpec``s) at ``rates`` (``sweep.core_s_per_step``), all and those on
    the native datasets (``generate.sampled_natively``)."""
    from znsac import sweep
    from znsac.generate import sampled_natively

    native = functools.cache(lambda dataset: sampled_natively(dataset, MANIFEST))
    left_s = [(r.dataset, sweep.core_s_per_step(r.config, rates)[0] * r.config.steps) for r in runs]
    return {"CPU-hours left (estimate)": sum(s for _, s in left_s) / 3600,
            "of them on native datasets": sum(s for d, s in left_s if native(d)) / 3600}


#: Runs trained on other draws of our datasets (``generate.other_draw``), kept apart from the study's.
VARIANT_RESULTS = "data/variant_results"


def draw_comparison(variant_dir: str | os.PathLike = VARIANT_RESULTS, results_dir: str | os.PathLike = DEFAULT_RESULTS
                    ) -> tuple[pd.DataFrame, stats.Comparison | None]:
    """The finished runs under ``variant_dir`` that trained on another draw of one of our datasets (the
    manifest's recipe, other arrays: ``generate.other_draw``), each beside its twin, the study's run of
    the same config and seed on the committed draw (``find_study_runs``).

    Returns ``(per_run, comparison)``. ``per_run``: one row per run of a cell that has runs on both
    draws; columns variant, dataset_name, seed, draw (``committed`` or ``other``), arrays (the first 12
    hex digits of the dataset's ``array_hash``), dataset_return (its behaviour return), dataset_samples,
    cpu (``run_cpu``) and score (Table 1's statistic). ``comparison``: ``stats.compare`` of "the other
    draw scores higher", a cell (variant and dataset) for a task, or None where no cell has both."""
    from znsac.generate import manifest_datasets

    entries = manifest_datasets(MANIFEST)
    other = [r for r in _finished([repo_path(variant_dir)]) if _on_other_draw(r.config, r.meta, entries)]
    keys = {_identity_key(r.config) for r in other}
    variants = sorted({(r.config["algo"], r.config["q_normalization"]) for r in other})
    twins = [r for r in find_study_runs(results_dir, variants, sorted({canonical_dataset(r.config["dataset"]) for r in other}))
             if _identity_key(r.config) in keys] if other else []
    twin_keys = {_identity_key(r.config) for r in twins}
    other = [r for r in other if _identity_key(r.config) in twin_keys]
    cols = ["variant", "dataset_name", "seed", "draw", "arrays", "dataset_return", "dataset_samples", "cpu", "score"]
    if not other:
        return pd.DataFrame(columns=cols), None
    draw = {str(r.path): "other" for r in other} | {str(r.path): "committed" for r in twins}
    by_path = {str(r.path): r for r in other + twins}
    per_run = run_scores(Runs("study", other + twins).evals())
    per_run["draw"] = per_run["run"].map(draw)
    md = {p: r.meta.get("dataset", {}).get("metadata", {}) for p, r in by_path.items()}
    per_run["arrays"] = per_run["run"].map(lambda p: str(md[p].get("array_hash", ""))[:12])
    per_run["dataset_return"] = per_run["run"].map(lambda p: md[p].get("return_mean", float("nan")))
    per_run["dataset_samples"] = per_run["run"].map(lambda p: md[p].get("samples"))
    per_run["cpu"] = per_run["run"].map(lambda p: run_cpu(by_path[p]))
    per_run["cell"] = per_run["variant"] + " on " + per_run["dataset_name"]
    cmp = stats.compare(per_run, "other", "committed", by="draw", task="cell")
    per_run = per_run.sort_values(["variant", "dataset_name", "draw", "seed"], ignore_index=True)
    return per_run[cols], cmp


def run_cpu(rec: results.RunRecord) -> str:
    """The CPU model that a run's last finished attempt ran on (its ``end`` line's ``cpu`` in the sweep's
    attempt log), or "not recorded" (a run outside a sweep, or a line older than the field). Where an attempt
    preloaded ``study/mkl_intel_cpu.c`` (MKL's Intel kernels on an AMD CPU: its ``start`` line's
    ``ld_preload``), that is said, with "part of the run" where an attempt from step 0 did not."""
    from znsac import sweep
    from znsac.train import mkl_intel_preloaded

    attempts = sweep.read_attempts(rec.path)
    ends = [a for a in attempts if a.get("event") == "end" and a.get("status") == "done"]
    if not ends:
        return "not recorded"
    cpu = ends[-1].get("cpu", "not recorded")
    preloaded = [a for a in attempts if a.get("event") == "start" and mkl_intel_preloaded(a.get("ld_preload"))]
    if preloaded:
        cpu += ", MKL's Intel kernels" + ("" if min(a.get("from_step", 0) for a in preloaded) == 0
                                          else " (part of the run)")
    return cpu


def compute_table(records: Sequence[results.RunRecord], by_stack: bool = False) -> pd.DataFrame:
    """What the runs cost, per algorithm, precision and machine: runs, gradient steps, process time
    (training with its evaluations, as each run's ``done.json`` records it, divided by the number of
    runs that shared its process, ``stacked_runs``) and seconds per 1,000 steps, and the device with
    its CPU model (``run_cpu``): the study's CPUs differ in speed, so rates of different machines are
    not pooled. With ``by_stack``, the rows are also split by ``stacked_runs`` (a column "runs per
    process"): what stacking saves per run on each machine (``stacking_table``)."""
    rows = []
    for r in records:
        done = r.done or {}
        share = max(int(done.get("stacked_runs", 1)), 1)
        rows.append({"algo": r.config["algo"], "precision": run_precision(r),
                     "steps": int(done.get("steps", r.config["steps"])),
                     "wall_s": float(done.get("wall_s", float("nan"))) / share,
                     "device": f"{r.meta.get('device', '?')} ({run_cpu(r)})", "runs per process": share})
    df = pd.DataFrame(rows)
    keys = ["algo", "precision", "device"] + (["runs per process"] if by_stack else [])
    columns = ["algorithm", "precision", "runs", "steps", "wall-clock hours", "s per 1k steps", "device"]
    columns = columns + (["runs per process"] if by_stack else [])
    if df.empty:
        return pd.DataFrame(columns=columns)
    out = (df.groupby(keys).agg(runs=("steps", "size"), steps=("steps", "sum"), wall_s=("wall_s", "sum"))
           .reset_index())
    out["s per 1k steps"] = 1000 * out["wall_s"] / out["steps"]
    out["wall-clock hours"] = out["wall_s"] / 3600
    out["algorithm"] = out["algo"].map(lambda a: ALGO_LABELS.get(a, a))
    return out[columns]


def stacking_table(records: Sequence[results.RunRecord]) -> pd.DataFrame:
    """What a stack of runs in one process (``--seeds``: one stacked agent) costs per run against a single run
    of the same algorithm and precision on the same machine: ``compute_table(by_stack=True)``'s rows of each
    (algorithm, precision, device) that has single runs and stacked ones, with "cost per run against a single
    run" (its seconds per 1k steps over the single runs'). The queue's deadline cuts a stack that would end
    too late to the seeds that fit (``znsac sweep --until``); this says what that costs per run. The runs of
    a row trained at other times, some beside another job on the second core, so a ratio is a measurement
    of the study's conditions, not a benchmark (``make bench`` is that)."""
    t = compute_table(records, by_stack=True)
    cols = ["algorithm", "precision", "device", "runs per process", "runs", "s per 1k steps",
            "cost per run against a single run"]
    parts = []
    for _, g in t.groupby(["algorithm", "precision", "device"], sort=True):
        single = g[g["runs per process"] == 1]
        if len(single) and (g["runs per process"] > 1).any():
            parts.append(g.assign(**{"cost per run against a single run":
                                     g["s per 1k steps"] / float(single["s per 1k steps"].iloc[0])}))
    if not parts:
        return pd.DataFrame(columns=cols)
    return pd.concat(parts, ignore_index=True).sort_values(
        ["algorithm", "precision", "device", "runs per process"], ignore_index=True)[cols]


# --------------------------------------------------------------------------- Sphinx: MathJax offline


#: Where ``make book`` installs the npm package mathjax@3 (see the Makefile).
LOCAL_MATHJAX = REPO / "_build" / "mathjax" / "node_modules" / "mathjax"


def setup(app):
    """A Sphinx extension (``_config.yml``): serve MathJax from the local npm package when ``make
    book`` installed it, so the book renders its equations offline; else leave the CDN default."""

    def use_local_mathjax(app):
        if (LOCAL_MATHJAX / "es5" / "tex-chtml.js").is_file():
            app.config.html_static_path = [*app.config.html_static_path, str(LOCAL_MATHJAX)]
            app.config.mathjax_path = "es5/tex-chtml.js"

    app.connect("builder-inited", use_local_mathjax)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
