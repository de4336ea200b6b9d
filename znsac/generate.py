"""Behaviour policies and D4RL-style datasets on Gymnasium MuJoCo v5, following D4RL's recipe.

D4RL (Fu et al., 2020; ``scripts/generation/mujoco/``) trained rlkit SAC agents online, kept
snapshots, and collected 1M-sample datasets from them with *sampled* actions. This module does
the same on Gymnasium's v5 tasks with the project's own SAC (``Config(algo="sac")``):

1. ``train_behaviour``: online SAC, one gradient step per env step after ``start_steps`` uniform
   random actions; a policy snapshot and its evaluation every ``eval_every`` steps; a checkpoint
   every ``checkpoint_every`` steps from which a killed run resumes.
2. ``select_policies``: picks the *expert* (best many-episode return) and the *medium* policy (the
   first snapshot whose return is about a third of the expert's), cuts the *medium-replay* buffer at the medium
   snapshot's step, measures our random and expert reference returns, and writes the small
   committed artefacts under ``data/behaviour/<task>/``.
3. ``make_dataset``: the five kinds -- random (uniform actions), medium and expert (actions sampled
   from the policy), medium-replay (re-simulated from the stored actions and reset seeds),
   medium-expert (medium then expert, concatenated) -- written with ``znsac.data.write_d4rl``.
4. ``update_manifest``, ``make_all``, ``verify``: the manifest ``data/manifest.json`` of what was
   made, from what, with which array hashes, and its regeneration check.
5. ``pack_run``, ``unpack_run``: a behaviour run that one machine cannot finish (Ant's 1M steps take
   longer than a session here) is carried to the next as its checkpoint without the buffer's
   observations (tens of MB instead of hundreds, committed under ``data/runpacks/``); the buffer is
   re-simulated from its actions and checked bit for bit, and the resumed run is the same run.

Choices where D4RL is silent or differs (each also in the docstrings below):

* **Whole episodes only, at most ``size`` samples.** Episodes are numbered; a dataset holds the
  longest run of episodes 0, 1, 2, ... whose total length is at most ``size`` (HalfCheetah's
  1000-step episodes give exactly 1M; Hopper falls slightly short). ``timeouts[i]`` marks the
  1000-step limit, ``terminals[i]`` a task termination; exactly one of the two ends every episode.
* **float32 everywhere**, medium-replay included (D4RL v2 stores medium-replay in float64):
  the simulator's float64 observations are rounded once, the way every other kind is.
* **Seeds.** Dataset episode ``j`` of kind ``k`` with seed ``s`` resets with a seed drawn from
  ``SeedSequence([TAG, k, s, j, 0])`` and draws its action noise from its own generator
  ``SeedSequence([TAG, k, s, j, 1])``, so an episode does not depend on which lane stepped it.
  Training episode ``e`` of run seed ``s`` resets with ``s * 1_000_000 + e``.
* **Medium-replay is stored as actions + reset seeds** (a compressed npz): MuJoCo is
  deterministic, so replaying them regenerates observations and rewards exactly; hashes of the
  recorded rewards and observations are stored and checked on every re-simulation.
* **Reference returns**: our random (uniform actions) and expert returns over 100 episodes each;
  the expert's both with sampled and with deterministic actions, the sampled one being the
  reference (it is the behaviour that made the expert dataset).
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import math
import os
import tempfile
import time
import zipfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from znsac.errors import ConfigError, DataError, OtherDrawError, RunError
from znsac.evaluate import LockstepEnvs, actor_act_fn, evaluate_policy
from znsac.networks import TanhGaussianActor, make_generators, tanh_gaussian_log_prob
from znsac.results import hold_lock, try_lock

#: Bumped whenever a change makes the same inputs give different arrays.
GENERATOR_VERSION = "1"

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_BEHAVIOUR_DIR = ROOT / "data" / "behaviour"
DEFAULT_DATASET_DIR = ROOT / "data" / "datasets"
DEFAULT_MANIFEST = ROOT / "data" / "manifest.json"

#: Kinds that need behaviour policies, and the index each kind mixes into its episode seeds.
POLICY_KINDS = ("medium", "medium-replay", "medium-expert", "expert")
#: Kinds whose actions the behaviour policy's forward pass samples while the dataset is made: the part that
#: depends on the machine (MKL picks its matmul code by CPU: ``_other_draw_refusal``). Random (numpy's uniform
#: draws) and medium-replay (the stored actions, re-simulated) take no forward pass, and an AMD EPYC without
#: AVX-512 reproduces them (sessions 10 and 11).
SAMPLED_KINDS = ("medium", "medium-expert", "expert")
#: How the forward pass of a sampled kind is computed, a recipe field (``arithmetic`` in a dataset's metadata and
#: manifest entry). ``"native"``: this process's torch as it is, MKL and ATen picking their code by CPU; what
#: the AVX-512 Xeons of sessions 1-9 made the committed datasets with (their entries carry no ``arithmetic``),
#: and what only a CPU running MKL's AVX-512 code reproduces (``_other_draw_refusal``; an AMD EPYC with AVX-512
#: under MKL's Intel kernels, session 35: ``study/pipeline.py``'s ``data_preload``). ``"portable"``: the lanes run in processes started
#: with ``PORTABLE_ENV``: MKL's conditional numerical reproducibility (``MKL_CBWR=COMPATIBLE``, one thread: the
#: same results on every x86-64 CPU, by Intel's documentation) and ATen's kernels without vector extensions.
#: On the AMD EPYC of session 14 (hopper medium policy, 19,839 samples) the portable arrays were the same
#: with and without MKL's Intel kernels preloaded and with ATen's AVX2 kernels, where the native ones changed
#: with the preload; about 20% slower to make.
ARITHMETICS = ("native", "portable")
PORTABLE_ENV = {"MKL_CBWR": "COMPATIBLE", "ATEN_CPU_CAPABILITY": "default", "MKL_NUM_THREADS": "1",
                "OMP_NUM_THREADS": "1"}
_KIND_INDEX = {"random": 0, "medium": 1, "medium-replay": 2, "medium-expert": 3, "expert": 4}
_SEED_TAG = 0x7A6E5AC  # "znsac"

#: Seeds of the evaluations made while choosing and measuring policies (disjoint from the
#: training episodes' ``seed * 1_000_000 + e`` for runs of fewer than 900k episodes).
EVAL_SEED_OFFSET = 900_000      # progress.csv evaluations: seed * 1_000_000 + 900_000 + j
SELECT_SEED = 1_000_000_000     # re-evaluation of the candidate snapshots
REFERENCE_SEED = 1_100_000_000  # the 100-episode reference returns

RUN_FILE, PROGRESS_FILE, CHECKPOINT_FILE = "run.json", "progress.csv", "checkpoint.ckpt"
BEHAVIOUR_LOCK_FILE = ".behaviour.lock"  # held (flock) by the process training the run
PROGRESS_COLUMNS = ("env_step", "updates", "episodes", "return_sampled", "std_sampled",
                    "return_det", "std_det", "wall_s", "snapshot")
BEHAVIOUR_FILE = "behaviour.json"
TRAINING_PROGRESS_FILE = "training_progress.csv"


# =============================================================================== small helpers


def _task_info(task: str):
    from znsac.data import TASKS

    key = str(task).strip().lower()
    if key not in TASKS:
        raise DataError(f"task {task!r}: unknown; allowed: {', '.join(TASKS)}")
    return TASKS[key]


def sha256_file(path: str | os.PathLike) -> str:
    """SHA-256 hex digest of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _sha256_array(arr: np.ndarray) -> str:
    arr = np.ascontiguousarray(arr)
    return hashlib.sha256(arr.dtype.str.encode() + repr(arr.shape).encode() + arr.tobytes()).hexdigest()


def _umask_mode() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def _atomic_write(path: Path, write) -> None:
    """Call ``write(tmp_path)``, then move the file to ``path`` (same directory, ``os.replace``)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, _umask_mode())  # mkstemp makes 0600 files
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    _atomic_write(Path(path), lambda tmp: Path(tmp).write_bytes(data))


def _write_json(path: Path, obj: Any) -> None:
    _atomic_write_bytes(Path(path), (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def _write_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    """A compressed ``.npz`` with fixed entry dates and order: the same arrays give the same bytes
    (``np.savez_compressed`` stamps the current time into every entry)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name in sorted(arrays):
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            with zf.open(info, "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, np.asarray(arrays[name]), allow_pickle=False)
    _atomic_write_bytes(Path(path), buf.getvalue())


def _stats(returns: np.ndarray, seed: int) -> dict[str, Any]:
    r = np.asarray(returns, dtype=np.float64).reshape(-1)
    return {"mean": float(r.mean()), "std": float(r.std()), "episodes": int(r.size), "seed": int(seed)}


def _with_scores(task: str, stats: dict[str, Any]) -> dict[str, Any]:
    from znsac.scores import d4rl_normalized_score

    out = dict(stats)
    out["normalized_d4rl"] = float(d4rl_normalized_score(task, stats["mean"]))
    return out


def versions() -> dict[str, str]:
    """Versions of the packages whose behaviour fixes the generated arrays."""
    import gymnasium
    import mujoco

    return {"gymnasium": gymnasium.__version__, "mujoco": mujoco.__version__,
            "numpy": np.__version__, "torch": torch.__version__.split("+")[0]}


def _set_threads(threads: int) -> None:
    if threads and threads > 0:
        torch.set_num_threads(int(threads))


# =============================================================================== policy files


def save_policy(path: str | os.PathLike, actor: TanhGaussianActor, member: int = 0) -> Path:
    """Write member ``member`` of a stacked ``TanhGaussianActor`` as a small float32 ``.npz``.

    Keys: the actor's ``state_dict`` names (``net.layers.0.weight`` of shape ``(1, in, out)``,
    ...) and ``max_action``. The bytes depend on the weights only (fixed zip dates).
    """
    arrays = {k: v.detach().cpu()[member: member + 1].numpy().astype(np.float32)
              for k, v in actor.state_dict().items()}
    arrays["max_action"] = np.array(actor.max_action, dtype=np.float32)
    path = Path(path)
    _write_npz(path, arrays)
    return path


def load_policy(path: str | os.PathLike) -> TanhGaussianActor:
    """Read a policy written by ``save_policy`` into a ``K = 1`` ``TanhGaussianActor`` (CPU).

    Raises:
      DataError: the file is missing or is not such a policy.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"behaviour policy not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        return _policy_from_arrays(arrays)
    except (KeyError, ValueError, OSError, RuntimeError, IndexError, zipfile.BadZipFile) as err:
        raise DataError(f"{path}: not a policy file written by save_policy ({err})") from err


def _policy_from_arrays(arrays: Mapping[str, np.ndarray]) -> TanhGaussianActor:
    """``save_policy``'s arrays as a ``K = 1`` actor in eval mode."""
    n_layers = sum(1 for k in arrays if k.endswith(".weight"))
    weights = [arrays[f"net.layers.{i}.weight"] for i in range(n_layers)]
    obs_dim, act_dim = weights[0].shape[1], weights[-1].shape[2] // 2
    hidden = tuple(int(w.shape[2]) for w in weights[:-1])
    actor = TanhGaussianActor(make_generators([0]), obs_dim, act_dim, hidden=hidden,
                              max_action=float(arrays["max_action"]))
    actor.load_state_dict({k: torch.from_numpy(np.asarray(v)) for k, v in arrays.items() if k != "max_action"})
    actor.eval()
    return actor


# =============================================================================== replay buffer


class ReplayBuffer:
    """A preallocated numpy FIFO of transitions, float32 (``terminal`` is the task's own end;
    time-limit truncations are not terminal)."""

    def __init__(self, obs_dim: int, act_dim: int, capacity: int):
        self.capacity = int(capacity)
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.action = np.zeros((capacity, act_dim), np.float32)
        self.reward = np.zeros(capacity, np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.terminal = np.zeros(capacity, np.float32)
        self.total = 0  # transitions ever added; the newest is at (total - 1) % capacity

    @property
    def size(self) -> int:
        return min(self.total, self.capacity)

    def add(self, obs, action, reward, next_obs, terminal) -> None:
        i = self.total % self.capacity
        self.obs[i], self.action[i], self.reward[i] = obs, action, reward
        self.next_obs[i], self.terminal[i] = next_obs, terminal
        self.total += 1

    def rows(self, start: int, stop: int) -> np.ndarray:
        """Buffer rows of the transitions number ``start .. stop - 1`` (must still be held)."""
        if start < self.total - self.size or stop > self.total:
            raise RunError(f"replay buffer: transitions {start}..{stop} are no longer held")
        return np.arange(start, stop) % self.capacity

    def sample(self, rng: np.random.Generator, batch_size: int):
        """A uniform minibatch with replacement as the agents' ``Batch`` of ``(1, B, ...)`` tensors."""
        from znsac.agents import Batch

        idx = rng.integers(0, self.size, size=batch_size)
        t = lambda a: torch.from_numpy(a[idx]).unsqueeze(0)  # noqa: E731
        return Batch(obs=t(self.obs), action=t(self.action), reward=t(self.reward),
                     next_obs=t(self.next_obs), done=t(self.terminal))

    def state(self) -> dict[str, Any]:
        n = self.size
        return {"capacity": self.capacity, "total": self.total,
                **{k: torch.from_numpy(getattr(self, k)[:n].copy())
                   for k in ("obs", "action", "reward", "next_obs", "terminal")}}

    def load(self, state: Mapping[str, Any]) -> None:
        if int(state["capacity"]) != self.capacity:
            raise ConfigError(f"buffer_size: the checkpoint's buffer holds {state['capacity']}, got {self.capacity}")
        n = state["obs"].shape[0]
        for k in ("obs", "action", "reward", "next_obs", "terminal"):
            getattr(self, k)[:n] = state[k].numpy()
        self.total = int(state["total"])


# =============================================================================== online SAC


def train_episode_seed(seed: int, episode: int) -> int:
    """Reset seed of training episode ``episode`` of a run with seed ``seed``."""
    return int(seed) * 1_000_000 + int(episode)


def _read_progress(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _write_progress(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=PROGRESS_COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    _atomic_write_bytes(path, buf.getvalue().encode())


def _append_progress(path: Path, row: Mapping[str, Any]) -> None:
    new = not path.is_file()
    with open(path, "a", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=PROGRESS_COLUMNS, lineterminator="\n")
        if new:
            writer.writeheader()
        writer.writerow(row)


def train_behaviour(
    task: str,
    out_dir: str | os.PathLike,
    env_steps: int = 1_000_000,
    seed: int = 0,
    start_steps: int = 10_000,
    eval_every: int = 10_000,
    checkpoint_every: int = 50_000,
    eval_episodes: int = 10,
    buffer_size: int = 1_000_000,
    config=None,
    env_kwargs: dict[str, Any] | None = None,
    threads: int = 1,
    progress: bool = True,
) -> dict[str, Any]:
    """Train a behaviour policy with online SAC; resumable.

    Online SAC with the project's agent (``Config(algo="sac")``: standard hyperparameters, lr 3e-4,
    batch 256, gamma 0.99, tau 0.005, automatic temperature): ``start_steps`` steps of uniform
    random actions, then actions sampled from the policy, one gradient update per env step from
    step ``start_steps`` on; minibatches sampled uniformly with replacement from a FIFO buffer of
    ``buffer_size``. Training episode ``e`` resets with ``seed * 1_000_000 + e`` so that the buffer
    can be re-simulated from its actions alone (see ``select_policies``).

    Every ``eval_every`` env steps: the actor is saved to ``snapshots/step_XXXXXXX.npz`` and
    evaluated on ``eval_episodes`` episodes with sampled and with deterministic actions (reset
    seeds ``seed * 1_000_000 + 900_000 + j``, the same every time), appended to ``progress.csv``
    (columns ``PROGRESS_COLUMNS``; ``wall_s`` counts training time over all sessions).

    Every ``checkpoint_every`` env steps and at the end, ``checkpoint.ckpt`` is replaced
    atomically: agent state (networks, optimisers, temperature, generators), buffer, counters, the
    numpy generator of random actions and minibatches. A run started again with the same
    ``out_dir`` resumes from it: the episode in progress is rebuilt by replaying its recorded
    actions from its reset seed (MuJoCo is deterministic; the replayed observation is checked
    against the recorded one), and rows of ``progress.csv`` after the checkpoint are dropped. With
    the same ``threads`` the resumed run is bit-identical to an uninterrupted one (a test checks
    this on a short run); across thread counts or machines it is not (float summation order). A
    larger ``env_steps`` extends a finished run.

    Args:
      task: ``hopper``, ``halfcheetah``, ``walker2d`` or ``ant``.
      out_dir: the run's directory (created).
      env_steps: total environment steps of the run.
      seed: the agent's seed (networks, noise) and the training episodes' reset seeds.
      start_steps: uniform random steps before the policy acts and updates begin.
      eval_every: env steps between snapshots/evaluations (0: none).
      checkpoint_every: env steps between checkpoints (0: only at the end).
      eval_episodes: episodes per evaluation, for each of sampled and deterministic actions.
      buffer_size: replay capacity (medium-replay needs the buffer to hold every step up to the
        medium snapshot: keep it >= env_steps).
      config: a ``Config(algo="sac", ...)``; default ``Config(algo="sac", seed=seed)``.
      env_kwargs: keyword arguments for ``gymnasium.make``.
      threads: torch threads (set for the whole process; 0 leaves torch's default).
      progress: show a tqdm bar (env steps/s, updates/s, last episode and evaluation returns).

    Returns:
      ``{"env_step", "updates", "episodes", "wall_s", "updates_per_s", "resumed_from", "out_dir"}``.

    Raises:
      ConfigError: a bad argument, or ``out_dir`` holds a different run (task, seed, config).
      RunError: another process is training into ``out_dir`` now (it holds ``BEHAVIOUR_LOCK_FILE``
        there, an ``flock`` that ends with its process), or a checkpoint's episode does not replay.
    """
    from tqdm.auto import tqdm

    from znsac.agents import make_agent
    from znsac.config import Config

    info = _task_info(task)
    if config is None:
        config = Config(algo="sac", seed=int(seed))
    if config.algo != "sac":
        raise ConfigError(f"config.algo: train_behaviour runs online SAC, got {config.algo!r}")
    for name, value in (("env_steps", env_steps), ("buffer_size", buffer_size), ("eval_episodes", eval_episodes)):
        if not (isinstance(value, int) and value >= 1):
            raise ConfigError(f"{name}: must be an integer >= 1, got {value!r}")
    for name, value in (("start_steps", start_steps), ("eval_every", eval_every),
                        ("checkpoint_every", checkpoint_every)):
        if not (isinstance(value, int) and value >= 0):
            raise ConfigError(f"{name}: must be an integer >= 0, got {value!r}")
    _set_threads(threads)
    out = Path(out_dir)
    (out / "snapshots").mkdir(parents=True, exist_ok=True)
    lock = try_lock(out / BEHAVIOUR_LOCK_FILE, tries=1)
    if lock is None:
        raise RunError(f"out_dir: another process is training {out} (it holds {out / BEHAVIOUR_LOCK_FILE}); "
                       f"wait for it to end or use another out_dir")
    try:
        env_kwargs = dict(env_kwargs or {})
        run = {"task": info.env, "env_id": info.gym_id, "env_kwargs": env_kwargs, "seed": int(seed),
               "start_steps": int(start_steps), "buffer_size": int(buffer_size),
               "eval_episodes": int(eval_episodes), "config": config.to_dict(),
               "generator_version": GENERATOR_VERSION}
        run_path = out / RUN_FILE
        if run_path.is_file():
            old = json.loads(run_path.read_text())
            if isinstance(old.get("config"), dict):
                old["config"] = Config.canonical(old["config"])  # fields added since take their defaults
            differs = [k for k in run if k != "generator_version" and old.get(k) != run[k]]
            if differs:
                raise ConfigError(f"out_dir: {out} holds a different run ({', '.join(differs)} differ); "
                                  f"use another out_dir")
        _write_json(run_path, {**run, "env_steps": int(env_steps), "versions": versions()})

        agent = make_agent(config, info.obs_dim, info.act_dim, seeds=[int(seed)], device="cpu")
        envs = LockstepEnvs(info.gym_id, 1, env_kwargs)
        buffer = ReplayBuffer(info.obs_dim, info.act_dim, buffer_size)
        rng = np.random.default_rng([int(seed), 7])  # random actions and minibatch indices
        env_step = updates = episode = 0
        episode_start = 0
        episodes: list[tuple[int, int, int, bool, float]] = []  # (seed, start, length, terminated, return)
        wall_before = 0.0
        resumed_from = None

        ckpt_path = out / CHECKPOINT_FILE
        progress_path = out / PROGRESS_FILE
        if ckpt_path.is_file():
            ckpt = torch.load(ckpt_path, weights_only=False)
            agent.load_state_dict(ckpt["agent"])
            buffer.load(ckpt["buffer"])
            rng.bit_generator.state = ckpt["rng"]
            env_step, updates, episode = ckpt["env_step"], ckpt["updates"], ckpt["episode"]
            episode_start, wall_before = ckpt["episode_start"], ckpt["wall_s"]
            episodes = [tuple(e) for e in ckpt["episodes"]]
            resumed_from = env_step
            _write_progress(progress_path, [r for r in _read_progress(progress_path)
                                            if int(r["env_step"]) <= env_step])
        else:
            progress_path.unlink(missing_ok=True)

        # (re)start the episode in progress: replay its recorded actions from its reset seed
        obs = envs.reset(0, train_episode_seed(seed, episode))
        ep_return = 0.0
        if env_step > episode_start:
            for row in buffer.rows(episode_start, env_step):
                obs, reward, _, _ = envs.step(0, buffer.action[row])
                ep_return += reward
            if not np.array_equal(obs.astype(np.float32), buffer.next_obs[(env_step - 1) % buffer.capacity]):
                raise RunError(f"{ckpt_path}: replaying the episode in progress did not reproduce its "
                               f"last observation (different MuJoCo build?)")

        def checkpoint():
            state = {"agent": agent.state_dict(), "buffer": buffer.state(), "rng": rng.bit_generator.state,
                     "env_step": env_step, "updates": updates, "episode": episode,
                     "episode_start": episode_start, "episodes": episodes,
                     "wall_s": wall_before + (time.perf_counter() - t0), "run": run}
            _atomic_write(ckpt_path, lambda tmp: torch.save(state, tmp))

        def evaluate_and_snapshot():
            snap = out / "snapshots" / f"step_{env_step:07d}.npz"
            save_policy(snap, agent.actor)
            eval_seed = int(seed) * 1_000_000 + EVAL_SEED_OFFSET
            was_training = agent.actor.training
            agent.actor.eval()
            sampled = evaluate_policy(actor_act_fn(agent.actor, deterministic=False, seed=eval_seed),
                                      info.gym_id, eval_episodes, eval_seed, env_kwargs=env_kwargs)
            det = evaluate_policy(actor_act_fn(agent.actor, deterministic=True), info.gym_id,
                                  eval_episodes, eval_seed, env_kwargs=env_kwargs)
            agent.actor.train(was_training)
            row = {"env_step": env_step, "updates": updates, "episodes": len(episodes),
                   "return_sampled": f"{sampled.mean():.3f}", "std_sampled": f"{sampled.std():.3f}",
                   "return_det": f"{det.mean():.3f}", "std_det": f"{det.std():.3f}",
                   "wall_s": f"{wall_before + time.perf_counter() - t0:.1f}",
                   "snapshot": snap.relative_to(out).as_posix()}
            _append_progress(progress_path, row)
            return float(sampled.mean()), float(det.mean())

        t0 = time.perf_counter()
        update_time, session_updates = 0.0, 0
        bar = tqdm(total=env_steps, initial=min(env_step, env_steps), unit="step", disable=not progress,
                   dynamic_ncols=True, smoothing=0.05, mininterval=2.0, desc=f"sac {info.env} s{seed}")
        last_eval = (math.nan, math.nan)
        last_return = episodes[-1][4] if episodes else math.nan
        try:
            while env_step < env_steps:
                if env_step < start_steps:
                    action = rng.uniform(-1.0, 1.0, info.act_dim).astype(np.float32)
                else:
                    with torch.no_grad():
                        x = torch.as_tensor(obs, dtype=torch.float32).view(1, 1, -1)
                        action = agent.act(x, deterministic=False).view(-1).numpy().astype(np.float32)
                next_obs, reward, terminated, truncated = envs.step(0, action)
                buffer.add(obs.astype(np.float32), action, reward, next_obs.astype(np.float32), terminated)
                env_step += 1
                ep_return += reward
                obs = next_obs
                if env_step >= start_steps:
                    tu = time.perf_counter()
                    agent.update(buffer.sample(rng, config.batch_size))
                    update_time += time.perf_counter() - tu
                    updates += 1
                    session_updates += 1
                if terminated or truncated:
                    episodes.append((train_episode_seed(seed, episode), episode_start,
                                     env_step - episode_start, bool(terminated), float(ep_return)))
                    last_return = ep_return
                    episode += 1
                    episode_start = env_step
                    obs = envs.reset(0, train_episode_seed(seed, episode))
                    ep_return = 0.0
                if eval_every and env_step % eval_every == 0:
                    last_eval = evaluate_and_snapshot()
                if (checkpoint_every and env_step % checkpoint_every == 0) or env_step == env_steps:
                    checkpoint()
                if progress and env_step % 200 == 0:
                    bar.update(200)
                    bar.set_postfix(ret=f"{last_return:.0f}", eval_s=f"{last_eval[0]:.0f}",
                                    eval_d=f"{last_eval[1]:.0f}",
                                    upd_s=f"{session_updates / max(update_time, 1e-9):.0f}", refresh=False)
        finally:
            bar.close()
            envs.close()
        if resumed_from is not None and resumed_from >= env_steps:
            wall = wall_before
        else:
            wall = wall_before + time.perf_counter() - t0
        return {"env_step": env_step, "updates": updates, "episodes": len(episodes), "wall_s": wall,
                "updates_per_s": session_updates / update_time if update_time else math.nan,
                "resumed_from": resumed_from, "out_dir": str(out)}
    finally:
        lock.close()


def _require_run_files(run_dir: Path) -> None:
    for name in (RUN_FILE, PROGRESS_FILE, CHECKPOINT_FILE):
        if not (run_dir / name).is_file():
            raise DataError(f"behaviour run: {run_dir / name} not found (train_behaviour writes it)")


def load_run(run_dir: str | os.PathLike) -> dict[str, Any]:
    """A behaviour run's ``run.json``, ``progress.csv`` rows and checkpoint (not the agent).

    Raises:
      DataError: a file is missing.
    """
    run_dir = Path(run_dir)
    _require_run_files(run_dir)
    run = json.loads((run_dir / RUN_FILE).read_text())
    rows = _read_progress(run_dir / PROGRESS_FILE)
    ckpt = torch.load(run_dir / CHECKPOINT_FILE, weights_only=False)
    ckpt.pop("agent", None)
    if not rows:
        raise DataError(f"behaviour run: {run_dir / PROGRESS_FILE} has no evaluations")
    return {"run": run, "progress": rows, "checkpoint": ckpt}


# =============================================================================== carrying a run


PACK_FILE, PACK_STATE_FILE = "pack.json", "state.pt"
PACK_CHUNK = 100_000  # env steps of actions per file: a full file never changes again
_BUFFER_KEYS = ("obs", "action", "reward", "next_obs", "terminal")


def _run_identity(run: Mapping[str, Any]) -> dict[str, Any]:
    """A run.json without what may change while it is the same run (its target env steps, package versions)."""
    return {k: v for k, v in run.items() if k not in ("env_steps", "versions")}


def _pack_files(pack: Path) -> list[Path]:
    return sorted(p for p in pack.rglob("*") if p.is_file() and p.name != PACK_FILE)


def pack_run(run_dir: str | os.PathLike, pack_dir: str | os.PathLike,
             keep_band: tuple[float, float] = (15.0, 50.0), keep_best: int = 5) -> dict[str, Any]:
    """Write a behaviour run's last checkpoint small enough to commit, so that it resumes elsewhere.

    A checkpoint holds the replay buffer (hundreds of MB at 1M env steps); the buffer is a function
    of its actions and the training episodes' reset seeds (MuJoCo is deterministic), as for
    medium-replay. The pack holds:

    * ``state.pt``: the checkpoint without the buffer's arrays (networks, optimisers, temperature,
      generators, counters, the episodes' seeds and lengths);
    * ``actions/actions_XXXXXXX.npz``: the buffer's actions, ``PACK_CHUNK`` env steps per file, so
      that a pack made again later rewrites only the last file (git keeps one copy of the rest);
    * ``run.json``, ``progress.csv`` (rows up to the checkpoint);
    * the snapshots that ``select_policies`` can still choose: those whose ``progress.csv`` sampled
      return lies in ``keep_band`` (D4RL-normalized points: the medium policy's range), and the
      ``keep_best`` best (an expert candidate later is either one of these or a later snapshot);
    * ``pack.json``: the env step, the sha256 of every file and of the buffer's arrays (which
      ``unpack_run`` checks its re-simulation against).

    Args:
      run_dir: a ``train_behaviour`` directory (it may be training now: the checkpoint is read).
      pack_dir: where the pack is written (created); a pack of the same run at an earlier step is
        brought up to date.
      keep_band: (low, high) D4RL-normalized sampled returns of the snapshots kept.
      keep_best: how many of the best snapshots are kept besides.

    Returns:
      The ``pack.json`` contents.

    Raises:
      DataError: missing run files, a buffer that no longer holds step 0 (``buffer_size < env_steps``).
      RunError: ``pack_dir`` holds another run, or this run at a later step (nothing is overwritten).
    """
    from znsac.scores import d4rl_normalized_score

    run_dir, pack = Path(run_dir), Path(pack_dir)
    _require_run_files(run_dir)
    run = json.loads((run_dir / RUN_FILE).read_text())
    ckpt = torch.load(run_dir / CHECKPOINT_FILE, weights_only=False)  # the agent too
    step = int(ckpt["env_step"])
    buf = ckpt.pop("buffer")
    if int(buf["total"]) != buf["action"].shape[0]:
        raise DataError(f"{run_dir / CHECKPOINT_FILE}: the buffer no longer holds step 0 "
                        f"(buffer_size {buf['capacity']} < env_step {buf['total']}); it cannot be packed")
    old_path = pack / PACK_FILE
    if old_path.is_file():
        old = json.loads(old_path.read_text())
        if old["run"] != _run_identity(run):
            raise RunError(f"pack_dir: {pack} holds a pack of another run; use another pack_dir")
        if int(old["env_step"]) > step:
            raise RunError(f"pack_dir: {pack} holds this run at env step {old['env_step']}, later than "
                           f"{run_dir}'s checkpoint ({step}); nothing was written")
    rows = [r for r in _read_progress(run_dir / PROGRESS_FILE) if int(r["env_step"]) <= step]
    score = lambda r: float(d4rl_normalized_score(run["task"], float(r["return_sampled"])))  # noqa: E731
    present = [r for r in rows if (run_dir / r["snapshot"]).is_file()]  # an earlier pack may have dropped some
    best = sorted(present, key=lambda r: (-float(r["return_sampled"]), int(r["env_step"])))[:keep_best]
    keep = {r["snapshot"] for r in present if keep_band[0] <= score(r) <= keep_band[1]} | {r["snapshot"] for r in best}

    (pack / "actions").mkdir(parents=True, exist_ok=True)
    (pack / "snapshots").mkdir(parents=True, exist_ok=True)
    actions = buf["action"].numpy()
    wanted = set()
    for start in range(0, step, PACK_CHUNK):
        path = pack / "actions" / f"actions_{start:07d}.npz"
        wanted.add(path)
        part = actions[start:start + PACK_CHUNK]
        if path.is_file():
            with np.load(path, allow_pickle=False) as z:
                if np.array_equal(z["actions"], part):
                    continue
        _write_npz(path, {"actions": part})
    for name in sorted(keep):
        dest = pack / name
        wanted.add(dest)
        if not dest.is_file() or dest.read_bytes() != (run_dir / name).read_bytes():
            _atomic_write_bytes(dest, (run_dir / name).read_bytes())
    state = {k: v for k, v in ckpt.items()}
    state["buffer"] = {"capacity": int(buf["capacity"]), "total": int(buf["total"])}
    blob = io.BytesIO()  # saved to a path, torch names the archive after the (random) temporary file
    torch.save(state, blob)
    _atomic_write_bytes(pack / PACK_STATE_FILE, blob.getvalue())
    _atomic_write_bytes(pack / RUN_FILE, (run_dir / RUN_FILE).read_bytes())
    _write_progress(pack / PROGRESS_FILE, rows)
    wanted |= {pack / PACK_STATE_FILE, pack / RUN_FILE, pack / PROGRESS_FILE}
    for p in _pack_files(pack):
        if p not in wanted:
            p.unlink()  # a partial actions file of an earlier pack is rewritten above; old snapshots go
    meta = {
        "run": _run_identity(run),
        "env_step": step, "updates": int(ckpt["updates"]), "episodes": len(ckpt["episodes"]),
        "wall_s": float(ckpt["wall_s"]), "chunk": PACK_CHUNK,
        "buffer_sha256": {k: _sha256_array(buf[k].numpy()) for k in _BUFFER_KEYS},
        "snapshots": {"kept": sorted(keep), "rule": f"progress.csv sampled return in {list(keep_band)} "
                      f"(D4RL-normalized) or among the {keep_best} best", "evaluations": len(rows)},
        "files": {p.relative_to(pack).as_posix(): sha256_file(p) for p in _pack_files(pack)},
        "versions": versions(),
    }
    _write_json(old_path, meta)
    return meta


def unpack_run(pack_dir: str | os.PathLike, run_dir: str | os.PathLike, progress: bool = False) -> dict[str, Any]:
    """Rebuild a behaviour run's checkpoint from a ``pack_run`` pack; ``train_behaviour`` then resumes it.

    The buffer is re-simulated from the pack's actions and the episodes' reset seeds (the episode in
    progress included) and checked bit for bit against the pack's hashes of the buffer's arrays.
    Then ``checkpoint.ckpt``, ``run.json``, ``progress.csv`` and the kept snapshots are written into
    ``run_dir``. Snapshots the pack dropped stay missing: ``select_policies`` never needs them.

    Returns:
      ``{"env_step", "unpacked": bool, "run_dir"}``; ``unpacked`` is False (and nothing is written)
      when ``run_dir`` holds this run at the pack's env step or later.

    Raises:
      DataError: a pack file is missing or its sha256 differs from ``pack.json``, or the
        re-simulation does not reproduce the buffer (a different MuJoCo build).
      ConfigError: ``run_dir`` holds another run.
      RunError: another process is training into ``run_dir`` now.
    """
    pack, out = Path(pack_dir), Path(run_dir)
    meta_path = pack / PACK_FILE
    if not meta_path.is_file():
        raise DataError(f"pack: {meta_path} not found (pack_run writes it)")
    meta = json.loads(meta_path.read_text())
    for rel, digest in meta["files"].items():
        if not (pack / rel).is_file():
            raise DataError(f"pack: {pack / rel} not found (listed in {meta_path})")
        if sha256_file(pack / rel) != digest:
            raise DataError(f"pack: {pack / rel} differs from the sha256 in {meta_path}")
    step = int(meta["env_step"])
    run_path = out / RUN_FILE
    if run_path.is_file():
        if _run_identity(json.loads(run_path.read_text())) != meta["run"]:
            raise ConfigError(f"run_dir: {out} holds a different run than the pack {pack}; use another run_dir")
    (out / "snapshots").mkdir(parents=True, exist_ok=True)
    lock = try_lock(out / BEHAVIOUR_LOCK_FILE, tries=1)
    if lock is None:
        raise RunError(f"run_dir: another process is training {out} (it holds {out / BEHAVIOUR_LOCK_FILE})")
    try:
        if (out / CHECKPOINT_FILE).is_file():
            have = int(torch.load(out / CHECKPOINT_FILE, weights_only=False)["env_step"])
            if have >= step:
                return {"env_step": have, "unpacked": False, "run_dir": str(out)}
        state = torch.load(pack / PACK_STATE_FILE, weights_only=False)
        run = meta["run"]
        info = _task_info(run["task"])
        starts = range(0, step, int(meta["chunk"]))
        actions = np.concatenate([np.load(pack / "actions" / f"actions_{s:07d}.npz")["actions"] for s in starts]) \
            if step else np.zeros((0, info.act_dim), np.float32)
        eps = [tuple(e) for e in state["episodes"]]
        seeds = [e[0] for e in eps]
        lengths = [e[2] for e in eps]
        open_episode = step > int(state["episode_start"])
        if open_episode:
            seeds.append(train_episode_seed(run["seed"], state["episode"]))
            lengths.append(step - int(state["episode_start"]))
        replayed = replay_episodes(info.env, np.array(seeds, np.int64), np.array(lengths, np.int64), actions,
                                   run.get("env_kwargs") or {}, progress, f"{info.env} buffer from {pack}",
                                   open_last=open_episode)
        arrays = {"obs": replayed["observations"], "action": replayed["actions"],
                  "reward": replayed["rewards"], "next_obs": replayed["next_observations"],
                  "terminal": replayed["terminals"].astype(np.float32)}
        differ = [k for k in _BUFFER_KEYS if _sha256_array(arrays[k]) != meta["buffer_sha256"][k]]
        if differ:
            raise DataError(f"pack: re-simulating {pack}'s actions did not reproduce the buffer's "
                            f"{', '.join(differ)} (different MuJoCo build?)")
        state["buffer"] = {**state["buffer"], **{k: torch.from_numpy(v) for k, v in arrays.items()}}
        for rel in meta["files"]:
            if rel.startswith("snapshots/"):
                _atomic_write_bytes(out / rel, (pack / rel).read_bytes())
        _atomic_write_bytes(run_path, (pack / RUN_FILE).read_bytes())
        _atomic_write_bytes(out / PROGRESS_FILE, (pack / PROGRESS_FILE).read_bytes())
        _atomic_write(out / CHECKPOINT_FILE, lambda tmp: torch.save(state, tmp))
        return {"env_step": step, "unpacked": True, "run_dir": str(out)}
    finally:
        lock.close()


# =============================================================================== selection


def _evaluate_file(path: Path, env_id: str, episodes: int, seed: int, env_kwargs, deterministic=False):
    actor = load_policy(path)
    act = actor_act_fn(actor, deterministic=deterministic, seed=seed)
    return evaluate_policy(act, env_id, episodes, seed, env_kwargs=env_kwargs)[0]


def random_returns(task: str, episodes: int = 100, seed: int = REFERENCE_SEED,
                   env_kwargs: dict[str, Any] | None = None) -> np.ndarray:
    """Returns of uniform random actions (a numpy generator seeded with ``seed``) over seeded episodes."""
    info = _task_info(task)
    rng = np.random.default_rng(seed)
    act = lambda obs: rng.uniform(-1.0, 1.0, obs.shape[:-1] + (info.act_dim,)).astype(np.float32)  # noqa: E731
    return evaluate_policy(act, info.gym_id, episodes, seed, env_kwargs=env_kwargs)[0]


def replay_episodes(task: str, seeds: np.ndarray, lengths: np.ndarray, actions: np.ndarray,
                    env_kwargs: dict[str, Any] | None = None, progress: bool = False,
                    label: str = "replay", open_last: bool = False) -> dict[str, np.ndarray]:
    """Re-simulate episodes from their reset seeds and actions.

    Args:
      task: the task key.
      seeds, lengths: ``(E,)`` reset seed and length of each episode.
      actions: ``(sum(lengths), act_dim)`` float32, the episodes' actions back to back.
      open_last: the last episode is still in progress (a training run's checkpoint): it may not
        end at its last recorded step.

    Returns:
      The dataset arrays (``observations``, ``actions``, ``rewards``, ``terminals``, ``timeouts``,
      ``next_observations``, ``qpos``, ``qvel``), float32 / bool.

    Raises:
      DataError: an episode ends (terminates) earlier or later than its recorded length.
    """
    from tqdm.auto import tqdm

    info = _task_info(task)
    envs = LockstepEnvs(info.gym_id, 1, env_kwargs)
    n = int(np.sum(lengths))
    if actions.shape != (n, info.act_dim):
        raise DataError(f"{label}: {actions.shape[0]} actions for episodes of {n} steps")
    nq, nv = envs.raw[0].data.qpos.size, envs.raw[0].data.qvel.size
    out = {"observations": np.empty((n, info.obs_dim), np.float32),
           "next_observations": np.empty((n, info.obs_dim), np.float32),
           "actions": np.ascontiguousarray(actions, np.float32),
           "rewards": np.empty(n, np.float32), "terminals": np.zeros(n, bool),
           "timeouts": np.zeros(n, bool), "qpos": np.empty((n, nq), np.float32),
           "qvel": np.empty((n, nv), np.float32)}
    row = 0
    try:
        for e, (s, length) in enumerate(tqdm(list(zip(seeds, lengths)), disable=not progress,
                                             desc=label, unit="ep")):
            obs = envs.reset(0, int(s))
            for t in range(int(length)):
                out["observations"][row] = obs
                out["qpos"][row], out["qvel"][row] = envs.raw[0].data.qpos, envs.raw[0].data.qvel
                obs, reward, terminated, truncated = envs.step(0, out["actions"][row])
                out["rewards"][row], out["next_observations"][row] = reward, obs
                ends = t == int(length) - 1 and not (open_last and e == len(seeds) - 1)
                if (terminated or truncated) != ends:
                    raise DataError(f"{label}: episode {e} (seed {s}) ended after {t + 1} steps when "
                                    f"replayed, recorded {length} (different MuJoCo build?)")
                out["terminals"][row], out["timeouts"][row] = terminated, truncated
                row += 1
    finally:
        envs.close()
    return out


def select_policies(
    task: str,
    run_dir: str | os.PathLike,
    behaviour_dir: str | os.PathLike = DEFAULT_BEHAVIOUR_DIR,
    candidates: int = 5,
    episodes: int = 50,
    reference_episodes: int = 100,
    medium_fraction: float = 1.0 / 3.0,
    medium_tolerance: float = 0.25,
    medium_step: int | None = None,
    threads: int = 1,
    progress: bool = True,
) -> dict[str, Any]:
    """Choose the expert and medium policies of a behaviour run and write the committed artefacts.

    * expert: the ``candidates`` snapshots with the best ``progress.csv`` sampled return are
      re-evaluated on ``episodes`` sampled episodes (seeds from ``SELECT_SEED``); the best mean
      wins (Hopper's return oscillates between snapshots: one 10-episode evaluation is not enough).
    * medium: the policy when it first *reached* the medium level (D4RL: "trained to about 1/3 of
      the expert"; its medium-replay is the buffer "up to the point where the policy reached the
      medium level"). Target ``medium_fraction`` of the expert's re-evaluated return, band
      ``+- medium_tolerance * target``. The earliest ``candidates`` snapshots (no later than the
      expert's) whose progress.csv sampled return lies in the band are re-evaluated likewise, and
      the earliest whose re-evaluated return lies in the band wins. If none does, the
      ``candidates`` snapshots closest to the target are re-evaluated and the closest wins (the
      json records which rule chose). ``medium_step`` picks the snapshot explicitly instead.
    * medium-replay: the complete training episodes that ended by the medium snapshot's env step,
      taken from the run's final checkpoint, stored as their actions and reset seeds; they are
      re-simulated here and the recorded rewards and observations checked bit for bit.
    * references: ``reference_episodes`` episodes (seeds from ``REFERENCE_SEED``, disjoint from the
      selection's, so the reported numbers are not selection-biased) of uniform random actions,
      and of the expert with sampled and with deterministic actions, plus the medium policy's
      sampled return.

    Writes under ``behaviour_dir/<task>/``: ``expert.npz``, ``medium.npz`` (``save_policy``),
    ``medium_replay.npz`` (``actions`` float32, ``seeds``, ``lengths``, ``terminated``),
    ``training_progress.csv`` (the run's ``progress.csv``: its evaluations over training) and
    ``behaviour.json`` (steps, returns raw and D4RL-normalized, sha256 of every file, the run's
    settings, the candidates' numbers, package versions).

    Args:
      task: the task key; must match the run's.
      run_dir: a ``train_behaviour`` directory.
      behaviour_dir: where the per-task artefact folders live.
      candidates, episodes: the re-evaluation of candidate snapshots.
      reference_episodes: episodes of each reference measurement.
      medium_fraction: the medium policy's target return as a fraction of the expert's.
      medium_tolerance: half-width of the medium band, as a fraction of the target.
      medium_step: use the snapshot of this env step as the medium policy (re-evaluated, no search).

    Returns:
      The ``behaviour.json`` contents.

    Raises:
      DataError: missing run files or snapshots, a run of another task, a buffer that no longer
        holds the medium-replay steps, or a re-simulation that does not reproduce the buffer.
    """
    info = _task_info(task)
    _set_threads(threads)
    run_dir = Path(run_dir)
    loaded = load_run(run_dir)
    run, rows, ckpt = loaded["run"], loaded["progress"], loaded["checkpoint"]
    if run["task"] != info.env:
        raise DataError(f"{run_dir}: a run of {run['task']}, not {info.env}")
    env_kwargs = run.get("env_kwargs") or {}
    say = print if progress else (lambda *a, **k: None)

    def reevaluate(chosen: Iterable[dict[str, str]]) -> list[dict[str, Any]]:
        out = []
        for r in chosen:
            if not (run_dir / r["snapshot"]).is_file():  # a run carried by pack_run keeps only some
                raise DataError(f"behaviour run: snapshot {run_dir / r['snapshot']} not found")
            ret = _evaluate_file(run_dir / r["snapshot"], info.gym_id, episodes, SELECT_SEED, env_kwargs)
            out.append({"env_step": int(r["env_step"]), "snapshot": r["snapshot"],
                        "return_progress": float(r["return_sampled"]), **_stats(ret, SELECT_SEED)})
            say(f"  step {int(r['env_step']):>8}: {episodes}-episode sampled return {ret.mean():9.1f}"
                f" (progress.csv {float(r['return_sampled']):.1f})")
        return out

    say(f"{info.env}: expert candidates")
    by_return = sorted(rows, key=lambda r: (-float(r["return_sampled"]), int(r["env_step"])))
    expert_cands = reevaluate(by_return[:candidates])
    expert = max(expert_cands, key=lambda c: (c["mean"], -c["env_step"]))
    target = medium_fraction * expert["mean"]
    say(f"{info.env}: medium candidates (target {target:.1f})")
    band = medium_tolerance * abs(target)
    early = sorted((r for r in rows if int(r["env_step"]) <= expert["env_step"]), key=lambda r: int(r["env_step"]))
    if medium_step is not None:
        chosen = [r for r in rows if int(r["env_step"]) == int(medium_step)]
        if not chosen:
            raise DataError(f"medium_step: no snapshot at env step {medium_step} in {run_dir / PROGRESS_FILE}")
        medium_cands = reevaluate(chosen)
        medium, medium_rule = medium_cands[0], f"medium_step={int(medium_step)} given"
    else:
        in_band = [r for r in early if abs(float(r["return_sampled"]) - target) <= band]
        medium_cands = reevaluate(in_band[:candidates])
        confirmed = [c for c in medium_cands if abs(c["mean"] - target) <= band]
        if confirmed:
            medium, medium_rule = confirmed[0], "earliest snapshot in the band"
        else:
            by_distance = sorted(early, key=lambda r: (abs(float(r["return_sampled"]) - target), int(r["env_step"])))
            medium_cands += reevaluate(by_distance[:candidates])
            medium = min(medium_cands, key=lambda c: (abs(c["mean"] - target), c["env_step"]))
            medium_rule = "none in the band: the closest to the target"

    # medium-replay: the complete episodes that ended by the medium step, from the final buffer
    cut = medium["env_step"]
    eps = [e for e in ckpt["episodes"] if e[1] + e[2] <= cut]
    if not eps:
        raise DataError(f"behaviour run {run_dir}: no complete episode before step {cut}")
    buf = ckpt["buffer"]
    n_replay = eps[-1][1] + eps[-1][2]
    held_from = int(buf["total"]) - buf["obs"].shape[0]
    if held_from > 0:
        raise DataError(f"behaviour run {run_dir}: the buffer no longer holds steps before {held_from} "
                        f"(buffer_size < env_steps); medium-replay needs steps 0..{n_replay}")
    recorded = {k: buf[k][:n_replay].numpy() for k in ("obs", "action", "reward", "terminal")}
    seeds = np.array([e[0] for e in eps], np.int64)
    lengths = np.array([e[2] for e in eps], np.int64)
    terminated = np.array([e[3] for e in eps], bool)
    replayed = replay_episodes(info.env, seeds, lengths, recorded["action"], env_kwargs, progress,
                               f"{info.env} medium-replay check")
    if not (np.array_equal(replayed["rewards"], recorded["reward"])
            and np.array_equal(replayed["observations"], recorded["obs"])
            and np.array_equal(replayed["terminals"], recorded["terminal"].astype(bool))):
        raise DataError(f"behaviour run {run_dir}: re-simulating the buffer's actions did not "
                        f"reproduce its rewards/observations")

    # reference returns
    say(f"{info.env}: reference returns ({reference_episodes} episodes each)")
    rand = random_returns(info.env, reference_episodes, REFERENCE_SEED, env_kwargs)
    out_dir = Path(behaviour_dir) / info.env
    out_dir.mkdir(parents=True, exist_ok=True)
    files = {}
    for role, chosen in (("expert", expert), ("medium", medium)):
        actor = load_policy(run_dir / chosen["snapshot"])
        save_policy(out_dir / f"{role}.npz", actor)
        files[role] = f"{role}.npz"
    exp_s = _evaluate_file(out_dir / "expert.npz", info.gym_id, reference_episodes, REFERENCE_SEED, env_kwargs)
    exp_d = _evaluate_file(out_dir / "expert.npz", info.gym_id, reference_episodes, REFERENCE_SEED,
                           env_kwargs, deterministic=True)
    med_s = _evaluate_file(out_dir / "medium.npz", info.gym_id, reference_episodes, REFERENCE_SEED, env_kwargs)
    _write_npz(out_dir / "medium_replay.npz", {"actions": recorded["action"], "seeds": seeds,
                                               "lengths": lengths, "terminated": terminated})
    # the run's learning curve up to its final checkpoint (the data chapter plots it)
    _write_progress(out_dir / TRAINING_PROGRESS_FILE,
                    [r for r in rows if int(r["env_step"]) <= int(ckpt["env_step"])])
    manifest = {
        "task": info.env, "env_id": info.gym_id, "env_kwargs": env_kwargs,
        "generator_version": GENERATOR_VERSION, "versions": versions(),
        "run": {"dir": str(run_dir), "seed": run["seed"], "env_steps": int(ckpt["env_step"]),
                "start_steps": run["start_steps"], "updates": int(ckpt["updates"]),
                "wall_s": float(ckpt["wall_s"]), "episodes": len(ckpt["episodes"]),
                "config": run["config"], "evaluations": len(rows), "progress": TRAINING_PROGRESS_FILE},
        "selection": {"candidates": candidates, "episodes": episodes, "seed": SELECT_SEED,
                      "medium_fraction": medium_fraction, "target": target,
                      "medium_tolerance": medium_tolerance, "medium_rule": medium_rule,
                      "expert_candidates": expert_cands, "medium_candidates": medium_cands},
        "expert": {"file": files["expert"], "sha256": sha256_file(out_dir / files["expert"]),
                   "env_step": expert["env_step"], "selection_return": expert["mean"],
                   "return_sampled": _with_scores(info.env, _stats(exp_s, REFERENCE_SEED)),
                   "return_det": _with_scores(info.env, _stats(exp_d, REFERENCE_SEED))},
        "medium": {"file": files["medium"], "sha256": sha256_file(out_dir / files["medium"]),
                   "env_step": medium["env_step"], "selection_return": medium["mean"],
                   "return_sampled": _with_scores(info.env, _stats(med_s, REFERENCE_SEED))},
        "medium_replay": {
            "file": "medium_replay.npz", "sha256": sha256_file(out_dir / "medium_replay.npz"),
            "env_step": cut, "samples": n_replay, "episodes": len(eps),
            "rewards_sha256": _sha256_array(recorded["reward"]),
            "observations_sha256": _sha256_array(recorded["obs"]),
            "return": _with_scores(info.env, _stats([e[4] for e in eps], 0) | {"seed": None})},
        "references": {
            "random": _with_scores(info.env, _stats(rand, REFERENCE_SEED)),
            "expert_sampled": _with_scores(info.env, _stats(exp_s, REFERENCE_SEED)),
            "expert_det": _with_scores(info.env, _stats(exp_d, REFERENCE_SEED)),
            "expert_is": "expert_sampled",
            "note": "random: uniform actions; expert: the expert policy, actions sampled (the "
                    "reference) or deterministic tanh(mean); seeds REFERENCE_SEED + j"},
    }
    _write_json(out_dir / BEHAVIOUR_FILE, manifest)
    return manifest


def load_behaviour(task: str, behaviour_dir: str | os.PathLike = DEFAULT_BEHAVIOUR_DIR) -> dict[str, Any]:
    """The ``behaviour.json`` of a task, with each file's sha256 checked.

    Raises:
      DataError: the folder or a file is missing (the path looked at is named) or a file's sha256
        differs from the one recorded.
    """
    info = _task_info(task)
    folder = Path(behaviour_dir) / info.env
    path = folder / BEHAVIOUR_FILE
    if not path.is_file():
        raise DataError(f"no behaviour policies for {info.env}: {path} not found "
                        f"(make them with train_behaviour and select_policies)")
    manifest = json.loads(path.read_text())
    for role in ("expert", "medium", "medium_replay"):
        file = folder / manifest[role]["file"]
        if not file.is_file():
            raise DataError(f"behaviour policy missing: {file} not found")
        if sha256_file(file) != manifest[role]["sha256"]:
            raise DataError(f"{file}: sha256 differs from the one in {path}")
    manifest["dir"] = str(folder)
    return manifest


# =============================================================================== datasets


def dataset_episode_seeds(kind: str, seed: int, episode: int) -> tuple[int, np.random.Generator]:
    """The reset seed and the action-noise generator of dataset episode ``episode``."""
    k = _KIND_INDEX[kind]
    reset = int(np.random.SeedSequence([_SEED_TAG, k, int(seed), int(episode), 0]).generate_state(1)[0])
    return reset, np.random.default_rng(np.random.SeedSequence([_SEED_TAG, k, int(seed), int(episode), 1]))


@dataclass
class _Episode:
    arrays: dict[str, np.ndarray]
    length: int


class _Lanes:
    """``n_envs`` lockstep lanes that run numbered dataset episodes (one process's simulator state).

    ``run(first, stop, size)`` starts episodes ``first, first + 1, ...`` in order, one per free lane,
    until ``stop`` (exclusive) or until the steps taken reach ``size``, and returns every episode
    it started, finished, by number. An episode depends on its number only (its reset seed and
    noise generator; one batched policy forward of a fixed ``(1, n_envs, obs_dim)`` shape per step,
    so the floating-point result of a lane does not depend on what the other lanes hold).
    """

    def __init__(self, task: str, kind: str, seed: int, actor: TanhGaussianActor | None, n_envs: int,
                 env_kwargs: dict[str, Any] | None):
        info = _task_info(task)
        self.kind, self.seed, self.actor, self.n = kind, int(seed), actor, int(n_envs)
        self.envs = LockstepEnvs(info.gym_id, n_envs, env_kwargs)
        T, A, O = self.envs.max_steps or 1000, info.act_dim, info.obs_dim
        nq, nv = self.envs.raw[0].data.qpos.size, self.envs.raw[0].data.qvel.size
        self.act_dim = A
        self.lane = {"observations": np.zeros((n_envs, T, O), np.float32),
                     "next_observations": np.zeros((n_envs, T, O), np.float32),
                     "actions": np.zeros((n_envs, T, A), np.float32),
                     "rewards": np.zeros((n_envs, T), np.float32),
                     "terminals": np.zeros((n_envs, T), bool), "timeouts": np.zeros((n_envs, T), bool),
                     "qpos": np.zeros((n_envs, T, nq), np.float32), "qvel": np.zeros((n_envs, T, nv), np.float32)}
        if actor is not None:
            self.lane["action_log_probs"] = np.zeros((n_envs, T), np.float32)

    def run(self, first: int, stop: int | None, size: int | None, bar=None) -> dict[int, _Episode]:
        envs, actor, n_envs, A, lane = self.envs, self.actor, self.n, self.act_dim, self.lane
        l_obs, l_next, l_act, l_rew = (lane[k] for k in ("observations", "next_observations", "actions", "rewards"))
        l_term, l_tout, l_qpos, l_qvel = (lane[k] for k in ("terminals", "timeouts", "qpos", "qvel"))
        l_logp = lane.get("action_log_probs")
        obs = np.zeros((n_envs, l_obs.shape[2]), np.float64)
        ep_of = np.full(n_envs, -1)
        rngs: list[np.random.Generator | None] = [None] * n_envs
        done: dict[int, _Episode] = {}
        steps_taken, next_episode = 0, int(first)

        def start(i: int) -> None:
            nonlocal next_episode
            if (size is not None and steps_taken >= size) or (stop is not None and next_episode >= stop):
                ep_of[i] = -1
                return
            reset_seed, rngs[i] = dataset_episode_seeds(self.kind, self.seed, next_episode)
            obs[i] = envs.reset(i, reset_seed)
            ep_of[i] = next_episode
            next_episode += 1

        for i in range(n_envs):
            start(i)
        noise = np.zeros((n_envs, A), np.float32)
        while (ep_of >= 0).any():
            active = np.flatnonzero(ep_of >= 0)
            if actor is not None:
                for i in active:
                    noise[i] = rngs[i].standard_normal(A, dtype=np.float32)
                with torch.no_grad():
                    mean, log_std = actor.distribution(torch.from_numpy(obs.astype(np.float32)).unsqueeze(0))
                    pre = mean + torch.exp(log_std) * torch.from_numpy(noise).unsqueeze(0)
                    logp = tanh_gaussian_log_prob(pre, mean, log_std)[0].numpy()
                    actions = (actor.max_action * torch.tanh(pre))[0].numpy()
            else:
                actions = np.zeros((n_envs, A), np.float32)
                for i in active:
                    actions[i] = rngs[i].uniform(-1.0, 1.0, A).astype(np.float32)
            for i in active.tolist():
                t = int(envs.t[i])
                data = envs.raw[i].data
                l_obs[i, t] = obs[i]
                l_qpos[i, t] = data.qpos
                l_qvel[i, t] = data.qvel
                l_act[i, t] = actions[i]
                if actor is not None:
                    l_logp[i, t] = logp[i]
                next_obs, reward, terminated, truncated = envs.step(i, l_act[i, t])
                l_rew[i, t] = reward
                l_next[i, t] = next_obs
                l_term[i, t] = terminated
                l_tout[i, t] = truncated
                obs[i] = next_obs
                steps_taken += 1
                if terminated or truncated:
                    n = t + 1
                    done[int(ep_of[i])] = _Episode({k: v[i, :n].copy() for k, v in lane.items()}, n)
                    if bar is not None:
                        bar.update(n)
                    start(i)
        return done

    def close(self) -> None:
        self.envs.close()


def _policy_arrays(actor: TanhGaussianActor) -> dict[str, np.ndarray]:
    """A ``K = 1`` actor as ``save_policy``'s arrays (to rebuild it in another process)."""
    arrays = {k: v.detach().cpu().numpy().copy() for k, v in actor.state_dict().items()}
    arrays["max_action"] = np.array(actor.max_action, dtype=np.float32)
    return arrays


def _lanes_worker(conn, spec: dict) -> None:
    """A collection worker: builds its lanes from ``spec``, runs the blocks ``(first, stop)`` it is
    sent until it is sent None, and answers ``("ok", first, episodes)`` or ``("error", text)``."""
    import traceback

    from znsac.sweep import die_with_parent

    die_with_parent()
    torch.set_num_threads(1)
    try:
        actor = _policy_from_arrays(spec["actor"]) if spec["actor"] is not None else None
        lanes = _Lanes(spec["task"], spec["kind"], spec["seed"], actor, spec["n_envs"], spec["env_kwargs"])
        while (block := conn.recv()) is not None:
            first, stop = block
            conn.send(("ok", first, lanes.run(first, stop, None)))
        lanes.close()
    except EOFError:
        pass
    except Exception as err:  # noqa: BLE001 -- reported to the driver, which raises it
        conn.send(("error", f"{type(err).__name__}: {err}\n{traceback.format_exc()}"))
    conn.close()


@contextlib.contextmanager
def _environ(env: Mapping[str, str] | None):
    """``os.environ`` with ``env`` set for the block (a spawned process inherits it when it starts), then as
    it was."""
    saved = {k: os.environ.get(k) for k in env or {}}
    os.environ.update(env or {})
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _collect_parallel(task: str, kind: str, size: int, seed: int, actor: TanhGaussianActor | None,
                      n_envs: int, env_kwargs: dict[str, Any] | None, workers: int, bar,
                      env: Mapping[str, str] | None = None) -> dict[int, _Episode]:
    """``collect``'s episodes from ``workers`` processes, in blocks of consecutive episodes handed
    out in order, until the finished episodes 0, 1, 2, ... without a gap reach ``size`` steps:
    the longest prefix that fits is then the one a single process finds. The processes start with
    ``env`` added to this one's environment (``PORTABLE_ENV``)."""
    import multiprocessing as mp
    from multiprocessing.connection import wait

    ctx = mp.get_context("spawn")
    spec = {"task": task, "kind": kind, "seed": int(seed), "n_envs": int(n_envs), "env_kwargs": env_kwargs,
            "actor": _policy_arrays(actor) if actor is not None else None}
    procs, conns = [], []
    for _ in range(workers):
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=_lanes_worker, args=(child, spec), daemon=True)
        with _environ(env):
            proc.start()
        child.close()
        procs.append(proc)
        conns.append(parent)
    done: dict[int, _Episode] = {}
    next_first, prefix_end, prefix_steps = 0, 0, 0
    block = n_envs  # episodes per block: a first guess, then sized from the mean episode length

    def hand_out(conn, n: int) -> None:
        nonlocal next_first
        conn.send((next_first, next_first + n))
        next_first += n

    try:
        for conn in conns:
            hand_out(conn, block)
        busy, idle = set(conns), []
        while True:
            for conn in wait(list(busy)):
                busy.discard(conn)
                try:
                    msg = conn.recv()
                except EOFError:
                    raise RunError(f"dataset {task} {kind}: a collection worker died") from None
                if msg[0] == "error":
                    raise RunError(f"dataset {task} {kind}: a collection worker failed: {msg[1]}")
                episodes = msg[2]
                done.update(episodes)
                if bar is not None:
                    bar.update(sum(e.length for e in episodes.values()))
                while prefix_end in done and prefix_steps < size:
                    prefix_steps += done[prefix_end].length
                    prefix_end += 1
                if prefix_steps >= size:
                    return done
                lengths = np.array([e.length for e in done.values()], dtype=np.float64)
                mean_len, sd_len = float(lengths.mean()), float(lengths.std())
                block = max(n_envs, int(math.ceil(size / (8 * workers * mean_len) / n_envs)) * n_envs)
                # the episodes still needed after the prefix, with a margin of two standard deviations of
                # their summed length (none when every episode is as long); blocks in flight may hold them
                remaining = size - prefix_steps
                needed = prefix_end + (remaining + 2.0 * sd_len * math.sqrt(remaining / mean_len)) / mean_len
                want = math.ceil(needed) - next_first
                if want > 0:
                    hand_out(conn, min(block, want))  # the last block only as large as still needed
                    busy.add(conn)
                else:
                    idle.append(conn)
            if not busy:  # the guess fell short: more episodes after all
                for conn in idle:
                    hand_out(conn, block)
                busy, idle = set(idle), []
    finally:
        for conn in conns:
            with contextlib.suppress(OSError):
                conn.send(None)
        for proc in procs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.kill()
                proc.join()
        for conn in conns:
            conn.close()


def collect(task: str, kind: str, size: int, seed: int = 0, actor: TanhGaussianActor | None = None,
            n_envs: int = 32, env_kwargs: dict[str, Any] | None = None,
            progress: bool = False, workers: int = 1, arithmetic: str = "native") -> dict[str, np.ndarray]:
    """Collect whole episodes with a policy (or uniform random actions) over lockstep envs.

    Episode ``j`` resets with ``dataset_episode_seeds(kind, seed, j)``'s seed and draws its noise
    (the Gaussian noise of a sampled action, or the uniform random action) from its own generator.
    Lanes start episodes 0, 1, 2, ... in order and stop starting them once the steps taken reach
    ``size``; the result is the longest prefix of episodes whose total length is at most
    ``size``. One batched policy forward per step over all ``n_envs`` lanes (a fixed batch shape,
    so the floating-point results do not depend on how many lanes are busy). With ``workers > 1``
    that many processes (one torch thread each) run blocks of consecutive episodes, each with its
    own ``n_envs`` lanes; the arrays are the same as with one (an episode depends on its number
    only), apart from the time. With an actor and ``arithmetic="portable"`` (``ARITHMETICS``) the lanes
    always run in spawned processes (``workers`` of them, one at least) started with ``PORTABLE_ENV``.

    Args:
      task, kind: the task key and the dataset kind (``kind`` only selects the seeds).
      size: the most samples to keep.
      seed: the dataset seed.
      actor: a ``K = 1`` tanh-Gaussian policy (actions sampled, like D4RL); None: uniform actions.
      n_envs: lockstep lanes (per worker).
      workers: processes.
      arithmetic: the policy forward's, ``"native"`` or ``"portable"`` (no effect without an actor).

    Returns:
      ``observations``, ``actions``, ``rewards``, ``terminals``, ``timeouts``,
      ``next_observations``, ``qpos``, ``qvel`` and, with an actor, ``action_log_probs``.

    Raises:
      DataError: not even one whole episode fits in ``size``.
      ConfigError: ``workers`` is not an integer >= 1, or ``arithmetic`` is not one of ``ARITHMETICS``.
    """
    from tqdm.auto import tqdm

    info = _task_info(task)
    if not (isinstance(workers, int) and workers >= 1):
        raise ConfigError(f"workers: must be an integer >= 1, got {workers!r}")
    _check_arithmetic(arithmetic)
    portable = arithmetic == "portable" and actor is not None
    bar = tqdm(total=size, unit="step", disable=not progress, desc=f"{info.env} {kind}", smoothing=0.05)
    try:
        if workers == 1 and not portable:
            lanes = _Lanes(task, kind, seed, actor, n_envs, env_kwargs)
            try:
                done = lanes.run(0, None, size, bar)
            finally:
                lanes.close()
        else:
            done = _collect_parallel(task, kind, size, seed, actor, n_envs, env_kwargs, workers, bar,
                                     PORTABLE_ENV if portable else None)
    finally:
        bar.close()
    kept, total = [], 0
    for j in range(len(done)):
        if j not in done or total + done[j].length > size:
            break
        kept.append(done[j])
        total += done[j].length
    if not kept:
        raise DataError(f"size: {size} samples hold no whole episode of {info.env} "
                        f"(the first has {done[0].length} steps)")
    return {k: np.concatenate([e.arrays[k] for e in kept]) for k in kept[0].arrays}


_MAIN = ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations")


def _split(arrays: Mapping[str, np.ndarray]) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    main = {k: arrays[k] for k in _MAIN}
    infos = {k: v for k, v in arrays.items() if k not in _MAIN}
    return main, infos


def _episode_returns(arrays: Mapping[str, np.ndarray]) -> np.ndarray:
    ends = np.flatnonzero(arrays["terminals"] | arrays["timeouts"]) + 1
    csum = np.concatenate([[0.0], np.cumsum(arrays["rewards"], dtype=np.float64)])
    starts = np.concatenate([[0], ends[:-1]])
    return csum[ends] - csum[starts]


def _policy_metadata(behaviour: Mapping[str, Any], role: str) -> dict[str, Any]:
    entry = behaviour[role]
    return {f"{role}_policy": f"{behaviour['task']}/{entry['file']}",
            f"{role}_policy_sha256": entry["sha256"],
            f"{role}_policy_env_step": int(entry["env_step"]),
            f"{role}_policy_return": float(entry["return_sampled"]["mean"])}


def generate_arrays(name: str, size: int = 1_000_000, seed: int = 0,
                    behaviour_dir: str | os.PathLike = DEFAULT_BEHAVIOUR_DIR, n_envs: int = 32,
                    progress: bool = False, cache: dict | None = None, workers: int = 1,
                    arithmetic: str = "native") -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The arrays and metadata of one of our datasets, without writing anything.

    ``cache`` (a dict) keeps the medium and expert arrays so that medium-expert reuses them.
    ``arithmetic`` (``ARITHMETICS``) applies to the kinds sampled from a policy (``SAMPLED_KINDS``), whose
    metadata then records ``arithmetic`` where it is ``"portable"`` (a native dataset's metadata is as it was
    before the field existed); the other kinds take no forward pass and ignore it.
    See ``make_dataset`` for the other arguments.
    """
    from znsac.data import parse_dataset_name

    parsed = parse_dataset_name(name)
    if parsed.source != "znsac":
        raise DataError(f"dataset {name!r}: D4RL's datasets are downloaded, not generated; "
                        f"ours are named znsac-{parsed.env}-{parsed.kind}-v5")
    if not (isinstance(size, int) and size >= 1):
        raise ConfigError(f"size: must be an integer >= 1, got {size!r}")
    if not (isinstance(n_envs, int) and n_envs >= 1):
        raise ConfigError(f"n_envs: must be an integer >= 1, got {n_envs!r}")
    _check_arithmetic(arithmetic)
    info, kind = parsed.task, parsed.kind
    meta: dict[str, Any] = {"env_id": info.gym_id, "env_name": info.env, "kind": kind,
                            "dataset": parsed.name, "seed": int(seed), "size_requested": int(size),
                            "n_envs": int(n_envs), "generator_version": GENERATOR_VERSION,
                            **{f"{k}_version": v for k, v in versions().items()}}
    if kind in SAMPLED_KINDS and arithmetic != "native":
        meta["arithmetic"] = arithmetic
    env_kwargs: dict[str, Any] = {}
    if kind == "random":
        arrays = collect(info.env, kind, size, seed, None, n_envs, env_kwargs, progress, workers)
        meta["algorithm"] = "uniform random actions in [-1, 1]"
    else:
        behaviour = load_behaviour(info.env, behaviour_dir)
        env_kwargs = behaviour.get("env_kwargs") or {}
        folder = Path(behaviour["dir"])
        meta["algorithm"] = "SAC (znsac.agents, Config(algo='sac')), actions sampled"
        if kind in ("medium", "expert"):
            key = (info.env, kind, size, seed, n_envs, behaviour[kind]["sha256"], arithmetic)
            if cache is not None and key in cache:
                arrays = cache[key]
            else:
                actor = load_policy(folder / behaviour[kind]["file"])
                arrays = collect(info.env, kind, size, seed, actor, n_envs, env_kwargs, progress, workers,
                                 arithmetic)
                if cache is not None:
                    cache[key] = arrays
            meta.update(_policy_metadata(behaviour, kind))
            meta["behaviour_policy"] = meta[f"{kind}_policy"]
            meta["behaviour_policy_sha256"] = meta[f"{kind}_policy_sha256"]
            meta["iteration"] = meta[f"{kind}_policy_env_step"]
        elif kind == "medium-expert":
            parts = [generate_arrays(f"znsac-{info.env}-{k}-v5", size, seed, behaviour_dir, n_envs,
                                     progress, cache if cache is not None else {}, workers, arithmetic)[0]
                     for k in ("medium", "expert")]
            arrays = {k: np.concatenate([parts[0][k], parts[1][k]]) for k in parts[0]}
            meta.update(_policy_metadata(behaviour, "medium"))
            meta.update(_policy_metadata(behaviour, "expert"))
            meta["behaviour_policy"] = f"{meta['medium_policy']} + {meta['expert_policy']}"
            meta["behaviour_policy_sha256"] = f"{meta['medium_policy_sha256']} + {meta['expert_policy_sha256']}"
            meta["note"] = "medium followed by expert, each generated as its own dataset (size each)"
        else:  # medium-replay
            replay_file = folder / behaviour["medium_replay"]["file"]
            with np.load(replay_file, allow_pickle=False) as z:
                actions, seeds, lengths = z["actions"], z["seeds"], z["lengths"]
            keep = int(np.searchsorted(np.cumsum(lengths), size, side="right"))
            if keep == 0:
                raise DataError(f"size: {size} samples hold no whole episode of {info.env} medium-replay")
            full = keep == len(lengths)
            arrays = replay_episodes(info.env, seeds[:keep], lengths[:keep],
                                     actions[: int(lengths[:keep].sum())], env_kwargs, progress,
                                     f"{info.env} medium-replay")
            entry = behaviour["medium_replay"]
            if full and (_sha256_array(arrays["rewards"]) != entry["rewards_sha256"]
                         or _sha256_array(arrays["observations"]) != entry["observations_sha256"]):
                raise DataError(f"{replay_file}: re-simulation does not reproduce the recorded rewards/"
                                f"observations (different MuJoCo build?)")
            meta.update({"behaviour_policy": f"{info.env}/{entry['file']}",
                         "behaviour_policy_sha256": entry["sha256"],
                         "iteration": int(entry["env_step"]),
                         "note": "the SAC run's replay buffer up to the medium snapshot's step, "
                                 "complete episodes only, re-simulated from actions and reset seeds"})
        if kind in ("medium", "expert"):
            meta["behaviour_return_measured"] = meta[f"{kind}_policy_return"]
    meta["env_kwargs_json"] = json.dumps(env_kwargs, sort_keys=True)
    from znsac.data import array_hash

    main, _ = _split(arrays)
    returns = _episode_returns(arrays)
    meta.update({"array_hash": array_hash(main), "samples": int(arrays["rewards"].shape[0]),
                 "episodes": int(returns.size), "return_mean": float(returns.mean()),
                 "return_std": float(returns.std())})
    return arrays, meta


def make_dataset(
    name: str,
    out_dir: str | os.PathLike = DEFAULT_DATASET_DIR,
    size: int = 1_000_000,
    seed: int = 0,
    progress: bool = True,
    behaviour_dir: str | os.PathLike = DEFAULT_BEHAVIOUR_DIR,
    manifest: str | os.PathLike | None = DEFAULT_MANIFEST,
    n_envs: int = 32,
    threads: int = 1,
    _cache: dict | None = None,
    workers: int = 1,
    arithmetic: str | None = None,
) -> Path:
    """Generate one of our D4RL-style datasets and write it with ``znsac.data.write_d4rl``.

    Kinds, as D4RL: ``random`` -- uniform random actions; ``medium`` and ``expert`` -- actions
    *sampled* from the behaviour policy; ``medium-replay`` -- the SAC run's buffer up to the
    medium snapshot, re-simulated from its stored actions and reset seeds (its size is that of
    the buffer, at most ``size``); ``medium-expert`` -- the medium dataset followed by the expert
    dataset, each of ``size`` (2M samples for the default, as D4RL's).

    Whole episodes only, at most ``size`` samples (see ``collect``). Keys: ``observations``,
    ``actions``, ``rewards``, ``terminals``, ``timeouts``, ``next_observations`` (all float32 or
    bool), ``infos/qpos``, ``infos/qvel`` (float32, the state before the action),
    ``infos/action_log_probs`` (policy kinds except medium-replay, whose mixed behaviour is not
    recorded), and ``metadata/*``: env id and kwargs (json), kind, seed, generator and package
    versions, the behaviour policy file(s) and sha256, their measured return, ``array_hash``, the
    dataset's own return mean/std, and the policy weights under ``metadata/policy/*``.

    Deterministic: the same name, size, seed, n_envs, behaviour files and package versions give
    identical arrays (``array_hash``) and identical file bytes.

    Args:
      name: ``znsac-hopper-medium-v5``, ``hopper-medium``, ... (``znsac.data.parse_dataset_name``).
      out_dir: where the file (``znsac_hopper_medium-v5.hdf5``) is written.
      size: the most samples (per part for medium-expert).
      seed: dataset seed (episode reset seeds and action noise; see ``dataset_episode_seeds``).
      progress: show a tqdm bar.
      behaviour_dir: where ``select_policies`` wrote the behaviour artefacts.
      manifest: the manifest to update with this dataset's entry (None: leave it).
      n_envs: lockstep lanes (part of what fixes the arrays: it is recorded).
      threads: torch threads for the policy forward.
      workers: collection processes (see ``collect``; the arrays and the file do not depend on it).
      arithmetic: the policy forward's for the sampled kinds (``ARITHMETICS``); None: the manifest entry's
        (``dataset_arithmetic``). Another than the entry's is another recipe: the dataset made replaces the
        entry (how a task's sampled datasets become portable), so runs trained on the old one no longer match.

    Returns:
      The written path.

    Raises:
      DataError: a D4RL name, an unknown task/kind, missing behaviour artefacts (the path is named).
      ConfigError: a bad size or n_envs.
    """
    from znsac.data import parse_dataset_name, write_d4rl

    _set_threads(threads)
    t0 = time.perf_counter()
    if arithmetic is None:
        arithmetic = dataset_arithmetic(name, manifest)
    arrays, meta = generate_arrays(name, size, seed, behaviour_dir, n_envs, progress, _cache, workers, arithmetic)
    meta["generation_s"] = 0.0  # filled in the manifest only: the file's bytes stay deterministic
    parsed = parse_dataset_name(name)
    entry = manifest_datasets(manifest).get(parsed.name) if manifest is not None else None
    remade = same_recipe(meta, entry)  # a re-making of a committed dataset: recorded, reproduced or not
    if manifest is not None and other_draw(meta, entry):  # refused, with its record written first
        write_reproduction(reproduction_record(parsed.name, meta, entry, seconds=time.perf_counter() - t0), manifest)
        raise _other_draw_refusal(parsed.name, meta, entry, manifest)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / parsed.filename
    main, infos = _split(arrays)
    file_meta = {k: v for k, v in meta.items() if k != "generation_s"}
    if parsed.kind in ("medium", "expert"):
        actor = load_policy(Path(load_behaviour(parsed.env, behaviour_dir)["dir"]) / f"{parsed.kind}.npz")
        file_meta["policy"] = {k: v.numpy()[0] for k, v in actor.state_dict().items()}
    write_d4rl(path, main, metadata=file_meta, infos=infos)
    elapsed = time.perf_counter() - t0
    if progress:
        print(f"{path}: {meta['samples']:,} samples, {meta['episodes']} episodes, return "
              f"{meta['return_mean']:.1f} +- {meta['return_std']:.1f}, {elapsed:.1f} s "
              f"({meta['samples'] / elapsed:,.0f} samples/s)")
    if manifest is not None:
        new_entry = _manifest_entry(parsed, path, meta, behaviour_dir, elapsed)
        if remade:
            write_reproduction(reproduction_record(parsed.name, meta, entry, new_entry["file_sha256"], elapsed),
                               manifest)
            if new_entry["file_sha256"] == entry.get("file_sha256") and "generation_s" in entry:
                # the committed file again: its entry keeps the first making's time, and this one's is in its
                # record. (A re-making that reuses a medium-expert's rollouts takes seconds: session 29's
                # walker2d-expert 11.4 s, against the 692 s of the medium-expert that rolled them out.)
                new_entry["generation_s"] = entry["generation_s"]
        update_manifest(manifest, datasets={parsed.name: new_entry})
    return path


#: What fixes a dataset's arrays besides the machine: a manifest entry with the same values is the
#: same dataset, and a regenerated one must have its ``array_hash``.
RECIPE_FIELDS = ("size_requested", "seed", "n_envs", "generator_version", "arithmetic")


def _check_arithmetic(arithmetic: str) -> None:
    if arithmetic not in ARITHMETICS:
        raise ConfigError(f"arithmetic: must be one of {', '.join(ARITHMETICS)}, got {arithmetic!r}")


def dataset_arithmetic(name: str, manifest: str | os.PathLike | None = DEFAULT_MANIFEST) -> str:
    """The arithmetic (``ARITHMETICS``) dataset ``name`` is made with: its manifest entry's, ``"native"`` for an
    entry without the field (made before it existed); ``"portable"`` for a dataset the manifest lacks (or with no
    manifest), so that a new dataset regenerates on any CPU."""
    from znsac.data import parse_dataset_name

    entry = manifest_datasets(manifest).get(parse_dataset_name(name).name) if manifest is not None else None
    return "portable" if entry is None else entry.get("arithmetic", "native")


def other_draw(meta: Mapping[str, Any], entry: Mapping[str, Any] | None) -> bool:
    """Whether a dataset's metadata (``generate_arrays``' meta, or a file's ``metadata/*``) has the recipe
    of a manifest ``entry`` (``RECIPE_FIELDS`` and the same behaviour files) but other arrays: the same
    dataset drawn otherwise, on a machine that does not reproduce the entry. False for another recipe
    (a size, seed or policy of its own: another dataset) and where there is no entry."""
    if entry is None or meta.get("array_hash") == entry.get("array_hash"):
        return False
    return same_recipe(meta, entry)


def other_arrays(meta: Mapping[str, Any], entry: Mapping[str, Any] | None) -> bool:
    """Whether a dataset's metadata (a run record's, or a file's ``metadata/*``) names other arrays than the
    manifest ``entry`` of its name holds: another draw of the entry's recipe (``other_draw``), or a dataset of
    another recipe under the same name (a size of its own; or one the manifest has since replaced, as a task's
    sampled datasets re-made in the portable arithmetic leave the runs of the native ones). False where there is
    no entry (not one of ours, or a real D4RL file) or the metadata records no ``array_hash``."""
    return entry is not None and "array_hash" in meta and meta["array_hash"] != entry.get("array_hash")


def run_dataset(config: Mapping[str, Any], meta: Mapping[str, Any], entries: Mapping[str, Any]
                ) -> tuple[Mapping[str, Any], Mapping[str, Any] | None]:
    """A run's dataset metadata (from its record's ``config`` and ``meta``, as ``config.json`` holds them) and the
    manifest ``entries``' entry of its dataset's name (``data.canonical_dataset``; None: not one of ours): the
    arguments of ``other_draw`` and ``other_arrays`` for a run."""
    from znsac.data import canonical_dataset

    return meta.get("dataset", {}).get("metadata", {}), entries.get(canonical_dataset(config["dataset"]))


def same_recipe(meta: Mapping[str, Any], entry: Mapping[str, Any] | None) -> bool:
    """Whether a dataset's metadata has a manifest ``entry``'s recipe: the same ``RECIPE_FIELDS`` (an absent
    ``arithmetic`` is native on both sides) and the same behaviour files. Such a dataset made again is a
    re-making of the entry: it reproduces it or is another draw (``other_draw``)."""
    if entry is None:
        return False
    fields = [f for f in RECIPE_FIELDS if f != "arithmetic"]
    return (all(meta.get(f) == entry.get(f) for f in fields)
            and meta.get("arithmetic", "native") == entry.get("arithmetic", "native")
            and _made_from(meta) == entry.get("made_from"))


def reproductions_dir(manifest: str | os.PathLike) -> Path:
    """Where the reproduction records of ``manifest``'s datasets are kept: ``reproductions/`` beside it
    (``data/reproductions/`` for the committed manifest), one folder per dataset."""
    return Path(manifest).parent / "reproductions"


def reproduction_record(name: str, meta: Mapping[str, Any], entry: Mapping[str, Any],
                        file_sha256: str | None = None, seconds: float | None = None) -> dict[str, Any]:
    """The record of one re-making of a manifest entry's recipe (``same_recipe``) on this machine: whether
    its arrays (``array_hash``) and, where a file was written, its bytes (``file_sha256``) are the entry's;
    the machine (``train.cpu_description``), the environment variables that change MKL's and ATen's code
    paths, an ``LD_PRELOAD`` (``study/mkl_intel_cpu.c``), package versions, the code's commit and the time.
    What the data chapter says about which machines reproduce which datasets is read from these."""
    from znsac.results import code_version
    from znsac.train import cpu_description

    return {
        "dataset": name, "arithmetic": entry.get("arithmetic", "native"), "kind": entry.get("kind"),
        "array_hash": meta["array_hash"], "manifest_array_hash": entry["array_hash"],
        "arrays_reproduced": meta["array_hash"] == entry["array_hash"],
        "file_sha256": file_sha256, "manifest_file_sha256": entry.get("file_sha256"),
        "file_reproduced": None if file_sha256 is None else file_sha256 == entry.get("file_sha256"),
        "cpu": cpu_description(), "environment": arithmetic_environment(),
        "versions": versions(), "code": code_version(),
        "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        **({"seconds": round(seconds, 1)} if seconds is not None else {}),
    }


#: The environment variables that change the code MKL and ATen run, and so a forward pass's last bits.
ARITHMETIC_ENV_KEYS = ("LD_PRELOAD", "MKL_CBWR", "MKL_ENABLE_INSTRUCTIONS", "ATEN_CPU_CAPABILITY", "MKL_DEBUG_CPU_TYPE")


def arithmetic_environment() -> dict[str, str]:
    """This process's values of ``ARITHMETIC_ENV_KEYS`` (those set and not empty). The portable arithmetic sets
    its own in the processes it spawns (``PORTABLE_ENV``); this is the environment a re-making started in."""
    return {k: os.environ[k] for k in ARITHMETIC_ENV_KEYS if os.environ.get(k)}


def _records_here(manifest: str | os.PathLike, reproduced: bool) -> list[dict[str, Any]]:
    """The reproduction records (``reproductions``) whose re-making reproduced its dataset's arrays or (not
    ``reproduced``) did not, on a machine like this one: the same ``train.cpu_description`` and
    ``arithmetic_environment``, and a manifest entry that still holds the hash they were compared with (a dataset
    re-made in another recipe since is another question)."""
    from znsac.train import cpu_description

    cpu, env, entries = cpu_description(), arithmetic_environment(), manifest_datasets(manifest)
    return [r for r in reproductions(manifest)
            if bool(r["arrays_reproduced"]) == reproduced and r.get("cpu") == cpu and r.get("environment", {}) == env
            and entries.get(r["dataset"], {}).get("array_hash") == r.get("manifest_array_hash")]


def refused_here(manifest: str | os.PathLike = DEFAULT_MANIFEST) -> list[dict[str, Any]]:
    """The records of re-makings on a machine like this one that did not reproduce their dataset's arrays
    (``_records_here``). What a fresh machine need not try again: re-making a sampled dataset takes minutes."""
    return _records_here(manifest, reproduced=False)


def reproduced_here(manifest: str | os.PathLike = DEFAULT_MANIFEST) -> list[dict[str, Any]]:
    """The records of re-makings on a machine like this one that reproduced their dataset's arrays
    (``_records_here``): where one is of a dataset ``sampled_natively``, this machine trains on those, which
    not every CPU re-makes (the AMD EPYCs of sessions 10-20, without AVX-512, re-made none)."""
    return _records_here(manifest, reproduced=True)


def sampled_natively(name: str, manifest: str | os.PathLike | None = DEFAULT_MANIFEST) -> bool:
    """Whether dataset ``name`` (``hopper-medium``, ``znsac-hopper-medium-v5``) is of a kind sampled from a policy
    (``SAMPLED_KINDS``) in the native arithmetic (``dataset_arithmetic``): only a CPU that re-makes the committed
    arrays trains on it (``_other_draw_refusal``)."""
    return name_is_sampled(name) and dataset_arithmetic(name, manifest) == "native"


def write_reproduction(record: Mapping[str, Any], manifest: str | os.PathLike) -> Path:
    """Write a ``reproduction_record`` under ``reproductions_dir(manifest)/<dataset>/`` as
    ``<time>-<pid>.json`` (a new file each time: records are never overwritten); returns its path."""
    out = reproductions_dir(manifest) / record["dataset"]
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{record['time'].replace(':', '').replace('-', '')}-{os.getpid()}.json"
    n = 1
    while path.exists():
        path, n = out / f"{path.stem.split('.')[0]}.{n}.json", n + 1
    path.write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
    return path


def reproductions(manifest: str | os.PathLike = DEFAULT_MANIFEST) -> list[dict[str, Any]]:
    """Every reproduction record of ``manifest``'s datasets (``write_reproduction``), oldest first, each with
    its ``path``; empty where there are none. A file that is not a record is named in a ``DataError``."""
    root = reproductions_dir(manifest)
    out = []
    for path in sorted(root.glob("*/*.json")) if root.is_dir() else []:
        try:
            rec = json.loads(path.read_text())
            rec["arrays_reproduced"], rec["dataset"], rec["time"]  # noqa: B018 -- the fields every record has
        except (ValueError, KeyError, TypeError) as err:
            raise DataError(f"{path}: not a reproduction record ({type(err).__name__}: {err})") from None
        out.append({**rec, "path": str(path), "_written": path.stat().st_mtime_ns})
    # oldest first: by time, then (records of the same second) by when each file was written
    return [{k: v for k, v in r.items() if k != "_written"} for r in sorted(out, key=lambda r: (r["time"], r["_written"]))]


def _other_draw_refusal(name: str, meta: Mapping[str, Any], entry: Mapping[str, Any], manifest) -> OtherDrawError:
    """The refusal of a dataset made to a manifest entry's recipe (``RECIPE_FIELDS``, the same behaviour files)
    whose arrays differ from the entry's (``other_draw``): written, it would replace the committed dataset with
    another draw, and the runs trained on it would mix with those trained on the committed one.

    The cause seen (session 10): the behaviour policy's forward pass in the native arithmetic. MKL picks its
    matmul code by CPU, and on an AMD EPYC without AVX-512 the sampled actions differ in their last bits from
    those of the AVX-512 Xeons that made the committed datasets; MuJoCo then amplifies the difference into
    other episodes. The portable arithmetic (``ARITHMETICS``) is another recipe, made to avoid this."""
    from znsac.train import cpu_flags, cpu_model

    isa = "with AVX-512" if "avx512f" in cpu_flags() else "without AVX-512"
    how = f"the {entry.get('arithmetic', 'native')} arithmetic, " if name_is_sampled(name) else ""
    return OtherDrawError(f"dataset {name!r}: made here with array hash {meta['array_hash'][:12]}, but {manifest} "
                          f"holds {entry['array_hash'][:12]} for the same recipe ({how}the same behaviour files): "
                          f"this machine ({cpu_model()}, {isa}) does not reproduce the committed dataset; nothing "
                          f"was written")


def name_is_sampled(name: str) -> bool:
    """Whether dataset ``name`` (``hopper-medium``, ``znsac-hopper-medium-v5``) is of a kind sampled from a
    policy (``SAMPLED_KINDS``)."""
    from znsac.data import parse_dataset_name

    return parse_dataset_name(name).kind in SAMPLED_KINDS


def _made_from(meta: Mapping[str, Any]) -> dict[str, str]:
    """The behaviour files a dataset was made from, with their sha256 (the manifest's ``made_from``)."""
    made_from = {}
    for key in ("medium_policy", "expert_policy"):
        if key in meta:
            made_from[meta[key]] = meta[f"{key}_sha256"]
    if meta.get("kind") == "medium-replay":
        made_from[meta["behaviour_policy"]] = meta["behaviour_policy_sha256"]
    return made_from


def _manifest_entry(parsed, path: Path, meta: Mapping[str, Any], behaviour_dir, elapsed: float) -> dict[str, Any]:
    from znsac.scores import D4RL_REF_SCORES, d4rl_normalized_score

    ref_min, ref_max = D4RL_REF_SCORES[parsed.env]
    made_from = _made_from(meta)
    return {
        "file": parsed.filename, "env_id": meta["env_id"], "kind": parsed.kind,
        "samples": meta["samples"], "episodes": meta["episodes"], "size_requested": meta["size_requested"],
        "seed": meta["seed"], "n_envs": meta["n_envs"], "generator_version": meta["generator_version"],
        **({"arithmetic": meta["arithmetic"]} if "arithmetic" in meta else {}),
        "return_mean": meta["return_mean"], "return_std": meta["return_std"],
        "normalized_d4rl_mean": float(d4rl_normalized_score(parsed.env, meta["return_mean"])),
        "normalized_d4rl_std": float(100.0 * meta["return_std"] / (ref_max - ref_min)),
        "array_hash": meta["array_hash"], "file_sha256": sha256_file(path),
        "made_from": made_from, "versions": versions(), "generation_s": round(elapsed, 1),
    }


# =============================================================================== manifest


def update_manifest(path: str | os.PathLike = DEFAULT_MANIFEST, datasets: Mapping[str, Any] | None = None,
                    tasks: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Merge dataset and task entries into the manifest (json, sorted keys, written atomically).

    Layout: ``{"datasets": {name: {file, samples, episodes, return_mean/std, normalized_d4rl_*,
    array_hash, file_sha256, made_from, seed, n_envs, ...}}, "tasks": {task: {env_id,
    random, expert_sampled, expert_det, expert_is, ...}}}``.

    The read and the write happen under an ``flock`` on ``.<name>.lock`` beside the manifest, so that
    two processes making datasets at once (two tasks' pipelines) do not lose each other's entries.
    """
    path = Path(path)
    with hold_lock(path.with_name(f".{path.name}.lock")):
        current = json.loads(path.read_text()) if path.is_file() else {}
        current.setdefault("datasets", {}).update(datasets or {})
        current.setdefault("tasks", {}).update(tasks or {})
        current["generator_version"] = GENERATOR_VERSION
        _write_json(path, current)
    return current


def task_references(task: str, behaviour_dir: str | os.PathLike = DEFAULT_BEHAVIOUR_DIR) -> dict[str, Any]:
    """The manifest's ``tasks`` entry of a task: our reference returns and the behaviour files."""
    b = load_behaviour(task, behaviour_dir)
    return {"env_id": b["env_id"], **b["references"],
            "expert_env_step": b["expert"]["env_step"], "medium_env_step": b["medium"]["env_step"],
            "medium_return_sampled": b["medium"]["return_sampled"],
            "files": {f"{b['task']}/{b[r]['file']}": b[r]["sha256"] for r in ("expert", "medium", "medium_replay")}}


def make_all(out_dir: str | os.PathLike = DEFAULT_DATASET_DIR, size: int = 1_000_000, seed: int = 0,
             behaviour_dir: str | os.PathLike = DEFAULT_BEHAVIOUR_DIR,
             manifest: str | os.PathLike = DEFAULT_MANIFEST, tasks: Sequence[str] | None = None,
             kinds: Sequence[str] | None = None, n_envs: int = 32, threads: int = 1,
             progress: bool = True, workers: int = 1, arithmetic: str | None = None) -> dict[str, list[str]]:
    """Make every dataset (4 tasks x 5 kinds) and update the manifest (``arithmetic``: ``make_dataset``'s,
    for each).

    ``random`` needs no behaviour policy and is always made; the other kinds of a task whose
    behaviour artefacts are missing are skipped with a message naming the path looked at.

    Returns:
      ``{"made": [names], "skipped": [names]}``.
    """
    from znsac.data import KINDS, TASKS

    made, skipped = [], []
    for task in tasks or list(TASKS):
        _task_info(task)
        cache: dict = {}
        try:
            update_manifest(manifest, tasks={task: task_references(task, behaviour_dir)})
            missing = None
        except DataError as err:
            missing = str(err)
        for kind in kinds or KINDS:
            if kind not in KINDS:
                raise DataError(f"kind {kind!r}: unknown; allowed: {', '.join(KINDS)}")
            name = f"znsac-{task}-{kind}-v5"
            if kind != "random" and missing:
                print(f"skipping {name}: {missing}")
                skipped.append(name)
                continue
            make_dataset(name, out_dir, size, seed, progress, behaviour_dir, manifest, n_envs, threads, cache,
                         workers, arithmetic)
            made.append(name)
    return {"made": made, "skipped": skipped}


def manifest_datasets(manifest: str | os.PathLike = DEFAULT_MANIFEST) -> dict[str, dict[str, Any]]:
    """The manifest's dataset entries by name (empty if there is no manifest yet)."""
    path = Path(manifest)
    return json.loads(path.read_text()).get("datasets", {}) if path.is_file() else {}


def verify(name: str, manifest: str | os.PathLike = DEFAULT_MANIFEST,
           behaviour_dir: str | os.PathLike = DEFAULT_BEHAVIOUR_DIR, progress: bool = True,
           threads: int = 1, workers: int = 1) -> dict[str, Any]:
    """Regenerate a dataset in memory and compare its ``array_hash`` with the manifest's.

    Returns:
      ``{"name", "array_hash", "ok": True}``.

    Raises:
      DataError: the dataset is not in the manifest, its behaviour files changed, or the hashes
        differ.
    """
    from znsac.data import parse_dataset_name

    parsed = parse_dataset_name(name)
    entries = manifest_datasets(manifest)
    if parsed.name not in entries:
        raise DataError(f"dataset {parsed.name!r}: not in {manifest}")
    entry = entries[parsed.name]
    _set_threads(threads)
    t0 = time.perf_counter()
    _, meta = generate_arrays(parsed.name, entry["size_requested"], entry["seed"], behaviour_dir,
                              entry["n_envs"], progress, workers=workers,
                              arithmetic=entry.get("arithmetic", "native"))
    if same_recipe(meta, entry):  # else the behaviour files changed: not a re-making of the entry
        write_reproduction(reproduction_record(parsed.name, meta, entry, seconds=time.perf_counter() - t0), manifest)
    if meta["array_hash"] != entry["array_hash"]:
        raise DataError(f"dataset {parsed.name!r}: regenerated array hash {meta['array_hash'][:12]} differs "
                        f"from the manifest's {entry['array_hash'][:12]} (package versions then "
                        f"{entry.get('versions')}, now {versions()})")
    return {"name": parsed.name, "array_hash": meta["array_hash"], "ok": True}


__all__ = [
    "ARITHMETICS", "ARITHMETIC_ENV_KEYS", "arithmetic_environment", "GENERATOR_VERSION", "PORTABLE_ENV", "ReplayBuffer", "collect", "dataset_arithmetic",
    "dataset_episode_seeds", "generate_arrays", "name_is_sampled",
    "load_behaviour", "load_policy", "load_run", "make_all", "make_dataset", "manifest_datasets", "other_arrays", "other_draw",
    "pack_run", "refused_here", "reproduction_record", "reproductions", "reproductions_dir", "same_recipe", "write_reproduction",
    "random_returns",
    "replay_episodes", "save_policy", "select_policies", "sha256_file", "task_references",
    "train_behaviour", "train_episode_seed", "unpack_run", "update_manifest", "verify", "versions",
]
