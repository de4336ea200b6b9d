"""The training runner: the paper's protocol over any agent and dataset, leaving a run record.

Protocol (defaults are the paper's): ``steps`` gradient steps on mini-batches sampled uniformly with
replacement; every ``eval_every`` steps an evaluation of ``eval_episodes`` episodes with
deterministic actions on the dataset's task, observations normalised with the dataset's statistics
(eq 3), on environments seeded with ``seed + 100 + i`` for episode ``i`` (the same seeds at every
evaluation, as the original TD3-BC reseeds its evaluation env); the run's score is the mean
D4RL-normalized score of its final ``final_evals`` evaluations (Table 1's statistic).

K runs that share everything but their seed, dataset (of one task) and rho train together in one
process on stacked networks (``train_many``): each keeps its own sampler, evaluation and run
directory, and its record equals the one a separate run would write.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from znsac import results
from znsac.agents import Batch, make_agent, merge_states, split_state
from znsac.config import Config
from znsac.equations import iql_reward_scale, normalize_states, state_stats, trajectory_returns
from znsac.errors import ConfigError, DataError, RunError
from znsac.evaluate import Episodes, evaluate_episodes
from znsac.networks import make_generators
from znsac.scores import d4rl_normalized_score

#: Config fields that may differ between runs trained together in one process.
STACKABLE_FIELDS = ("seed", "dataset", "rho")
#: Config fields that do not change a run's numbers (a resumed run may change them).
RUNTIME_FIELDS = ("device", "threads")
#: The losses watched for divergence, in the order they are reported.
WATCHED = ("critic_loss", "actor_loss", "q_mean")
EVAL_SEED_OFFSET = 100


def sampler_seed(seed: int) -> int:
    """The seed of a run's mini-batch sampler, a stream independent of the agent's ``seed``."""
    return int(np.random.SeedSequence([int(seed), 1]).generate_state(1)[0])


def run_name(config: Config) -> str:
    """A directory name that identifies a run within a sweep."""
    rho = f"{config.rho:g}"
    return f"{config.algo}__{config.dataset.replace('/', '_')}__{config.q_normalization}__rho{rho}__seed{config.seed}"


#: The CPU flags of native bf16 matmuls (Sapphire Rapids' AMX, Cooper Lake's AVX512-BF16). Without
#: one, oneDNN emulates bf16 and a bf16 run is slower than fp32, not faster: on an AVX-512 Xeon
#: without them ZNSAC-BC's stacked step (K = 3) took 145 ms in bf16 against 54 ms in fp32, BCQ's
#: 226 against 71.
NATIVE_BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")


def _cpuinfo(cpuinfo: str | None) -> str:
    if cpuinfo is not None:
        return cpuinfo
    try:
        return Path("/proc/cpuinfo").read_text()
    except OSError:
        return ""


def _cpuinfo_field(field: str, cpuinfo: str | None) -> str:
    for line in _cpuinfo(cpuinfo).splitlines():
        if line.startswith(field):
            return line.split(":", 1)[1].strip()
    return "unknown"


def cpu_model(cpuinfo: str | None = None) -> str:
    """The CPU's model name (``/proc/cpuinfo``, or ``cpuinfo``'s text), "unknown" where none is given."""
    return _cpuinfo_field("model name", cpuinfo)


def cpu_label(cpuinfo: str | None = None) -> str:
    """The CPU as the sweep's attempt logs name it (an end line's ``cpu``) and its speed estimates go by: the model
    name with ``cpu family`` and ``model`` (``/proc/cpuinfo``, or ``cpuinfo``'s text), "AMD EPYC (family 23, model
    1)". The name alone does not tell CPUs apart: session 31's AMD EPYC of family 23 and model 1 trained IQL at about
    0.033 core-seconds per run-step, where the model 49 of sessions 28-30, also "AMD EPYC", took 0.013-0.019."""
    family, model = _cpuinfo_field("cpu family", cpuinfo), _cpuinfo_field("model\t", cpuinfo)
    return f"{cpu_model(cpuinfo)} (family {family}, model {model})"


def cpu_vendor(cpuinfo: str | None = None) -> str:
    """The CPU's vendor (``AuthenticAMD``, ``GenuineIntel``; ``/proc/cpuinfo`` or ``cpuinfo``'s text), "unknown"
    where none is given."""
    return _cpuinfo_field("vendor_id", cpuinfo)


def cpu_flags(cpuinfo: str | None = None) -> set[str]:
    """The CPU's feature flags (``/proc/cpuinfo``, or ``cpuinfo``'s text); empty where none can be read."""
    flags: set[str] = set()
    for line in _cpuinfo(cpuinfo).splitlines():
        if line.startswith("flags"):
            flags.update(line.split(":", 1)[1].split())
    return flags


#: The CPU flags that choose the code MKL and ATen run (and so can change a forward pass's last bits):
#: what ``cpu_description`` reports of a machine.
ISA_CPU_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16")


def cpu_description(cpuinfo: str | None = None) -> dict[str, Any]:
    """What tells one CPU from another where arithmetic can differ: model name, vendor, ``cpu family``,
    ``model`` and ``stepping`` (``/proc/cpuinfo``, or ``cpuinfo``'s text; "unknown" where absent), and which
    of :data:`ISA_CPU_FLAGS` it has. A model name alone does not do it: every AMD EPYC reads "AMD EPYC"."""
    flags = cpu_flags(cpuinfo)
    return {"model_name": cpu_model(cpuinfo), "vendor": cpu_vendor(cpuinfo),
            "family": _cpuinfo_field("cpu family", cpuinfo), "model": _cpuinfo_field("model\t", cpuinfo),
            "stepping": _cpuinfo_field("stepping", cpuinfo), "isa": [f for f in ISA_CPU_FLAGS if f in flags]}


#: The library that ``study/mkl_intel_cpu.c`` builds (``study/pipeline.py``'s ``mkl_intel_path``): preloaded on an
#: AMD CPU, MKL runs its Intel kernels there.
MKL_INTEL_LIB = "mkl_intel_cpu.so"


def mkl_intel_preloaded(ld_preload: str | None) -> bool:
    """Whether an ``LD_PRELOAD`` value (paths separated by colons or spaces, as ld.so reads it) preloads
    :data:`MKL_INTEL_LIB`: a path whose file name is that library, not one that merely contains its name."""
    return any(Path(p).name == MKL_INTEL_LIB for p in (ld_preload or "").replace(":", " ").split())


def native_bf16(device: torch.device | str = "cpu", cpuinfo: str | None = None) -> bool:
    """Whether ``device`` multiplies bf16 natively, so that ``precision = "bf16"`` is a speed-up there:
    a CUDA device that supports bf16, or a CPU with one of :data:`NATIVE_BF16_CPU_FLAGS` among the
    flags of ``/proc/cpuinfo`` (or of ``cpuinfo``'s text). False where the flags cannot be read."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    return any(f in cpu_flags(cpuinfo) for f in NATIVE_BF16_CPU_FLAGS)


def resolve_device(config: Config) -> torch.device:
    if config.device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        return torch.device(config.device)
    except RuntimeError as err:
        raise ConfigError(f"device: {err}") from err


# --------------------------------------------------------------------------- data


@dataclass
class TrainingData:
    """A dataset's transitions as tensors, states normalised (eq 3), with what evaluation needs."""

    name: str
    env: str
    env_id: str
    env_kwargs: dict
    obs: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_obs: torch.Tensor
    done: torch.Tensor
    mean: torch.Tensor
    std: torch.Tensor
    eps: float
    provenance: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return self.obs.shape[0]

    @property
    def obs_dim(self) -> int:
        return self.obs.shape[1]

    @property
    def act_dim(self) -> int:
        return self.action.shape[1]


def resolve_dataset(name: str) -> Path:
    """The file of dataset ``name`` (a D4RL name, one of ours, or a path).

    One of our datasets that is not there yet is made from the committed behaviour policies.
    """
    from znsac import data

    try:
        return data.find_dataset(name)
    except DataError:
        parsed = _parse_or_none(name)
        if parsed is None or parsed.source != "znsac":
            raise
    from znsac import generate

    print(f"znsac: dataset {parsed.name} is not made yet; making it from the committed behaviour policy")
    generate.make_dataset(parsed.name)
    return data.find_dataset(name)


def _parse_or_none(name: str):
    from znsac import data

    try:
        return data.parse_dataset_name(name)
    except DataError:
        return None


def load_training_data(config: Config, device: torch.device | str = "cpu") -> TrainingData:
    """Read ``config.dataset``, turn it into transitions (``config.data_mode``) and normalise states."""
    from znsac import data

    path = resolve_dataset(config.dataset)
    raw = data.load_d4rl(path, task=config.env, infos=False, next_observations=config.data_mode == "stored")
    tr = data.to_transitions(raw, mode=config.data_mode)
    env = tr.env or config.env
    if env is None:
        raise ConfigError(f"env: the dataset {path} does not name its task; pass --env (one of {', '.join(data.TASKS)})")
    if env not in data.TASKS:
        raise ConfigError(f"env: unknown task {env!r}; choose one of {', '.join(data.TASKS)}")
    if config.batch_size > len(tr.observations):
        raise ConfigError(f"batch_size: {config.batch_size} is larger than the dataset's "
                          f"{len(tr.observations)} transitions ({path})")

    def tensor(x):
        return torch.as_tensor(np.ascontiguousarray(x), dtype=torch.float32, device=device)

    reward_scale = 1.0
    if config.reward_normalization == "return_range":  # IQL's locomotion reward scaling
        returns = trajectory_returns(*(torch.as_tensor(x) for x in
                                       (tr.rewards, tr.dones, tr.observations, tr.next_observations)))
        reward_scale = float(iql_reward_scale(returns))

    obs, next_obs = tensor(tr.observations), tensor(tr.next_observations)
    if config.normalize_states:
        mean, std = state_stats(obs)
        eps = config.state_eps
        obs, next_obs = normalize_states(obs, mean, std, eps), normalize_states(next_obs, mean, std, eps)
    else:
        mean, std, eps = torch.zeros(obs.shape[1], device=device), torch.ones(obs.shape[1], device=device), 0.0
    env_kwargs = dict(tr.env_kwargs or {})
    provenance = {
        "path": str(path),
        "hash": data.array_hash(raw.arrays),
        "mode": config.data_mode,
        "transitions": int(len(tr.observations)),
        "reward_mean": float(np.mean(tr.rewards, dtype=np.float64)),  # of the transitions, before reward_scale
        "source": getattr(_parse_or_none(path.name) or _parse_or_none(config.dataset), "source", "file"),
        "metadata": {k: (v if isinstance(v, (str, int, float, bool)) else str(v)) for k, v in raw.metadata.items()},
        "notes": list(raw.notes),
        "reward_scale": reward_scale,
    }
    return TrainingData(
        name=config.dataset, env=env, env_id=data.TASKS[env].gym_id, env_kwargs=env_kwargs,
        obs=obs, action=tensor(tr.actions), reward=tensor(tr.rewards) * reward_scale, next_obs=next_obs,
        done=tensor(tr.dones), mean=mean, std=std, eps=eps, provenance=provenance)


class Sampler:
    """Uniform mini-batches with replacement, one generator and one dataset per agent.

    ``sample()`` returns an ``agents.Batch`` of ``(K, B, ...)`` tensors; agent ``k`` draws exactly
    the indices a single run with the same seed draws.
    """

    def __init__(self, datas: Sequence[TrainingData], seeds: Sequence[int], batch_size: int):
        self.datas = list(datas)
        self.batch_size = batch_size
        device = self.datas[0].obs.device
        self.generators = make_generators([sampler_seed(s) for s in seeds], device)
        self.shared = all(d is self.datas[0] for d in self.datas)

    def sample(self):
        b = self.batch_size
        if self.shared:
            d = self.datas[0]
            idx = torch.stack([torch.randint(d.n, (b,), generator=g, device=d.obs.device) for g in self.generators])
            return Batch(d.obs[idx], d.action[idx], d.reward[idx], d.next_obs[idx], d.done[idx])
        parts = []
        for d, g in zip(self.datas, self.generators):
            i = torch.randint(d.n, (b,), generator=g, device=d.obs.device)
            parts.append((d.obs[i], d.action[i], d.reward[i], d.next_obs[i], d.done[i]))
        return Batch(*(torch.stack(x) for x in zip(*parts)))

    def state_of(self, k: int) -> torch.Tensor:
        return self.generators[k].get_state()

    def set_state_of(self, k: int, state: torch.Tensor) -> None:
        self.generators[k].set_state(state)


# --------------------------------------------------------------------------- evaluation


def evaluate_agents(agent, datas: Sequence[TrainingData], seeds: Sequence[int], episodes: int) -> Episodes:
    """The deterministic policies' evaluation episodes, ``(K, episodes)`` returns and lengths, one batched act
    per step."""

    device = datas[0].obs.device
    mean = torch.stack([d.mean for d in datas]).unsqueeze(1)
    std = torch.stack([d.std for d in datas]).unsqueeze(1)
    eps = datas[0].eps

    def act_fn(obs: np.ndarray) -> np.ndarray:
        o = torch.as_tensor(obs, dtype=torch.float32, device=device)
        return agent.act(normalize_states(o, mean, std, eps), deterministic=True).cpu().numpy()

    return evaluate_episodes(act_fn, datas[0].env_id, episodes=episodes,
                             seed=[int(s) + EVAL_SEED_OFFSET for s in seeds], n_agents=len(seeds),
                             env_kwargs=datas[0].env_kwargs)


# --------------------------------------------------------------------------- one run's record


class _Run:
    """The bookkeeping of one run inside a (possibly stacked) training process."""

    def __init__(self, config: Config, out: Path):
        self.config = config
        self.out = Path(out)
        self.evals: list[dict[str, Any]] = []
        self.metrics: list[dict[str, Any]] = []
        self.wall_offset = 0.0
        self.start_step = 0
        self.checkpoint: dict | None = None
        self.finished: results.RunRecord | None = None
        self.diverged: tuple[int, str] | None = None

    def prepare(self) -> None:
        """Skip a finished run, refuse a directory of another run, load a checkpoint to resume;
        the temporary files of a killed predecessor's interrupted writes are deleted."""
        results.remove_stale_temp_files(self.out)
        cfg_path = self.out / results.CONFIG_FILE
        if cfg_path.exists():
            rec = results.read_run(self.out)
            if not same_run(rec.config, self.config.to_dict()):
                stored = Config.canonical(rec.config)
                diff = sorted(k for k in self.config.to_dict()
                              if k not in RUNTIME_FIELDS and stored.get(k) != getattr(self.config, k))
                raise RunError(f"{self.out}: holds a run of another config (differs in {', '.join(diff)}); "
                               f"refusing to overwrite it, choose another --out")
            if rec.done is not None:
                self.finished = rec
                return
        ckpt_path = self.out / results.CHECKPOINT_FILE
        if ckpt_path.exists():
            try:
                ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
            except Exception as err:  # noqa: BLE001 -- a broken file is reported, never trained on
                raise RunError(f"{ckpt_path}: unreadable checkpoint ({err}); delete it to start the run again") from err
            self.checkpoint = ckpt
            self.start_step = int(ckpt["step"])
            self.evals, self.metrics = ckpt["evals"], ckpt["metrics"]
            self.wall_offset = float(ckpt["wall_s"])

    def write_config(self, data: TrainingData, device: torch.device) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        meta = {
            "code": results.code_version(),
            "packages": results.package_versions(),
            "dataset": data.provenance,
            "env": data.env,
            "eval_env_id": data.env_id,
            "eval_env_kwargs": data.env_kwargs,
            "eval_seeds": [self.config.seed + EVAL_SEED_OFFSET + i for i in range(self.config.eval_episodes)],
            "device": str(device),
        }
        if data.provenance.get("source") == "d4rl":
            meta["eval_note"] = (f"D4RL's data were collected on gym's v2 MuJoCo tasks (mujoco-py); this run "
                                 f"evaluates on the Gymnasium counterpart {data.env_id}.")
        results.atomic_write_json(self.out / results.CONFIG_FILE, {"config": self.config.to_dict(), "meta": meta})

    def write_tables(self) -> None:
        results.atomic_write_text(self.out / results.EVALS_FILE, results.rows_to_csv(self.evals))
        results.atomic_write_text(self.out / results.METRICS_FILE, results.rows_to_csv(self.metrics))

    def finish(self, status: str, step: int, wall_s: float, steps_per_s: float, stacked_runs: int) -> None:
        self.write_tables()
        done = {"status": status, "steps": step, "wall_s": wall_s, "steps_per_s": steps_per_s,
                "stacked_runs": stacked_runs,
                "score": results.run_score(_frame(self.evals), self.config.final_evals)}
        if self.diverged:
            done["diverged_at"], done["diverged_loss"] = self.diverged
        results.atomic_write_json(self.out / results.DONE_FILE, done)
        ckpt = self.out / results.CHECKPOINT_FILE
        if status == "done" and ckpt.exists():
            ckpt.unlink()


def _frame(rows):
    import pandas as pd

    return pd.DataFrame(rows)


def same_run(a: dict, b: dict) -> bool:
    """Whether two config dicts describe the same run (runtime-only fields aside; fields added to
    Config since either was stored take their defaults)."""
    a, b = Config.canonical(a), Config.canonical(b)
    keys = (set(a) | set(b)) - set(RUNTIME_FIELDS)
    return all(a.get(k) == b.get(k) for k in keys)


# --------------------------------------------------------------------------- the loop


def train(config: Config, out: str | Path | None = None, *, progress: bool = True) -> results.RunRecord:
    """Train one run (the paper's protocol) and return its record; resumes from ``out``'s checkpoint."""
    out = Path(out) if out is not None else Path("runs") / run_name(config)
    return train_many([config], [out], progress=progress)[0]


def train_many(configs: Sequence[Config], outs: Sequence[str | Path], *, progress: bool = True
               ) -> list[results.RunRecord]:
    """Train several runs together on stacked networks; each gets its own run directory.

    The configs may differ only in ``seed``, ``dataset`` (of one task) and ``rho``. Runs already
    finished are skipped; runs with checkpoints resume (runs at different steps train in separate
    passes).
    """
    if len(configs) != len(outs):
        raise ConfigError(f"outs: {len(outs)} output directories for {len(configs)} configs")
    if not configs:
        return []
    base = configs[0].to_dict()
    for c in configs[1:]:
        diff = [k for k, v in c.to_dict().items() if k not in STACKABLE_FIELDS and v != base[k]]
        if diff:
            raise ConfigError(f"configs trained together may differ only in {', '.join(STACKABLE_FIELDS)}; "
                              f"these differ in {', '.join(diff)}")
    if len({Path(o).resolve() for o in outs}) != len(outs):
        raise ConfigError("outs: two runs share one output directory")

    cfg0 = configs[0]
    if cfg0.threads:
        torch.set_num_threads(cfg0.threads)
    device = resolve_device(cfg0)
    if cfg0.precision == "bf16" and not native_bf16(device):
        where = f"{cpu_model()}, without {' or '.join(NATIVE_BF16_CPU_FLAGS)}" if device.type == "cpu" else str(device)
        warnings.warn(f"precision: bf16 is emulated on this device ({where}), and slower than fp32", stacklevel=2)
    runs = [_Run(c, Path(o)) for c, o in zip(configs, outs)]
    for r in runs:
        r.prepare()
    todo = [r for r in runs if r.finished is None]
    cache: dict[str, TrainingData] = {}
    datas = {}
    for r in todo:
        if r.config.dataset not in cache:
            cache[r.config.dataset] = load_training_data(r.config, device)
        datas[id(r)] = cache[r.config.dataset]
    envs = {datas[id(r)].env for r in todo}
    if len(envs) > 1:
        raise ConfigError(f"dataset: runs trained together must share one task, got {', '.join(sorted(envs))}")
    for r in todo:
        r.write_config(datas[id(r)], device)
    by_step: dict[int, list[_Run]] = {}
    for r in todo:
        by_step.setdefault(r.start_step, []).append(r)
    for start in sorted(by_step):
        _train_group(by_step[start], [datas[id(r)] for r in by_step[start]], start, device, progress)
    return [results.read_run(r.out) for r in runs]


def _train_group(runs: list[_Run], datas: list[TrainingData], start: int, device: torch.device,
                 progress: bool) -> None:

    cfg = runs[0].config
    seeds = [r.config.seed for r in runs]
    d0 = datas[0]
    if any(d.obs_dim != d0.obs_dim or d.act_dim != d0.act_dim for d in datas):
        raise ConfigError("dataset: runs trained together must have the same observation and action dims")
    agent = make_agent(cfg, d0.obs_dim, d0.act_dim, seeds=seeds, device=device, rho=[r.config.rho for r in runs])
    sampler = Sampler(datas, seeds, cfg.batch_size)
    if start > 0:
        agent.load_state_dict(merge_states([r.checkpoint["agent"] for r in runs]))
        for k, r in enumerate(runs):
            sampler.set_state_of(k, r.checkpoint["sampler"])
    k_runs = len(runs)
    first_bad = torch.full((k_runs, len(WATCHED)), -1, dtype=torch.long, device=device)
    active = [True] * k_runs

    bar = None
    if progress:
        from tqdm.auto import tqdm

        label = cfg.algo if k_runs == 1 else f"{cfg.algo} x{k_runs}"
        bar = tqdm(total=cfg.steps, initial=start, desc=f"{label} {cfg.dataset}", unit="step", dynamic_ncols=True,
                   mininterval=1.0)
    t0 = time.perf_counter()
    step = start

    def wall(r: _Run) -> float:
        return r.wall_offset + time.perf_counter() - t0

    def check_divergence() -> None:
        bad = first_bad.cpu().numpy()
        for k, r in enumerate(runs):
            if active[k] and (bad[k] >= 0).any():
                j = int(np.argmin(np.where(bad[k] >= 0, bad[k], np.iinfo(np.int64).max)))
                r.diverged = (int(bad[k, j]), WATCHED[j])
                active[k] = False
                r.finish("diverged", int(bad[k, j]), wall(r), (step - start) / max(time.perf_counter() - t0, 1e-9),
                         k_runs)
                msg = (f"znsac: {r.out}: non-finite {WATCHED[j]} at step {bad[k, j]}; run stopped and marked "
                       f"diverged, last good checkpoint kept")
                (bar.write if bar else print)(msg)

    try:
        while step < cfg.steps and any(active):
            step += 1
            diag = bool(cfg.diagnostics_every) and step % cfg.diagnostics_every == 0
            log = bool(cfg.log_every) and step % cfg.log_every == 0
            metrics = agent.update(sampler.sample(), diagnostics=diag, logged=log or diag)
            finite = torch.stack([torch.isfinite(metrics[name]) for name in WATCHED], dim=1)
            if "actor_updated" in metrics:  # carried actor metrics are NaN before the first actor step
                finite[:, WATCHED.index("actor_loss")] |= metrics["actor_updated"] == 0
            first_bad = torch.where((first_bad < 0) & ~finite, torch.full_like(first_bad, step), first_bad)
            evaluate = (cfg.eval_every and step % cfg.eval_every == 0) or step == cfg.steps
            ckpt = cfg.checkpoint_every and step % cfg.checkpoint_every == 0 and step < cfg.steps
            if not (log or diag or evaluate or ckpt):
                continue
            check_divergence()
            if log or diag:
                host = {name: v.detach().float().cpu().numpy() for name, v in metrics.items()}
                for k, r in enumerate(runs):
                    if active[k]:
                        row = {"step": step, "diagnostics": int(diag)}
                        row.update({name: float(v[k]) for name, v in host.items()})
                        r.metrics.append(row)
            if evaluate:
                live = [k for k in range(k_runs) if active[k]]
                episodes = evaluate_agents(agent, datas, seeds, cfg.eval_episodes)

                for k in live:
                    r = runs[k]
                    ret = episodes.returns[k]
                    row = {"step": step, "wall_s": round(wall(r), 3), "return_mean": float(ret.mean()),
                           "score": float(np.mean(d4rl_normalized_score(datas[k].env, ret)))}
                    row.update({f"return_{i}": float(x) for i, x in enumerate(ret)})
                    row.update({f"length_{i}": int(n) for i, n in enumerate(episodes.lengths[k])})
                    r.evals.append(row)
                    r.write_tables()
                if bar is not None:
                    bar.set_postfix_str(f"score {np.mean([runs[k].evals[-1]['score'] for k in live]):.1f}")
            elif log:
                for k, r in enumerate(runs):
                    if active[k]:
                        results.atomic_write_text(r.out / results.METRICS_FILE, results.rows_to_csv(r.metrics))
            if ckpt:
                _save_checkpoints(runs, active, agent, sampler, step, wall, split_state)
            if bar is not None:
                bar.update(step - bar.n)
        check_divergence()
        elapsed = max(time.perf_counter() - t0, 1e-9)
        for k, r in enumerate(runs):
            if active[k]:
                r.finish("done", step, wall(r), (step - start) / elapsed, k_runs)
    finally:
        if bar is not None:
            bar.close()


def _save_checkpoints(runs, active, agent, sampler, step, wall, split_state) -> None:
    import io

    state = agent.state_dict()
    for k, r in enumerate(runs):
        if not active[k]:
            continue  # a diverged run keeps its last good checkpoint
        buf = io.BytesIO()
        torch.save({"format": 1, "step": step, "agent": split_state(state, k, len(runs)),
                    "sampler": sampler.state_of(k), "evals": r.evals, "metrics": r.metrics,
                    "wall_s": wall(r), "config": r.config.to_dict()}, buf)
        results.atomic_write_bytes(r.out / results.CHECKPOINT_FILE, buf.getvalue())
