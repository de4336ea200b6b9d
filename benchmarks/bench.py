"""``make bench``: per-agent step times of the stacked agents against a plain eager baseline, and the rest of the pipeline.

What it measures, all in one run (so that every ratio compares figures taken under the same load):

1. **Gradient steps.** Per-agent milliseconds per gradient step at batch 256 (sampling from a
   1M-transition tensor dataset included) for TD3-BC, SAC-BC and ZNSAC-BC, on the hopper (11/3)
   and halfcheetah (17/6) shapes, with K = 1, 4, 8 agents per process, fp32 and bf16 autocast,
   each against the baseline of ``benchmarks/baseline.py`` (single agent, eager, fp32, written the
   usual way). Timing is interleaved: every round times a baseline block and then a candidate
   block, for every candidate in turn, and the candidate's speedup in that round is the adjacent
   baseline block's time over its own per-agent time. Reported: the median over rounds of the
   times and of the speedups (and the speedups' quartiles). Absolute times on a shared machine
   drift; the ratios are what to read.
2. **Roofline.** The matmuls of one step counted from the layer shapes (``baseline.step_matmuls``),
   each divided by this machine's measured ``bmm`` throughput at that exact shape and dtype (timed
   every fourth round of the same group, so under the same load; medians): the time the step would
   take if it did nothing but its matmuls at the measured rate. The fraction reached is that time
   over the measured step time; the baseline's is computed the same way from its own matmuls.
3. **A profile** (``torch.profiler``) of the K = 8 SAC-BC step and of the baseline step, by
   category (matmul, relu, copies, optimiser, soft update, other), the aten ops per update, and the
   ``.item()`` calls per update outside ``Optimizer.step`` (host synchronisations; torch's CPU Adam
   reads its step counters with ``.item()`` inside the optimiser).
4. **The rest of the pipeline**: online SAC (``generate.train_behaviour``, updates/s), evaluation
   of 10 episodes of 1,000 steps (``train.evaluate_agents``), dataset generation
   (``generate.collect``, transitions/s, with the raw MuJoCo step rate and a cProfile breakdown
   beside it) and loading a 1M-transition file (``data.load_d4rl`` + ``to_transitions``, split into
   its parts, and the runner's ``train.load_training_data``). Where a target is not met, the table
   ends with what stands in the way, from this run's own profile and measurements.

Threads: ``--threads 1`` by default. On this 2-core machine, shared with long training runs, two
OpenMP threads wait on each other whenever one is descheduled: measured here at a load average of
about 5, SAC-BC steps with 2 threads were 10-40x slower than with one (with
``OMP_WAIT_POLICY=PASSIVE`` about as fast as one thread, not faster). The study runs one thread
per process. The benchmark records the threads, the load average (``os.getloadavg``) at the start
and end, at the end of every step group and at the start of every other section, and the device.

When CUDA is available the step benchmark also runs on the GPU for K = 1 and 8.

Outputs: ``benchmarks/results/bench.json`` (everything), ``bench.csv`` (the step table),
``figures.csv`` (the other figures), ``profile.txt`` (the profiler tables), ``table.txt`` (what is
printed). A full run takes about 8 minutes; ``--budget-s`` sets the step section's share.

Usage: ``python benchmarks/bench.py [--budget-s 360] [--threads 1] [--quick] [--sections steps,profile,...]``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from benchmarks.baseline import make_baseline, step_flops, step_matmuls  # noqa: E402
from znsac.train import cpu_model, native_bf16  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
ALGOS = ("td3_bc", "sac_bc", "znsac_bc")
SHAPES = {"hopper": (11, 3), "halfcheetah": (17, 6)}
KS = (1, 4, 8)
PRECISIONS = ("fp32", "bf16")
BATCH = 256
DATASET_N = 1_000_000
#: The issue's targets (this 2-core machine, same run as the baseline).
TARGETS = {"speedup_k8_fp32": 1.5, "speedup_k8_bf16": 3.0, "eval_10x1000_s": 3.0,
           "generation_transitions_per_s": 10_000.0, "load_1m_s": 2.0}


def load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def quartiles(xs: list[float]) -> tuple[float, float, float]:
    if len(xs) < 2:
        return xs[0], xs[0], xs[0]
    q = statistics.quantiles(xs, n=4, method="inclusive")
    return q[0], statistics.median(xs), q[2]


# --------------------------------------------------------------------------- data for the step benchmark


def synthetic_data(obs_dim: int, act_dim: int, n: int, device: torch.device, seed: int = 0):
    """``(obs, action, reward, next_obs, done)`` tensors of ``n`` transitions (values do not change speed)."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, obs_dim, generator=g)
    data = (obs, torch.rand(n, act_dim, generator=g) * 2 - 1, torch.randn(n, generator=g),
            torch.randn(n, obs_dim, generator=g), (torch.rand(n, generator=g) < 0.01).float())
    return tuple(x.to(device) for x in data)


def training_data(data, env: str):
    """The runner's ``TrainingData`` around synthetic tensors, for ``train.Sampler``."""
    from znsac.data import TASKS
    from znsac.train import TrainingData

    obs_dim = data[0].shape[1]
    dev = data[0].device
    return TrainingData(name=f"synthetic-{env}", env=env, env_id=TASKS[env].gym_id, env_kwargs={},
                        obs=data[0], action=data[1], reward=data[2], next_obs=data[3], done=data[4],
                        mean=torch.zeros(obs_dim, device=dev), std=torch.ones(obs_dim, device=dev), eps=1e-3)


class Candidate:
    """K stacked agents of ``algo`` and the runner's sampler: one ``step()`` = one update of all K."""

    def __init__(self, algo: str, env: str, data, k: int, precision: str, device: torch.device):
        from znsac.agents import make_agent
        from znsac.config import Config
        from znsac.train import Sampler

        self.algo, self.k, self.precision, self.device = algo, k, precision, device
        obs_dim, act_dim = data[0].shape[1], data[1].shape[1]
        seeds = list(range(k))
        self.agent = make_agent(Config(algo=algo, precision=precision, device=str(device)), obs_dim, act_dim,
                                seeds=seeds, device=device)
        self.sampler = Sampler([training_data(data, env)] * k, seeds, BATCH)

    def step(self):
        return self.agent.update(self.sampler.sample())


def time_block(fn, n: int, device: torch.device) -> float:
    """Seconds per call of ``fn`` over ``n`` calls."""
    _sync(device)
    t = time.perf_counter()
    for _ in range(n):
        fn()
    _sync(device)
    return (time.perf_counter() - t) / n


# --------------------------------------------------------------------------- matmul throughput at the layer shapes


def matmul_shapes(algo: str, obs_dim: int, act_dim: int, k: int, eager: bool = False):
    """``(batch, m, kk, n, count)``: the ``bmm`` calls of one update of ``k`` stacked agents (``step_matmuls``
    with its members and agents as the batch), or with ``eager`` the baseline's, one matmul per member."""
    out = []
    for members, m, kk, n, count in step_matmuls(algo, obs_dim, act_dim, BATCH, eager=eager):
        out.append((1, m, kk, n, count * members) if eager else (members * k, m, kk, n, count))
    return out


class MatmulProbe:
    """Timings of ``torch.bmm`` at fixed ``(batch, m, k, n)`` shapes and dtypes, one sample of each per
    ``run_once()`` (so that they can be interleaved with the step timings, under the same load)."""

    def __init__(self, shapes: set, dtypes, device: torch.device, min_s: float = 0.003):
        g = torch.Generator().manual_seed(0)
        self.device, self.cases = device, []
        for (b, m, kk, n) in sorted(shapes):
            for dt in dtypes:
                x = torch.randn(b, m, kk, generator=g).to(device, dt)
                w = torch.randn(b, kk, n, generator=g).to(device, dt)
                fn = (lambda x=x, w=w: torch.bmm(x, w))
                t1 = time_block(fn, 2, device)
                reps = max(1, min(200, int(min_s / max(t1, 1e-7))))
                self.cases.append(((b, m, kk, n, str(dt).replace("torch.", "")), fn, reps, 2.0 * b * m * kk * n))
        self.samples = {c[0]: [] for c in self.cases}

    def run_once(self) -> None:
        for key, fn, reps, flops in self.cases:
            self.samples[key].append(flops / time_block(fn, reps, self.device) / 1e9)

    def gflops(self) -> dict:
        """Median GFLOP/s of each ``(batch, m, k, n, dtype)``."""
        return {key: statistics.median(v) for key, v in self.samples.items() if v}


def roofline_s(shapes, gflops: dict, dtype: str) -> float:
    return sum(count * 2.0 * b * m * kk * n / (gflops[(b, m, kk, n, dtype)] * 1e9) for b, m, kk, n, count in shapes)


# --------------------------------------------------------------------------- section 1-2: steps and roofline


def bench_steps(args, device: torch.device, report: dict) -> list[dict]:
    ks = KS if device.type == "cpu" else (1, 8)
    precisions = PRECISIONS if (device.type == "cuda" or _bf16_ok(device)) else ("fp32",)
    groups = [(algo, env) for env in SHAPES for algo in ALGOS]
    if args.quick:
        groups, ks = groups[:1] + groups[4:5], (1, 8) if not args.tiny else (1, 2)
    rows = []
    t_section = time.perf_counter()
    gpu = torch.cuda.is_available()
    budget = args.budget_s * ((0.6 if gpu else 0.8) if device.type == "cpu" else 0.25)
    for gi, (algo, env) in enumerate(groups):
        obs_dim, act_dim = SHAPES[env]
        data = synthetic_data(obs_dim, act_dim, args.dataset_n, device)
        base = make_baseline(algo, data, obs_dim, act_dim, device=device)
        cands = [Candidate(algo, env, data, k, p, device) for k in ks for p in precisions]
        # warm-up (first calls allocate, oneDNN and CUDA initialise)
        time_block(base.step, 3, device)
        for c in cands:
            time_block(c.step, 2, device)
        base_n = 2
        # the matmul shapes of this group's steps and of its baseline, timed every few rounds
        shapes = {sh[:4] for c in cands for sh in matmul_shapes(algo, obs_dim, act_dim, c.k)}
        shapes |= {sh[:4] for sh in matmul_shapes(algo, obs_dim, act_dim, 1, eager=True)}
        dtypes = [torch.float32] + ([torch.bfloat16] if "bf16" in precisions else [])
        probe = MatmulProbe(shapes, dtypes, device)
        probe.run_once()
        samples = {id(c): {"t": [], "ratio": [], "base": []} for c in cands}
        left = budget - (time.perf_counter() - t_section)
        per_group = left / (len(groups) - gi)
        t_group = time.perf_counter()
        rounds = 0
        order = np.random.default_rng(gi)
        while True:
            t_round = time.perf_counter()
            for j in order.permutation(len(cands)):
                c = cands[j]
                tb = time_block(base.step, base_n, device)
                tc = time_block(c.step, max(1, 8 // c.k), device) / c.k
                s = samples[id(c)]
                s["t"].append(tc), s["base"].append(tb), s["ratio"].append(tb / tc)
            rounds += 1
            if rounds % 4 == 0:
                probe.run_once()
            spent = time.perf_counter() - t_group
            round_s = time.perf_counter() - t_round
            if rounds >= args.max_rounds or (rounds >= args.min_rounds and spent + round_s > per_group):
                break
        probe.run_once()
        gflops = probe.gflops()
        load_now = load()[0]
        stored = report.setdefault("matmul_gflops", {}).setdefault(device.type, {})
        for (b, m, kk, n, dt), v in gflops.items():
            stored.setdefault(f"bmm[{b}]({m}x{kk})@({kk}x{n}) {dt}", []).append(round(v, 1))
        for c in cands:
            s = samples[id(c)]
            q1, med, q3 = quartiles(s["ratio"])
            r = {"device": device.type, "algo": algo, "env": env, "obs_dim": obs_dim, "act_dim": act_dim,
                 "k": c.k, "precision": c.precision, "ms_per_agent_step": 1e3 * statistics.median(s["t"]),
                 "baseline_ms": 1e3 * statistics.median(s["base"]), "speedup": med, "speedup_q1": q1,
                 "speedup_q3": q3, "rounds": rounds, "load_1min": load_now}
            # roofline: the matmuls' time at the throughput measured in this group's rounds, over the step time
            dt = "float32" if c.precision == "fp32" else "bfloat16"
            roof = roofline_s(matmul_shapes(algo, obs_dim, act_dim, c.k), gflops, dt)
            r["roofline_ms_per_agent"] = 1e3 * roof / c.k
            r["roofline_fraction"] = r["roofline_ms_per_agent"] / r["ms_per_agent_step"]
            eager_roof = roofline_s(matmul_shapes(algo, obs_dim, act_dim, 1, eager=True), gflops, "float32")
            r["baseline_roofline_fraction"] = 1e3 * eager_roof / r["baseline_ms"]
            r["gflop_per_agent_step"] = step_flops(algo, obs_dim, act_dim, BATCH) / 1e9
            rows.append(r)
        print(f"  {device.type} {algo:9s} {env:12s} {rounds} rounds, load {load_now}", flush=True)
        del base, cands, data, probe
    return rows


def _bf16_ok(device: torch.device) -> bool:
    """bf16 matmuls are fast only with AMX (or AVX512-BF16); measure them anyway where they run."""
    try:
        with torch.autocast(device.type, dtype=torch.bfloat16):
            torch.bmm(torch.ones(1, 2, 2, device=device), torch.ones(1, 2, 2, device=device))
        return True
    except RuntimeError:
        return False


# --------------------------------------------------------------------------- section 3: profile

#: Profiler categories: short name -> the aten ops of self CPU time counted in it.
CATEGORIES = {
    "matmul": ("aten::bmm", "aten::baddbmm", "aten::mm", "aten::addmm", "aten::matmul"),
    "relu": ("aten::clamp_min", "aten::clamp_min_", "aten::relu", "aten::relu_", "aten::threshold_backward"),
    "copies": ("aten::copy_", "aten::_to_copy", "aten::cat", "aten::stack", "aten::index", "aten::clone",
               "aten::expand"),
    "optimiser": ("aten::_fused_adam_", "aten::addcdiv_", "aten::addcmul_", "aten::sqrt", "aten::mul_",
                  "aten::add_", "aten::div_", "aten::zero_", "aten::fill_"),
    "soft_update": ("aten::lerp_",),
}
OTHER = "other"


def _host_syncs(prof, n: int) -> tuple[float, float]:
    """``.item()`` calls per update, outside and inside ``Optimizer.step`` (torch's CPU Adam reads
    its step counts with ``.item()``; on CUDA the fused kernel does not)."""
    outside = inside = 0
    for e in prof.events():
        if e.name != "aten::item":
            continue
        q, in_opt = e.cpu_parent, False
        while q is not None:
            if q.name.startswith("Optimizer.step"):
                in_opt = True
                break
            q = q.cpu_parent
        inside += in_opt
        outside += not in_opt
    return outside / n, inside / n


def profile_steps(args, device: torch.device, report: dict) -> str:
    """torch.profiler of the K = 8 SAC-BC (halfcheetah shape) update in fp32 and bf16, and of the baseline."""
    from torch.profiler import ProfilerActivity, profile

    obs_dim, act_dim = SHAPES["halfcheetah"]
    data = synthetic_data(obs_dim, act_dim, 100_000, device)
    k = 8 if not args.tiny else 2
    subjects = {"baseline sac_bc (K=1 eager fp32)": (make_baseline("sac_bc", data, obs_dim, act_dim, device=device), 1)}
    for p in PRECISIONS:
        subjects[f"stacked sac_bc K={k} {p}"] = (Candidate("sac_bc", "halfcheetah", data, k, p, device), k)
    text, out = [], {}
    for name, (subject, kk) in subjects.items():
        n = 8 if not args.tiny else 2
        time_block(subject.step, 2, device)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(n):
                subject.step()
        events = prof.key_averages()
        total = sum(e.self_cpu_time_total for e in events)
        cats = {c: 0.0 for c in (*CATEGORIES, OTHER)}
        for e in events:
            cat = next((c for c, names in CATEGORIES.items() if e.key in names), OTHER)
            cats[cat] += e.self_cpu_time_total
        syncs, opt_syncs = _host_syncs(prof, n)
        ops = sum(e.count for e in events if e.key.startswith("aten::")) / n
        out[name] = {"ms_per_agent_step_profiled": total / 1e3 / n / kk,
                     "share": {c: v / total for c, v in cats.items()},
                     "ms_per_agent_step": {c: v / 1e3 / n / kk for c, v in cats.items()},
                     "host_syncs_per_update": syncs, "optimizer_item_calls_per_update": opt_syncs,
                     "aten_ops_per_update": ops}
        text.append(f"== {name}: {n} updates, load {load()[0]}\n"
                    + events.table(sort_by="self_cpu_time_total", row_limit=18, max_name_column_width=40))
    report["profile"] = out
    return "\n\n".join(text)


# --------------------------------------------------------------------------- section 4: the rest of the pipeline


def bench_online_sac(args, report: dict) -> list[dict]:
    from znsac.generate import train_behaviour

    updates = 300 if not args.tiny else 20
    start = 1000 if not args.tiny else 300
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        res = train_behaviour("hopper", Path(tmp) / "run", env_steps=start + updates, seed=0, start_steps=start,
                              eval_every=0, checkpoint_every=0, eval_episodes=1, buffer_size=10_000,
                              threads=args.threads, progress=False)
        wall = time.perf_counter() - t
    return [{"figure": "online SAC updates/s (train_behaviour, hopper, K=1, incl. env step)",
             "value": res["updates_per_s"], "unit": "updates/s", "target": None,
             "note": f"{updates} updates after {start} random steps; {1e3 / res['updates_per_s']:.2f} ms/update; "
                     f"run wall {wall:.1f} s"}]


#: The environments of the evaluation and generation figures: Hopper-v5 with termination off, so
#: that every episode runs the full 1,000 steps (an untrained policy falls at once otherwise; the
#: fallen hopper is in contact with the floor, which makes its physics slower than a hopping one's);
#: HalfCheetah-v5 never terminates.
PIPELINE_ENVS = (("hopper", "Hopper-v5", {"terminate_when_unhealthy": False}), ("halfcheetah", "HalfCheetah-v5", {}))


def raw_step_rate(env_id: str, kwargs: dict, n: int) -> float:
    """MuJoCo steps/s of one env with an untrained policy's typical (zero) action, stepped through
    ``env.unwrapped`` as ``LockstepEnvs`` does: the physics with gymnasium's step, no policy, no bookkeeping."""
    from znsac.evaluate import LockstepEnvs

    envs = LockstepEnvs(env_id, 1, kwargs)
    envs.reset(0, 0)
    a = np.zeros(envs.act_dim, np.float32)
    t = time.perf_counter()
    for _ in range(n):
        _, _, term, trunc = envs.step(0, a)
        if term or trunc:
            envs.reset(0, 0)
    rate = n / (time.perf_counter() - t)
    envs.close()
    return rate


def bench_evaluation(args, report: dict) -> list[dict]:
    from znsac.agents import make_agent
    from znsac.config import Config
    from znsac.train import evaluate_agents

    rows = []
    episodes = 10 if not args.tiny else 2
    for env, env_id, kwargs in PIPELINE_ENVS:
        obs_dim, act_dim = SHAPES[env]
        n_raw = 3000 if not args.tiny else 300
        for k in ((1, 8) if not args.tiny else (1,)):
            agent = make_agent(Config(algo="sac_bc"), obs_dim, act_dim, seeds=list(range(k)))
            td = training_data(synthetic_data(obs_dim, act_dim, 1000, torch.device("cpu")), env)
            td.env_kwargs = kwargs
            before = raw_step_rate(env_id, kwargs, n_raw)
            t = time.perf_counter()
            rets = evaluate_agents(agent, [td] * k, list(range(k)), episodes)
            s = time.perf_counter() - t
            raw = (before + raw_step_rate(env_id, kwargs, n_raw)) / 2
            assert rets.shape == (k, episodes)
            physics = k * episodes * 1000 / raw
            rows.append({"figure": f"evaluation {env}, K={k}: {episodes} episodes x 1000 steps per agent",
                         "value": s, "unit": "s", "target": TARGETS["eval_10x1000_s"] if k == 1 else None,
                         "note": f"train.evaluate_agents, {k * episodes} lockstep envs, one batched act per step; "
                                 f"{s / k:.2f} s per agent; at one env's raw physics rate measured just before and "
                                 f"after ({raw:.0f} steps/s) these steps alone take {physics:.2f} s"})
    return rows


def _cprofile_shares(fn) -> tuple[object, dict]:
    """Run ``fn`` under cProfile; self time by where it is spent (MuJoCo, gymnasium, torch, numpy, znsac, other)."""
    import cProfile
    import pstats

    prof = cProfile.Profile()
    result = prof.runcall(fn)
    st = pstats.Stats(prof)
    groups: dict[str, float] = {}
    for (filename, _, name), (_, _, tottime, _, _) in st.stats.items():
        where = ("mujoco (mj_step etc.)" if "mujoco" in name or "mujoco" in filename and "gymnasium" not in filename
                 else "gymnasium env step (Python)" if "gymnasium" in filename
                 else "torch (policy forward)" if "torch" in filename or "torch" in name
                 else "numpy" if "numpy" in filename or name.startswith("<method '") and "numpy" in name
                 else "znsac code (collect's loop, log-prob)" if "znsac" in filename
                 else "other")
        groups[where] = groups.get(where, 0.0) + tottime
    total = sum(groups.values()) or 1.0
    return result, {k: round(v / total, 3) for k, v in sorted(groups.items(), key=lambda kv: -kv[1])}


def bench_generation(args, report: dict) -> list[dict]:
    from znsac.generate import collect
    from znsac.networks import TanhGaussianActor, make_generators

    rows = []
    # Every lane runs one full 1,000-step episode; with size = 999 lanes + 1 no lane starts a second
    # one (collect stops starting episodes once the steps taken reach size), and the last episode to
    # finish is left out of the result (it would pass size): 1000 lanes steps simulated, 1000 (lanes - 1) kept.
    lanes = 32 if not args.tiny else 2
    size = 999 * lanes + 1
    for env, env_id, kwargs in PIPELINE_ENVS:
        obs_dim, act_dim = SHAPES[env]
        actor = TanhGaussianActor(make_generators([0]), obs_dim, act_dim)
        t = time.perf_counter()
        arrays = collect(env, "medium", size, seed=0, actor=actor, n_envs=lanes, env_kwargs=kwargs)
        s = time.perf_counter() - t
        kept = int(arrays["rewards"].shape[0])
        simulated = 1000 * lanes
        raw = raw_step_rate(env_id, kwargs, 5000 if not args.tiny else 300)
        # where collect's time goes (cProfile, a quarter of the lanes; its overhead inflates the Python shares)
        small = max(1, lanes // 4)
        _, shares = _cprofile_shares(lambda: collect(env, "medium", 999 * small + 1, seed=0, actor=actor,
                                                     n_envs=small, env_kwargs=kwargs))
        report.setdefault("generation_profile", {})[env] = {"lanes": small, "self_time_share": shares}
        top = ", ".join(f"{k} {100 * v:.0f}%" for k, v in list(shares.items())[:5])
        rows.append({"figure": f"dataset generation {env} (generate.collect, {lanes} lanes, sampled SAC actions)",
                     "value": simulated / s, "unit": "transitions/s", "target": TARGETS["generation_transitions_per_s"],
                     "raw_steps_per_s": raw,
                     "note": f"{simulated} transitions simulated in {s:.1f} s ({kept} kept: whole episodes up to size); "
                             f"one env's raw physics here: {raw:.0f} steps/s; cProfile of collect ({small} lanes): {top}"})
    # the same collection in one process per core (znsac data make --workers), start-up included, at the
    # size `znsac data make` makes (1M transitions, D4RL's), against the same in one process
    workers = os.cpu_count() or 1
    if workers > 1:
        env, env_id, kwargs = PIPELINE_ENVS[0]
        obs_dim, act_dim = SHAPES[env]
        actor = TanhGaussianActor(make_generators([0]), obs_dim, act_dim)
        size = 1_000_000 if not args.tiny else 2_000
        t = time.perf_counter()
        one = collect(env, "medium", size, seed=0, actor=actor, n_envs=lanes, env_kwargs=kwargs)
        s1 = time.perf_counter() - t
        t = time.perf_counter()
        many = collect(env, "medium", size, seed=0, actor=actor, n_envs=lanes, env_kwargs=kwargs, workers=workers)
        sw = time.perf_counter() - t
        same = all(np.array_equal(one[k], many[k]) for k in one)
        kept = int(many["rewards"].shape[0])
        rows.append({"figure": f"dataset generation {env} (generate.collect, {workers} worker processes x {lanes} lanes)",
                     "value": kept / sw, "unit": "transitions/s", "target": TARGETS["generation_transitions_per_s"],
                     "note": f"{kept} transitions kept in {sw:.1f} s with {workers} processes (their start-up "
                             f"included) against {s1:.1f} s in one ({kept / s1:.0f}/s); arrays identical: {same}"})
    return rows


def bench_loading(args, report: dict) -> list[dict]:
    import h5py

    from znsac import data as D
    from znsac.config import Config
    from znsac.train import load_training_data

    n = DATASET_N if not args.tiny else 20_000
    obs_dim, act_dim = SHAPES["hopper"]
    rng = np.random.default_rng(0)
    ends = np.zeros(n, bool)
    ends[999::1000] = True
    obs = rng.standard_normal((n, obs_dim), dtype=np.float32)
    arrays = {"observations": obs, "actions": rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
              "rewards": rng.standard_normal(n, dtype=np.float32), "terminals": np.zeros(n, bool),
              "timeouts": ends, "next_observations": np.roll(obs, -1, axis=0)}
    infos = {"qpos": rng.standard_normal((n, 6), dtype=np.float32),
             "qvel": rng.standard_normal((n, 6), dtype=np.float32),
             "action_log_probs": rng.standard_normal(n, dtype=np.float32)}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "znsac_hopper_medium-v5.hdf5"
        t = time.perf_counter()
        D.write_d4rl(path, arrays, metadata={"env_name": "hopper"}, infos=infos)
        write_s = time.perf_counter() - t
        mb = path.stat().st_size / 2**20
        D.load_d4rl(path, task="hopper")  # once, so that every timing below reads a page-cached file
        t = time.perf_counter()
        raw = D.load_d4rl(path, task="hopper")  # everything: what `znsac data info` reads
        full_s = time.perf_counter() - t
        del raw
        t = time.perf_counter()  # what training reads: no infos/*, no next_observations (qlearning mode)
        raw = D.load_d4rl(path, task="hopper", infos=False, next_observations=False)
        t1 = time.perf_counter()
        tr = D.to_transitions(raw)
        load_s, conv_s = t1 - t, time.perf_counter() - t1
        assert len(tr) == n - n // 1000
        t = time.perf_counter()
        with h5py.File(path, "r") as f:
            for key in D.MAIN_KEYS:
                if key in f:
                    f[key][()]
        main_s = time.perf_counter() - t
        t = time.perf_counter()
        with h5py.File(path, "r") as f:
            for key in f["infos"]:
                f["infos"][key][()]
        infos_s = time.perf_counter() - t
        t = time.perf_counter()
        td = load_training_data(Config(dataset=str(path), env="hopper"))
        runner_s = time.perf_counter() - t
        assert td.n == len(tr)
    total = load_s + conv_s
    report["loading_breakdown_s"] = {"load_d4rl (training's keys)": load_s, "to_transitions": conv_s,
                                     "load_d4rl of every key": full_s,
                                     "h5py read of the main arrays alone (timed separately)": main_s,
                                     "h5py read of infos/* alone (timed separately)": infos_s}
    rows.append({"figure": f"load a {n // 1000}k-transition file for training (data.load_d4rl + to_transitions)",
                 "value": total, "unit": "s", "target": TARGETS["load_1m_s"],
                 "note": f"{mb:.0f} MB gzip HDF5 as write_d4rl writes it (hopper, next_observations and infos), "
                         f"page-cached, written in {write_s:.1f} s; load_d4rl without infos/* and "
                         f"next_observations, as training reads it, {load_s:.2f} s + to_transitions {conv_s:.2f} s; "
                         f"load_d4rl of every key {full_s:.2f} s; timed separately, h5py's read (gzip inflate) of "
                         f"the main arrays takes {main_s:.2f} s and of infos/* {infos_s:.2f} s"})
    rows.append({"figure": "runner's load_training_data of the same file", "value": runner_s, "unit": "s",
                 "target": None, "note": "train.load_training_data: the above + array hash, tensors, state normalisation"})
    return rows


# --------------------------------------------------------------------------- report


def targets_summary(step_rows: list[dict], fig_rows: list[dict]) -> list[dict]:
    out = []
    for prec, key in (("fp32", "speedup_k8_fp32"), ("bf16", "speedup_k8_bf16")):
        for r in step_rows:
            if r["device"] == "cpu" and r["k"] == 8 and r["precision"] == prec:
                out.append({"target": f"K=8 {prec} {r['algo']} {r['env']}: speedup >= {TARGETS[key]}x",
                            "value": round(r["speedup"], 2), "met": r["speedup"] >= TARGETS[key]})
    for f in fig_rows:
        if f.get("target") is not None:
            lower_better = f["unit"] == "s"
            met = f["value"] <= f["target"] if lower_better else f["value"] >= f["target"]
            out.append({"target": f"{f['figure']}: {'<=' if lower_better else '>='} {f['target']:g} {f['unit']}",
                        "value": round(f["value"], 2), "met": met})
    return out


def obstacle_notes(step_rows: list[dict], fig_rows: list[dict], report: dict) -> list[str]:
    """What stands in the way of each target not met, from this run's own profile and measurements."""
    notes = []
    unmet = [t["target"] for t in report.get("targets", []) if not t["met"]]
    prof = report.get("profile", {})
    base = next((p for name, p in prof.items() if name.startswith("baseline")), None)
    for prec in PRECISIONS:
        stacked = next((p for name, p in prof.items() if name.startswith("stacked") and name.endswith(prec)), None)
        if not (base and stacked and any(f" {prec} " in t and "speedup" in t for t in unmet)):
            continue
        ms, bms = stacked["ms_per_agent_step"], base["ms_per_agent_step"]
        ceiling = base["ms_per_agent_step_profiled"] / max(ms["matmul"], 1e-9)
        rows = [r for r in step_rows if r["device"] == "cpu" and r["k"] == 8 and r["precision"] == prec]
        roof = statistics.median(r["roofline_fraction"] for r in rows) if rows else math.nan
        parts = ", ".join(f"{c} {100 * stacked['share'][c]:.0f}%" for c in stacked["share"])
        notes.append(
            f"K=8 {prec}: in the profile of the SAC-BC K=8 step the time goes to {parts}. Its matmuls take "
            f"{ms['matmul']:.2f} ms per agent-step against the baseline's {bms['matmul']:.2f} ms"
            + ((" (the same FLOPs at about the same per-matmul speed" if ms["matmul"] <= 1.15 * bms["matmul"] else
                f" (the same FLOPs; under the profiler the stacked baddbmm reads "
                f"{ms['matmul'] / max(bms['matmul'], 1e-9):.1f}x slower than the baseline's mm, which the timed "
                "rows above, not the profile, measure")
               + f": stacking removes per-op overhead -- the baseline's 'other' {bms['other']:.2f} ms is "
               f"{ms['other']:.2f} ms stacked -- not matmul time)" if prec == "fp32" else " (AMX bf16)")
            + f"; with everything but the matmuls removed the speedup would be {ceiling:.1f}x. Median roofline "
            f"fraction of the K=8 rows: {100 * roof:.0f}%. "
            + ("What is left besides the matmuls is memory traffic over the (2K, 256, 256) activations (ReLU "
               "forward and backward, the bias broadcast of baddbmm), Adam and the soft updates: per agent the same "
               "bytes as the baseline moves."
               if prec == "fp32" else
               "In bf16 the rest dominates: ReLU forward/backward on bf16 activations, the fp32->bf16 casts of every "
               "weight at every forward (autocast) and of the weight gradients back, Adam and the soft updates "
               "(fp32, the same bytes per agent as the baseline)."))
    for f in fig_rows:
        if not any(t.startswith(f["figure"]) for t in unmet):
            continue
        if f["figure"].startswith("evaluation"):
            notes.append(f"{f['figure']}: {f['note']}: the evaluation is bound by the physics (an untrained, fallen "
                         "hopper lies in contact with the floor; a hopping one steps faster, ~9k steps/s unloaded "
                         "per the NOTES); the rest is gymnasium's Python step and one policy forward per step. "
                         "Below 3 s needs faster physics or the evaluation episodes spread over processes.")
        elif f["figure"].startswith("dataset generation"):
            raw = f.get("raw_steps_per_s")
            physics = (f"; one env's physics alone takes {1e6 / raw:.0f} us of it here, collect runs at "
                       f"{100 * f['value'] / raw:.0f}% of that raw rate") if raw else ""
            if "worker processes" in f["figure"]:
                notes.append(f"{f['figure']}: {f['note']}. Processes scale with free cores; on a machine whose cores "
                             "are busy with other training they only share them.")
            else:
                notes.append(f"{f['figure']}: {f['note']}. At 10k transitions/s the whole budget of a step is 100 us"
                             f"{physics}. One process cannot reach it; `znsac data make --workers N` splits the "
                             "episodes over N processes (the row with worker processes), and batched stepping in C "
                             "(mujoco.rollout) with gymnasium's observation and reward rebuilt outside it would "
                             "cut the per-step Python.")
        elif f["figure"].startswith("load"):
            parts = report.get("loading_breakdown_s", {})
            share = parts.get("load_d4rl (training's keys)", math.nan) / f["value"]
            notes.append(f"{f['figure']}: {f['note']}. Training already skips infos/* and next_observations; "
                         f"load_d4rl is {100 * share:.0f}% of the rest, most of it h5py's one-threaded gzip inflate, "
                         "the remainder the value checks and to_transitions' masked copies. Further gains need a "
                         "cheaper filter than D4RL's gzip (lzf, or none) when writing, a fidelity trade-off "
                         "against D4RL's own files that we have not made.")
    return notes


#: Which section made a stored figure row written before rows carried their section.
_SECTION_PREFIXES = (("online SAC", "online"), ("evaluation", "eval"), ("dataset generation", "generation"),
                     ("load ", "loading"), ("runner's load", "loading"))


def _section_of(row: dict) -> str:
    return row.get("section") or next((sec for pre, sec in _SECTION_PREFIXES if row["figure"].startswith(pre)), "?")


def merge_update(stored: dict, new: dict, sections: set[str], step_rows: list[dict], fig_rows: list[dict]
                 ) -> tuple[dict, list[dict], list[dict]]:
    """``--update``: the stored report with the re-measured sections' rows replaced and a line saying
    when and at what load they were measured (the header's load stays the stored run's)."""
    steps = step_rows if "steps" in sections else stored.get("steps", [])
    kept = [f for f in stored.get("figures", []) if _section_of(f) not in sections]
    merged = {**stored, "steps": steps, "figures": kept + fig_rows}
    for key in ("loading_breakdown_s", "generation_profile", "profile"):
        if key in new:
            merged[key] = new[key]
    merged["updates"] = [*stored.get("updates", []),
                         {"sections": sorted(sections), "load_start": new["env"]["load_start"],
                          "load_end": new["env"]["load_end"], "wall_s": new["env"]["wall_s"],
                          "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}]
    return merged, steps, merged["figures"]


def format_table(step_rows: list[dict], fig_rows: list[dict], report: dict) -> str:
    lines = [f"znsac benchmark: {report['env']['cpu']}, torch {report['env']['torch']}, threads {report['env']['threads']}, "
             f"load {report['env']['load_start']} -> {report['env']['load_end']} (1/5/15-min averages, {report['env']['cores']} cores)"]
    for u in report.get("updates", []):
        lines.append(f"  re-measured {u['date']} (--update): {', '.join(u['sections'])}, load {u['load_start']} -> "
                     f"{u['load_end']}")
    if step_rows:
        lines += ["", "Per-agent ms per gradient step (batch 256, sampling included); speedup = eager baseline / this, "
                  "median over interleaved rounds [quartiles]; roofline = matmul-only time at the measured bmm rate / "
                  "measured; load = 1-min load average at the end of the group",
                  f"{'dev':4s} {'algo':9s} {'shape':12s} {'K':>2s} {'prec':4s} {'ms/agent':>9s} {'base ms':>8s} "
                  f"{'speedup':>8s} {'[q1, q3]':>13s} {'roofline':>8s} {'base roof':>9s} {'rounds':>6s} {'load':>5s}"]
    for r in step_rows:
        lines.append(f"{r['device']:4s} {r['algo']:9s} {r['env']:12s} {r['k']:2d} {r['precision']:4s} "
                     f"{r['ms_per_agent_step']:9.2f} {r['baseline_ms']:8.2f} {r['speedup']:7.2f}x "
                     f"[{r['speedup_q1']:4.2f}, {r['speedup_q3']:4.2f}] {100 * r['roofline_fraction']:7.0f}% "
                     f"{100 * r['baseline_roofline_fraction']:8.0f}% {r['rounds']:6d} {r['load_1min']:5.1f}")
    if fig_rows:
        lines += ["", "Pipeline figures"]
        for f in fig_rows:
            tgt = f" (target {f['target']:g})" if f.get("target") is not None else ""
            lines.append(f"  {f['figure']}: {f['value']:.2f} {f['unit']}{tgt} -- {f['note']}")
    prof = report.get("profile")
    if prof:
        lines += ["", "Profile (torch.profiler self CPU time by category, ms per agent-step; profiler overhead included)"]
        for name, p in prof.items():
            cats = ", ".join(f"{c} {v:.2f} ({100 * p['share'][c]:.0f}%)" for c, v in p["ms_per_agent_step"].items())
            lines.append(f"  {name}: {p['ms_per_agent_step_profiled']:.2f} ms = {cats}; per update "
                         f"{p['aten_ops_per_update']:.0f} aten ops, {p['host_syncs_per_update']:.0f} .item() calls "
                         f"outside the optimiser ({p['optimizer_item_calls_per_update']:.0f} in torch's CPU Adam)")
    if report.get("targets"):
        lines += ["", "Targets"]
        for t in report["targets"]:
            lines.append(f"  [{'met' if t['met'] else 'NOT met'}] {t['target']}: {t['value']}")
    if report.get("notes"):
        lines += ["", "What stands in the way (from this run's profile and measurements)"]
        lines += [f"  - {n}" for n in report["notes"]]
    return "\n".join(lines)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1, see the module docstring)")
    ap.add_argument("--budget-s", type=float, default=360.0,
                    help="wall-clock budget of the step section's rounds (80%% of it on the CPU; with a GPU 60%% there, 25%% on it)")
    ap.add_argument("--min-rounds", type=int, default=5)
    ap.add_argument("--max-rounds", type=int, default=40)
    ap.add_argument("--dataset-n", type=int, default=DATASET_N, help="transitions of the synthetic training set")
    ap.add_argument("--sections", default="steps,profile,online,eval,generation,loading")
    ap.add_argument("--quick", action="store_true", help="two algorithm/shape groups, K = 1 and 8")
    ap.add_argument("--tiny", action="store_true", help=argparse.SUPPRESS)  # the smoke test's seconds-long run
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument("--render", type=Path, metavar="BENCH_JSON",
                    help="measure nothing: print the table (and rewrite table.txt) of a stored bench.json")
    ap.add_argument("--update", action="store_true",
                    help="measure --sections only and replace those sections' rows in the stored OUT/bench.json "
                         "(the other rows, and the header's machine load, stay from their own run)")
    args = ap.parse_args(argv)
    if args.render is not None:
        report = json.loads(args.render.read_text())
        report["targets"] = targets_summary(report["steps"], report["figures"])
        report["notes"] = obstacle_notes(report["steps"], report["figures"], report)
        table = format_table(report["steps"], report["figures"], report)
        print(table)
        args.render.write_text(json.dumps(report, indent=1, default=float) + "\n")
        (args.render.parent / "table.txt").write_text(table + "\n")
        return report
    torch.set_num_threads(args.threads)
    sections = set(args.sections.split(","))
    t0 = time.perf_counter()
    report: dict = {"env": {"cpu": cpu_model(), "native_bf16": native_bf16("cpu"), "cores": os.cpu_count(), "torch": torch.__version__,
                            "threads": args.threads, "cuda": torch.cuda.is_available(), "load_start": load(),
                            "python": platform.python_version(), "argv": sys.argv[1:] if argv is None else list(argv)},
                    "targets_def": TARGETS}
    step_rows: list[dict] = []
    fig_rows: list[dict] = []
    profile_text = ""
    devices = [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() else [])
    if "steps" in sections:
        for dev in devices:
            print(f"steps on {dev} (load {load()})", flush=True)
            step_rows += bench_steps(args, dev, report)
    if "profile" in sections:
        print(f"profile (load {load()})", flush=True)
        profile_text = profile_steps(args, torch.device("cpu"), report)
    for name, fn in (("online", bench_online_sac), ("eval", bench_evaluation), ("generation", bench_generation),
                     ("loading", bench_loading)):
        if name in sections:
            print(f"{name} (load {load()})", flush=True)
            l0 = load()
            for row in fn(args, report):
                row["load"] = l0
                row["section"] = name
                fig_rows.append(row)
    report["env"]["load_end"] = load()
    report["env"]["wall_s"] = round(time.perf_counter() - t0, 1)
    if args.update and (args.out / "bench.json").is_file():
        report, step_rows, fig_rows = merge_update(json.loads((args.out / "bench.json").read_text()), report,
                                                   sections, step_rows, fig_rows)
    report["steps"] = step_rows
    report["figures"] = fig_rows
    report["targets"] = targets_summary(step_rows, fig_rows)
    report["notes"] = obstacle_notes(step_rows, fig_rows, report)
    table = format_table(step_rows, fig_rows, report)
    print(table)
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench.json").write_text(json.dumps(report, indent=1, default=float) + "\n")
    if step_rows:
        with open(out / "bench.csv", "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(step_rows[0]), lineterminator="\n")
            w.writeheader()
            for r in step_rows:
                w.writerow({k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()})
    if fig_rows:
        with open(out / "figures.csv", "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=["figure", "value", "unit", "target", "note", "load"], lineterminator="\n",
                               extrasaction="ignore")
            w.writeheader()
            for r in fig_rows:
                w.writerow({**r, "value": round(r["value"], 4), "load": " ".join(map(str, r["load"]))})
    if profile_text:
        (out / "profile.txt").write_text(profile_text + "\n")
    (out / "table.txt").write_text(table + "\n")
    print(f"\nwrote {out}/bench.json, bench.csv, figures.csv, profile.txt, table.txt ({report['env']['wall_s']} s)")
    return report


if __name__ == "__main__":
    main()
