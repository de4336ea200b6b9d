"""The ``znsac`` command line: the only place that parses arguments.

Every failure the project foresees (a bad file, a bad parameter, a refused overwrite) prints one line
``znsac: error: ...`` and exits with status 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from znsac.config import Config, config_fields
from znsac.errors import ConfigError, ZnsacError

_TRUE, _FALSE = {"true", "1", "yes", "on"}, {"false", "0", "no", "off"}


def parse_field_value(name: str, text: str):
    """Parse the command-line text of Config field ``name`` by its annotation (strict booleans:
    ``--normalize-states false`` is False, unlike argparse's ``type=bool``)."""
    fields = {f.name: f for f in config_fields()}
    if name not in fields:
        raise ConfigError(f"{name}: not a parameter of the run config")
    kinds = [k.strip() for k in str(fields[name].type).split("|")]
    low = text.strip().lower()
    if "str" in kinds and low == "auto":
        return "auto"
    if "None" in kinds and low in ("none", "null", ""):
        return None
    for kind in kinds:
        try:
            if kind == "bool":
                if low in _TRUE:
                    return True
                if low in _FALSE:
                    return False
                continue
            if kind == "int":
                return int(text)
            if kind == "float":
                return float(text)
        except ValueError:
            continue
    if kinds == ["str"] or kinds == ["str", "None"]:
        return text
    raise ConfigError(f"{name}: cannot read {text!r} as {' or '.join(kinds)}")


def _add_config_flags(p: argparse.ArgumentParser) -> None:
    defaults = Config(algo="znsac_bc")
    for f in config_fields():
        flag = "--" + f.name.replace("_", "-")
        p.add_argument(flag, dest=f.name, metavar=f.name.upper(), default=None,
                       help=f"(default: {getattr(defaults, f.name)!r} for znsac_bc; auto fields follow --algo)")


def config_from_args(ns: argparse.Namespace, **overrides) -> Config:
    values = {}
    for f in config_fields():
        text = getattr(ns, f.name, None)
        if text is not None:
            values[f.name] = parse_field_value(f.name, text)
    values.update(overrides)
    return Config(**values)


# --------------------------------------------------------------------------- commands


def _cmd_train(ns) -> int:
    from znsac.train import run_name, train_many

    seeds = [int(s) for s in ns.seeds.split(",")] if ns.seeds else None
    if seeds:
        configs = [config_from_args(ns, seed=s) for s in seeds]
    else:
        configs = [config_from_args(ns)]
    if ns.out is None:
        outs = [Path("runs") / run_name(c) for c in configs]
    elif len(configs) == 1:
        outs = [Path(ns.out)]
    else:
        outs = [Path(ns.out) / f"seed{c.seed}" for c in configs]
    records = train_many(configs, outs, progress=not ns.no_progress)
    for rec in records:
        print(f"{rec.path}: {rec.status}, score {rec.score:.2f} "
              f"(mean D4RL-normalized score of the final {rec.config['final_evals']} evaluations)")
    return 0


def _cmd_data_info(ns) -> int:
    from znsac import data

    d = data.info(ns.dataset, mode=ns.mode)
    print(json.dumps(d, indent=2, sort_keys=True, default=str) if ns.json else data.format_info(d))
    return 0


def _cmd_data_make(ns) -> int:
    from znsac import generate

    if ns.name == "all":
        done = generate.make_all(size=ns.size, workers=ns.workers, arithmetic=ns.arithmetic)
        for key, names in done.items():
            print(f"{key}: {', '.join(names) if names else '-'}")
    else:
        print(generate.make_dataset(ns.name, size=ns.size, workers=ns.workers, arithmetic=ns.arithmetic))
    return 0


def _cmd_data_verify(ns) -> int:
    from znsac import generate

    if ns.name == "all":
        from znsac.data import KINDS, TASKS

        made = generate.manifest_datasets()
        every = [f"znsac-{env}-{kind}-v5" for env in TASKS for kind in KINDS]
        names = [n for n in every if n in made]
        missing = [n for n in every if n not in made]
        if missing:
            print(f"not in the manifest (not made yet), not verified: {', '.join(missing)}")
    else:
        names = [ns.name]
    for name in names:
        res = generate.verify(name, workers=ns.workers)
        print(f"{res['name']}: hash {res['array_hash'][:12]} matches the manifest")
    return 0


def _cmd_data_behaviour(ns) -> int:
    from znsac import generate

    generate.train_behaviour(ns.task, ns.out, env_steps=ns.env_steps, seed=ns.seed)
    return 0


def _cmd_data_select(ns) -> int:
    from znsac import generate

    generate.select_policies(ns.task, ns.run)
    return 0


def _parse_overrides(items) -> dict:
    """``--set field=value`` pairs as Config values (parsed as ``znsac train`` parses its flags)."""
    out = {}
    for item in items or ():
        name, sep, text = item.partition("=")
        name = name.strip().replace("-", "_")
        if not sep:
            raise ConfigError(f"--set: expected FIELD=VALUE, got {item!r}")
        out[name] = parse_field_value(name, text)
    return out


def _cmd_sweep(ns) -> int:
    from znsac import sweep

    if ns.list:
        print(sweep.format_grids(ns.results))
        return 0
    if ns.target is None:
        raise ConfigError(f"sweep: name a grid ({', '.join(sweep.GRIDS)}), status, or --list")
    if ns.target == "status":
        print(sweep.format_status(sweep.sweep_status(ns.results)))
        return 0
    runs = sweep.expand(ns.target, ns.budget, ns.results, datasets=ns.datasets, algos=ns.algos, seeds=ns.seeds,
                        data_dir=ns.data_dir, overrides=_parse_overrides(ns.set))
    if ns.dry_run:
        rates = sweep.measured_rates(ns.results)
        secs = sum(sweep.core_s_per_step(r.config, rates)[0] * r.config.steps for r in runs)
        for r in runs:
            print(r.out)
        print(f"{len(runs)} runs, about {secs / 3600:,.1f} CPU-hours")
        return 0
    try:
        until = sweep.parse_until(ns.until) if ns.until is not None else None
        report = sweep.run_sweep(runs, backend=ns.backend, workers=ns.workers, address=ns.address,
                                 group_size=ns.group_size, grid=ns.target, budget=ns.budget, until=until)
    except KeyboardInterrupt:
        print("znsac sweep: interrupted; the same command resumes the sweep (finished runs are kept, the others "
              "resume from their last checkpoints)", file=sys.stderr)
        return 130
    print(f"znsac sweep: {ns.target} --budget {ns.budget}: {len(report.skipped) + len(report.done)} done, "
          f"{len(report.diverged)} diverged, {len(report.failed)} failed, {len(report.busy)} held elsewhere, "
          + (f"{len(report.deferred)} deferred (past --until), " if report.deferred else "")
          + f"of {report.total} runs ({report.wall_s:.1f} s)")
    for name, error in report.failed.items():
        print(f"  failed: {name}: {error}")
    return 0 if report.ok else 1


def notebook_path(name: str) -> Path:
    """``ablation`` or ``notebooks/ablation.ipynb`` -> the notebook's path (ConfigError if none)."""
    path = Path(name)
    if not path.suffix:
        path = Path(__file__).resolve().parents[1] / "notebooks" / f"{name}.ipynb"
    if not path.is_file():
        known = sorted(p.stem for p in (Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))
        raise ConfigError(f"notebook: {name!r} not found; the notebooks are {', '.join(known)}")
    return path


def check_notebook_parameters(path: Path, names) -> dict:
    """The declared parameters of a notebook; ConfigError naming any of ``names`` it does not declare
    (papermill itself only warns and runs on)."""
    import papermill

    declared = papermill.inspect_notebook(str(path))
    unknown = [n for n in names if n not in declared]
    if unknown:
        raise ConfigError(f"{', '.join(unknown)}: not a parameter of {path.name} (its parameters: "
                          f"{', '.join(declared)})")
    return declared


def _cmd_notebook(ns) -> int:
    import papermill
    import yaml

    path = notebook_path(ns.notebook)
    params = {}
    for key, text in ns.p or []:
        params[key] = yaml.safe_load(text)  # numbers, lists and booleans as papermill's -p reads them
    for key, text in ns.r or []:
        params[key] = text
    check_notebook_parameters(path, params)
    Path(ns.output).parent.mkdir(parents=True, exist_ok=True)
    papermill.execute_notebook(str(path), ns.output, parameters=params, kernel_name="python3",
                               cwd=str(path.parent), progress_bar=False)
    print(ns.output)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="znsac", description="ZNSAC-BC reproducibility study: train offline-RL agents, make and inspect datasets.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks instead of one-line errors")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("train", help="train an agent with the paper's protocol and write a run record")
    _add_config_flags(p)
    p.add_argument("--seeds", help="comma-separated seeds trained together in one process (overrides --seed)")
    p.add_argument("--out", help="run directory (with --seeds: a parent, one seed<N>/ per seed)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_train)

    pd_ = sub.add_parser("data", help="D4RL-format datasets: inspect, make, verify, behaviour policies")
    dsub = pd_.add_subparsers(dest="data_command", required=True)
    q = dsub.add_parser("info", help="validate a dataset file and print what it holds")
    q.add_argument("dataset", help="a D4RL name (hopper-medium-v2), one of ours (hopper-medium) or a path")
    q.add_argument("--mode", default="qlearning", choices=["qlearning", "stored"])
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.set_defaults(func=_cmd_data_info)
    q = dsub.add_parser("make", help="make one of our datasets (or all twenty) from the committed behaviour policies")
    q.add_argument("name", help="e.g. hopper-medium, or all")
    q.add_argument("--size", type=int, default=1_000_000, help="samples per dataset (default 1M)")
    q.add_argument("--workers", type=int, default=1, help="collection processes, e.g. one per core (the arrays "
                   "do not depend on it; default 1)")
    q.add_argument("--arithmetic", help="native or portable (generate.ARITHMETICS): the policy forward's, for the "
                   "kinds sampled from a policy (default: the manifest entry's; portable for a new dataset). Another "
                   "than the entry's replaces the entry: runs trained on the old dataset no longer match it")
    q.set_defaults(func=_cmd_data_make)
    q = dsub.add_parser("verify", help="regenerate a dataset and compare its hash with the manifest")
    q.add_argument("name", help="e.g. hopper-medium, or all (every dataset the manifest holds)")
    q.add_argument("--workers", type=int, default=1, help="collection processes (default 1)")
    q.set_defaults(func=_cmd_data_verify)
    q = dsub.add_parser("behaviour", help="train a behaviour policy with online SAC (resumable)")
    q.add_argument("task", help="hopper, halfcheetah, walker2d or ant")
    q.add_argument("--out", required=True, help="run directory (checkpoints, snapshots, progress.csv)")
    q.add_argument("--env-steps", type=int, default=1_000_000)
    q.add_argument("--seed", type=int, default=0)
    q.set_defaults(func=_cmd_data_behaviour)
    q = dsub.add_parser("select", help="pick the expert and medium policies of a behaviour run and commit them")
    q.add_argument("task")
    q.add_argument("--run", required=True, help="the behaviour run directory")
    q.set_defaults(func=_cmd_data_select)

    p = sub.add_parser("sweep", help="the Table 1 and ablation grids as resumable sweeps (local cores or Ray)",
                       description="Train a named grid of runs, resumably: finished runs are skipped, killed ones "
                                   "resume from their checkpoints. `znsac sweep status` shows where sweeps stand.")
    p.add_argument("target", nargs="?", help="a grid (table1, ablation, rho_sweep) or status")
    p.add_argument("--list", action="store_true", help="list the grids, their budgets and the compute they take")
    p.add_argument("--budget", default="reduced", choices=["smoke", "reduced", "full"],
                   help="steps, seeds and evaluation cadence (full: the paper's protocol; default reduced)")
    p.add_argument("--results", default="runs/sweeps",
                   help="results root, a path every worker sees (runs go to RESULTS/GRID/BUDGET/RUN)")
    p.add_argument("--backend", default="local", choices=["local", "ray"])
    p.add_argument("--address", help="Ray cluster address (auto, ray://host:10001); none: a local Ray instance")
    p.add_argument("--workers", type=int, help="processes at a time (local) or CPUs of a local Ray instance "
                                               "(default: all cores)")
    p.add_argument("--group-size", type=int, default=8, help="most runs stacked in one process (default 8)")
    p.add_argument("--until", metavar="TIME",
                   help="start only what should finish by TIME (ISO, UTC: 2026-12-16T16:50; or +170m, +2.5h), at "
                        "the measured speed of earlier runs; the rest is deferred (local backend)")
    p.add_argument("--datasets", help="comma-separated names or patterns (hopper-*, hopper-medium-v2)")
    p.add_argument("--algos", help="comma-separated subset of the grid's algorithms, named as its runs are "
                   "(SAC-BC with the z-score is znsac_bc)")
    p.add_argument("--seeds", help="seeds, e.g. 0,1 or 0-4 (default: the budget's)")
    p.add_argument("--data-dir", help="read each dataset from its standard file name in this directory")
    p.add_argument("--set", action="append", metavar="FIELD=VALUE",
                   help="another run config field for every run (repeatable), e.g. --set device=cuda")
    p.add_argument("--dry-run", action="store_true", help="print the run directories and the compute, train nothing")
    p.set_defaults(func=_cmd_sweep)
    q = sub.add_parser("notebook", help="run a notebook with papermill, checking its parameters first")
    q.add_argument("notebook", help="ablation, rho_sweep, gradient_sign, table1, figure2, or a path")
    q.add_argument("output", help="where the executed notebook goes (e.g. _build/papermill/ablation.ipynb)")
    q.add_argument("-p", nargs=2, action="append", metavar=("NAME", "VALUE"), help="a parameter (parsed as YAML)")
    q.add_argument("-r", nargs=2, action="append", metavar=("NAME", "VALUE"), help="a raw string parameter")
    q.set_defaults(func=_cmd_notebook)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    ns = parser.parse_args(argv)
    try:
        return ns.func(ns)
    except ZnsacError as err:
        if ns.debug:
            raise
        print(f"znsac: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("znsac: interrupted; a rerun with the same --out resumes from the last checkpoint", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
