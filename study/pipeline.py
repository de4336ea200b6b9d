"""The study's long jobs, resumable: run it again after a stop and every step skips what is finished.

    python study/pipeline.py data TASK [TASK ...]   per task in turn: behaviour SAC, selection, datasets
    python study/pipeline.py queue [FILE]           the sweeps of study/queue.txt, one after the other

``data``: ``znsac.generate.train_behaviour`` (1M env steps, hopper 300k; checkpoints every 10k env steps
under ``$ZNSAC_RUNS/behaviour/<task>-s0``, default /root/znsac_runs), ``select_policies`` (skipped when
``data/behaviour/<task>/behaviour.json`` exists), then the task's datasets not yet in the manifest.

``queue``: each line ``GRID DATASETS [ALGOS]`` is ``znsac sweep GRID --budget reduced --datasets DATASETS
--algos ALGOS --workers 1 --results data/results``; a line whose datasets are not all made yet is skipped
(so that no sweep makes a dataset the data job is making), and the queue goes on.
"""

from __future__ import annotations

import fnmatch
import os
import subprocess
import sys
import time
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


def say(msg: str) -> None:
    print(f"{time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())} {msg}", flush=True)


def data(tasks: list[str]) -> None:
    from znsac import generate
    from znsac.data import KINDS

    for task in tasks:
        out = RUNS / "behaviour" / f"{task}-s0"
        steps = STEPS.get(task, 1_000_000)
        say(f"{task}: behaviour SAC to {steps} env steps ({out})")
        say(f"{task}: {generate.train_behaviour(task, out, env_steps=steps, seed=0, checkpoint_every=10_000, progress=False)}")
        if not (generate.DEFAULT_BEHAVIOUR_DIR / task / generate.BEHAVIOUR_FILE).is_file():
            say(f"{task}: selecting the expert and medium policies")
            generate.select_policies(task, out, progress=False)
        kinds = [name.split("-", 1)[1] for name in _not_made([f"{task}-{k}" for k in KINDS])]
        if kinds:
            say(f"{task}: making {', '.join(kinds)}")
            say(f"{task}: {generate.make_all(tasks=[task], kinds=kinds, progress=False)}")
        say(f"{task}: done")


def _datasets_ready(grid: str, pattern_list: str) -> tuple[bool, list[str]]:
    from znsac import sweep

    wanted = [n for n in sweep.GRIDS[grid].datasets if any(fnmatch.fnmatch(n, p) for p in pattern_list.split(","))]
    missing = _not_made(wanted)
    return not missing and bool(wanted), missing


def queue(path: Path) -> None:
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        grid, datasets, *algos = line.split()
        ready, missing = _datasets_ready(grid, datasets)
        if not ready:
            say(f"skip {line}: not made yet: {', '.join(missing) or 'no dataset matches'}")
            continue
        say(f"sweep {line}")
        cmd = [str(REPO / ".venv" / "bin" / "znsac"), "sweep", grid, "--budget", "reduced", "--datasets", datasets,
               "--workers", "1", "--results", "data/results"] + (["--algos", algos[0]] if algos else [])
        code = subprocess.call(cmd, cwd=REPO, stdin=subprocess.DEVNULL)
        say(f"sweep {line}: exit {code}")
    say("queue done")


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("MKL_NUM_THREADS", "1")
    if len(sys.argv) >= 3 and sys.argv[1] == "data":
        data(sys.argv[2:])
    elif len(sys.argv) in (2, 3) and sys.argv[1] == "queue":
        queue(Path(sys.argv[2]) if len(sys.argv) == 3 else REPO / "study" / "queue.txt")
    else:
        sys.exit(__doc__)
