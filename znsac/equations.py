r"""The paper's equations (2)-(14), and its baselines' IQL and BCQ, one pure function each, on torch tensors.

Shape convention. Leading dimensions ``...`` index independent agents (``K`` stacked agents, or
none for a single agent); ``B`` is the mini-batch and ``A`` the action dimension. Q-values are
``(..., B)``, actions ``(..., B, A)``. Every reduction is over ``B`` (and ``A``), never over the
leading dimensions, so a loss comes back as ``(...)``, one value per agent, and the sum of the
per-agent losses gives each agent exactly the gradient it would get alone. A per-agent
coefficient (``lam``, ``rho``, ``alpha``) is a Python float, a 0-d tensor, or a tensor of shape
``(...)``.

Gradient semantics are part of each function's contract and are stated in its docstring: the
lambdas (2) and (7) and the TD targets carry no gradient; the z-score (8) detaches its mean and
keeps the gradient of its standard deviation, as the paper specifies.

This module imports nothing of znsac.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import torch
from torch import nn

Coefficient = float | torch.Tensor


# --------------------------------------------------------------------------- helpers


def _check_same_shape(name_a: str, a: torch.Tensor, name_b: str, b: torch.Tensor) -> None:
    if a.shape != b.shape:
        raise ValueError(f"{name_b} has shape {tuple(b.shape)} but {name_a} has shape {tuple(a.shape)}")


def _check_ndim(name: str, x: torch.Tensor, min_ndim: int) -> None:
    if x.ndim < min_ndim:
        raise ValueError(f"{name} must have at least {min_ndim} dimension(s), got shape {tuple(x.shape)}")


def _per_agent(c: Coefficient, trailing: int) -> Coefficient:
    """Reshape a per-agent coefficient of shape ``(...)`` so that it broadcasts over ``trailing`` dims."""
    if isinstance(c, torch.Tensor) and c.ndim > 0:
        return c.reshape(c.shape + (1,) * trailing)
    return c


def standard_normal_like(x: torch.Tensor, generator=None) -> torch.Tensor:
    """Standard normal noise shaped like ``x`` (not an equation: the noise source of the agents).

    Args:
      x: ``(K, ...)`` tensor giving shape, dtype and device.
      generator: ``None`` (the global generator), one ``torch.Generator``, or a sequence of ``K``
        generators, one per agent along dim 0. With one generator per agent, agent ``k`` of a
        stack draws exactly the noise that a single agent with the same generator would draw.
    """
    if generator is None or isinstance(generator, torch.Generator):
        return torch.randn(x.shape, generator=generator, dtype=x.dtype, device=x.device)
    if len(generator) != x.shape[0]:
        raise ValueError(f"generator: got {len(generator)} generators for {x.shape[0]} agents")
    return torch.stack(
        [torch.randn(x.shape[1:], generator=g, dtype=x.dtype, device=x.device) for g in generator]
    )


# --------------------------------------------------------------------------- (3) states


def state_stats(states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    r"""Mean and standard deviation of the dataset's states, for eq. (3).

    .. math:: \mu = \frac{1}{N}\sum_i s_i, \qquad \sigma = \sqrt{\frac{1}{N}\sum_i (s_i - \mu)^2}

    Args:
      states: ``(N, obs_dim)``, every state of the dataset.
    Returns:
      ``(mean, std)``, each ``(obs_dim,)``.

    Differences: the population standard deviation (``numpy.std``'s default, which the original
    TD3-BC uses), not the unbiased one. The paper writes :math:`\mu_i, \sigma_i` as if they were
    per-batch; the original code, and this function, use the whole dataset once.
    """
    _check_ndim("states", states, 2)
    return states.mean(0), states.std(0, correction=0)


def normalize_states(states: torch.Tensor, mean: torch.Tensor, std: torch.Tensor,
                     eps: float = 1e-3) -> torch.Tensor:
    r"""Eq. (3): states normalised to zero mean and unit variance.

    .. math:: s \leftarrow \frac{s - \mu}{\sigma + \epsilon}

    Args:
      states: ``(..., obs_dim)``.
      mean, std: ``(obs_dim,)`` from ``state_stats``.
      eps: the offset :math:`\epsilon`; 1e-3 as in the original TD3-BC.
    Returns:
      ``(..., obs_dim)``.
    """
    if states.shape[-1:] != mean.shape[-1:]:
        raise ValueError(f"mean has shape {tuple(mean.shape)}, which does not fit states of shape {tuple(states.shape)}")
    _check_same_shape("mean", mean, "std", std)
    return (states - mean) / (std + eps)


# --------------------------------------------------------------------------- (1), (2), (4): RL-BC


def td3bc_lambda(q: torch.Tensor, rho: Coefficient = 2.5) -> torch.Tensor:
    r"""Eq. (2): TD3-BC's weight of the RL term, :math:`\lambda = \rho / \mathbb{E}|Q|`.

    .. math:: \lambda = \frac{\rho}{\frac{1}{B}\sum_{i} |Q_i|}

    Args:
      q: ``(..., B)`` Q-values of the mini-batch.
      rho: :math:`\rho` (the original code's ``alpha``), float or ``(...)``.
    Returns:
      ``(...)``, carrying no gradient (the original detaches it).

    Differences: the paper writes :math:`Q(s, a)` at the dataset's actions; the original code, and
    the agents here, pass ``Q1(s, pi(s))`` at the policy's actions.
    """
    _check_ndim("q", q, 1)
    return (rho / q.detach().abs().mean(-1))


def rl_bc_actor_loss(q_pi: torch.Tensor, pi_action: torch.Tensor, data_action: torch.Tensor,
                     lam: Coefficient) -> torch.Tensor:
    r"""Eqs. (1) and (5): the RL-BC policy loss to minimise (the negated objective).

    .. math:: L(\theta) = -\lambda \frac{1}{B}\sum_i Q(s_i, \pi(s_i))
              + \frac{1}{BA}\sum_{i,j} (\pi(s_i)_j - a_{ij})^2

    With ``q_pi`` the soft value :math:`Q^\alpha` this is SAC-BC's eq. (5).

    Args:
      q_pi: ``(..., B)``, Q (or :math:`Q^\alpha`) at the policy's actions.
      pi_action, data_action: ``(..., B, A)``.
      lam: :math:`\lambda`, float or ``(...)``.
    Returns:
      ``(...)``.

    Differences: the paper's :math:`(\pi(s) - a)^2` is a squared norm (a sum over action dims);
    the original code's ``F.mse_loss`` averages over batch *and* action dims, which this function
    follows, so the BC term here is the paper's divided by ``A``.
    """
    _check_same_shape("pi_action", pi_action, "data_action", data_action)
    if q_pi.shape != pi_action.shape[:-1]:
        raise ValueError(f"q_pi has shape {tuple(q_pi.shape)}, expected {tuple(pi_action.shape[:-1])}")
    bc = (pi_action - data_action).pow(2).mean((-2, -1))
    return -lam * q_pi.mean(-1) + bc


def rl_bc_action_gradient(dq_da: torch.Tensor, pi_action: torch.Tensor, data_action: torch.Tensor,
                          lam: Coefficient, *, bc_scale: float = 1.0) -> torch.Tensor:
    r"""The exact gradient of the per-sample RL-BC objective with respect to the policy's action.

    .. math:: \frac{\partial}{\partial \hat a}\big[\lambda Q(s,\hat a) - \|\hat a - a\|^2\big]
              = \lambda \nabla_{\hat a} Q(s, \hat a) - 2(\hat a - a)

    This is what multiplies :math:`\nabla_\theta \hat a` in the true policy gradient of (1); the
    paper's printed eq. (4) is a different expression (``paper_eq4_gradient``).

    Args:
      dq_da: ``(..., B, A)``, :math:`\nabla_{\hat a} Q`.
      pi_action, data_action: ``(..., B, A)``.
      lam: :math:`\lambda`, float or ``(...)``.
      bc_scale: factor of the BC term: 1 for the paper's squared norm, ``1 / A`` for the loss as
        the original code (and ``rl_bc_actor_loss``) computes it.
    Returns:
      ``(..., B, A)``.
    """
    _check_same_shape("dq_da", dq_da, "pi_action", pi_action)
    _check_same_shape("dq_da", dq_da, "data_action", data_action)
    return _per_agent(lam, 2) * dq_da - 2.0 * bc_scale * (pi_action - data_action)


def paper_eq4_gradient(dq_da: torch.Tensor, pi_action: torch.Tensor, data_action: torch.Tensor,
                       lam: Coefficient) -> torch.Tensor:
    r"""Eq. (4) as printed: :math:`\nabla_{\hat a} Q(s, \hat a)\,[\lambda - 2(\hat a - a)]`.

    Differences: this is *not* the gradient of (1) (see ``rl_bc_action_gradient``): the printed
    form multiplies the BC term by :math:`\nabla_{\hat a} Q`. The two agree only where
    :math:`\hat a = a` or :math:`\nabla_{\hat a} Q = 1`. The paper's Section-4 argument (the sign
    of the gradient follows :math:`\nabla_{\hat a} Q` when :math:`\lambda \ge 2`, the fixed point
    :math:`\hat a - a = \lambda / 2`) is made on this expression.

    Args:
      dq_da, pi_action, data_action: ``(..., B, A)``.
      lam: float or ``(...)``.
    Returns:
      ``(..., B, A)``.
    """
    _check_same_shape("dq_da", dq_da, "pi_action", pi_action)
    _check_same_shape("dq_da", dq_da, "data_action", data_action)
    return dq_da * (_per_agent(lam, 2) - 2.0 * (pi_action - data_action))


def sign_agreement(g: torch.Tensor, dq_da: torch.Tensor) -> torch.Tensor:
    r"""Fraction of elements where ``g`` and :math:`\nabla_{\hat a} Q` have the same sign.

    Section 4's diagnostic: 1 means the objective's action-gradient always pushes where Q
    increases, 0.5 that it is unrelated to it. ``sign(0) = 0`` counts as its own sign.

    Args:
      g, dq_da: ``(..., B, A)``.
    Returns:
      ``(...)``, in [0, 1].
    """
    _check_same_shape("dq_da", dq_da, "g", g)
    _check_ndim("g", g, 2)
    return (torch.sign(g) == torch.sign(dq_da)).to(g.dtype).mean((-2, -1))


# --------------------------------------------------------------------------- (6), (7): SAC-BC


def soft_q(q: torch.Tensor, log_prob: torch.Tensor, alpha: Coefficient) -> torch.Tensor:
    r"""Eq. (6): the modified (soft) Q-value, Q minus the entropy term.

    .. math:: Q^\alpha(s, \pi(\cdot|s)) = Q(s, \pi(\cdot|s)) - \alpha \log \pi(\cdot|s)

    Args:
      q, log_prob: ``(..., B)``.
      alpha: the temperature :math:`\alpha`, float or ``(...)``; pass it detached unless the
        temperature is meant to be trained through this term (it is not, in SAC).
    Returns:
      ``(..., B)``.
    """
    _check_same_shape("q", q, "log_prob", log_prob)
    return q - _per_agent(alpha, 1) * log_prob


def sacbc_lambda(soft_q_values: torch.Tensor, rho: Coefficient = 2.5) -> torch.Tensor:
    r"""Eq. (7): SAC-BC's weight of the RL term, :math:`\lambda = \rho / \mathbb{E}|Q^\alpha|`.

    .. math:: \lambda = \frac{\rho}{\frac{1}{B}\sum_i |Q^\alpha_i|}

    Eq. (2) applied to the soft value of (6); no gradient.

    Args:
      soft_q_values: ``(..., B)``.
      rho: float or ``(...)``.
    Returns:
      ``(...)``.

    Differences: as in (2), the paper writes the dataset's actions; the agents pass the soft
    value at the policy's actions.
    """
    return td3bc_lambda(soft_q_values, rho)


# --------------------------------------------------------------------------- (8), (9), (12): ZNSAC-BC


def zscore(x: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    r"""Eq. (8): z-score over the mini-batch, mean detached, standard deviation differentiable.

    .. math:: z_i = \frac{x_i - \mu}{\sigma + \epsilon}, \quad
              \mu = \mathrm{sg}\big[\tfrac{1}{B}\textstyle\sum_j x_j\big], \quad
              \sigma = \sqrt{\tfrac{1}{B}\textstyle\sum_j (x_j - \bar x)^2}

    The paper: ":math:`\mu_{Q^\alpha}` ... is constant at every policy update,
    :math:`\sigma_{Q^\alpha}` is connected with the trainable policy parameter".

    Finding (tested): because :math:`\mu` is the same batch's mean, :math:`\sum_i (x_i - \mu) = 0`
    and the gradient that flows through :math:`\sigma` into :math:`\mathrm{mean}(z)` is exactly
    zero: :math:`\nabla \mathrm{mean}(z) = \nabla \mathrm{mean}(x) / (\sigma + \epsilon)`. Z-scoring
    in (9) thus acts as a fixed :math:`\lambda = \rho / (\sigma + \epsilon)`, recomputed every batch.

    Args:
      x: ``(..., B)``.
      eps: added to :math:`\sigma` (the paper has none; it keeps a constant batch finite).
    Returns:
      ``(..., B)``.

    Differences: the population standard deviation (``correction=0``). The paper calls the batch
    entries "features".
    """
    _check_ndim("x", x, 1)
    mu = x.detach().mean(-1, keepdim=True)
    sigma = x.std(-1, correction=0, keepdim=True)
    return (x - mu) / (sigma + eps)


def znsac_actor_loss(soft_q_pi: torch.Tensor, pi_action: torch.Tensor, data_action: torch.Tensor,
                     rho: Coefficient = 2.5, eps: float = 1e-6) -> torch.Tensor:
    r"""Eqs. (9) and (12): ZNSAC-BC's policy loss to minimise (the negated objective).

    .. math:: L(\theta) = -\rho \frac{1}{B}\sum_i \frac{Q^\alpha(s_i,\pi(s_i)) - \mu_{Q^\alpha}}
              {\sigma_{Q^\alpha}} + \frac{1}{BA}\sum_{i,j} (\pi(s_i)_j - a_{ij})^2

    Its gradient is the closed form (13),
    :math:`\rho \nabla Q^\alpha / \sigma - 2 \nabla\pi (\pi - a)`, with no term through
    :math:`\sigma` (see ``zscore``).

    Args:
      soft_q_pi: ``(..., B)``, :math:`Q^\alpha` at the policy's actions.
      pi_action, data_action: ``(..., B, A)``.
      rho: float or ``(...)``.
      eps: passed to ``zscore``.
    Returns:
      ``(...)``.

    Differences: the BC term is averaged over action dims as in ``rl_bc_actor_loss``.
    """
    return rl_bc_actor_loss(zscore(soft_q_pi, eps), pi_action, data_action, rho)


# --------------------------------------------------------------------------- (10), (11): critic


def soft_td_target(reward: torch.Tensor, done: torch.Tensor, next_soft_q: torch.Tensor,
                   gamma: float = 0.99) -> torch.Tensor:
    r"""Eq. (10)'s target: :math:`y = r + \gamma (1 - d)\, Q^\alpha_{\omega'}(s', a')`, no gradient.

    Args:
      reward, done: ``(..., B)``; ``done`` is 1.0 where the episode terminated (not timed out).
      next_soft_q: ``(..., B)``, the target critic's soft value at ``(s', a')``; for SAC
        ``min(Q1', Q2') - alpha log pi(a'|s')``.
      gamma: discount.
    Returns:
      ``(..., B)``, detached.

    Differences: the printed (10) has no done mask; every implementation (and this one) needs it.
    """
    _check_same_shape("reward", reward, "done", done)
    _check_same_shape("reward", reward, "next_soft_q", next_soft_q)
    return (reward + gamma * (1.0 - done) * next_soft_q).detach()


def critic_loss(q_preds: torch.Tensor | Sequence[torch.Tensor], target: torch.Tensor) -> torch.Tensor:
    r"""Eq. (10): the critic loss, half the mean squared TD error, summed over the critic heads.

    .. math:: L(\omega) = \sum_h \frac{1}{B}\sum_i \tfrac12 \big(y_i - Q_{\omega_h}(s_i, a_i)\big)^2

    Its gradient is eq. (11), :math:`\frac1B \sum_i \nabla_\omega Q (Q - y)` per head.

    Args:
      q_preds: ``(..., H, B)`` (or a sequence of ``H`` tensors ``(..., B)``), each head's Q(s, a).
      target: ``(..., B)``, from ``soft_td_target`` or ``td3_target``.
    Returns:
      ``(...)``.

    Differences: the original TD3-BC's loss is ``mse(Q1, y) + mse(Q2, y)``, without the 1/2: its
    gradients are twice these (Adam is nearly invariant to that scale).
    """
    if not isinstance(q_preds, torch.Tensor):
        q_preds = torch.stack(list(q_preds), dim=-2)
    _check_ndim("q_preds", q_preds, 2)
    if q_preds.shape[:-2] + q_preds.shape[-1:] != target.shape:
        raise ValueError(f"target has shape {tuple(target.shape)}, which does not fit q_preds of shape {tuple(q_preds.shape)}")
    return 0.5 * (q_preds - target.unsqueeze(-2)).pow(2).mean(-1).sum(-1)


def td3_target(reward: torch.Tensor, done: torch.Tensor, q1_next: torch.Tensor, q2_next: torch.Tensor,
               gamma: float = 0.99) -> torch.Tensor:
    r"""TD3's clipped double-Q target, :math:`y = r + \gamma (1 - d) \min(Q'_1, Q'_2)`, no gradient.

    Args:
      reward, done, q1_next, q2_next: ``(..., B)``; the Q's are the target critic's at
        ``(s', smoothed_target_action(pi'(s')))``.
    Returns:
      ``(..., B)``, detached.

    Equivalence (tested): ``soft_td_target(r, d, min(q1, q2))`` with :math:`\alpha = 0`.
    """
    _check_same_shape("q1_next", q1_next, "q2_next", q2_next)
    return soft_td_target(reward, done, torch.minimum(q1_next, q2_next), gamma)


def smoothed_target_action(next_action: torch.Tensor, noise_std: float = 0.2, noise_clip: float = 0.5,
                           max_action: float = 1.0, generator=None) -> torch.Tensor:
    r"""TD3's target policy smoothing: :math:`a' = \mathrm{clip}(\pi'(s') + \mathrm{clip}(\epsilon, -c, c), -a_{max}, a_{max})`.

    :math:`\epsilon \sim N(0, (\sigma a_{max})^2)`, :math:`c = \text{noise\_clip} \cdot a_{max}`,
    as the original code scales both by ``max_action``. No gradient.

    Args:
      next_action: ``(..., B, A)``, the target actor's action at s'.
      noise_std, noise_clip: as fractions of ``max_action`` (0.2 and 0.5 in TD3-BC).
      generator: see ``standard_normal_like``.
    Returns:
      ``(..., B, A)``.
    """
    next_action = next_action.detach()
    noise = (standard_normal_like(next_action, generator) * (noise_std * max_action)).clamp(
        -noise_clip * max_action, noise_clip * max_action)
    return (next_action + noise).clamp(-max_action, max_action)


# --------------------------------------------------------------------------- SAC's temperature


def temperature_loss(log_alpha: torch.Tensor, log_prob: torch.Tensor, target_entropy: float) -> torch.Tensor:
    r"""SAC's automatic temperature loss (Haarnoja et al. 2018b, eq. 18), not in the paper.

    .. math:: L(\alpha) = -\frac1B \sum_i \log\alpha \, \mathrm{sg}[\log\pi(a_i|s_i) + \bar{\mathcal{H}}]

    Args:
      log_alpha: ``(...)``, the trainable log-temperature of each agent.
      log_prob: ``(..., B)``, log-probabilities of fresh policy samples (detached here).
      target_entropy: :math:`\bar{\mathcal{H}}`, usually ``-A``.
    Returns:
      ``(...)``.

    Differences: the gradient is taken with respect to :math:`\log\alpha`, as in the SAC authors'
    code (the paper's text optimises :math:`\alpha`).
    """
    if log_prob.shape[:-1] != log_alpha.shape:
        raise ValueError(f"log_prob has shape {tuple(log_prob.shape)}, which does not fit log_alpha of shape {tuple(log_alpha.shape)}")
    return -(log_alpha * (log_prob.detach() + target_entropy).mean(-1))


# --------------------------------------------------------------------------- (14) targets


@torch.no_grad()
def soft_update(*, target: nn.Module | Iterable[torch.Tensor], source: nn.Module | Iterable[torch.Tensor],
                tau: float) -> None:
    r"""Eq. (14): Polyak averaging of target parameters, in place, building no autograd graph.

    .. math:: \omega' \leftarrow \tau \omega + (1 - \tau) \omega'

    Args (keyword-only, so that target and source cannot be swapped by position):
      target: module or tensors updated in place.
      source: module or tensors of the same shapes, read only.
      tau: in [0, 1]; 0 leaves the target as is, 1 copies the source exactly.
    """
    if not 0.0 <= tau <= 1.0:
        raise ValueError(f"tau must be in [0, 1], got {tau}")
    t = list(target.parameters()) if isinstance(target, nn.Module) else list(target)
    s = list(source.parameters()) if isinstance(source, nn.Module) else list(source)
    if len(t) != len(s):
        raise ValueError(f"source has {len(s)} tensors but target has {len(t)}")
    torch._foreach_lerp_(t, s, tau)


# --------------------------------------------------------------------------- baselines: IQL
#
# Implicit Q-learning (Kostrikov, Nair & Levine 2021, "Offline Reinforcement Learning with Implicit
# Q-Learning"), as the authors' code ikostrikov/implicit_q_learning (critic.py, actor.py,
# learner.py, train_offline.py) computes it; CORL's algorithms/offline/iql.py is the PyTorch port.


def expectile_loss(diff: torch.Tensor, expectile: Coefficient = 0.7) -> torch.Tensor:
    r"""IQL's value loss (its eq. 5): the asymmetric squared error of expectile regression.

    .. math:: L_2^\tau(u) = \frac1B \sum_i |\tau - \mathbb{1}(u_i < 0)|\, u_i^2,
              \qquad u_i = Q_{\hat\theta}(s_i, a_i) - V_\psi(s_i)

    Positive errors (Q above V) weigh :math:`\tau`, negative ones :math:`1 - \tau`; with
    :math:`\tau > 0.5` the minimiser :math:`V` is an upper expectile of Q over the data's actions
    (:math:`\tau = 0.5` is half the mean squared error).

    Args:
      diff: ``(..., B)``, :math:`u = Q - V`; pass Q detached (the target critic's, in IQL), so that
        the gradient reaches only V.
      expectile: :math:`\tau \in (0, 1)`, float or ``(...)``; 0.7 for the locomotion tasks
        (configs/mujoco_config.py).
    Returns:
      ``(...)``.

    Differences: none in value. At :math:`u = 0` the original weighs by :math:`1 - \tau`
    (``where(diff > 0, tau, 1 - tau)``) and CORL by :math:`\tau`; the term is 0 there either way.
    """
    _check_ndim("diff", diff, 1)
    tau = _per_agent(expectile, 1)
    weight = torch.abs(tau - (diff < 0).to(diff.dtype))
    return (weight * diff.pow(2)).mean(-1)


def iql_advantage_weights(adv: torch.Tensor, beta: Coefficient = 3.0, max_weight: float = 100.0) -> torch.Tensor:
    r"""IQL's advantage weights of its policy extraction (eq. 7), clipped, without gradient.

    .. math:: w_i = \min\big(\exp(\beta\, A_i),\ w_{max}\big), \qquad A_i = Q_{\hat\theta}(s_i, a_i) - V_\psi(s_i)

    Args:
      adv: ``(..., B)``, the advantage of the data actions.
      beta: inverse temperature :math:`\beta` (the original's ``temperature``), float or ``(...)``;
        3.0 for locomotion. :math:`\beta = 0` gives weights 1: plain behavioural cloning.
      max_weight: :math:`w_{max}`, 100 in the original (``jnp.minimum(exp_a, 100.0)``) and CORL
        (``EXP_ADV_MAX``). ``exp`` may overflow to ``inf`` first; the clip maps it to ``max_weight``.
    Returns:
      ``(..., B)``, detached.
    """
    _check_ndim("adv", adv, 1)
    return torch.exp(_per_agent(beta, 1) * adv.detach()).clamp(max=max_weight)


def awr_actor_loss(log_prob: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    r"""IQL's policy loss (eq. 7): advantage-weighted behavioural cloning, to minimise.

    .. math:: L_\pi(\phi) = -\frac1B \sum_i w_i \log \pi_\phi(a_i | s_i)

    Args:
      log_prob: ``(..., B)``, the policy's log-density of the *data* actions (summed over
        action dims).
      weights: ``(..., B)``, from ``iql_advantage_weights`` (no gradient).
    Returns:
      ``(...)``.
    """
    _check_same_shape("log_prob", log_prob, "weights", weights)
    return -(weights.detach() * log_prob).mean(-1)


def iql_q_target(reward: torch.Tensor, done: torch.Tensor, next_v: torch.Tensor, gamma: float = 0.99) -> torch.Tensor:
    r"""IQL's Q target (eq. 6): :math:`y = r + \gamma (1 - d)\, V_\psi(s')`, no gradient.

    The bootstrap is the learnt state value, not a Q at a policy's action: IQL never queries Q
    outside the data's actions.

    Args:
      reward, done, next_v: ``(..., B)``; ``next_v`` is the value net at ``s'`` (the one just
        updated, in the original's order).
    Returns:
      ``(..., B)``, detached.

    Equivalence (tested): ``soft_td_target(r, d, next_v)``.
    """
    return soft_td_target(reward, done, next_v, gamma)


def cosine_lr(base_lr: float, step: int, total_steps: int) -> float:
    r"""The cosine-decayed learning rate of IQL's actor for its ``step``-th update (0-based).

    .. math:: \eta_t = \eta_0 \cdot \tfrac12 \big(1 + \cos(\pi \min(t, T) / T)\big)

    As ``optax.cosine_decay_schedule(-actor_lr, max_steps)`` in the original (whose count starts
    at 0, so the first update uses :math:`\eta_0`) and ``CosineAnnealingLR(opt, max_steps)``
    stepped after each update in CORL; it reaches 0 at :math:`t = T`.

    Args:
      base_lr: :math:`\eta_0`.
      step: :math:`t \ge 0`, updates already made.
      total_steps: :math:`T \ge 1`, the run's length.
    Returns:
      a float.
    """
    if total_steps < 1 or step < 0:
        raise ValueError(f"cosine_lr: need step >= 0 and total_steps >= 1, got {step} and {total_steps}")
    return base_lr * 0.5 * (1.0 + math.cos(math.pi * min(step, total_steps) / total_steps))


def trajectory_returns(reward: torch.Tensor, done: torch.Tensor, obs: torch.Tensor, next_obs: torch.Tensor,
                       atol: float = 1e-6) -> torch.Tensor:
    r"""Undiscounted returns of the trajectories of a transition set, split as the IQL authors do.

    Transition :math:`i` ends a trajectory when ``done[i]`` or when
    :math:`\|s'_i - s_{i+1}\| > 10^{-6}` (the next transition does not continue it: a dropped
    timeout of ``d4rl.qlearning_dataset``, or a stored ``next_observations``); the last transition
    always ends one, so a trailing incomplete piece counts as a trajectory. This is
    ``dataset_utils.split_into_trajectories`` of ikostrikov/implicit_q_learning with the
    ``dones_float`` of its ``D4RLDataset``.

    Args:
      reward, done: ``(N,)``, in dataset order.
      obs, next_obs: ``(N, obs_dim)``.
      atol: the distance above which ``next_obs[i]`` and ``obs[i + 1]`` differ.
    Returns:
      ``(E,)`` float64, one return per trajectory, in order.
    """
    _check_same_shape("reward", reward, "done", done)
    _check_same_shape("obs", obs, "next_obs", next_obs)
    if reward.ndim != 1 or obs.ndim != 2 or obs.shape[0] != reward.shape[0] or reward.shape[0] == 0:
        raise ValueError(f"trajectory_returns: need reward (N,) and obs (N, obs_dim) with N >= 1, "
                         f"got {tuple(reward.shape)} and {tuple(obs.shape)}")
    ends = done.to(torch.bool).clone()
    ends[:-1] |= torch.linalg.vector_norm((next_obs[:-1] - obs[1:]).double(), dim=-1) > atol
    ends[-1] = True
    csum = torch.cat([torch.zeros(1, dtype=torch.float64, device=reward.device), reward.double().cumsum(0)])
    stops = torch.nonzero(ends).squeeze(-1) + 1
    starts = torch.cat([stops.new_zeros(1), stops[:-1]])
    return csum[stops] - csum[starts]


def iql_reward_scale(returns: torch.Tensor, target: float = 1000.0) -> float:
    r"""The factor IQL multiplies locomotion rewards by: :math:`1000 / (\max_j R_j - \min_j R_j)`.

    ``normalize`` in the original's train_offline.py (and CORL's ``modify_reward``): rewards are
    divided by the spread of the dataset's trajectory returns and multiplied by 1000, so that every
    dataset's returns span 1000 whatever its task and quality.

    Args:
      returns: ``(E,)`` trajectory returns (``trajectory_returns``), at least two different.
      target: the spread after scaling, 1000.
    Returns:
      a float, to multiply every reward of the dataset by.
    """
    returns = torch.as_tensor(returns, dtype=torch.float64)
    if returns.ndim != 1 or returns.numel() < 2:
        raise ValueError(f"iql_reward_scale: need at least two trajectory returns, got shape {tuple(returns.shape)}")
    spread = float(returns.max() - returns.min())
    if not (math.isfinite(spread) and spread > 0):
        raise ValueError(f"iql_reward_scale: the returns' spread must be finite and > 0, got {spread}")
    return target / spread


# --------------------------------------------------------------------------- baselines: BCQ
#
# Batch-Constrained deep Q-learning (Fujimoto, Meger & Precup 2019, "Off-Policy Deep Reinforcement
# Learning without Exploration"), as the authors' code sfujim/BCQ (continuous_BCQ/BCQ.py) computes it.


def vae_kl(mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    r"""KL divergence of the VAE's posterior :math:`N(\mu, \sigma^2)` from :math:`N(0, I)`, averaged over
    batch *and* latent dims as sfujim/BCQ computes it.

    .. math:: D = -\frac{1}{2BL} \sum_{i,j} \big(1 + \log \sigma_{ij}^2 - \mu_{ij}^2 - \sigma_{ij}^2\big)

    Args:
      mean, log_std: ``(..., B, L)``, the encoder's outputs (log-std already clamped).
    Returns:
      ``(...)``.

    Differences: the true KL of a diagonal Gaussian sums over the ``L`` latent dims; the original's
    ``.mean()`` averages over them, so this is the KL divided by ``L`` (kept, as the 0.5 weight of
    ``vae_loss`` was tuned with it).
    """
    _check_same_shape("mean", mean, "log_std", log_std)
    _check_ndim("mean", mean, 2)
    return -0.5 * (1.0 + 2.0 * log_std - mean.pow(2) - torch.exp(2.0 * log_std)).mean((-2, -1))


def vae_loss(recon: torch.Tensor, action: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor,
             kl_weight: float = 0.5) -> torch.Tensor:
    r"""BCQ's generative-model loss: reconstruction MSE plus half the KL term.

    .. math:: L(\omega) = \frac{1}{BA}\sum_{i,j} (\tilde a_{ij} - a_{ij})^2 + 0.5\, D(\mu, \sigma)

    with :math:`\tilde a = ` decoder(s, z), :math:`z = \mu + \sigma \epsilon` (``ConditionalVAE``)
    and :math:`D` = ``vae_kl``, exactly ``recon_loss + 0.5 * KL_loss`` of sfujim/BCQ.

    Args:
      recon, action: ``(..., B, A)``.
      mean, log_std: ``(..., B, L)``.
      kl_weight: 0.5 as the original.
    Returns:
      ``(...)``.
    """
    _check_same_shape("action", action, "recon", recon)
    return (recon - action).pow(2).mean((-2, -1)) + kl_weight * vae_kl(mean, log_std)


def perturb_action(action: torch.Tensor, xi: torch.Tensor, phi: float = 0.05, max_action: float = 1.0) -> torch.Tensor:
    r"""BCQ's perturbation: :math:`a + \xi_\phi(s, a, \Phi)`, clipped to the action box.

    .. math:: \mathrm{clip}\big(a + \Phi\, a_{max}\, \xi,\ -a_{max},\ a_{max}\big), \qquad \xi \in [-1, 1]

    Args:
      action: ``(..., B, A)``, a sample of the generative model.
      xi: ``(..., B, A)``, the perturbation network's ``tanh`` output.
      phi: :math:`\Phi`, the largest perturbation as a fraction of ``max_action``; 0.05.
      max_action: :math:`a_{max}`.
    Returns:
      ``(..., B, A)``; gradient flows through ``xi`` (and ``action``) except where clipped.
    """
    _check_same_shape("action", action, "xi", xi)
    return (action + phi * max_action * xi).clamp(-max_action, max_action)


def bcq_target(reward: torch.Tensor, done: torch.Tensor, q1_next: torch.Tensor, q2_next: torch.Tensor,
               lam: Coefficient = 0.75, gamma: float = 0.99) -> torch.Tensor:
    r"""BCQ's target: soft clipped double Q, maximised over the sampled next actions, no gradient.

    .. math:: y = r + \gamma (1 - d) \max_{j \le n} \big[\lambda \min(Q'_1, Q'_2)(s', a_j)
              + (1 - \lambda) \max(Q'_1, Q'_2)(s', a_j)\big]

    where :math:`a_j = a'_j + \xi_{\phi'}(s', a'_j)`, :math:`a'_j \sim G_\omega(s')`, ``n``
    samples per next state (10 in the original).

    Args:
      reward, done: ``(..., B)``.
      q1_next, q2_next: ``(..., B, n)``, the target critic's heads at the ``n`` perturbed samples
        of each next state (the original's ``repeat_interleave(next_state, 10, 0)`` viewed as
        ``(B, 10)``).
      lam: :math:`\lambda`, 0.75; float or ``(...)``.
      gamma: discount.
    Returns:
      ``(..., B)``, detached.

    Equivalence (tested): with :math:`\lambda = 1` and ``n = 1`` this is ``td3_target``.
    """
    _check_same_shape("q1_next", q1_next, "q2_next", q2_next)
    if q1_next.shape[:-1] != reward.shape:
        raise ValueError(f"q1_next has shape {tuple(q1_next.shape)}, which does not fit reward of shape {tuple(reward.shape)}")
    lam = _per_agent(lam, 2)
    mixed = lam * torch.minimum(q1_next, q2_next) + (1.0 - lam) * torch.maximum(q1_next, q2_next)
    return soft_td_target(reward, done, mixed.max(-1).values, gamma)


def select_by_q(actions: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    r"""BCQ's action selection: of ``n`` candidate actions per state, the one of highest Q.

    .. math:: \pi(s) = \arg\max_{a_j} Q_1(s, a_j)

    Args:
      actions: ``(..., N, n, A)``, ``n`` candidates for each of ``N`` states.
      q: ``(..., N, n)``, their values (the original uses the first critic head). Ties go to the
        first candidate, as ``argmax``.
    Returns:
      ``(..., N, A)``.
    """
    if q.shape != actions.shape[:-1]:
        raise ValueError(f"q has shape {tuple(q.shape)}, expected {tuple(actions.shape[:-1])}")
    idx = q.argmax(-1, keepdim=True).unsqueeze(-1).expand(*q.shape[:-1], 1, actions.shape[-1])
    return actions.gather(-2, idx).squeeze(-2)
