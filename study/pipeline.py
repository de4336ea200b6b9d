"""The study's long jobs, resumable: run it again after a stop and every step skips what is finished.

    python study/pipeline.py data TASK [TASK ...]   per task in turn: behaviour SAC, selection, datasets
    python study/pipeline.py data --queue [FILE]    the datasets the queue's lines need, in its order
    python study/pipeline.py queue [FILE]           the sweeps of study/queue.txt, one after the other
    python study/pipeline.py queue --data-first [FILE]   ``data --queue``, then ``queue``, in one process
    python study/pipeline.py preload                the LD_PRELOAD a sweep gets here (``sweep_env``; empty: none)
    python study/pipeline.py supersede              move the runs on datasets the manifest has since replaced
                                                    out of data/results (``supersede``), so the queue retrains them
    python study/pipeline.py convert TASK           re-make TASK's medium, expert and medium-expert in the portable
                                                    arithmetic, then ``supersede`` (``convert``): the runs on the
                                                    old ones leave data/results, and the queue trains them again
    python study/pipeline.py stage                  ``git add`` the files of the finished runs not yet committed
                                                    (``stage_finished``): unfinished runs and checkpoints stay out

``data``: ``znsac.generate.train_behaviour`` (1M env steps, hopper 300k; checkpoints every 10k env steps
under ``$ZNSAC_RUNS/behaviour/<task>-s0``, default /root/znsac_runs; first rebuilt from
``data/runpacks/<task>-s0`` by ``unpack_run`` where that pack is ahead of the run) and ``select_policies``, both skipped
when ``data/behaviour/<task>/behaviour.json`` exists (the policies are committed), then the task's datasets
that the manifest lacks or that data/datasets does not hold (a fresh machine re-makes them from the
committed policies).

``data --queue``: only the datasets that the queue's lines have runs left on and this machine lacks, in the
order the queue needs them (``data_for_queue``); start the queues beside it, and each line runs once its
datasets are made.

A machine that does not reproduce the committed datasets (``generate.other_draw``: on the AMD EPYC of
sessions 10-14, without AVX-512, MKL's matmuls draw other actions) gets none of the kinds sampled from a
policy (``generate.SAMPLED_KINDS``) in the native arithmetic (``generate.ARITHMETICS``): ``make_dataset``
refuses the first one it makes there, the job does not try the others, and the queues train on the portable,
random and medium-replay datasets, which that machine reproduces (the data chapter). Where a random or
medium-replay dataset is refused too, the data job stops and the queues train nothing.

``queue --data-first``: on a fresh 2-core machine, each core's job: it makes the queue's datasets, then
becomes a queue. Start one on each core (``study/run.sh queue-data-first`` twice): each claims a dataset before
it makes it (``_claim``: a lock file under data/datasets, and one per task for the medium, expert and
medium-expert, whose rollouts a job keeps for the medium-expert), so the two split the datasets and neither
makes one the other is making. There are never more jobs than cores. With ``ZNSAC_UNTIL`` a job makes only
the datasets whose runs the session can train (``data_for_queue``), and later makes the next one whenever
every line with runs left waits for one. (Until session 29 a plain ``queue`` ran beside one data job and
waited: on session 29's fresh Xeon the first two native Table 1 datasets took some 10 minutes each, one core
idle meanwhile.) A data job beside two queues put three processes on two cores (session 10, an AMD EPYC):
BCQ trained at 122 ms per step there against 60 ms beside one other process, and the data job itself slowed
as much.

``queue``: each line ``GRID DATASETS [ALGOS]`` is ``znsac sweep GRID --budget reduced --datasets DATASETS
--algos ALGOS --workers 1 --results data/results``, run for those of its datasets that are made already
(so that no sweep makes a dataset the data job is making). After each sweep the file is read again and the
first line with runs left goes next: a line whose datasets appear later (the data job made them) takes its
place in the order, and the file may be edited while the queue runs. On a machine that re-makes the datasets
sampled in the native arithmetic (an AVX-512 Xeon), every line's part on those comes first (``_native_first``):
no other machine can train it. When every line with runs left waits
for a dataset, the queue polls every ``POLL_S`` seconds; it ends when no line has runs left, or when the
datasets they wait for are all ones this machine refuses to make (``_makeable``: an AMD EPYC and the native
medium, expert and medium-expert), since no data job here will make them. A sweep that
ends with runs of its line still unfinished (a failed run) is not tried again by the same queue process.
With ``ZNSAC_UNTIL`` set (``+170m`` or an ISO time, UTC: ``znsac.sweep.parse_until``, read once at the
start) every sweep gets ``--until``: it starts only the stacks expected to finish by then and defers the
rest, and the queue ends when that time has passed or no line has a run that fits. On a CPU without native
bf16 (``znsac.train.native_bf16``: bf16 is emulated there, slower than fp32) a bf16 twin line runs its fp32
grid and a ``bf16_check`` line is skipped (``grid_here``). On an AMD CPU the sweeps preload
``study/mkl_intel_cpu.c`` (``mkl_intel_path``; ``ZNSAC_MKL_INTEL_PATH=0`` turns it off), so that torch's MKL
runs its Intel kernels there (``sweep_env``; ``study/run.sh sweep`` takes it too); each run's attempt log records
the preload. The data commands (``data``, ``queue``) preload it only on an AMD CPU with AVX-512 (``data_preload``):
there it re-makes the native datasets, which it refuses without it, and a queue's native lines go first only where
the records made under it are read (``_native_first``).
"""

from __future__ import annotations

import fcntl
import fnmatch
import functools
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RUNS = Path(os.environ.get("ZNSAC_RUNS", "/root/znsac_runs"))
STEPS = {"hopper": 300_000}


def _not_made(names: list[str]) -> list[str]:
    """Those of ``names`` (``hopper-medium``) that the manifest lacks or whose file is not in data/datasets."""
    from znsac import generate

    made = generate.manifest_datasets()
    return [n for n in names if f"znsac-{n}-v5" not in made
            or not (generate.DEFAULT_DATASET_DIR / made[f"znsac-{n}-v5"]["file"]).is_file()]


#: What this process has learnt that the machine does not reproduce (``make_dataset`` refused it): an arithmetic
#: (``generate.ARITHMETICS``) after a dataset of a kind sampled from a policy in it (``generate.SAMPLED_KINDS``;
#: the cause, the policy's forward pass, draws every such kind of that arithmetic otherwise: the three native
#: ones tried in session 10 all were), "all" after any other.
_refused: set[str] = set()


def _cause(name: str) -> str:
    """What dataset ``name`` (``hopper-medium``) is refused with on a machine that does not reproduce it
    (``_refused``): the arithmetic of a sampled kind (``generate.dataset_arithmetic``), else "all"."""
    from znsac import generate

    return generate.dataset_arithmetic(name) if generate.name_is_sampled(name) else "all"


def _learn_refused() -> None:
    """Add to ``_refused`` what the reproduction records say machines like this one refused
    (``generate.refused_here``): the native hopper-medium took a fresh AMD EPYC 7 minutes to be refused again
    each session. Read again at each call (some twenty small files), so that a job learns what the other data
    job was refused (``make_dataset`` writes the record before it refuses)."""
    from znsac import generate

    for rec in generate.refused_here():
        name = rec["dataset"].removeprefix("znsac-").removesuffix("-v5")
        cause = _cause(name)
        if cause not in _refused:
            _refused.add(cause)
            where = Path(rec["path"])
            where = where.relative_to(REPO) if where.is_relative_to(REPO) else where
            say(f"{name} was refused on a machine like this one before ({where}): "
                + (f"no dataset sampled from a policy in the {cause} arithmetic is made here" if cause != "all"
                   else "no dataset is made here"))

#: Where the data jobs claim what they make (``_claim``): a lock file per dataset, and one per task for the kinds
#: sampled from its policies, which share rollouts (``data_for_queue``' cache). Git ignores data/datasets.
CLAIMS_DIR = REPO / "data" / "datasets"


def _claim_key(name: str) -> str:
    """What a data job claims to make dataset ``name`` (``hopper-medium``): the task's sampled kinds together
    (``hopper-sampled``: a job keeps their medium and expert rollouts for the medium-expert), else the dataset."""
    from znsac import generate

    return f"{name.split('-', 1)[0]}-sampled" if generate.name_is_sampled(name) else name


def _claim(key: str):
    """An open lock file that holds ``key`` (``_claim_key``) for this job until it is closed (or the process ends),
    or None where another job holds it: two data jobs (``queue --data-first`` on each core of a fresh machine)
    split the datasets between them, and neither makes what the other is making."""
    CLAIMS_DIR.mkdir(parents=True, exist_ok=True)
    f = open(CLAIMS_DIR / f".making-{key}.lock", "w")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        return None
    return f


def _makeable(names: list[str]) -> list[str]:
    """Those of ``names`` (``hopper-medium``) that this process has not learnt this machine refuses (``_refused``,
    with what the committed records say: ``_learn_refused``)."""
    _learn_refused()
    if "all" in _refused:
        return []
    return [n for n in names if _cause(n) not in _refused]


def _make(name: str, **kwargs) -> bool:
    """``generate.make_dataset`` of ``name`` (``hopper-medium``); False where it is refused, which ``_refused``
    then records (and says): the datasets this machine does not reproduce are not tried again."""
    from znsac import generate
    from znsac.errors import OtherDrawError

    try:
        generate.make_dataset(f"znsac-{name}-v5", progress=False, **kwargs)
        return True
    except OtherDrawError as e:
        cause = _cause(name)
        _refused.add(cause)
        say(f"refused: {e}")
        say(f"no dataset sampled from a policy (medium, medium-expert, expert) in the {cause} arithmetic is made "
            "here; the others still are" if cause != "all" else "no dataset is made here")
        return False


def say(msg: str) -> None:
    print(f"{time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())} {msg}", flush=True)


def data(tasks: list[str]) -> None:
    from znsac import generate
    from znsac.data import KINDS

    for task in tasks:
        out = RUNS / "behaviour" / f"{task}-s0"
        steps = STEPS.get(task, 1_000_000)
        if (generate.DEFAULT_BEHAVIOUR_DIR / task / generate.BEHAVIOUR_FILE).is_file():
            # committed policies: no training (on a fresh machine there is no run to resume)
            say(f"{task}: behaviour policies committed ({generate.DEFAULT_BEHAVIOUR_DIR / task})")
        else:
            pack = REPO / "data" / "runpacks" / f"{task}-s0"
            if (pack / generate.PACK_FILE).is_file():  # a run that an earlier session packed (run.sh pack)
                say(f"{task}: {generate.unpack_run(pack, out)} (from {pack})")
            say(f"{task}: behaviour SAC to {steps} env steps ({out})")
            say(f"{task}: {generate.train_behaviour(task, out, env_steps=steps, seed=0, checkpoint_every=10_000, progress=False)}")
            say(f"{task}: selecting the expert and medium policies")
            generate.select_policies(task, out, progress=False)
        kinds = [name.split("-", 1)[1] for name in _not_made([f"{task}-{k}" for k in KINDS])]
        if kinds:
            say(f"{task}: making {', '.join(kinds)}")
            say(f"{task}: {generate.make_all(tasks=[task], kinds=kinds, progress=False)}")
        say(f"{task}: done")


POLL_S = 120

#: The C source of the preload that gives MKL its Intel kernels on an AMD CPU (its comment says why and what it
#: measured); ``mkl_intel_path`` builds it under ``$ZNSAC_RUNS/lib``.
MKL_INTEL_CPU_C = REPO / "study" / "mkl_intel_cpu.c"

#: Run under the preload before it is used: MKL's fp32 products of BCQ's sizes, stacked (``bmm``) and plain, against
#: numpy's float64 product of the same numbers.
_MKL_CHECK = """
import numpy as np, torch
torch.manual_seed(0)
a, w = torch.randn(2, 2560, 750), torch.randn(2, 750, 300)
ref = np.matmul(a.double().numpy(), w.double().numpy())
tol = 1e-4 * np.abs(ref).max()
for name, got, want in (("bmm", torch.bmm(a, w), ref), ("matmul", a[0] @ w[0], ref[0])):
    err = np.abs(got.double().numpy() - want).max()
    assert err < tol, f"MKL's {name} is off by {err:.3g} (tolerance {tol:.3g})"
"""


def mkl_intel_path(cpuinfo: str | None = None, lib_dir: Path | None = None) -> str | None:
    """On an AMD CPU, ``study/mkl_intel_cpu.c`` built as a shared library (under ``lib_dir``, default
    ``$ZNSAC_RUNS/lib``; rebuilt when the source is newer) for the queue's sweeps to preload (``LD_PRELOAD``):
    torch's MKL then runs its Intel kernels there: on the AMD EPYC of session 13, 18-23% less time per step for
    stacks of 3 or 4 runs, little for one SAC-BC run (the C file's comment). Before it is returned, a Python
    under the preload checks MKL's products (``_MKL_CHECK``).

    ``None`` (and MKL as it is) on any other vendor (``train.cpu_vendor`` of ``cpuinfo``), with
    ``ZNSAC_MKL_INTEL_PATH=0``, or where the library cannot be built or fails the check (said, one line)."""
    from znsac import train

    if os.environ.get("ZNSAC_MKL_INTEL_PATH", "1") == "0" or train.cpu_vendor(cpuinfo) != "AuthenticAMD":
        return None
    lib_dir = Path(lib_dir) if lib_dir is not None else RUNS / "lib"
    lib = lib_dir / train.MKL_INTEL_LIB
    try:
        if not lib.is_file() or lib.stat().st_mtime < MKL_INTEL_CPU_C.stat().st_mtime:
            lib_dir.mkdir(parents=True, exist_ok=True)
            tmp = lib_dir / f".mkl_intel_cpu.{os.getpid()}.so"
            subprocess.run(["gcc", "-shared", "-fPIC", "-O2", "-o", str(tmp), str(MKL_INTEL_CPU_C)],
                           check=True, capture_output=True, text=True)
            os.replace(tmp, lib)
    except (OSError, subprocess.SubprocessError) as e:
        detail = getattr(e, "stderr", None) or e
        say(f"MKL keeps its code for non-Intel CPUs: {MKL_INTEL_CPU_C} was not built ({str(detail).strip()})")
        return None
    try:
        check = subprocess.run([sys.executable, "-c", _MKL_CHECK], capture_output=True, text=True, timeout=600,
                               env={**os.environ, "LD_PRELOAD": str(lib)})
        failed = None if check.returncode == 0 else (check.stderr.strip().splitlines() or ["no output"])[-1]
    except (OSError, subprocess.SubprocessError) as e:  # a check that could not run, or ran past 600 s
        failed = str(e)
    if failed is not None:
        say(f"MKL keeps its code for non-Intel CPUs: under the preload of {lib} its products failed the check "
            f"({failed})")
        return None
    return str(lib)


def _preloaded(preload: str, env: dict[str, str]) -> dict[str, str]:
    """``env`` with ``preload`` ahead of its ``LD_PRELOAD`` (not twice: a queue that runs under it already)."""
    rest = [p for p in env.get("LD_PRELOAD", "").split(":") if p and p != preload]
    return {**env, "LD_PRELOAD": ":".join([preload, *rest])}


def sweep_env() -> dict[str, str]:
    """The environment a sweep runs in: this process's, with ``mkl_intel_path`` ahead of its ``LD_PRELOAD``
    where there is one (said, one line). The queue's sweeps and ``study/run.sh sweep`` (``pipeline.py preload``)
    both take it."""
    env = dict(os.environ)
    preload = mkl_intel_path()
    if preload:
        env = _preloaded(preload, env)
        say(f"the sweeps preload {preload}: MKL's Intel kernels on this AMD CPU ({MKL_INTEL_CPU_C.name})")
    return env


def data_preload(cpuinfo: str | None = None) -> str | None:
    """The library a data command runs under (``LD_PRELOAD``): ``mkl_intel_path`` on an AMD CPU with AVX-512
    (``avx512f`` among ``train.cpu_flags``), None elsewhere. There MKL's Intel kernels are those of the AVX-512
    Xeons that sampled the committed native datasets: on the AMD EPYC of session 35 (family 26, model 2) the native
    walker2d-medium was re-made bit for bit under the preload and refused without it, as hopper-medium-expert was
    (the reproduction records of both). On an AMD EPYC without AVX-512 the preload changed the native arrays
    without making them the Xeons' (session 14), so the data job runs there without it, as before."""
    from znsac import train

    if "avx512f" not in train.cpu_flags(cpuinfo):
        return None
    return mkl_intel_path(cpuinfo)


def _exec_under_data_preload(argv: list[str]) -> None:
    """Run this command (``argv``) again under ``data_preload`` where this process does not have it (the preload
    takes effect only at a process's start); returns, and the command runs as it is, elsewhere. The re-made datasets'
    reproduction records then carry the preload (``generate.arithmetic_environment``), and so a later machine like
    this one reads the records made under the same preload."""
    preload = data_preload()
    if preload is None or preload in os.environ.get("LD_PRELOAD", "").split(":"):
        return
    say(f"{argv[0]} runs again under {preload}: MKL's Intel kernels on this AMD CPU with AVX-512 ({MKL_INTEL_CPU_C.name})")
    os.execve(sys.executable, [sys.executable, str(Path(__file__).resolve()), *argv], _preloaded(preload, dict(os.environ)))


def _named(grid: str, pattern_list: str) -> list[str]:
    """The grid's datasets that ``pattern_list`` (``hopper-*,walker2d-medium``) names, in the grid's order."""
    from znsac import sweep

    return [n for n in sweep.GRIDS[grid].datasets if any(fnmatch.fnmatch(n, p) for p in pattern_list.split(","))]


def _made_and_missing(grid: str, pattern_list: str) -> tuple[list[str], list[str]]:
    """The grid's datasets that ``pattern_list`` names: (made, not made)."""
    wanted = _named(grid, pattern_list)
    missing = _not_made(wanted)
    return [n for n in wanted if n not in missing], missing


def _left_by_dataset(grid: str, datasets: list[str], algos: list[str]) -> dict[str, int]:
    """Per dataset, how many of the line's runs are neither finished here nor in another grid of the budget."""
    from znsac import sweep

    left = dict.fromkeys(datasets, 0)
    if not datasets:
        return left
    runs = sweep.expand(grid, "reduced", REPO / "data" / "results", datasets=datasets, algos=algos or None)
    for r in runs:
        if _is_left(r):
            left[r.dataset] += 1
    return left


def _is_left(run) -> bool:
    """Whether a grid run (``sweep.RunSpec``) is neither finished here nor finished in another grid."""
    from znsac import sweep

    return not sweep.is_finished(run.out) and sweep.same_run_elsewhere(run.out, run.config) is None


def _runs_left(grid: str, datasets: list[str], algos: list[str]) -> int:
    """How many of the line's runs are neither finished here nor finished in another grid of the budget."""
    return sum(_left_by_dataset(grid, datasets, algos).values())


def queue_datasets(path: Path, native_bf16: bool) -> list[str]:
    """The datasets (``hopper-medium``) that the lines of ``path`` have runs left on, in the order the
    queue needs them: line by line, each line's in its grid's order (as ``grid_here`` runs the line)."""
    out: list[str] = []
    for line_grid, patterns, algos in _read_queue(path):
        grid = grid_here(line_grid, native_bf16)
        if grid is None:
            continue
        left = _left_by_dataset(grid, _named(grid, patterns), algos)
        out += [d for d, n in left.items() if n and d not in out]
    return out


def ready_core_s(path: Path, native_bf16: bool, rates: dict | None = None) -> float:
    """Core-seconds of the runs left on the datasets made here, in the lines of ``path`` up to the first
    line that waits for a dataset, that line's made ones included: the work the queue has before it
    needs the next dataset. Each run once (a line's runs may be another's), at this CPU's measured speed
    (``sweep.measured_rates``, else the defaults), from its checkpoint where it has one. Later lines'
    ready runs do not count: they would put off the datasets of the lines the queue file puts first."""
    from znsac import sweep, train

    if rates is None:
        rates = sweep.measured_rates(REPO / "data" / "results", cpu=train.cpu_label())
    seen: dict[Path, float] = {}
    for line_grid, patterns, algos in _read_queue(path):
        grid = grid_here(line_grid, native_bf16)
        if grid is None:
            continue
        made, missing = _made_and_missing(grid, patterns)
        runs = sweep.expand(grid, "reduced", REPO / "data" / "results", datasets=made, algos=algos or None) if made else []
        for r in runs:
            if r.out in seen or not _is_left(r):
                continue
            seen[r.out] = sweep.core_s_per_step(r.config, rates)[0] * max(0, r.config.steps - sweep.checkpoint_step(r.out))
        if missing and any(_left_by_dataset(grid, _makeable(missing), algos).values()):
            break  # (a dataset this machine does not make holds up nothing: the line's made ones count, and on)
    return sum(seen.values())


def data_for_queue(path: Path, until: float | None = None, cores: int | None = None) -> str:
    """Make the datasets that the queue's lines need and this machine lacks, in the queue's order
    (``queue_datasets``): on a fresh machine the first sweeps can start within minutes, rather than after
    all twenty datasets, and a dataset whose runs are all finished is not made. A task's medium and
    expert rollouts are kept for its medium-expert (as ``generate.make_all`` does), then let go.
    Each dataset is claimed before it is made (``_claim``; a task's sampled kinds as one, held while their rollouts
    are kept), and one that another data job holds, or has made since this job read the list, is left to it.

    With ``until`` (epoch seconds), only what the session can use: no dataset is begun once the runs
    left on the datasets made (``ready_core_s``) would keep this machine's ``cores`` (default: those this
    process may use) busy until then, or once ``until`` has passed. A fresh machine makes its datasets
    again each session (about 36 min of a core for all twenty on the AMX machine, some 2 h on the AMD
    EPYC of session 10), and a dataset made for runs that a later session trains is made again there.
    A dataset that ``make_dataset`` refuses (this machine does not reproduce it) is not written, and those of
    the same cause are not tried (``_make``): on an AMD EPYC without AVX-512 the first medium, expert or
    medium-expert dataset of the native arithmetic is refused, and the portable, random and medium-replay
    ones are made.
    Returns ``"made"`` (every dataset the queue needs that this machine makes), ``"paused"`` (enough work made),
    ``"late"`` (past ``until``) or ``"refused"`` (a random or medium-replay dataset was refused: this machine
    makes none)."""
    from znsac import train

    native = train.native_bf16("cpu")
    names = queue_datasets(path, native)
    todo = _not_made(names)
    say(f"the queue needs {len(names)} datasets; {len(todo)} to make: {', '.join(todo) or 'none'}")
    cores = cores or len(os.sched_getaffinity(0))
    rates = None
    if until is not None:
        from znsac import sweep

        rates = sweep.measured_rates(REPO / "data" / "results", cpu=train.cpu_label())
    caches: dict[str, dict] = {}  # claim key (a task's sampled kinds) -> its rollouts, kept for its medium-expert
    held: dict = {}  # claim key -> its lock file (``_claim``): a task's, while this job keeps its rollouts
    others: list[str] = []  # those another data job held
    try:
        for i, name in enumerate(todo):
            if name not in _makeable([name]):
                continue
            key = _claim_key(name)
            if key not in held:
                claim = _claim(key)
                if claim is None:
                    say(f"{name}: another data job holds it ({key}); on to the next")
                    others.append(name)
                    continue
                held[key] = claim
            if not _not_made([name]):  # the other data job made it since this job read what to make
                if key not in caches:
                    held.pop(key).close()
                continue
            if until is not None:
                left_s = until - time.time()
                if left_s <= 0:
                    say(f"data stopped: past ZNSAC_UNTIL, {len(todo) - i} datasets not made")
                    return "late"
                ready = ready_core_s(path, native, rates)
                if ready >= cores * left_s:
                    say(f"data paused: the datasets made hold {ready / 3600:.1f} core-hours of runs, more than "
                        f"{cores} cores have before ZNSAC_UNTIL ({cores * left_s / 3600:.1f}); {len(todo) - i} not made")
                    return "paused"
            say(f"making {name}")
            if not _make(name, _cache=caches.setdefault(key, {})):
                if "all" in _refused:
                    say("data stopped: this machine does not reproduce the committed datasets")
                    return "refused"
                caches.pop(key, None)  # rollouts of a draw this machine does not reproduce: of no later use
                held.pop(key).close()
                continue
            if not any(_claim_key(n) == key for n in todo[i + 1:]):
                caches.pop(key, None)  # no later dataset of this task reuses its rollouts: they, and the claim, go
                held.pop(key).close()
        say(("the queue's datasets are made" if not _refused
             else f"the queue's datasets are made, but for those sampled in the {' or '.join(sorted(_refused))} "
                  "arithmetic")
            + (f"; another data job has {', '.join(others)}" if others else ""))
        return "made"
    finally:
        for f in held.values():
            f.close()


#: The queue lines already named as skipped, unreadable to this process's code (each is said once).
_SKIPPED_LINES: set[str] = set()


def _unreadable(grid: str, algos: list[str]) -> str | None:
    """Why this process's code cannot run a queue line of ``grid`` and ``algos``, or None: a grid it does not
    know, or an algorithm not in the grid's runs (``sweep.check_algos``, as ``sweep.expand`` refuses it)."""
    from znsac import sweep
    from znsac.errors import ConfigError

    if grid not in sweep.GRIDS:
        return (f"grid {grid!r} is unknown to the code this queue runs (a queue file newer than the process: start "
                "the queue again to run it)")
    try:
        sweep.check_algos(sweep.GRIDS[grid], algos)
    except ConfigError as e:
        return str(e)
    return None


def _read_queue(path: Path) -> list[tuple[str, str, list[str]]]:
    """The lines of the queue file ``path``: (grid, dataset patterns, algos). A line this process's code cannot
    run (``_unreadable``: a typo, or a grid added since the process started) is left out, and said once with its
    reason: the file is re-read after every sweep, so it can be newer than the code a long-running queue
    imported, and the queue goes on with the other lines."""
    lines = []
    for raw in path.read_text().splitlines():
        line = raw.split("#", 1)[0].strip()
        if line:
            grid, datasets, *rest = line.split()
            algos = rest[0].split(",") if rest else []
            reason = _unreadable(grid, algos)
            if reason is not None:
                if line not in _SKIPPED_LINES:
                    _SKIPPED_LINES.add(line)
                    say(f"line '{line}' skipped: {reason}")
                continue
            lines.append((grid, datasets, algos))
    return _native_first(lines)


def _native_first(lines: list[tuple[str, str, list[str]]]) -> list[tuple[str, str, list[str]]]:
    """``lines`` as they are, or, on a machine that re-makes the datasets sampled in the native arithmetic (a
    reproduction record of one on a machine like this: ``generate.reproduced_here``, written by the data job's
    first such dataset if not committed before), each line's part on those datasets first (in the file's order),
    then the other lines and the rest of each: a line wholly on them moves to the front. Only such a machine can
    train those runs (``generate.sampled_natively``; the book's study progress counts their hours) and any machine
    the rest, so the scarce machine does the work that waits for it."""
    from znsac import generate

    if not any(generate.sampled_natively(r["dataset"]) for r in generate.reproduced_here()):
        return lines
    native = functools.cache(generate.sampled_natively)  # each call reads the manifest
    front, rest = [], []
    for grid, patterns, algos in lines:
        names = _named(grid, patterns)
        mine = [n for n in names if native(n)]
        if mine:
            front.append((grid, ",".join(mine), algos))
        if len(mine) < len(names):
            rest.append((grid, patterns, algos))
    return front + rest


def grid_here(grid: str, native_bf16: bool) -> str | None:
    """The grid a queue line runs on this machine: on a CPU without native bf16 (``train.native_bf16``)
    a bf16 twin grid (``table1_bf16``) runs as its fp32 grid (the same runs, which the book reads
    first), and ``bf16_check`` is not run (None): its bf16 runs would be emulated, slower than fp32."""
    from znsac import sweep

    if native_bf16:
        return grid
    if grid in sweep.BF16_TWIN_GRIDS:
        return grid.removesuffix("_bf16")
    return None if grid == "bf16_check" else grid


def queue(path: Path, until: float | None = None, make_data: bool = False) -> None:
    """The queue (the module docstring). With ``make_data`` (``queue --data-first``), where every line with
    runs left waits for a dataset, the queue makes the first of them (in ``queue_datasets``' order) rather
    than wait: ``data_for_queue`` with a deadline leaves datasets unmade when the made ones hold enough
    work, and an estimate that proves long must not leave both cores waiting."""
    from znsac import train

    native = train.native_bf16("cpu")
    if not native:
        say(f"queue: this CPU ({train.cpu_model()}) has no native bf16 ({' or '.join(train.NATIVE_BF16_CPU_FLAGS)}): "
            "bf16 twin grids run as their fp32 grids, bf16_check lines are skipped")
    tried: set[tuple] = set()
    waiting_for: str | None = None
    env = sweep_env()
    if until is not None:
        say(f"queue: starting only what should finish by {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime(until))}")
    while True:
        if until is not None and time.time() >= until:
            say("queue stopped: past ZNSAC_UNTIL")
            return
        todo, waiting, awaited = None, [], {}
        for line_grid, patterns, algos in _read_queue(path):
            key = (line_grid, patterns, tuple(algos))
            grid = grid_here(line_grid, native)
            if key in tried or grid is None:
                continue
            made, missing = _made_and_missing(grid, patterns)
            by_dataset = _left_by_dataset(grid, made + missing, algos)  # (one sweep.expand for the line)
            if any(by_dataset[d] for d in made):
                todo = (grid, made, algos, key)
                break
            wanted = [d for d in missing if by_dataset[d]]  # (one whose runs are all done: none)
            if wanted:
                waiting.append(f"{grid} {patterns} ({', '.join(wanted)})")
                awaited.update(dict.fromkeys(wanted))
        if todo is None:
            if not waiting:
                say("queue done: no line has runs left" if until is None or not tried
                    else "queue done: no line has runs left that fit before ZNSAC_UNTIL")
                return
            if not _makeable(list(awaited)):  # no data job here makes them: waiting would idle the core for good
                say("queue done: the lines with runs left wait only for datasets this machine does not make "
                    f"({', '.join(awaited)}; see the data chapter)")
                return
            tried_one = False
            for name in _makeable(_not_made(queue_datasets(path, native))) if make_data else []:
                claim = _claim(_claim_key(name))
                if claim is None:  # another data job is making it, or its task's: the next
                    continue
                with claim:
                    if _not_made([name]):  # (not made by that job since)
                        say(f"queue: every line with runs left waits for a dataset; making {name}")
                        _make(name)
                tried_one = True
                break
            if tried_one:
                continue
            if waiting_for != "; ".join(waiting):
                waiting_for = "; ".join(waiting)
                say(f"waiting for datasets: {waiting_for}")
            time.sleep(POLL_S if until is None else min(POLL_S, max(1.0, until - time.time())))
            continue
        grid, made, algos, key = todo
        line = f"{grid} {','.join(made)}" + (f" {','.join(algos)}" if algos else "")
        say(f"sweep {line}")
        cmd = [str(REPO / ".venv" / "bin" / "znsac"), "sweep", grid, "--budget", "reduced", "--datasets",
               ",".join(made), "--workers", "1", "--results", "data/results"] + (["--algos", ",".join(algos)] if algos else [])
        if until is not None:
            cmd += ["--until", time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(until))]
        code = subprocess.call(cmd, cwd=REPO, stdin=subprocess.DEVNULL, env=env)
        left = _runs_left(grid, made, algos)
        say(f"sweep {line}: exit {code}, {left} runs left")
        if left:
            tried.add(key)
        waiting_for = None


def supersede(results_dir: Path = REPO / "data" / "results", to: Path = REPO / "data" / "superseded_results"
              ) -> list[Path]:
    """Move every finished run under ``results_dir`` that trained on other arrays than the manifest holds for its
    dataset (``generate.other_arrays``, as ``sweep.finished_on_other_arrays``) to the same place under ``to``, and return the new places. The step of a
    dataset re-made in another recipe (``znsac data make hopper-medium --arithmetic portable``): the study's pages
    would read them as runs of the dataset (``book.find_study_runs`` leaves out only other draws of the recipe
    the manifest holds), and a sweep, seeing their ``done.json``, would not train them again on the new one (it names them: ``SweepReport.other_arrays``).
    Moved, they are kept, out of the sweeps' and the pages' way. Nothing is moved if one
    of them is already under ``to`` (a ``ConfigError`` names it)."""
    from znsac import book, generate
    from znsac.errors import ConfigError

    entries = generate.manifest_datasets(book.MANIFEST)
    stale = [r.path for r in book._finished([results_dir])
             if generate.other_arrays(*generate.run_dataset(r.config, r.meta, entries))]
    moves = [(Path(p), to / Path(p).relative_to(results_dir)) for p in sorted(stale)]
    taken = [dst for _, dst in moves if dst.exists()]
    if taken:
        raise ConfigError(f"{taken[0]}: already exists; nothing was moved ({len(taken)} of {len(moves)} taken)")
    for src, dst in moves:
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(src), str(dst))
        say(f"superseded: {src.relative_to(results_dir)} trained on arrays the manifest no longer holds; now under {to}")
    say(f"supersede: {len(moves)} runs moved" if moves else "supersede: every finished run is on the manifest's arrays")
    return [dst for _, dst in moves]


def convert(task: str, workers: int = 1, results_dir: Path = REPO / "data" / "results",
            to: Path = REPO / "data" / "superseded_results") -> list[Path]:
    """Re-make ``task``'s datasets sampled from a policy (``generate.SAMPLED_KINDS``) in the portable arithmetic
    (``generate.ARITHMETICS``), replacing their manifest entries, then move the runs trained on the old ones out of
    ``results_dir`` (``supersede``), and return where those went.

    The way out for a machine that does not reproduce a task's native datasets (the AMD EPYC of sessions 10-18:
    MKL's matmul code is picked by CPU, and only AVX-512 Xeons draw the committed arrays): the portable datasets
    regenerate on any CPU, and the queue then trains the task's runs here, the superseded ones again. All three
    kinds at once, in one ``make_all`` (medium-expert reuses the medium and expert arrays it has just made), so that
    the task's medium-expert stays its medium followed by its expert, as D4RL's is. Its cost: the medium and expert
    collections (the portable ant-medium took 927 s of a core on that EPYC, beside a training), the superseded runs'
    compute, and the book's pages on that task lose those runs until they are trained again. Run it again after a stop: a kind already portable is made again and reproduced. A task
    whose three are portable already is refused (``ConfigError``), and nothing is made or moved."""
    from znsac import generate
    from znsac.data import TASKS
    from znsac.errors import ConfigError

    if task not in TASKS:
        raise ConfigError(f"task: must be one of {', '.join(TASKS)}, got {task!r}")
    entries = generate.manifest_datasets(generate.DEFAULT_MANIFEST)
    names = [f"znsac-{task}-{kind}-v5" for kind in generate.SAMPLED_KINDS]
    if all(entries.get(n, {}).get("arithmetic") == "portable" for n in names):
        raise ConfigError(f"convert {task}: {', '.join(names)} are portable already in {generate.DEFAULT_MANIFEST}; "
                          "nothing was made or moved")
    say(f"convert {task}: making {', '.join(generate.SAMPLED_KINDS)} in the portable arithmetic")
    say(f"convert {task}: {generate.make_all(tasks=[task], kinds=list(generate.SAMPLED_KINDS), progress=False, workers=workers, arithmetic='portable')}")
    return supersede(results_dir, to)


def stage_finished(dirs: Sequence[Path] = (REPO / "data" / "results", REPO / "data" / "superseded_results"),
                   repo: Path = REPO) -> list[Path]:
    """``git add`` the untracked files of every finished run (a ``done.json`` beside them) under ``dirs`` in the
    git work tree ``repo``, and return those runs' directories. A run still training (no ``done.json``) is left
    out, and so are the files ``.gitignore`` names (checkpoints, sweep locks): what a session commits at its end
    is then whole run records only. A directory of ``dirs`` that does not exist is skipped. Each directory's rate
    probes (``sweep.PROBES_FILE``, the deadline's measure of a new CPU) are added too, and so is the grid manifest
    (``sweep.MANIFEST_FILE``) beside a finished run, untracked or changed: a new grid's first record comes with
    its list, and a run a later sweep added to a committed grid comes with the list that names it."""
    from znsac import results, sweep

    dirs = [Path(d) for d in dirs if Path(d).is_dir()]
    if not dirs:
        return []
    listed = subprocess.run(["git", "ls-files", "--others", "--exclude-standard", "-z", "--", *map(str, dirs)],
                            cwd=repo, capture_output=True, text=True, check=True).stdout
    files = [repo / f for f in listed.split("\0") if f]
    runs = sorted({f.parent for f in files if (f.parent / results.DONE_FILE).is_file()})
    staged = [str(f.relative_to(repo)) for f in files if f.parent in runs]
    n_run_files = len(staged)
    manifests = sorted({r.parent / sweep.MANIFEST_FILE for r in runs})  # new, or changed since committed
    staged += [str(m.relative_to(repo)) for m in manifests if m.is_file()]
    staged += [str((d / sweep.PROBES_FILE).relative_to(repo)) for d in dirs if (d / sweep.PROBES_FILE).is_file()]
    for i in range(0, len(staged), 200):  # a bounded command line
        subprocess.run(["git", "add", "--", *staged[i:i + 200]], cwd=repo, check=True)
    say(f"stage: {n_run_files} files of {len(runs)} finished runs added, with their grids' manifests" if runs
        else "stage: no finished run to add")
    return runs


def main(argv: list[str]) -> None:
    """The command line (the module docstring): ``argv`` without the program name."""
    if argv[:1] in (["data"], ["queue"]):  # a plain queue too: it reads the records made under the preload
        _exec_under_data_preload(argv)
    if len(argv) in (2, 3) and argv[:2] == ["data", "--queue"]:
        data_for_queue(Path(argv[2]) if len(argv) == 3 else REPO / "study" / "queue.txt")
    elif len(argv) >= 2 and argv[0] == "data":
        data(argv[1:])
    elif argv[:1] == ["queue"] and len([a for a in argv[1:] if a != "--data-first"]) <= 1:
        from znsac.sweep import parse_until

        until = os.environ.get("ZNSAC_UNTIL")
        until = parse_until(until) if until else None
        files = [a for a in argv[1:] if a != "--data-first"]
        path = Path(files[0]) if files else REPO / "study" / "queue.txt"
        make_data = "--data-first" in argv[1:]
        if make_data:  # a machine that refused one dataset would refuse the next: the queue makes none
            make_data = data_for_queue(path, until=until) != "refused"
        queue(path, until=until, make_data=make_data)
    elif argv == ["supersede"]:
        supersede()
    elif len(argv) == 2 and argv[0] == "convert":
        convert(argv[1])
    elif argv == ["stage"]:
        stage_finished()
    elif argv == ["preload"]:  # for study/run.sh sweep: the LD_PRELOAD a sweep gets (empty: none); what it says, on stderr
        from contextlib import redirect_stdout

        with redirect_stdout(sys.stderr):
            value = sweep_env().get("LD_PRELOAD", "")
        print(value)
    else:
        sys.exit(__doc__)


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("MKL_NUM_THREADS", "1")
    main(sys.argv[1:])
