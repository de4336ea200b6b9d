"""The run configuration: one frozen dataclass whose fields are the CLI flags and papermill parameters."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, fields
from typing import Any

from znsac.errors import ConfigError

#: The longest evaluation episode, in steps: the time limit of the four tasks (``max_episode_steps`` of Hopper,
#: HalfCheetah, Walker2d and Ant v5), which ``evaluate.evaluate_episodes`` counts. An evaluation episode that is
#: shorter ended because the task terminated it: the hopper, walker or ant fell (HalfCheetah never terminates).
EPISODE_STEPS = 1000

#: Offline algorithms of the study (the paper's method, its RL-BC relatives and its baselines IQL
#: and BCQ), and ``sac``: plain online SAC, the behaviour-policy trainer.
ALGOS = ("td3_bc", "sac_bc", "znsac_bc", "sac", "iql", "bcq")
#: The paper's baselines that are not RL-BC methods: they have no rho, no Q normalisation and no
#: BC weight, and update every network on every step.
BASELINES = ("iql", "bcq")
#: How the RL term of the actor loss is scaled: eqs (2)/(7), eq (8), or a fixed rho.
Q_NORMALIZATIONS = ("mean_abs", "zscore", "none")
DATA_MODES = ("qlearning", "stored")
PRECISIONS = ("fp32", "bf16")
#: Learning-rate schedules of the actor: constant, or IQL's cosine decay to 0 over ``steps``.
ACTOR_SCHEDULES = ("constant", "cosine")
#: Reward preprocessing: none, or IQL's locomotion scaling by 1000 / (max - min trajectory return).
REWARD_NORMALIZATIONS = ("none", "return_range")
AUTO = "auto"


def offline_algos() -> tuple[str, ...]:
    """Every offline algorithm of the library and the study (``ALGOS`` without online ``sac``)."""
    return tuple(a for a in ALGOS if a != "sac")


# Per-algorithm values of the fields whose default is "auto". TD3-BC: the original code
# (sfujim/TD3_BC). SAC-BC and ZNSAC-BC: the paper where it speaks, standard SAC where it is
# silent (see SILENT_CHOICES). sac: standard online SAC (Haarnoja et al. 2018b). iql and bcq: their
# authors' code (see BASELINE_SOURCES); their rho, q_normalization, bc_weight, policy_freq and
# target_actor are placeholders that describe them (no RL-BC term, every step, BCQ's target
# perturbation net) and may not be changed.
_RL_BC_SHARED = {"batch_size": 256, "actor_lr": 3e-4, "critic_lr": 3e-4, "actor_schedule": "constant",
                 "reward_normalization": "none"}
_AUTO_VALUES: dict[str, dict[str, Any]] = {
    "td3_bc": {"rho": 2.5, "q_normalization": "mean_abs", "policy_freq": 2, "target_actor": True, "bc_weight": 1.0,
               **_RL_BC_SHARED},
    "sac_bc": {"rho": 2.5, "q_normalization": "mean_abs", "policy_freq": 1, "target_actor": True, "bc_weight": 1.0,
               **_RL_BC_SHARED},
    "znsac_bc": {"rho": 2.5, "q_normalization": "zscore", "policy_freq": 1, "target_actor": True, "bc_weight": 1.0,
                 **_RL_BC_SHARED},
    "sac": {"rho": 1.0, "q_normalization": "none", "policy_freq": 1, "target_actor": False, "bc_weight": 0.0,
            **_RL_BC_SHARED},
    "iql": {"rho": 1.0, "q_normalization": "none", "policy_freq": 1, "target_actor": False, "bc_weight": 0.0,
            "batch_size": 256, "actor_lr": 3e-4, "critic_lr": 3e-4, "actor_schedule": "cosine",
            "reward_normalization": "return_range"},
    "bcq": {"rho": 1.0, "q_normalization": "none", "policy_freq": 1, "target_actor": True, "bc_weight": 0.0,
            "batch_size": 100, "actor_lr": 1e-3, "critic_lr": 1e-3, "actor_schedule": "constant",
            "reward_normalization": "none"},
}
#: The auto fields that IQL and BCQ do not read: they must keep their placeholder values.
_BASELINE_PLACEHOLDERS = ("rho", "q_normalization", "bc_weight", "policy_freq", "target_actor")

#: Every choice made where the paper is silent, with the reason; the book's method chapter shows it.
SILENT_CHOICES: dict[str, str] = {
    "actor_lr, critic_lr": "3e-4 for SAC-BC and ZNSAC-BC, as TD3-BC and standard SAC.",
    "alpha_init": "1.0 (log alpha = 0), the SAC authors' and rlkit's initial temperature.",
    "auto_alpha": "on: SAC's automatic temperature tuning (Haarnoja et al. 2018b).",
    "alpha_lr": "3e-4, standard SAC.",
    "target_entropy": "-|A| (None means -act_dim), standard SAC.",
    "policy_freq": "1 for SAC-BC and ZNSAC-BC (SAC updates the actor every step); 2 for TD3-BC as the original.",
    "target_actor": "on for SAC-BC and ZNSAC-BC: eq (10) and Algorithm 1 keep a target actor; standard SAC has none.",
    "target updates": "SAC-BC and ZNSAC-BC move their targets on actor steps, which with policy_freq = 1 is every step.",
    "entropy_in_target": "on: eq (10) bootstraps the soft value Q^alpha of the target critic.",
    "q for lambda": "TD3-BC: lambda (eq 2) from Q1(s, pi(s)), as the original. SAC-BC and ZNSAC-BC: lambda (eq 7) and the z-score (eq 8) from the same Q^alpha that enters the RL term.",
    "soft Q in the actor loss": "Q^alpha = min(Q1, Q2)(s, pi(s)) - alpha log pi(s), as SAC's actor; TD3-BC uses Q1 only.",
    "zscore_eps": "1e-6 added to sigma in eq (8); the paper has none.",
    "BC action (SAC family)": "the BC term compares the reparameterised sample a_hat ~ pi(.|s) with the data action (eq 4's a_hat), not the policy's mean.",
    "temperature step": "after the actor step, on that step's log-probabilities; the critic and actor steps of one update use the same alpha, detached.",
    "Section 4 diagnostics": "grad_a Q is taken of the critic's value (Q1 for TD3-BC, min(Q1, Q2) for the SAC family) at the policy's action, without the entropy term; lambda is the effective weight (rho / (sigma + eps) for the z-score).",
    "hidden, depth": "2 x 256 ReLU for every network, as TD3-BC.",
    "batch_size": "256, as TD3-BC.",
}

#: Every hyperparameter of the baselines IQL and BCQ: its value here, and where it comes from. The
#: book's method chapter shows this table; differences from the published code are stated.
BASELINE_SOURCES: dict[str, str] = {
    # --- IQL: Kostrikov, Nair & Levine (2021); code ikostrikov/implicit_q_learning (the paper's
    # numbers), configs/mujoco_config.py, learner.py, critic.py, actor.py, policy.py, train_offline.py.
    "iql: expectile": "0.7 (tau of eq. 5 for locomotion): IQL paper appendix and configs/mujoco_config.py (expectile = 0.7).",
    "iql: beta": "3.0, the inverse temperature of eq. 7: configs/mujoco_config.py (temperature = 3.0).",
    "iql: max_weight": "100: exp-advantage weights clipped at 100, actor.py (jnp.minimum(exp_a, 100.0)); CORL's EXP_ADV_MAX.",
    "iql: value_lr, critic_lr, actor_lr": "3e-4 each, Adam: configs/mujoco_config.py.",
    "iql: actor_schedule": "cosine: learner.py's optax.cosine_decay_schedule(-actor_lr, max_steps), from actor_lr at the first update to 0 at `steps`; V and Q keep a constant rate.",
    "iql: batch_size": "256: train_offline.py (--batch_size 256).",
    "iql: hidden, depth": "2 x 256 ReLU for the policy, V and both Q heads: configs/mujoco_config.py (hidden_dims = (256, 256)).",
    "iql: gamma, tau": "0.99 and 0.005 (soft update of the target critic every step): configs/mujoco_config.py.",
    "iql: dropout": "none for locomotion (dropout_rate = None); not implemented.",
    "iql: policy, iql_log_std_min": "Gaussian, mean max_action * tanh(MLP(s)), state-independent log-std initialised to 0 and clamped to [-5, 2] (learner.py: state_dependent_std=False, tanh_squash_distribution=False, log_std_min=-5.0; policy.py LOG_STD_MAX = 2). CORL clamps to [-20, 2].",
    "iql: evaluation action": "the policy's mean, clipped to the action box: the original's evaluation.py samples at temperature 0 (std scaled by 0, i.e. the mean); CORL's act uses dist.mean in eval mode.",
    "iql: data actions": "as stored; the original's D4RLDataset clips them to +-(1 - 1e-5) (clip_to_eps), which only matters for a tanh-squashed policy, not for this Gaussian one.",
    "iql: target of V and of the weights": "min(Q1, Q2) of the *target* critic at the data actions: critic.py update_v and actor.py.",
    "iql: update order": "V step, then the actor step with the updated V, then the Q step bootstrapping the updated V(s'), then the target critic: learner.py _update_jit. CORL uses V before its step for both the weights and the Q target.",
    "iql: critic loss": "mse(Q1, y) + mse(Q2, y) (the original's ((q1 - y)^2 + (q2 - y)^2).mean(); CORL averages the two), i.e. 2 * critic_loss of eq. 10.",
    "iql: reward_normalization": "return_range: rewards * 1000 / (max - min trajectory return) of the dataset, trajectories split as the original (terminals and next-state discontinuities, trailing piece included): train_offline.py normalize(). The original applies it to halfcheetah, hopper and walker2d; here to every task (all four are MuJoCo locomotion, Ant included), applied by the training runner.",
    "iql: states": "normalised as every other algorithm here (eq. 3, eps 1e-3), as CORL; the original IQL does not normalise states.",
    "iql: initialisation": "PyTorch's default uniform init, as CORL; the original uses orthogonal init (flax default_init).",
    # --- BCQ: Fujimoto, Meger & Precup (2019); code sfujim/BCQ, continuous_BCQ/BCQ.py and main.py.
    "bcq: bcq_phi": "0.05, the perturbation's bound Phi as a fraction of max_action: BCQ.py (phi=0.05).",
    "bcq: bcq_lambda": "0.75, the soft clipped double-Q weight: BCQ.py (lmbda=0.75).",
    "bcq: bcq_n_target": "10 VAE samples per next state in the target: BCQ.py (repeat_interleave(next_state, 10, 0)).",
    "bcq: bcq_n_act": "10 candidate actions at action selection, the paper's n (Algorithm 1 samples n actions both in the target and in the policy); the code's select_action uses 100.",
    "bcq: actor_lr, critic_lr, vae_lr": "1e-3 each, Adam: BCQ.py (lr=1e-3 for actor and critic; the VAE's Adam at torch's default 1e-3).",
    "bcq: batch_size": "100: BCQ.py train(batch_size=100).",
    "bcq: bcq_hidden1, bcq_hidden2": "400-300 ReLU for the perturbation actor on concat(s, a) and for each of the two critic heads: BCQ.py Actor and Critic.",
    "bcq: vae_hidden, vae_latent": "encoder and decoder 750-750 ReLU, latent 2 |A| (None means 2 * act_dim): BCQ.py VAE (latent_dim = action_dim * 2).",
    "bcq: VAE details": "log-std clamped to [-4, 15], latents of the prior clipped to [-0.5, 0.5] when generating, decoder max_action * tanh: BCQ.py VAE.",
    "bcq: vae_kl_weight": "0.5: vae_loss = recon_loss + 0.5 * KL_loss, with the KL averaged over batch and latent dims (BCQ.py).",
    "bcq: gamma, tau": "0.99 and 0.005, both targets (critic and perturbation actor) soft-updated every step: BCQ.py.",
    "bcq: update order": "VAE step, critic step (target from the just-updated VAE and the target actor and critic), actor step on -Q1(s, xi(s, G(s))) of the just-updated critic, then both targets: BCQ.py train().",
    "bcq: critic loss": "mse(Q1, y) + mse(Q2, y): BCQ.py, i.e. 2 * critic_loss of eq. 10.",
    "bcq: evaluation action": "argmax of Q1 over bcq_n_act perturbed VAE samples, noise from a per-agent evaluation generator separate from training's, so that evaluating never changes training: BCQ.py select_action draws from torch's global generator.",
    "bcq: states, rewards": "states normalised (eq. 3), as every other algorithm here; sfujim/BCQ does not normalise states. Rewards as stored.",
    "bcq: initialisation": "PyTorch's default uniform init (as BCQ.py); the encoder's mean and log-std heads are one fused output layer of the same init.",
    # --- both
    "protocol": "1M steps, 10 evaluation episodes every 5,000 steps, evaluation seeds seed + 100 + i, the final-10 statistic: the same as every algorithm here (the paper uses one protocol for all).",
}


@dataclass(frozen=True)
class Config:
    """All hyperparameters of one training run. Fields map one-to-one to ``znsac train`` flags
    (``--field-name``) and to the notebooks' papermill parameters. ``"auto"`` fields take their
    per-algorithm value at construction, so a stored config is always concrete."""

    # --- what to run
    algo: str = "znsac_bc"            # one of ALGOS
    dataset: str = "hopper-medium"    # a D4RL name (hopper-medium-v2), one of ours (hopper-medium), or a path
    env: str | None = None            # the task (hopper, ...) when the dataset file does not name it
    data_mode: str = "qlearning"      # transitions as d4rl.qlearning_dataset, or from stored next_observations
    seed: int = 0

    # --- protocol (the paper's: 1M steps, evaluation of 10 episodes every 5,000 steps)
    steps: int = 1_000_000            # gradient steps
    eval_every: int = 5_000           # steps between evaluations (0: evaluate only at the end)
    eval_episodes: int = 10
    final_evals: int = 10             # Table 1's statistic: mean over the final N evaluations

    # --- shared hyperparameters
    batch_size: int | str = AUTO      # 256 (100 for bcq)
    gamma: float = 0.99
    tau: float = 0.005                # eq (14)
    actor_lr: float | str = AUTO      # 3e-4 (1e-3 for bcq)
    critic_lr: float | str = AUTO     # 3e-4 (1e-3 for bcq)
    actor_schedule: str = AUTO        # constant | cosine (iql: cosine decay to 0 over `steps`)
    reward_normalization: str = AUTO  # none | return_range (iql: rewards * 1000 / (max - min trajectory return))
    hidden: int = 256                 # units per hidden layer
    depth: int = 2                    # hidden layers
    normalize_states: bool = True     # eq (3)
    state_eps: float = 1e-3           # eq (3)'s epsilon, as the original

    # --- the RL-BC balance
    rho: float | str = AUTO           # eqs (2), (7), (9); TD3-BC's alpha (2.5; 1 for online sac)
    q_normalization: str = AUTO       # mean_abs (eqs 2, 7) | zscore (eq 8) | none (lambda = rho)
    zscore_eps: float = 1e-6
    bc_weight: float | str = AUTO     # weight of the BC term (1 offline; 0 for online sac)

    # --- TD3
    policy_noise: float = 0.2         # times max_action
    noise_clip: float = 0.5           # times max_action
    policy_freq: int | str = AUTO     # actor (and target) update every N critic steps

    # --- SAC's temperature
    alpha_init: float = 1.0
    auto_alpha: bool = True
    alpha_lr: float = 3e-4
    target_entropy: float | None = None  # None: -act_dim
    target_actor: bool | str = AUTO   # a' from the target actor (eq 10) or the current one (standard SAC)
    entropy_in_target: bool = True    # bootstrap Q^alpha (eq 10) or plain min Q

    # --- IQL (Kostrikov et al. 2021; sources in BASELINE_SOURCES)
    expectile: float = 0.7            # tau of the expectile value loss
    beta: float = 3.0                 # inverse temperature of the advantage weights
    max_weight: float = 100.0         # advantage weights exp(beta * A) clipped here
    value_lr: float = 3e-4
    iql_log_std_min: float = -5.0     # the policy's log-std clamped to [iql_log_std_min, 2]

    # --- BCQ (Fujimoto et al. 2019; sources in BASELINE_SOURCES)
    bcq_phi: float = 0.05             # perturbation bound, times max_action
    bcq_lambda: float = 0.75          # soft clipped double Q: lambda min + (1 - lambda) max
    bcq_n_target: int = 10            # VAE samples per next state in the target
    bcq_n_act: int = 10               # candidate actions at action selection
    bcq_hidden1: int = 400            # perturbation actor and critics: bcq_hidden1-bcq_hidden2 ReLU
    bcq_hidden2: int = 300
    vae_hidden: int = 750             # VAE encoder and decoder: 2 layers of vae_hidden
    vae_latent: int | None = None     # None: 2 * act_dim
    vae_lr: float = 1e-3
    vae_kl_weight: float = 0.5

    # --- logging, checkpoints, compute
    log_every: int = 1_000            # metrics.csv row every N steps
    diagnostics_every: int = 5_000    # Section 4 diagnostics every N steps (0: off)
    checkpoint_every: int = 10_000
    device: str = AUTO                # auto: cuda when available, else cpu
    threads: int = 0                  # torch threads (0: torch's default)
    precision: str = "fp32"           # fp32 | bf16 autocast on matmuls

    def __post_init__(self):
        if self.algo not in ALGOS:
            raise ConfigError(f"algo: unknown algorithm {self.algo!r}; choose one of {', '.join(ALGOS)}")
        for name, value in _AUTO_VALUES[self.algo].items():
            if getattr(self, name) == AUTO:
                object.__setattr__(self, name, value)
        self._validate()

    def _validate(self) -> None:
        def bad(name: str, why: str):
            raise ConfigError(f"{name}: {why}, got {getattr(self, name)!r}")

        if self.q_normalization not in Q_NORMALIZATIONS:
            bad("q_normalization", f"must be one of {', '.join(Q_NORMALIZATIONS)}")
        if self.data_mode not in DATA_MODES:
            bad("data_mode", f"must be one of {', '.join(DATA_MODES)}")
        if self.precision not in PRECISIONS:
            bad("precision", f"must be one of {', '.join(PRECISIONS)}")
        if not (isinstance(self.rho, (int, float)) and math.isfinite(self.rho) and self.rho >= 0):
            bad("rho", "must be a finite number >= 0")
        if not 0.0 <= self.tau <= 1.0:
            bad("tau", "must be in [0, 1]")
        if not 0.0 <= self.gamma < 1.0:
            bad("gamma", "must be in [0, 1)")
        for name in ("steps", "batch_size", "eval_episodes", "final_evals", "hidden", "depth", "policy_freq"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                bad(name, "must be an integer >= 1")
        for name in ("eval_every", "log_every", "diagnostics_every", "checkpoint_every", "threads"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 0):
                bad(name, "must be an integer >= 0")
        for name in ("actor_lr", "critic_lr", "alpha_lr", "alpha_init", "state_eps", "zscore_eps"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                bad(name, "must be a finite number > 0")
        if not (isinstance(self.bc_weight, (int, float)) and math.isfinite(self.bc_weight) and self.bc_weight >= 0):
            bad("bc_weight", "must be a finite number >= 0")
        for name in ("policy_noise", "noise_clip"):
            if not getattr(self, name) >= 0:
                bad(name, "must be >= 0")
        self._validate_baselines(bad)

    def _validate_baselines(self, bad) -> None:
        if self.actor_schedule not in ACTOR_SCHEDULES:
            bad("actor_schedule", f"must be one of {', '.join(ACTOR_SCHEDULES)}")
        if self.actor_schedule == "cosine" and self.algo != "iql":
            bad("actor_schedule", "the cosine schedule is implemented for iql only")
        if self.reward_normalization not in REWARD_NORMALIZATIONS:
            bad("reward_normalization", f"must be one of {', '.join(REWARD_NORMALIZATIONS)}")
        if self.algo in BASELINES:
            for name in _BASELINE_PLACEHOLDERS:
                if getattr(self, name) != _AUTO_VALUES[self.algo][name]:
                    bad(name, f"{self.algo} has no such setting; leave it at auto ({_AUTO_VALUES[self.algo][name]!r})")

        def finite(name: str, lo: float, hi: float = math.inf, lo_open: bool = False, hi_open: bool = False):
            v = getattr(self, name)
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            ok = ok and (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
            if not ok:
                bad(name, f"must be a finite number in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}")

        finite("expectile", 0.0, 1.0, lo_open=True, hi_open=True)
        finite("beta", 0.0)
        finite("max_weight", 0.0, lo_open=True)
        finite("value_lr", 0.0, lo_open=True)
        finite("vae_lr", 0.0, lo_open=True)
        finite("iql_log_std_min", -math.inf, 2.0, hi_open=True)
        finite("bcq_phi", 0.0)
        finite("bcq_lambda", 0.0, 1.0)
        finite("vae_kl_weight", 0.0)
        for name in ("bcq_n_target", "bcq_n_act", "bcq_hidden1", "bcq_hidden2", "vae_hidden"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                bad(name, "must be an integer >= 1")
        if self.vae_latent is not None and not (isinstance(self.vae_latent, int) and self.vae_latent >= 1):
            bad("vae_latent", "must be None (2 * act_dim) or an integer >= 1")

    # ------------------------------------------------------------------ round trip

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Config":
        """Build from a dict; unknown keys raise ConfigError naming them."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"unknown parameter(s): {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        return cls(**d)

    @classmethod
    def canonical(cls, d: dict[str, Any]) -> dict[str, Any]:
        """A stored config dict as the current code reads it: fields added since it was written
        take their defaults, so that a record made before a new field existed compares equal to
        the same config made now."""
        return cls.from_dict(d).to_dict()

    def replace(self, **changes) -> "Config":
        """A copy with ``changes``; ``auto`` fields are re-resolved when ``algo`` changes."""
        d = self.to_dict()
        if "algo" in changes and changes["algo"] != self.algo:
            for name in _AUTO_VALUES[self.algo]:
                if name not in changes:
                    d[name] = AUTO
        d.update(changes)
        return Config.from_dict(d)

    @property
    def is_stochastic(self) -> bool:
        """Whether the actor is SAC's tanh-Gaussian (else TD3's deterministic actor)."""
        return self.algo in ("sac_bc", "znsac_bc", "sac")


def config_fields() -> list[dataclasses.Field]:
    """The fields of Config, in order (for the CLI and the papermill parameter checks)."""
    return list(fields(Config))


def canonical_algo(algo: str, q_normalization: str | None = None) -> str:
    """SAC-BC with the z-score is ZNSAC-BC and ZNSAC-BC with the mean-abs lambda is SAC-BC (their
    configs differ in nothing else), so each such run has one name and one directory."""
    if algo in ("sac_bc", "znsac_bc") and q_normalization in ("mean_abs", "zscore"):
        return "znsac_bc" if q_normalization == "zscore" else "sac_bc"
    return algo
