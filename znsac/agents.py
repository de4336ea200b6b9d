r"""The agents: TD3-BC, SAC-BC, ZNSAC-BC, online SAC and the baselines IQL and BCQ, as thin wiring of ``znsac.equations``.

Each agent holds ``K`` independent agents stacked along a leading dimension (``znsac.networks``)
and one ``torch.Generator`` per agent, seeded from its seed. The generator initialises that agent's
networks (actor first, then critic; targets are copies) and then draws *all* its noise: TD3's
target smoothing, SAC's samples. Every loss is a ``(K,)`` tensor, summed over agents before
``backward``, and each network has one Adam over its stacked parameters; since Adam is
element-wise, agent ``k`` of a stack trains exactly as a ``K = 1`` agent with seed ``seeds[k]``
(up to float rounding; tested).

An ``update`` reads top to bottom like Algorithm 1: the step counter, the critic step (eqs 10,
11), and every ``policy_freq`` steps the actor step (eqs 5-9, 13), SAC's temperature step, and the
soft target updates (eq 14). What moves when:

=====================  ====================================  ====================================
                       TD3-BC                                SAC-BC, ZNSAC-BC, sac
=====================  ====================================  ====================================
critic                 every update                          every update
actor                  when ``steps % policy_freq == 0``     same (``policy_freq`` 1 by default)
log alpha              --                                    on actor steps, if ``auto_alpha``
critic target          on actor steps, after the actor       same
actor target           on actor steps, after the actor       same, if ``target_actor`` (not sac)
=====================  ====================================  ====================================

The baselines ``IQLAgent`` and ``BCQAgent`` step every network on every update, in their original
code's order; their docstrings give it, and ``test_baselines`` checks it through what each network
reads.

Gradients: the critic step computes its target without gradient, so it never touches the actor;
the actor step runs the critic with its parameters frozen (``requires_grad`` off), so the critic's
parameters and ``.grad`` are left exactly as the critic step left them, and the critic's weight
gradients are not even computed. ``alpha`` enters the critic and actor steps detached.

Metrics (``update``'s return) are detached ``(K,)`` tensors; nothing on this path calls
``.item()`` or numpy, so an update never synchronises with an accelerator:

- every update: ``critic_loss`` (the loss the critic stepped on: the original's sum of the two
  MSEs for TD3-BC, eq. 10 with its 1/2 for the SAC family), ``q_mean`` (mean of both heads'
  :math:`Q(s, a)` at the data actions), ``actor_updated`` (1.0 if this update had an actor
  step), and for the SAC family ``alpha`` (the temperature this update used);
- from the actor step: ``actor_loss``, ``bc_mse`` (:math:`\mathrm{mean}(\hat a - a)^2` over
  batch and action dims), ``rl_weight`` (the effective weight of the mean Q in the loss:
  :math:`\lambda` for ``mean_abs``, :math:`\rho/(\sigma_Q + \epsilon)` for ``zscore``,
  :math:`\rho` for ``none``), ``q_pi_mean`` (mean of the critic's value in the RL term, Q1 or
  :math:`\min(Q_1, Q_2)`, at the policy's action), and for the SAC family ``entropy``
  (:math:`-\mathrm{mean} \log\pi`), ``soft_q_mu``, ``soft_q_sigma`` (batch mean and population
  std of :math:`Q^\alpha`, the z-score's :math:`\mu, \sigma`). On an update without an actor
  step (TD3-BC's odd steps) these are the *last* actor step's values, NaN before the first one.
  Note that ZNSAC-BC's ``actor_loss`` equals its ``bc_mse`` up to rounding: the z-scores of a
  batch average to exactly 0.
- with ``diagnostics=True``: ``DIAGNOSTICS`` (see ``section4_diagnostics``), from this update's
  actor step, or, on an update without one, from the same tensors computed without stepping
  anything (and with the generators restored), so asking for them never changes training.
"""

from __future__ import annotations

import contextlib
import copy
import math
from collections.abc import Iterable, Sequence
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor, nn

from znsac.config import Config
from znsac.equations import (
    awr_actor_loss,
    bcq_target,
    cosine_lr,
    critic_loss,
    expectile_loss,
    iql_advantage_weights,
    iql_q_target,
    paper_eq4_gradient,
    rl_bc_action_gradient,
    rl_bc_actor_loss,
    sacbc_lambda,
    sign_agreement,
    smoothed_target_action,
    soft_q,
    soft_td_target,
    soft_update,
    td3_target,
    td3bc_lambda,
    select_by_q,
    temperature_loss,
    vae_kl,
    vae_loss,
    znsac_actor_loss,
    zscore,
)
from znsac.errors import ConfigError
from znsac.networks import (
    IQL_LOG_STD_MAX,
    ConditionalVAE,
    DeterministicActor,
    GaussianActor,
    PerturbationActor,
    TanhGaussianActor,
    TwinCritic,
    ValueNet,
    make_generators,
)

#: Keys of the metrics every update returns (the SAC family adds ``SAC_METRICS``).
METRICS = ("critic_loss", "q_mean", "actor_loss", "bc_mse", "rl_weight", "q_pi_mean", "actor_updated")
SAC_METRICS = ("alpha", "entropy", "soft_q_mu", "soft_q_sigma")
#: Keys added by ``update(batch, diagnostics=True)``: the quantities of the paper's Section 4.
DIAGNOSTICS = ("dq_da_abs_mean", "sign_agree_exact", "sign_agree_eq4", "pi_minus_a_mean",
               "pi_minus_a_std", "pi_minus_a_q10", "pi_minus_a_q50", "pi_minus_a_q90", "half_lam")
#: The metrics an actor step produces (carried over to the updates without one).
_ACTOR_METRICS = ("actor_loss", "bc_mse", "rl_weight", "q_pi_mean")
#: Keys of the metrics an IQL update returns (see ``IQLAgent``); ``logged=False`` leaves out ``bc_mse``.
IQL_METRICS = ("critic_loss", "q_mean", "actor_loss", "value_loss", "v_mean", "adv_mean", "awr_weight_mean",
               "awr_weight_clipped", "actor_lr", "policy_log_std", "bc_mse", "actor_updated")
#: Keys of the metrics every BCQ update returns (see ``BCQAgent``).
BCQ_METRICS = ("critic_loss", "q_mean", "actor_loss", "vae_loss", "vae_recon", "vae_kl", "target_mean",
               "q_pi_mean", "perturbation_abs_mean", "actor_updated")


class Batch(NamedTuple):
    """A mini-batch for ``K`` agents: every field ``(K, B, ...)``, float32, on the agent's device.

    ``obs``, ``next_obs``: ``(K, B, obs_dim)``; ``action``: ``(K, B, A)``; ``reward``, ``done``:
    ``(K, B)``, ``done`` 1.0 where the episode terminated (not where it timed out).
    """

    obs: Tensor
    action: Tensor
    reward: Tensor
    next_obs: Tensor
    done: Tensor


# --------------------------------------------------------------------------- helpers


def _adam(params: Iterable[Tensor], lr: float) -> torch.optim.Adam:
    """Adam with torch's defaults; the fused kernel (element-wise, CPU and CUDA) is ~3x faster
    than ``foreach`` on CPU for these sizes."""
    return torch.optim.Adam(params, lr=lr, fused=True)


def _step(optimizer: torch.optim.Optimizer, loss: Tensor) -> None:
    """One gradient step on the sum over agents of a ``(K,)`` loss."""
    optimizer.zero_grad(set_to_none=True)
    loss.sum().backward()
    optimizer.step()


@contextlib.contextmanager
def _frozen(params: Sequence[Tensor]):
    """Inside the block, ``params`` take no gradient (the graph built there has no edge to them)."""
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in params:
            p.requires_grad_(True)


def _target_copy(net: nn.Module) -> nn.Module:
    """A target network: a copy of ``net`` that never takes gradients."""
    target = copy.deepcopy(net)
    target.requires_grad_(False)
    return target


def first_head(critic: TwinCritic, obs: Tensor, action: Tensor) -> Tensor:
    """``critic(obs, action)[:, 0]``, the original TD3-BC's ``critic.Q1``, computing only that head.

    The first heads are members ``0, H, 2H, ...`` of the critic's fused stack (see
    ``TwinCritic``); running only them halves the critic's cost in TD3-BC's actor step.

    Args:
      obs: ``(K, B, obs_dim)``; action: ``(K, B, A)``.
    Returns:
      ``(K, B)``.
    """
    x = torch.cat([obs, action], dim=-1)
    layers = critic.net.layers
    for i, layer in enumerate(layers):
        x = torch.baddbmm(layer.bias[::critic.heads], x, layer.weight[::critic.heads])
        if i < len(layers) - 1:
            x = x.relu_()  # in place, as StackedMLP.forward
    return x.to(layers[-1].weight.dtype).squeeze(-1)


def rl_bc_loss(q: Tensor, pi_action: Tensor, data_action: Tensor, *, rho: Tensor, normalization: str,
               zscore_eps: float, bc_weight: float, lambda_fn=td3bc_lambda) -> tuple[Tensor, Tensor]:
    r"""The RL-BC actor loss for one way of scaling its RL term, and the weight that term carries.

    ``normalization``:

    - ``"mean_abs"``: :math:`\lambda = \rho / \mathrm{mean}|Q|` by ``lambda_fn``: eq. (2)
      ``td3bc_lambda`` for TD3-BC, eq. (7) ``sacbc_lambda`` on :math:`Q^\alpha` for SAC-BC (the
      same arithmetic); loss ``rl_bc_actor_loss`` (eqs 1, 5);
    - ``"zscore"``: ``znsac_actor_loss`` (eqs 8, 9); its effective weight is
      :math:`\rho / (\sigma_Q + \epsilon)` (see ``equations.zscore``);
    - ``"none"``: :math:`\lambda = \rho`.

    ``bc_weight`` multiplies the BC term; at 1 the loss is exactly the equation's (same calls,
    same floats), at 0 the BC term is left out.

    Args:
      q: ``(K, B)``, the Q (or :math:`Q^\alpha`) of the RL term at the policy's actions.
      pi_action, data_action: ``(K, B, A)``.
      rho: ``(K,)``.
    Returns:
      ``(loss (K,), rl_weight (K,))``, the weight detached.
    """
    if normalization == "mean_abs":
        q_term, lam = q, lambda_fn(q, rho)
        rl_weight = lam
    elif normalization == "zscore":
        q_term, lam = zscore(q, zscore_eps), rho
        rl_weight = rho / (q.detach().std(-1, correction=0) + zscore_eps)
    elif normalization == "none":
        q_term, lam = q, rho
        rl_weight = rho
    else:
        raise ConfigError(f"q_normalization: unknown value {normalization!r}")

    if bc_weight == 1.0:
        if normalization == "zscore":
            loss = znsac_actor_loss(q, pi_action, data_action, rho, zscore_eps)
        else:
            loss = rl_bc_actor_loss(q_term, pi_action, data_action, lam)
    else:
        # The RL term alone: against its own (detached) action the BC term is exactly 0.
        loss = rl_bc_actor_loss(q_term, pi_action, pi_action.detach(), lam)
        if bc_weight != 0.0:
            bc = rl_bc_actor_loss(torch.zeros_like(q), pi_action, data_action, 0.0)  # lam 0: BC alone
            loss = loss + bc_weight * bc
    return loss, rl_weight.detach()


def section4_diagnostics(q: Tensor, pi_action: Tensor, data_action: Tensor, rl_weight: Tensor,
                         bc_weight: float) -> dict[str, Tensor]:
    r"""The quantities of the paper's Section 4 on one actor step, each ``(K,)``.

    - ``dq_da``: :math:`\nabla_{\hat a} Q(s, \hat a)` at the policy's action, by autograd
      through the critic (Q1 for TD3-BC, :math:`\min(Q_1, Q_2)` for the SAC family, without the
      entropy term); reported as ``dq_da_abs_mean``, its mean :math:`|\cdot|`;
    - ``sign_agree_exact``: ``sign_agreement`` of the true action-gradient of the loss being
      minimised, ``rl_bc_action_gradient(dq_da, pi, a, lam, bc_scale=bc_weight / A)``, with
      ``dq_da`` (``lam`` is the effective ``rl_weight``; ``bc_scale`` is ``1 / A`` offline);
    - ``sign_agree_eq4``: the same for the printed eq. (4), ``paper_eq4_gradient``;
    - ``pi_minus_a_{mean,std,q10,q50,q90}``: :math:`\hat a - a` over batch and action dims
      (population std; quantiles linearly interpolated);
    - ``half_lam``: :math:`\lambda / 2`, the fixed point of :math:`\hat a - a` Section 4 predicts.

    Args:
      q: ``(K, B)``, the critic's value at ``pi_action``, still attached to its graph.
      pi_action: ``(K, B, A)``, the policy's action with its graph (the gradient is taken here).
      data_action: ``(K, B, A)``.
      rl_weight: ``(K,)``.
    """
    (dq_da,) = torch.autograd.grad(q.sum(), pi_action, retain_graph=True)
    pi = pi_action.detach()
    act_dim = pi.shape[-1]
    exact = rl_bc_action_gradient(dq_da, pi, data_action, rl_weight, bc_scale=bc_weight / act_dim)
    eq4 = paper_eq4_gradient(dq_da, pi, data_action, rl_weight)
    diff = (pi - data_action).flatten(1)
    levels = torch.tensor([0.1, 0.5, 0.9], dtype=diff.dtype, device=diff.device)
    q10, q50, q90 = torch.quantile(diff, levels, dim=-1)
    return {
        "dq_da_abs_mean": dq_da.abs().mean((-2, -1)),
        "sign_agree_exact": sign_agreement(exact, dq_da),
        "sign_agree_eq4": sign_agreement(eq4, dq_da),
        "pi_minus_a_mean": diff.mean(-1),
        "pi_minus_a_std": diff.std(-1, correction=0),
        "pi_minus_a_q10": q10,
        "pi_minus_a_q50": q50,
        "pi_minus_a_q90": q90,
        "half_lam": rl_weight / 2,
    }


class _ActorTerms(NamedTuple):
    """What an actor step computes before its backward."""

    loss: Tensor          # (K,)
    pi_action: Tensor     # (K, B, A), attached
    q: Tensor             # (K, B), the critic's value at pi_action, attached
    rl_weight: Tensor     # (K,)
    log_prob: Tensor | None = None  # (K, B), SAC family
    soft_q: Tensor | None = None    # (K, B), SAC family, detached


# --------------------------------------------------------------------------- agents


class Agent:
    r"""What every agent shares: generators, precision, optimisers, checkpoints.

    Attributes:
      k: number of stacked agents.
      config: the run's ``Config``.
      steps: ``update`` calls so far (TD3-BC's ``total_it``).
      rho: ``(K,)``, each agent's :math:`\rho`.
      generators: one per agent.
    """

    def __init__(self, config: Config, obs_dim: int, act_dim: int, seeds: Sequence[int],
                 device: str | torch.device, rho: Tensor, max_action: float):
        self.config = config
        self.k = len(seeds)
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.max_action = float(max_action)
        self.device = torch.device(device)
        self.rho = rho
        self.steps = 0
        self.generators = make_generators(seeds, self.device)
        self._autocast_dtype = torch.bfloat16 if config.precision == "bf16" else None
        self._actor_metrics = {name: torch.full((self.k,), math.nan, device=self.device)
                               for name in _ACTOR_METRICS}

    # ------------------------------------------------------------------ pieces

    def _cache_soft_update_params(self) -> None:
        """The parameter lists of the soft updates (eq 14) and of `_frozen`, made once, not every step:
        ``_{actor,critic}{,_target}_params``, None where the agent has no such network."""
        for name in ("actor", "critic", "actor_target", "critic_target"):
            module = getattr(self, name, None)
            setattr(self, f"_{name}_params", list(module.parameters()) if module is not None else None)

    def _precision(self):
        """The context of every network forward: bf16 autocast if ``precision == "bf16"``
        (weights and optimiser states stay fp32; outputs come back fp32)."""
        if self._autocast_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=self._autocast_dtype)

    def _check_batch(self, batch: Batch) -> None:
        b = batch.obs.shape[1] if batch.obs.ndim == 3 else -1
        expected = {"obs": (self.k, b, self.obs_dim), "action": (self.k, b, self.act_dim),
                    "reward": (self.k, b), "next_obs": (self.k, b, self.obs_dim), "done": (self.k, b)}
        for name, shape in expected.items():
            if tuple(getattr(batch, name).shape) != shape:
                raise ValueError(f"batch.{name} has shape {tuple(getattr(batch, name).shape)}, expected {shape}")

    def _diagnostics_without_update(self, batch: Batch, **kwargs) -> dict[str, Tensor]:
        """Section 4 diagnostics on an update without an actor step: the actor step's tensors are
        computed, nothing is stepped, and the generators are put back as they were, so that
        asking for diagnostics never changes training."""
        states = [g.get_state() for g in self.generators]
        terms = self._actor_terms(batch, **kwargs)
        diag = section4_diagnostics(terms.q, terms.pi_action, batch.action, terms.rl_weight, self.config.bc_weight)
        for g, state in zip(self.generators, states):
            g.set_state(state)
        return diag

    def _actor_step_metrics(self, terms: _ActorTerms, batch: Batch) -> dict[str, Tensor]:
        pi = terms.pi_action.detach()
        return {
            "actor_loss": terms.loss.detach(),
            "bc_mse": (pi - batch.action).pow(2).mean((-2, -1)),
            "rl_weight": terms.rl_weight.expand(self.k).clone(),
            "q_pi_mean": terms.q.detach().mean(-1),
        }

    # ------------------------------------------------------------------ checkpoints

    def _modules(self) -> dict[str, nn.Module | torch.optim.Optimizer | None]:
        raise NotImplementedError

    def state_dict(self) -> dict:
        """Everything needed for an exact resume: networks, targets, optimisers, ``log_alpha``,
        the step counter, every generator's state and the carried actor metrics."""
        d = {name: (m.state_dict() if m is not None else None) for name, m in self._modules().items()}
        d.update(
            algo=self.config.algo,
            k=self.k,
            steps=self.steps,
            rho=self.rho.clone(),
            generators=[g.get_state() for g in self.generators],
            actor_metrics={n: t.clone() for n, t in self._actor_metrics.items()},
            config=self.config.to_dict(),
        )
        return d

    def load_state_dict(self, d: dict) -> None:
        """Restore ``state_dict()``'s output (from an agent of the same algorithm and ``K``).

        The input is deep-copied first: torch's optimiser ``load_state_dict`` keeps references
        to the given state tensors, so loading a live agent's state would otherwise share its
        Adam moments with it."""
        d = copy.deepcopy(d)
        if d.get("algo") != self.config.algo or d.get("k") != self.k:
            raise ConfigError(f"checkpoint: made by a {d.get('algo')} agent with K={d.get('k')}, "
                              f"cannot load into a {self.config.algo} agent with K={self.k}")
        for name, m in self._modules().items():
            if m is not None:
                m.load_state_dict(d[name])
        self.steps = int(d["steps"])
        self.rho = d["rho"].to(self.device).clone()
        for g, state in zip(self.generators, d["generators"], strict=True):
            g.set_state(state.cpu())
        self._actor_metrics = {n: t.to(self.device).clone() for n, t in d["actor_metrics"].items()}

    def update(self, batch: Batch, diagnostics: bool = False, logged: bool = True) -> dict[str, Tensor]:
        """One training iteration on ``batch``; returns the metrics, each ``(K,)``.

        ``diagnostics``: add the Section 4 quantities (``DIAGNOSTICS``) where the agent has them.
        ``logged=False`` says the caller reads only ``znsac.train.WATCHED`` (and ``actor_updated``)
        of this update, so an agent may leave out metrics that cost a network pass of their
        own (IQL's ``bc_mse``); training is the same either way."""
        raise NotImplementedError

    def act(self, obs: Tensor, deterministic: bool = True) -> Tensor:
        raise NotImplementedError


class TD3BCAgent(Agent):
    r"""TD3-BC exactly as sfujim/TD3_BC's ``train()`` (Fujimoto & Gu 2021), ``K`` at a time.

    One ``update``:

    1. ``steps += 1`` (the original's ``total_it``, incremented first);
    2. critic step, every update: :math:`a' = ` ``smoothed_target_action(actor_target(s'))``,
       :math:`y = ` ``td3_target`` (clipped double Q), loss ``mse(Q1, y) + mse(Q2, y)`` as the
       original, which is ``2 * critic_loss`` (eq. 10 has the 1/2);
    3. when ``steps % policy_freq == 0``: actor step on ``rl_bc_loss`` with
       :math:`Q = Q_1(s, \pi(s))` (``q_normalization`` ``mean_abs``: the original's
       :math:`\lambda = \rho / \mathrm{mean}|Q_1|`; ``zscore``: eq. (9) on :math:`Q_1`; ``none``:
       :math:`\lambda = \rho`), then both targets soft-updated with ``tau`` (eq. 14). On other
       updates the targets do not move.
    """

    def __init__(self, config: Config, obs_dim: int, act_dim: int, seeds: Sequence[int], device, rho, max_action):
        super().__init__(config, obs_dim, act_dim, seeds, device, rho, max_action)
        hidden = (config.hidden,) * config.depth
        self.actor = DeterministicActor(self.generators, obs_dim, act_dim, hidden, self.max_action)
        self.critic = TwinCritic(self.generators, obs_dim, act_dim, hidden)
        self.actor_target = _target_copy(self.actor)
        self.critic_target = _target_copy(self.critic)
        self.actor_opt = _adam(self.actor.parameters(), config.actor_lr)
        self.critic_opt = _adam(self.critic.parameters(), config.critic_lr)
        self._cache_soft_update_params()

    def _modules(self):
        return {"actor": self.actor, "critic": self.critic, "actor_target": self.actor_target,
                "critic_target": self.critic_target, "actor_opt": self.actor_opt, "critic_opt": self.critic_opt}

    def update(self, batch: Batch, diagnostics: bool = False, logged: bool = True) -> dict[str, Tensor]:
        """One TD3-BC iteration; see the class docstring. Returns ``METRICS`` (and ``DIAGNOSTICS``)."""
        self._check_batch(batch)
        cfg = self.config
        self.steps += 1

        # Critic: clipped double-Q target with target policy smoothing.
        with torch.no_grad(), self._precision():
            next_action = smoothed_target_action(self.actor_target(batch.next_obs), cfg.policy_noise,
                                                 cfg.noise_clip, self.max_action, generator=self.generators)
            q_next = self.critic_target(batch.next_obs, next_action)
        target = td3_target(batch.reward, batch.done, q_next[:, 0], q_next[:, 1], cfg.gamma)
        with self._precision():
            q = self.critic(batch.obs, batch.action)
        loss_c = 2.0 * critic_loss(q, target)  # = mse(Q1, y) + mse(Q2, y), the original's
        _step(self.critic_opt, loss_c)
        metrics = {"critic_loss": loss_c.detach(), "q_mean": q.detach().mean((-2, -1))}

        # Delayed actor step, then both targets (only on actor steps).
        actor_step = self.steps % cfg.policy_freq == 0
        if actor_step:
            terms = self._actor_terms(batch)
            if diagnostics:
                metrics |= section4_diagnostics(terms.q, terms.pi_action, batch.action, terms.rl_weight, cfg.bc_weight)
            _step(self.actor_opt, terms.loss)
            soft_update(target=self._critic_target_params, source=self._critic_params, tau=cfg.tau)
            soft_update(target=self._actor_target_params, source=self._actor_params, tau=cfg.tau)
            self._actor_metrics = self._actor_step_metrics(terms, batch)
        elif diagnostics:
            metrics |= self._diagnostics_without_update(batch)
        metrics |= self._actor_metrics
        metrics["actor_updated"] = torch.full((self.k,), float(actor_step), device=self.device)
        return metrics

    def _actor_terms(self, batch: Batch) -> _ActorTerms:
        """The actor loss on :math:`Q_1(s, \\pi(s))`, with the critic frozen."""
        with _frozen(self._critic_params), self._precision():
            pi = self.actor(batch.obs)
            q1 = first_head(self.critic, batch.obs, pi)
        loss, rl_weight = rl_bc_loss(q1, pi, batch.action, rho=self.rho, normalization=self.config.q_normalization,
                                     zscore_eps=self.config.zscore_eps, bc_weight=self.config.bc_weight)
        return _ActorTerms(loss, pi, q1, rl_weight)

    @torch.no_grad()
    def act(self, obs: Tensor, deterministic: bool = True) -> Tensor:
        """``pi(s)``: ``(K, N, obs_dim) -> (K, N, A)``. TD3-BC's policy is deterministic only."""
        if not deterministic:
            raise ValueError("TD3-BC's actor is deterministic: act(obs, deterministic=False) is not defined")
        with self._precision():
            return self.actor(obs)


class SACBCAgent(Agent):
    r"""SAC-BC (eqs 5-7), ZNSAC-BC (eqs 8-13, Algorithm 1) and, with ``algo="sac"``, plain SAC.

    One ``update``, with :math:`\alpha = \exp(\log\alpha)` (or ``alpha_init`` if not
    ``auto_alpha``) the same, detached, in every step of it:

    1. ``steps += 1``;
    2. critic step (eqs 10, 11), every update: :math:`a', \log\pi(a'|s')` sampled from the
       target actor if ``target_actor`` (eq. 10) else from the current actor (standard SAC),
       without gradient; next value :math:`\min(Q'_1, Q'_2)(s', a') - \alpha \log\pi(a'|s')`
       (``soft_q``; the plain min if not ``entropy_in_target``); :math:`y = ` ``soft_td_target``;
       loss ``critic_loss`` (eq. 10, with its 1/2, summed over the two heads);
    3. when ``steps % policy_freq == 0`` (every update by default):

       a. actor step: :math:`\hat a, \log\pi(\hat a|s)` sampled (reparameterised),
          :math:`Q^\alpha = ` ``soft_q(min(Q1, Q2)(s, â), log π, α)`` (eq. 6), loss
          ``rl_bc_loss`` on :math:`Q^\alpha`: ``mean_abs`` is SAC-BC's eqs (5, 7), ``zscore``
          ZNSAC-BC's eqs (8, 9, 12), ``none`` :math:`\lambda = \rho`; the BC term compares the
          sample :math:`\hat a` with the data action and is scaled by ``bc_weight``. For ``sac``
          (``rho`` 1, ``none``, ``bc_weight`` 0) this is exactly SAC's
          :math:`\mathrm{mean}(\alpha \log\pi - \min Q)`;
       b. temperature step (if ``auto_alpha``): ``temperature_loss`` on the actor step's
          log-probabilities, target entropy ``target_entropy`` or :math:`-|A|`, own Adam
          (``alpha_lr``), :math:`\log\alpha` starting at :math:`\log` ``alpha_init``;
       c. soft target updates (eq. 14) of the critic and, if ``target_actor``, of the actor.
    """

    def __init__(self, config: Config, obs_dim: int, act_dim: int, seeds: Sequence[int], device, rho, max_action):
        super().__init__(config, obs_dim, act_dim, seeds, device, rho, max_action)
        hidden = (config.hidden,) * config.depth
        self.actor = TanhGaussianActor(self.generators, obs_dim, act_dim, hidden, self.max_action)
        self.critic = TwinCritic(self.generators, obs_dim, act_dim, hidden)
        self.actor_target = _target_copy(self.actor) if config.target_actor else None
        self.critic_target = _target_copy(self.critic)
        self.log_alpha = nn.Parameter(torch.full((self.k,), math.log(config.alpha_init), device=self.device))
        self.target_entropy = float(config.target_entropy) if config.target_entropy is not None else -float(act_dim)
        self.actor_opt = _adam(self.actor.parameters(), config.actor_lr)
        self.critic_opt = _adam(self.critic.parameters(), config.critic_lr)
        self.alpha_opt = _adam([self.log_alpha], config.alpha_lr) if config.auto_alpha else None
        self._cache_soft_update_params()
        self._actor_metrics |= {name: torch.full((self.k,), math.nan, device=self.device)
                                for name in ("entropy", "soft_q_mu", "soft_q_sigma")}

    def _modules(self):
        return {"actor": self.actor, "critic": self.critic, "actor_target": self.actor_target,
                "critic_target": self.critic_target, "actor_opt": self.actor_opt, "critic_opt": self.critic_opt,
                "alpha_opt": self.alpha_opt}

    def state_dict(self) -> dict:
        d = super().state_dict()
        d["log_alpha"] = self.log_alpha.detach().clone()
        return d

    def load_state_dict(self, d: dict) -> None:
        super().load_state_dict(d)
        with torch.no_grad():
            self.log_alpha.copy_(d["log_alpha"])

    def alpha(self) -> Tensor:
        """``(K,)``, the current temperature, detached."""
        if not self.config.auto_alpha:
            return torch.full((self.k,), self.config.alpha_init, device=self.device)
        return self.log_alpha.detach().exp()

    def update(self, batch: Batch, diagnostics: bool = False, logged: bool = True) -> dict[str, Tensor]:
        """One SAC-BC / ZNSAC-BC / SAC iteration; see the class docstring. Returns ``METRICS``,
        ``SAC_METRICS`` (and ``DIAGNOSTICS``)."""
        self._check_batch(batch)
        cfg = self.config
        self.steps += 1
        alpha = self.alpha()

        # Critic (eqs 10, 11): soft TD target from the target critic at a' ~ pi'(.|s').
        next_actor = self.actor_target if cfg.target_actor else self.actor
        with torch.no_grad(), self._precision():
            next_action, next_log_prob = next_actor(batch.next_obs, generator=self.generators)
            q_next = self.critic_target(batch.next_obs, next_action)
        next_value = torch.minimum(q_next[:, 0], q_next[:, 1])
        if cfg.entropy_in_target:
            next_value = soft_q(next_value, next_log_prob, alpha)
        target = soft_td_target(batch.reward, batch.done, next_value, cfg.gamma)
        with self._precision():
            q = self.critic(batch.obs, batch.action)
        loss_c = critic_loss(q, target)
        _step(self.critic_opt, loss_c)
        metrics = {"critic_loss": loss_c.detach(), "q_mean": q.detach().mean((-2, -1)), "alpha": alpha}

        # Actor (eqs 6-9, 12, 13), temperature, targets (eq 14).
        actor_step = self.steps % cfg.policy_freq == 0
        if actor_step:
            terms = self._actor_terms(batch, alpha=alpha)
            if diagnostics:
                metrics |= section4_diagnostics(terms.q, terms.pi_action, batch.action, terms.rl_weight, cfg.bc_weight)
            _step(self.actor_opt, terms.loss)
            if cfg.auto_alpha:
                _step(self.alpha_opt, temperature_loss(self.log_alpha, terms.log_prob, self.target_entropy))
            soft_update(target=self._critic_target_params, source=self._critic_params, tau=cfg.tau)
            if cfg.target_actor:
                soft_update(target=self._actor_target_params, source=self._actor_params, tau=cfg.tau)
            self._actor_metrics = self._actor_step_metrics(terms, batch) | {
                "entropy": -terms.log_prob.detach().mean(-1),
                "soft_q_mu": terms.soft_q.mean(-1),
                "soft_q_sigma": terms.soft_q.std(-1, correction=0),
            }
        elif diagnostics:
            metrics |= self._diagnostics_without_update(batch, alpha=alpha)
        metrics |= self._actor_metrics
        metrics["actor_updated"] = torch.full((self.k,), float(actor_step), device=self.device)
        return metrics

    def _actor_terms(self, batch: Batch, alpha: Tensor) -> _ActorTerms:
        """The actor loss on :math:`Q^\\alpha` at a fresh sample, with the critic frozen."""
        with _frozen(self._critic_params), self._precision():
            pi, log_prob = self.actor(batch.obs, generator=self.generators)
            q_pi = self.critic(batch.obs, pi)
        q_min = torch.minimum(q_pi[:, 0], q_pi[:, 1])
        q_alpha = soft_q(q_min, log_prob, alpha)
        loss, rl_weight = rl_bc_loss(q_alpha, pi, batch.action, rho=self.rho, normalization=self.config.q_normalization,
                                     zscore_eps=self.config.zscore_eps, bc_weight=self.config.bc_weight,
                                     lambda_fn=sacbc_lambda)
        return _ActorTerms(loss, pi, q_min, rl_weight, log_prob, q_alpha.detach())

    @torch.no_grad()
    def act(self, obs: Tensor, deterministic: bool = True) -> Tensor:
        """``(K, N, obs_dim) -> (K, N, A)``: ``max_action * tanh(mean)`` if ``deterministic``,
        else a sample drawn from each agent's own generator."""
        with self._precision():
            action, _ = self.actor(obs, generator=self.generators, deterministic=deterministic)
        return action


# --------------------------------------------------------------------------- baselines


def _baseline_seed(seed: int, stream: int) -> int:
    """The seed of an extra per-agent noise stream, independent of the agent's own ``seed``
    (the training runner's sampler uses stream 1)."""
    return int(np.random.SeedSequence([int(seed), int(stream)]).generate_state(1)[0])


class IQLAgent(Agent):
    r"""Implicit Q-learning (Kostrikov, Nair & Levine 2021), as the authors' ``learner.py``, ``K`` at a time.

    Networks (2 x ``hidden`` ReLU each, initialised from the agent's generator in this order):
    the Gaussian policy (``GaussianActor``: ``tanh`` mean, state-independent log-std), the twin
    critic :math:`Q_{\theta_1}, Q_{\theta_2}` and its target copy, the value net :math:`V_\psi`.
    No target actor, no target value net.

    One ``update``, every network on every step, in the original's order:

    1. ``steps += 1``;
    2. value step (IQL eq. 5): :math:`u = \min(Q'_1, Q'_2)(s, a) - V(s)` with the *target*
       critic at the data actions, loss ``expectile_loss(u, expectile)``, Adam ``value_lr``;
    3. actor step (eq. 7): advantages :math:`A = \min(Q'_1, Q'_2)(s, a) - V(s)` with the value
       net *just updated*, weights ``iql_advantage_weights(A, beta, max_weight)``, loss
       ``awr_actor_loss(log pi(a|s), w)``; Adam at ``cosine_lr(actor_lr, steps - 1, config.steps)``
       if ``actor_schedule == "cosine"``, else ``actor_lr``;
    4. Q step (eq. 6): :math:`y = ` ``iql_q_target(r, d, V(s'))`` with the updated value net,
       loss ``mse(Q1, y) + mse(Q2, y)`` as the original (``2 * critic_loss``), Adam ``critic_lr``;
    5. soft update of the target critic (eq. 14) with ``tau``.

    No step reads another network's gradient: every cross-network quantity is computed without
    gradient, so each loss moves only its own network.

    Metrics (``IQL_METRICS``, each ``(K,)``): ``critic_loss`` (step 4's), ``q_mean`` (both heads
    at the data), ``value_loss``, ``v_mean`` (V before its step), ``adv_mean`` (step 3's
    advantages), ``awr_weight_mean``, ``awr_weight_clipped`` (fraction of weights at
    ``max_weight``), ``actor_loss``, ``actor_lr`` (the rate step 3 used), ``policy_log_std``
    (mean clamped log-std), ``bc_mse`` (mean squared distance of the policy's mean, after its
    step, from the data action; left out by ``update(..., logged=False)``), ``actor_updated``
    (1.0). ``diagnostics`` is accepted and ignored: the Section 4 diagnostics are of RL-BC actor
    losses, which IQL does not have.
    """

    def __init__(self, config: Config, obs_dim: int, act_dim: int, seeds: Sequence[int], device, rho, max_action):
        super().__init__(config, obs_dim, act_dim, seeds, device, rho, max_action)
        hidden = (config.hidden,) * config.depth
        self.actor = GaussianActor(self.generators, obs_dim, act_dim, hidden, self.max_action,
                                   config.iql_log_std_min, IQL_LOG_STD_MAX)
        self.critic = TwinCritic(self.generators, obs_dim, act_dim, hidden)
        self.value = ValueNet(self.generators, obs_dim, hidden)
        self.critic_target = _target_copy(self.critic)
        self.actor_opt = _adam(self.actor.parameters(), config.actor_lr)
        self.critic_opt = _adam(self.critic.parameters(), config.critic_lr)
        self.value_opt = _adam(self.value.parameters(), config.value_lr)
        self._cache_soft_update_params()
        self._actor_metrics = {}

    def _modules(self):
        return {"actor": self.actor, "critic": self.critic, "critic_target": self.critic_target, "value": self.value,
                "actor_opt": self.actor_opt, "critic_opt": self.critic_opt, "value_opt": self.value_opt}

    def actor_lr(self) -> float:
        """The learning rate of the actor's next update (``steps`` updates made so far)."""
        cfg = self.config
        if cfg.actor_schedule == "cosine":
            return cosine_lr(cfg.actor_lr, self.steps, cfg.steps)
        return cfg.actor_lr

    def update(self, batch: Batch, diagnostics: bool = False, logged: bool = True) -> dict[str, Tensor]:
        """One IQL iteration; see the class docstring. Returns ``IQL_METRICS``."""
        self._check_batch(batch)
        cfg = self.config
        lr = self.actor_lr()
        self.steps += 1

        # Value step (eq. 5): expectile regression of V on the target critic's min Q at the data.
        with torch.no_grad(), self._precision():
            q_target = self.critic_target(batch.obs, batch.action)
        q_data = torch.minimum(q_target[:, 0], q_target[:, 1])
        with self._precision():
            v = self.value(batch.obs)
        loss_v = expectile_loss(q_data - v, cfg.expectile)
        _step(self.value_opt, loss_v)

        # Actor step (eq. 7): advantage-weighted BC, advantages from the updated V.
        with torch.no_grad(), self._precision():
            adv = q_data - self.value(batch.obs)
        weights = iql_advantage_weights(adv, cfg.beta, cfg.max_weight)
        for group in self.actor_opt.param_groups:
            group["lr"] = lr
        with self._precision():
            log_prob = self.actor.log_prob(batch.obs, batch.action)
        loss_a = awr_actor_loss(log_prob, weights)
        _step(self.actor_opt, loss_a)

        # Q step (eq. 6): bootstrap the updated V at s'.
        with torch.no_grad(), self._precision():
            next_v = self.value(batch.next_obs)
        target = iql_q_target(batch.reward, batch.done, next_v, cfg.gamma)
        with self._precision():
            q = self.critic(batch.obs, batch.action)
        loss_q = 2.0 * critic_loss(q, target)  # = mse(Q1, y) + mse(Q2, y), the original's
        _step(self.critic_opt, loss_q)

        # Target critic (eq. 14), every step.
        soft_update(target=self._critic_target_params, source=self._critic_params, tau=cfg.tau)

        metrics = {
            "critic_loss": loss_q.detach(),
            "q_mean": q.detach().mean((-2, -1)),
            "actor_loss": loss_a.detach(),
            "value_loss": loss_v.detach(),
            "v_mean": v.detach().mean(-1),
            "adv_mean": adv.mean(-1),
            "awr_weight_mean": weights.mean(-1),
            "awr_weight_clipped": (weights >= cfg.max_weight).to(weights.dtype).mean(-1),
            "actor_lr": torch.full((self.k,), lr, device=self.device),
            "policy_log_std": self.actor.clamped_log_std().detach().mean(-1),
            "actor_updated": torch.ones(self.k, device=self.device),
        }
        if logged:  # the actor's forward pass for bc_mse alone is ~6% of an IQL update
            with torch.no_grad(), self._precision():
                mean, _ = self.actor.distribution(batch.obs)
            metrics["bc_mse"] = (mean - batch.action).pow(2).mean((-2, -1))
        return metrics

    @torch.no_grad()
    def act(self, obs: Tensor, deterministic: bool = True) -> Tensor:
        """``(K, N, obs_dim) -> (K, N, A)``: the policy's mean if ``deterministic`` (evaluation),
        else a sample from each agent's generator; clipped to the action box."""
        with self._precision():
            return self.actor(obs, generator=self.generators, deterministic=deterministic)


class BCQAgent(Agent):
    r"""Batch-Constrained deep Q-learning (Fujimoto, Meger & Precup 2019) for continuous control, as
    sfujim/BCQ's ``continuous_BCQ/BCQ.py``, ``K`` at a time.

    Networks, initialised from the agent's generator in this order: the perturbation actor
    :math:`\xi_\phi` (``PerturbationActor``, ``bcq_hidden1``-``bcq_hidden2`` ReLU on
    ``concat(s, a)``), the twin critic (same sizes), the conditional VAE :math:`G_\omega`
    (``ConditionalVAE``, ``vae_hidden`` x 2, latent ``vae_latent`` or ``2 |A|``); targets of the
    actor and critic are copies. All noise of ``update`` comes from the agent's generator.

    One ``update``, every network on every step, in the original's order:

    1. ``steps += 1``;
    2. VAE step: :math:`(\tilde a, \mu, \log\sigma) = G_\omega(s, a)`, loss
       ``vae_loss(ã, a, μ, log σ, vae_kl_weight)``, Adam ``vae_lr``;
    3. critic step: every next state repeated ``bcq_n_target`` times, actions
       :math:`a_j = \xi_{\phi'}(s', G_\omega(s'))` from the just-updated VAE and the target actor,
       :math:`y = ` ``bcq_target(r, d, Q'_1, Q'_2, bcq_lambda)`` (soft clipped double Q, max over
       the samples), loss ``mse(Q1, y) + mse(Q2, y)`` (``2 * critic_loss``), Adam ``critic_lr``;
    4. actor step: loss :math:`-\mathrm{mean}\, Q_1(s, \xi_\phi(s, \tilde a))` with
       :math:`\tilde a \sim G_\omega(s)` fresh samples, the just-updated critic frozen, Adam
       ``actor_lr``;
    5. soft updates (eq. 14) of the critic and actor targets with ``tau``.

    Action selection (``act``): ``bcq_n_act`` VAE samples per state, perturbed, the argmax of
    :math:`Q_1` (``select_by_q``). Its noise comes from a second per-agent generator
    (``act_generators``, seeded from ``SeedSequence([seed, 2])``), so that evaluating a policy
    never shifts the training noise; both are saved by ``state_dict``.

    Metrics (``BCQ_METRICS``, each ``(K,)``): ``critic_loss``, ``q_mean`` (both heads at the
    data), ``actor_loss``, ``q_pi_mean`` (:math:`Q_1` at the perturbed actions, i.e.
    ``-actor_loss``), ``perturbation_abs_mean`` (mean :math:`|\xi_\phi(s, \tilde a) - \tilde a|`),
    ``vae_loss``, ``vae_recon`` (its MSE), ``vae_kl`` (its ``vae_kl``, before the 0.5),
    ``target_mean`` (mean :math:`y`), ``actor_updated`` (1.0). ``diagnostics`` is accepted and
    ignored, as for IQL.
    """

    def __init__(self, config: Config, obs_dim: int, act_dim: int, seeds: Sequence[int], device, rho, max_action):
        super().__init__(config, obs_dim, act_dim, seeds, device, rho, max_action)
        hidden = (config.bcq_hidden1, config.bcq_hidden2)
        self.latent_dim = config.vae_latent if config.vae_latent is not None else 2 * act_dim
        self.actor = PerturbationActor(self.generators, obs_dim, act_dim, hidden, self.max_action, config.bcq_phi)
        self.critic = TwinCritic(self.generators, obs_dim, act_dim, hidden)
        self.vae = ConditionalVAE(self.generators, obs_dim, act_dim, self.latent_dim,
                                  (config.vae_hidden, config.vae_hidden), self.max_action)
        self.actor_target = _target_copy(self.actor)
        self.critic_target = _target_copy(self.critic)
        self.actor_opt = _adam(self.actor.parameters(), config.actor_lr)
        self.critic_opt = _adam(self.critic.parameters(), config.critic_lr)
        self.vae_opt = _adam(self.vae.parameters(), config.vae_lr)
        self._cache_soft_update_params()
        self.act_generators = make_generators([_baseline_seed(s, 2) for s in seeds], self.device)
        self._actor_metrics = {}

    def _modules(self):
        return {"actor": self.actor, "critic": self.critic, "vae": self.vae, "actor_target": self.actor_target,
                "critic_target": self.critic_target, "actor_opt": self.actor_opt, "critic_opt": self.critic_opt,
                "vae_opt": self.vae_opt}

    def state_dict(self) -> dict:
        d = super().state_dict()
        # One row per agent, so that split_state / merge_states slice it like any stacked tensor.
        d["act_generators"] = torch.stack([g.get_state() for g in self.act_generators])
        return d

    def load_state_dict(self, d: dict) -> None:
        super().load_state_dict(d)
        for g, state in zip(self.act_generators, d["act_generators"], strict=True):
            g.set_state(state.cpu().clone())

    def _perturbed_samples(self, obs: Tensor, n: int, generators, actor: PerturbationActor) -> tuple[Tensor, Tensor]:
        """``n`` perturbed VAE samples per state: ``(obs repeated (K, B n, obs_dim), actions
        (K, B n, A))``, the ``n`` copies of each state consecutive (``repeat_interleave``)."""
        rep = torch.repeat_interleave(obs, n, dim=1)
        return rep, actor(rep, self.vae.decode(rep, generator=generators))

    def update(self, batch: Batch, diagnostics: bool = False, logged: bool = True) -> dict[str, Tensor]:
        """One BCQ iteration; see the class docstring. Returns ``BCQ_METRICS``."""
        self._check_batch(batch)
        cfg = self.config
        self.steps += 1
        k, b = batch.reward.shape

        # VAE step: reconstruction + 0.5 KL.
        with self._precision():
            recon, mean, log_std = self.vae(batch.obs, batch.action, generator=self.generators)
        loss_vae = vae_loss(recon, batch.action, mean, log_std, cfg.vae_kl_weight)
        _step(self.vae_opt, loss_vae)

        # Critic step: soft clipped double Q over bcq_n_target perturbed samples of the updated VAE.
        n = cfg.bcq_n_target
        with torch.no_grad(), self._precision():
            next_rep, next_action = self._perturbed_samples(batch.next_obs, n, self.generators, self.actor_target)
            q_next = self.critic_target(next_rep, next_action).view(k, 2, b, n)
        target = bcq_target(batch.reward, batch.done, q_next[:, 0], q_next[:, 1], cfg.bcq_lambda, cfg.gamma)
        with self._precision():
            q = self.critic(batch.obs, batch.action)
        loss_c = 2.0 * critic_loss(q, target)  # = mse(Q1, y) + mse(Q2, y), the original's
        _step(self.critic_opt, loss_c)

        # Actor step: the perturbation maximising Q1 of the updated critic at fresh VAE samples.
        with torch.no_grad(), self._precision():
            sampled = self.vae.decode(batch.obs, generator=self.generators)
        with _frozen(self._critic_params), self._precision():
            perturbed = self.actor(batch.obs, sampled)
            q_pi = first_head(self.critic, batch.obs, perturbed)
        loss_a = -q_pi.mean(-1)
        _step(self.actor_opt, loss_a)

        # Both targets (eq. 14), every step.
        soft_update(target=self._critic_target_params, source=self._critic_params, tau=cfg.tau)
        soft_update(target=self._actor_target_params, source=self._actor_params, tau=cfg.tau)

        return {
            "critic_loss": loss_c.detach(),
            "q_mean": q.detach().mean((-2, -1)),
            "actor_loss": loss_a.detach(),
            "vae_loss": loss_vae.detach(),
            "vae_recon": (recon.detach() - batch.action).pow(2).mean((-2, -1)),
            "vae_kl": vae_kl(mean.detach(), log_std.detach()),
            "target_mean": target.mean(-1),
            "q_pi_mean": q_pi.detach().mean(-1),
            "perturbation_abs_mean": (perturbed.detach() - sampled).abs().mean((-2, -1)),
            "actor_updated": torch.ones(self.k, device=self.device),
        }

    @torch.no_grad()
    def act(self, obs: Tensor, deterministic: bool = True) -> Tensor:
        """``(K, N, obs_dim) -> (K, N, A)``: BCQ's action selection, the argmax of :math:`Q_1`
        over ``bcq_n_act`` perturbed VAE samples per state, drawn from ``act_generators``.

        BCQ has one policy, which samples; ``deterministic=False`` is not defined (as TD3-BC's)."""
        if not deterministic:
            raise ValueError("BCQ's policy is its argmax over VAE samples: act(obs, deterministic=False) is not defined")
        k, n_states, _ = obs.shape
        n = self.config.bcq_n_act
        with self._precision():
            rep, candidates = self._perturbed_samples(obs, n, self.act_generators, self.actor)
            q1 = first_head(self.critic, rep, candidates)
        return select_by_q(candidates.view(k, n_states, n, -1), q1.view(k, n_states, n))


#: The agent class of each ``Config.algo``.
AGENTS: dict[str, type[Agent]] = {
    "td3_bc": TD3BCAgent,
    "sac_bc": SACBCAgent,
    "znsac_bc": SACBCAgent,
    "sac": SACBCAgent,
    "iql": IQLAgent,
    "bcq": BCQAgent,
}


def make_agent(config: Config, obs_dim: int, act_dim: int, seeds: Sequence[int], device: str | torch.device = "cpu",
               rho: float | Sequence[float] | None = None, max_action: float = 1.0) -> Agent:
    """``K = len(seeds)`` independent agents of ``config.algo``, stacked.

    Args:
      config: the run's configuration (``algo`` picks the agent).
      obs_dim, act_dim: the task's sizes.
      seeds: one per agent; agent ``k`` is initialised from, and draws all its noise from, a
        generator seeded with ``seeds[k]``.
      device: where networks, generators and batches live.
      rho: :math:`\\rho` for every agent (a float) or one per agent (a sequence of ``K``, for a
        rho sweep in one process); default ``config.rho``.
      max_action: the action bound (actions in ``[-max_action, max_action]``).
    """
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ConfigError("seeds: need at least one seed")
    rho_values = [float(config.rho)] * len(seeds) if rho is None else (
        [float(rho)] * len(seeds) if isinstance(rho, (int, float)) else [float(r) for r in rho])
    if len(rho_values) != len(seeds):
        raise ConfigError(f"rho: got {len(rho_values)} values for {len(seeds)} agents")
    if not all(math.isfinite(r) and r >= 0 for r in rho_values):
        raise ConfigError(f"rho: must be finite numbers >= 0, got {rho_values}")
    rho_t = torch.tensor(rho_values, dtype=torch.float32, device=device)
    return AGENTS[config.algo](config, obs_dim, act_dim, seeds, device, rho_t, max_action)


# --------------------------------------------------------------------------- one agent's share of a stack

#: Top-level state entries whose tensors hold two stacked members (the twin Q heads) per agent.
_TWO_MEMBER_PREFIX = "critic"
_AGENT_COUNT_KEYS = ("k",)


def _members(path: tuple) -> int:
    return 2 if str(path[0]).startswith(_TWO_MEMBER_PREFIX) else 1


def split_state(state: dict, index: int, k: int) -> dict:
    """Agent ``index``'s share of a ``K``-stack's ``state_dict()``: a ``K = 1`` state.

    Every tensor with a leading stack dimension is sliced (``K`` members, or ``2K`` for the twin
    critics' entries, whose names start with ``critic``); 0-d tensors (Adam's step counts) and
    plain values are kept; ``generators`` keeps agent ``index``'s. ``merge_states`` is the inverse,
    so a run of a stack can resume alone or in another stack.
    """

    def walk(x, path):
        if isinstance(x, dict):
            return {key: walk(v, path + (key,)) for key, v in x.items()}
        if path == ("generators",):
            return [x[index]]
        if isinstance(x, (list, tuple)):
            return type(x)(walk(v, path + (i,)) for i, v in enumerate(x))
        if path in (("k",),):
            return 1
        if isinstance(x, torch.Tensor) and x.ndim > 0 and path[0] != "config":
            m = _members(path)
            if x.shape[0] != m * k:
                raise ValueError(f"state entry {'/'.join(map(str, path))} has {x.shape[0]} members, expected {m * k}")
            return x[index * m:(index + 1) * m].clone()
        return x

    return walk(state, ())


def merge_states(states: Sequence[dict]) -> dict:
    """The ``state_dict()`` of a stack from its agents' ``K = 1`` states (inverse of ``split_state``)."""
    if len(states) == 1:
        return states[0]

    def walk(xs, path):
        x0 = xs[0]
        if isinstance(x0, dict):
            return {key: walk([x[key] for x in xs], path + (key,)) for key in x0}
        if path == ("generators",):
            return [g for x in xs for g in x]
        if isinstance(x0, (list, tuple)):
            return type(x0)(walk([x[i] for x in xs], path + (i,)) for i in range(len(x0)))
        if path == ("k",):
            return sum(xs)
        if isinstance(x0, torch.Tensor) and x0.ndim > 0 and path[0] != "config":
            return torch.cat(xs)
        return x0

    return walk(list(states), ())
