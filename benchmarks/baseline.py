"""The benchmark's baseline: plain single-agent eager PyTorch TD3-BC, SAC-BC and ZNSAC-BC steps, written the usual way.

What "the usual way" means here (the issue's words, and the shape of sfujim/TD3_BC and CORL):
separate actor and critic ``nn.Module`` s of ``nn.Linear`` layers, the twin critic as two
separate stacks of layers in one module (``Q1``, ``Q2``); one ``torch.optim.Adam`` each with
torch's default implementation; the actor's loss backpropagates into the critic too (its
gradients are zeroed by the next critic step, as in the original); soft updates by a Python loop
over parameters; the mini-batch indexed from tensors with ``torch.randint``. Nothing calls
``.item()`` (the original TD3-BC does not either): the losses are returned as tensors.

The updates are the same arithmetic as ``znsac.agents`` (same losses, same order, same targets)
so that the benchmark compares the same work done two ways; it is not imported by the package
and is not used for training. The FLOP count of one step (``step_matmuls``) is shared with the
stacked agents: the matmuls are the same.
"""

from __future__ import annotations

import copy
import math

import torch
import torch.nn.functional as F
from torch import nn

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0


class Actor(nn.Module):
    """TD3-BC's actor (sfujim/TD3_BC): 2 x 256 ReLU, ``max_action * tanh``."""

    def __init__(self, obs_dim, act_dim, max_action=1.0, hidden=256):
        super().__init__()
        self.l1, self.l2, self.l3 = nn.Linear(obs_dim, hidden), nn.Linear(hidden, hidden), nn.Linear(hidden, act_dim)
        self.max_action = max_action

    def forward(self, state):
        a = F.relu(self.l1(state))
        a = F.relu(self.l2(a))
        return self.max_action * torch.tanh(self.l3(a))


class GaussianActor(nn.Module):
    """SAC's actor (CORL's ``TanhGaussianPolicy``): 2 x 256 ReLU trunk, mean and log-std heads."""

    def __init__(self, obs_dim, act_dim, max_action=1.0, hidden=256):
        super().__init__()
        self.trunk = nn.Sequential(nn.Linear(obs_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
        self.mu = nn.Linear(hidden, act_dim)
        self.log_std = nn.Linear(hidden, act_dim)
        self.max_action = max_action

    def forward(self, state, generator=None):
        h = self.trunk(state)
        mean, log_std = self.mu(h), self.log_std(h).clamp(LOG_STD_MIN, LOG_STD_MAX)
        std = log_std.exp()
        u = mean + std * torch.randn(mean.shape, generator=generator, device=mean.device)
        log_prob = (-0.5 * ((u - mean) / std).pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        log_prob = log_prob - (2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))).sum(-1)
        return self.max_action * torch.tanh(u), log_prob


class Critic(nn.Module):
    """Twin Q (sfujim/TD3_BC's ``Critic``): two 2 x 256 ReLU stacks on ``concat(s, a)``."""

    def __init__(self, obs_dim, act_dim, hidden=256):
        super().__init__()
        self.l1, self.l2, self.l3 = nn.Linear(obs_dim + act_dim, hidden), nn.Linear(hidden, hidden), nn.Linear(hidden, 1)
        self.l4, self.l5, self.l6 = nn.Linear(obs_dim + act_dim, hidden), nn.Linear(hidden, hidden), nn.Linear(hidden, 1)

    def forward(self, state, action):
        sa = torch.cat([state, action], 1)
        q1 = self.l3(F.relu(self.l2(F.relu(self.l1(sa)))))
        q2 = self.l6(F.relu(self.l5(F.relu(self.l4(sa)))))
        return q1, q2

    def Q1(self, state, action):
        sa = torch.cat([state, action], 1)
        return self.l3(F.relu(self.l2(F.relu(self.l1(sa)))))


def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """The usual per-parameter loop (sfujim/TD3_BC)."""
    for param, target_param in zip(source.parameters(), target.parameters()):
        target_param.data.copy_(tau * param.data + (1 - tau) * target_param.data)


class _Base:
    def __init__(self, data, seed: int, batch_size: int):
        self.data = data  # (obs, action, reward, next_obs, done), each (N, ...) tensors
        self.batch_size = batch_size
        self.n = data[0].shape[0]
        self.g = torch.Generator(device=data[0].device).manual_seed(seed)
        self.total_it = 0

    def sample(self):
        idx = torch.randint(0, self.n, (self.batch_size,), generator=self.g, device=self.data[0].device)
        obs, action, reward, next_obs, done = (x[idx] for x in self.data)
        return obs, action, reward.unsqueeze(1), next_obs, done.unsqueeze(1)


class EagerTD3BC(_Base):
    """sfujim/TD3_BC's ``train()``, one iteration per ``step()`` (sampling included)."""

    def __init__(self, data, obs_dim, act_dim, seed=0, batch_size=256, device="cpu", max_action=1.0,
                 discount=0.99, tau=0.005, policy_noise=0.2, noise_clip=0.5, policy_freq=2, alpha=2.5):
        super().__init__(data, seed, batch_size)
        torch.manual_seed(seed)
        self.actor = Actor(obs_dim, act_dim, max_action).to(device)
        self.actor_target = copy.deepcopy(self.actor)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=3e-4)
        self.critic = Critic(obs_dim, act_dim).to(device)
        self.critic_target = copy.deepcopy(self.critic)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=3e-4)
        self.max_action, self.discount, self.tau = max_action, discount, tau
        self.policy_noise, self.noise_clip, self.policy_freq, self.alpha = policy_noise, noise_clip, policy_freq, alpha

    def step(self):
        self.total_it += 1
        state, action, reward, next_state, done = self.sample()
        with torch.no_grad():
            noise = (torch.randn(action.shape, generator=self.g, device=action.device) * self.policy_noise
                     ).clamp(-self.noise_clip, self.noise_clip)
            next_action = (self.actor_target(next_state) + noise).clamp(-self.max_action, self.max_action)
            target_q1, target_q2 = self.critic_target(next_state, next_action)
            target_q = reward + (1 - done) * self.discount * torch.min(target_q1, target_q2)
        current_q1, current_q2 = self.critic(state, action)
        critic_loss = F.mse_loss(current_q1, target_q) + F.mse_loss(current_q2, target_q)
        self.critic_optimizer.zero_grad()
        critic_loss.backward()
        self.critic_optimizer.step()
        out = {"critic_loss": critic_loss.detach()}
        if self.total_it % self.policy_freq == 0:
            pi = self.actor(state)
            q = self.critic.Q1(state, pi)
            lmbda = self.alpha / q.abs().mean().detach()
            actor_loss = -lmbda * q.mean() + F.mse_loss(pi, action)
            self.actor_optimizer.zero_grad()
            actor_loss.backward()
            self.actor_optimizer.step()
            soft_update(self.critic_target, self.critic, self.tau)
            soft_update(self.actor_target, self.actor, self.tau)
            out["actor_loss"] = actor_loss.detach()
        return out


class EagerSACBC(_Base):
    """SAC-BC (``zscore=False``, eqs 5-7) or ZNSAC-BC (``zscore=True``, eqs 8-9), written the usual way:
    target actor and target critic for the soft TD target, actor step on
    :math:`Q^\\alpha = \\min(Q_1, Q_2) - \\alpha \\log\\pi` at a reparameterised sample, temperature step,
    then both targets."""

    def __init__(self, data, obs_dim, act_dim, seed=0, batch_size=256, device="cpu", max_action=1.0,
                 discount=0.99, tau=0.005, rho=2.5, zscore=False, eps=1e-6):
        super().__init__(data, seed, batch_size)
        torch.manual_seed(seed)
        self.actor = GaussianActor(obs_dim, act_dim, max_action).to(device)
        self.actor_target = copy.deepcopy(self.actor)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=3e-4)
        self.critic = Critic(obs_dim, act_dim).to(device)
        self.critic_target = copy.deepcopy(self.critic)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=3e-4)
        self.log_alpha = torch.zeros(1, device=device, requires_grad=True)
        self.alpha_optimizer = torch.optim.Adam([self.log_alpha], lr=3e-4)
        self.target_entropy = -float(act_dim)
        self.discount, self.tau, self.rho, self.zscore, self.eps = discount, tau, rho, zscore, eps

    def step(self):
        self.total_it += 1
        state, action, reward, next_state, done = self.sample()
        alpha = self.log_alpha.detach().exp()
        with torch.no_grad():
            next_action, next_log_prob = self.actor_target(next_state, self.g)
            tq1, tq2 = self.critic_target(next_state, next_action)
            next_v = torch.min(tq1, tq2) - alpha * next_log_prob.unsqueeze(1)
            target_q = reward + (1 - done) * self.discount * next_v
        q1, q2 = self.critic(state, action)
        critic_loss = 0.5 * (F.mse_loss(q1, target_q) + F.mse_loss(q2, target_q))
        self.critic_optimizer.zero_grad()
        critic_loss.backward()
        self.critic_optimizer.step()

        pi, log_prob = self.actor(state, self.g)
        q1_pi, q2_pi = self.critic(state, pi)
        q_alpha = torch.min(q1_pi, q2_pi).squeeze(1) - alpha * log_prob
        if self.zscore:
            z = (q_alpha - q_alpha.detach().mean()) / (q_alpha.std(correction=0) + self.eps)
            actor_loss = -self.rho * z.mean() + F.mse_loss(pi, action)
        else:
            lmbda = self.rho / q_alpha.abs().mean().detach()
            actor_loss = -lmbda * q_alpha.mean() + F.mse_loss(pi, action)
        self.actor_optimizer.zero_grad()
        actor_loss.backward()
        self.actor_optimizer.step()

        alpha_loss = -(self.log_alpha * (log_prob.detach() + self.target_entropy)).mean()
        self.alpha_optimizer.zero_grad()
        alpha_loss.backward()
        self.alpha_optimizer.step()

        soft_update(self.critic_target, self.critic, self.tau)
        soft_update(self.actor_target, self.actor, self.tau)
        return {"critic_loss": critic_loss.detach(), "actor_loss": actor_loss.detach()}


def make_baseline(algo: str, data, obs_dim: int, act_dim: int, seed: int = 0, device="cpu"):
    """The eager single-agent baseline of ``algo`` (``td3_bc``, ``sac_bc`` or ``znsac_bc``)."""
    if algo == "td3_bc":
        return EagerTD3BC(data, obs_dim, act_dim, seed, device=device)
    if algo in ("sac_bc", "znsac_bc"):
        return EagerSACBC(data, obs_dim, act_dim, seed, device=device, zscore=algo == "znsac_bc")
    raise ValueError(f"no baseline for {algo!r}")


# --------------------------------------------------------------------------- FLOPs from the layer shapes


def step_matmuls(algo: str, obs_dim: int, act_dim: int, batch: int = 256, hidden: int = 256,
                 policy_freq: int | None = None, eager: bool = False) -> list[tuple[int, int, int, int, float]]:
    """The matmuls of one gradient step of one agent, from the layer shapes.

    Returns ``(members, m, k, n, count)`` tuples: ``members`` independent ``(m x k) @ (k x n)``
    products (2 for the twin critic's heads), done ``count`` times per step on average (``1 /
    policy_freq`` for the actor step's). A layer ``in -> out`` on ``rows`` inputs costs a forward
    ``(rows x in) @ (in x out)``, where its weight takes a gradient ``(in x rows) @ (rows x out)``, and
    where its input does ``(rows x out) @ (out x in)``; FLOPs ``2 m k n`` each.

    Counted as the stacked agents do the work: the critic step's first layer takes no input gradient
    (its input is data); the actor step's frozen critic takes input gradients only, down to the
    action, and TD3-BC's runs Q1 only. The eager baseline does more: with ``eager=True`` the list
    includes the critic's weight gradients that its actor step forms (and the next critic step zeroes).
    """
    o, a, h, b = obs_dim, act_dim, hidden, batch
    sac = algo in ("sac_bc", "znsac_bc", "sac")
    actor_layers = [(o, h), (h, h), (h, 2 * a if sac else a)]
    critic_layers = [(o + a, h), (h, h), (h, 1)]
    out: list[tuple[int, int, int, int, float]] = []

    def net(layers, members, *, wgrad: bool, igrad: bool, first_igrad: bool = False, count: float = 1.0):
        for i, (n_in, n_out) in enumerate(layers):
            out.append((members, b, n_in, n_out, count))
            if wgrad:
                out.append((members, n_in, b, n_out, count))
            if igrad and (i > 0 or first_igrad):
                out.append((members, b, n_out, n_in, count))

    # critic step: target actor and target critic forward; critic forward, weight grads, input grads
    # of the layers above the first.
    net(actor_layers, 1, wgrad=False, igrad=False)
    net(critic_layers, 2, wgrad=False, igrad=False)
    net(critic_layers, 2, wgrad=True, igrad=True)
    # actor step (every policy_freq steps): actor forward, weight grads, input grads above its first
    # layer; the frozen critic forward and input grads of every layer, down to the action.
    freq = policy_freq if policy_freq is not None else (2 if algo == "td3_bc" else 1)
    heads = 1 if algo == "td3_bc" else 2
    net(actor_layers, 1, wgrad=True, igrad=True, count=1.0 / freq)
    net(critic_layers, heads, wgrad=eager, igrad=True, first_igrad=True, count=1.0 / freq)
    return out


def step_flops(algo: str, obs_dim: int, act_dim: int, batch: int = 256, hidden: int = 256,
               eager: bool = False) -> float:
    """Matmul FLOPs of one gradient step of one agent (``step_matmuls``)."""
    return sum(2.0 * members * m * k * n * count
               for members, m, k, n, count in step_matmuls(algo, obs_dim, act_dim, batch, hidden, eager=eager))
