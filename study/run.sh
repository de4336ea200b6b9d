#!/usr/bin/env bash
# The study's long jobs, each resumable: run the same command again after a stop and it goes on
# from its last checkpoint. One thread per job: two single-threaded jobs use two cores best.
#
#   study/run.sh behaviour TASK [ENV_STEPS]   online SAC behaviour policy (default 1M steps; hopper 300k)
#   study/run.sh select TASK                  pick expert/medium, write data/behaviour/TASK/
#   study/run.sh datasets TASK                make TASK's five datasets (data/datasets/, manifest)
#   study/run.sh sweep GRID DATASETS [ALGOS]  a sweep at the reduced budget into data/results/ (preloads as queue does)
#   study/run.sh pipeline TASK [TASK ...]     per task in turn: behaviour, select, datasets (study/pipeline.py)
#   study/run.sh queue-data [FILE]            only the datasets the queue needs, in its order (a fresh machine)
#   study/run.sh queue [FILE]                 the sweeps of study/queue.txt in its order, re-read after each sweep
#                                             (ZNSAC_UNTIL=+170m: only the stacks that finish by then; pipeline.py)
#   study/run.sh queue-data-first [FILE]      queue-data, then queue, in one job: on a fresh machine start it
#                                             twice, one job per core; the two split the datasets (pipeline.py)
#   study/run.sh pack TASK                    the behaviour run's last checkpoint as a small pack in data/runpacks/
#   study/run.sh status                       where the behaviour runs and the sweeps stand
#   study/run.sh supersede                    after a dataset is re-made in another recipe: its old runs leave
#                                             data/results for data/superseded_results, and the queue retrains them
#   study/run.sh convert TASK                 TASK's medium, expert, medium-expert re-made portable, then supersede
#                                             (a machine that does not reproduce the native ones; pipeline.convert)
#   study/run.sh stage                        git add the finished runs' records not yet committed (no checkpoints,
#                                             no unfinished runs), for the session's closing commit
#
# `pipeline` and `queue` run in the background, one core each, and can be started again after a stop:
# every step skips what is finished and resumes what is not. Two pipelines of different tasks may run at
# once (`pipeline walker2d` beside `pipeline ant`): a behaviour run is locked by the process training it,
# and the manifest is updated under a lock.
# Behaviour runs live outside the repository (RUNS, default /root/znsac_runs): their checkpoints hold
# replay buffers of hundreds of MB. What is committed comes out of them through `select`, and, for a run
# that a session cannot finish, through `pack` (znsac.generate.pack_run: the buffer as its actions, some tens
# of MB): commit data/runpacks/TASK-s0 before the session ends, and `pipeline TASK` on a fresh machine
# rebuilds the checkpoint from it (unpack_run, checked bit for bit) and trains on.
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${ZNSAC_RUNS:-/root/znsac_runs}
PY=.venv/bin/python
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
mkdir -p "$RUNS/behaviour" "$RUNS/logs"

default_steps() { case "$1" in hopper) echo 300000 ;; *) echo 1000000 ;; esac; }

case "${1:-}" in
  behaviour)
    task=$2; steps=${3:-$(default_steps "$task")}
    out="$RUNS/behaviour/$task-s0"
    nohup $PY -c "from znsac.generate import train_behaviour; print(train_behaviour('$task', '$out', env_steps=$steps, seed=0, checkpoint_every=10000, progress=False))" \
      >> "$out.log" 2>&1 &
    echo "behaviour $task: pid $!, log $out.log" ;;
  select)
    task=$2
    $PY -c "from znsac.generate import select_policies; select_policies('$task', '$RUNS/behaviour/$task-s0', progress=False)"
    echo "wrote data/behaviour/$task/" ;;
  datasets)
    task=$2
    nohup $PY -c "from znsac.generate import make_all; print(make_all(tasks=['$task'], progress=False))" \
      > "$RUNS/logs/datasets-$task.log" 2>&1 &
    echo "datasets $task: pid $!, log $RUNS/logs/datasets-$task.log" ;;
  sweep)
    grid=$2; datasets=$3; algos=${4:-}
    log="$RUNS/logs/sweep-$grid-${datasets//[,*]/_}.log"
    # MKL's Intel kernels on an AMD CPU, as the queue's sweeps get them (pipeline.sweep_env)
    preload=$($PY study/pipeline.py preload 2>> "$log")
    LD_PRELOAD=$preload nohup .venv/bin/znsac sweep "$grid" --budget reduced --datasets "$datasets" ${algos:+--algos "$algos"} \
      --workers 1 --results data/results >> "$log" 2>&1 &
    echo "sweep $grid $datasets: pid $!, log $log" ;;
  pipeline)
    shift
    nohup $PY study/pipeline.py data "$@" >> "$RUNS/logs/pipeline.log" 2>&1 &
    echo "pipeline $*: pid $!, log $RUNS/logs/pipeline.log" ;;
  queue-data)
    nohup $PY study/pipeline.py data --queue ${2:+"$2"} >> "$RUNS/logs/pipeline.log" 2>&1 &
    echo "queue-data: pid $!, log $RUNS/logs/pipeline.log" ;;
  queue)
    nohup $PY study/pipeline.py queue ${2:+"$2"} >> "$RUNS/logs/queue.log" 2>&1 &
    echo "queue: pid $!, log $RUNS/logs/queue.log" ;;
  queue-data-first)
    log="$RUNS/logs/queue-data-first-$$.log"  # one per job: two run side by side
    nohup $PY study/pipeline.py queue --data-first ${2:+"$2"} >> "$log" 2>&1 &
    echo "queue-data-first: pid $!, log $log" ;;
  pack)
    task=$2
    $PY -c "from znsac.generate import pack_run; m = pack_run('$RUNS/behaviour/$task-s0', 'data/runpacks/$task-s0'); print(f\"packed {m['env_step']} env steps, {len(m['files'])} files\")"
    du -sh "data/runpacks/$task-s0" ;;
  supersede)
    $PY study/pipeline.py supersede ;;
  convert)
    nohup $PY study/pipeline.py convert "$2" >> "$RUNS/logs/convert-$2.log" 2>&1 &
    echo "convert $2: pid $!, log $RUNS/logs/convert-$2.log" ;;
  stage)
    $PY study/pipeline.py stage ;;
  status)
    for d in "$RUNS"/behaviour/*/; do
      [ -f "$d/progress.csv" ] || continue
      target=$($PY -c "import json; print(json.load(open('$d/run.json')).get('env_steps', 0))" 2>/dev/null || echo 0)
      # the rate over the last two evaluations (wall_s counts training time only), and the time left at it
      tail -n 2 "$d/progress.csv" | awk -F, -v run="$(basename "$d")" -v target="$target" \
        '$1 ~ /^[0-9]+$/ {s0 = s1; w0 = w1; s1 = $1; w1 = $8; r = $4; det = $6}
         END {rate = (s0 != "" && w1 > w0) ? (s1 - s0) / (w1 - w0) : 0
              left = (rate > 0 && target > s1) ? sprintf(", %.0f env steps/s, %.1f h to %d", rate, (target - s1) / rate / 3600, target) : ""
              printf "%s: %d env steps, return sampled %.0f, deterministic %.0f%s\n", run, s1, r, det, left}'
    done
    .venv/bin/znsac sweep status --results data/results 2>/dev/null || true ;;
  *)
    sed -n '2,22p' "$0"; exit 2 ;;
esac
