"""The run configuration: one frozen dataclass whose fields are the CLI flags and papermill parameters."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, fields
from typing import Any

from znsac.errors import ConfigError

#: Offline algorithms of the study, and ``sac``: plain online SAC, the behaviour-policy trainer.
ALGOS = ("td3_bc", "sac_bc", "znsac_bc", "sac")
#: How the RL term of the actor loss is scaled: eqs (2)/(7), eq (8), or a fixed rho.
Q_NORMALIZATIONS = ("mean_abs", "zscore", "none")
DATA_MODES = ("qlearning", "stored")
PRECISIONS = ("fp32", "bf16")
AUTO = "auto"

# Per-algorithm values of the fields whose default is "auto". TD3-BC: the original code
# (sfujim/TD3_BC). SAC-BC and ZNSAC-BC: the paper where it speaks, standard SAC where it is
# silent (see SILENT_CHOICES). sac: standard online SAC (Haarnoja et al. 2018b).
_AUTO_VALUES: dict[str, dict[str, Any]] = {
    "td3_bc": {"rho": 2.5, "q_normalization": "mean_abs", "policy_freq": 2, "target_actor": True, "bc_weight": 1.0},
    "sac_bc": {"rho": 2.5, "q_normalization": "mean_abs", "policy_freq": 1, "target_actor": True, "bc_weight": 1.0},
    "znsac_bc": {"rho": 2.5, "q_normalization": "zscore", "policy_freq": 1, "target_actor": True, "bc_weight": 1.0},
    "sac": {"rho": 1.0, "q_normalization": "none", "policy_freq": 1, "target_actor": False, "bc_weight": 0.0},
}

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
    batch_size: int = 256
    gamma: float = 0.99
    tau: float = 0.005                # eq (14)
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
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
