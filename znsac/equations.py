r"""The paper's equations (2)-(14), one pure function each, on torch tensors.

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
