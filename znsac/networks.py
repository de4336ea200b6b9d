"""Stacked networks: K independent agents' actors, critics (and the baselines' value nets and VAEs) as one batched computation.

Every network here holds the weights of ``K`` independent agents stacked along a leading
dimension, and maps inputs of shape ``(K, B, in)`` to outputs of shape ``(K, B, out)`` with one
``torch.baddbmm`` per layer. ``K = 1`` is the ordinary single agent. Agent ``k`` is initialised
from its own ``torch.Generator`` only, in the same order whatever ``K`` is, so that agent ``k`` of
a stack and a ``K = 1`` network built from the same seed hold identical weights, and (since every
loss is summed over agents and Adam is element-wise) train identically.

Layer initialisation follows ``torch.nn.Linear``'s default: weights and biases uniform in
``[-1/sqrt(fan_in), 1/sqrt(fan_in)]``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from znsac.equations import perturb_action, standard_normal_like

#: The Gaussian actor's log-std is clamped to this range (rlkit's SAC, which made D4RL's
#: behaviour policies, and most SAC implementations use [-20, 2]).
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0


def make_generators(seeds: Sequence[int], device: str | torch.device = "cpu") -> list[torch.Generator]:
    """One seeded ``torch.Generator`` per agent, on ``device``."""
    gens = []
    for seed in seeds:
        g = torch.Generator(device=device)
        g.manual_seed(int(seed))
        gens.append(g)
    return gens


class StackedLinear(nn.Module):
    """``K`` independent linear layers: ``y[k] = x[k] @ W[k] + b[k]``.

    Args:
      generators: one generator per stacked member, used only for the initialisation.
      in_features, out_features: layer sizes.

    Shapes: weight ``(K, in, out)``, bias ``(K, 1, out)``; input ``(K, B, in)``, output ``(K, B, out)``.
    """

    def __init__(self, generators: Sequence[torch.Generator], in_features: int, out_features: int):
        super().__init__()
        bound = 1.0 / math.sqrt(in_features)
        device = generators[0].device
        weights, biases = [], []
        for g in generators:
            weights.append((torch.rand(in_features, out_features, generator=g, device=device) * 2 - 1) * bound)
            biases.append((torch.rand(1, out_features, generator=g, device=device) * 2 - 1) * bound)
        self.weight = nn.Parameter(torch.stack(weights))
        self.bias = nn.Parameter(torch.stack(biases))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class StackedMLP(nn.Module):
    """ReLU MLP of ``StackedLinear`` layers (no activation after the last).

    The output is cast back to the parameters' dtype, so that under ``torch.autocast`` (bf16
    matmuls) everything after the network -- tanh, the Gaussian noise, log-probabilities and the
    losses -- is computed in fp32; without autocast the cast is a no-op.
    """

    def __init__(self, generators: Sequence[torch.Generator], sizes: Sequence[int]):
        super().__init__()
        self.layers = nn.ModuleList(
            StackedLinear(generators, n_in, n_out) for n_in, n_out in zip(sizes[:-1], sizes[1:])
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < last:
                # In place: the layer's fresh output is needed by nothing else (baddbmm's backward
                # keeps its inputs, not its output), and relu's backward reads only its result.
                # Same numbers as torch.relu, one (K, B, hidden) allocation and pass fewer per layer.
                x = x.relu_()
        return x.to(self.layers[-1].weight.dtype)


class DeterministicActor(nn.Module):
    """TD3-BC's actor: 2 x 256 ReLU, output ``max_action * tanh``.

    ``forward(obs (K, B, obs_dim)) -> action (K, B, act_dim)``.
    """

    def __init__(self, generators, obs_dim: int, act_dim: int, hidden: Sequence[int] = (256, 256),
                 max_action: float = 1.0):
        super().__init__()
        self.max_action = float(max_action)
        self.net = StackedMLP(generators, [obs_dim, *hidden, act_dim])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.max_action * torch.tanh(self.net(obs))


def tanh_gaussian_log_prob(pre_tanh: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """Log-density of ``a = tanh(u)``, ``u ~ N(mean, exp(log_std)^2)``, summed over action dims.

    log pi(a|s) = sum_j [ log N(u_j; mean_j, std_j) - log(1 - tanh(u_j)^2) ], with the
    numerically stable ``log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u))`` (SAC, Appendix C).

    Args:
      pre_tanh, mean, log_std: ``(..., A)``.
    Returns:
      ``(...)``: the log-probability of the squashed action (before any ``max_action`` scaling).
    """
    z = (pre_tanh - mean) * torch.exp(-log_std)
    gauss = -0.5 * z.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
    correction = 2.0 * (math.log(2.0) - pre_tanh - nn.functional.softplus(-2.0 * pre_tanh))
    return (gauss - correction).sum(-1)


class TanhGaussianActor(nn.Module):
    """SAC's actor: 2 x 256 ReLU trunk, mean and log-std heads, ``tanh`` squashing.

    The two heads are one output layer of ``2 * act_dim`` units, split in halves; log-std is
    clamped to ``[LOG_STD_MIN, LOG_STD_MAX]``.
    """

    def __init__(self, generators, obs_dim: int, act_dim: int, hidden: Sequence[int] = (256, 256),
                 max_action: float = 1.0):
        super().__init__()
        self.max_action = float(max_action)
        self.act_dim = act_dim
        self.net = StackedMLP(generators, [obs_dim, *hidden, 2 * act_dim])

    def distribution(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and clamped log-std of the pre-tanh Gaussian, each ``(K, B, A)``."""
        out = self.net(obs)
        mean, log_std = out[..., : self.act_dim], out[..., self.act_dim:]
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def forward(self, obs: torch.Tensor, generator=None, deterministic: bool = False):
        """Sample with the reparameterisation trick.

        Args:
          obs: ``(K, B, obs_dim)``.
          generator: a generator or one per agent (see ``standard_normal_like``).
          deterministic: act with ``tanh(mean)``; the log-probability is then that of the mean.
        Returns:
          ``(action (K, B, A), log_prob (K, B))``.
        """
        mean, log_std = self.distribution(obs)
        if deterministic:
            pre_tanh = mean
        else:
            pre_tanh = mean + torch.exp(log_std) * standard_normal_like(mean, generator)
        log_prob = tanh_gaussian_log_prob(pre_tanh, mean, log_std)
        return self.max_action * torch.tanh(pre_tanh), log_prob


class TwinCritic(nn.Module):
    """Two Q heads, 2 x 256 ReLU each, on ``concat(s, a)``, fused into one stack of ``2K`` MLPs.

    ``forward(obs (K, B, obs_dim), action (K, B, A)) -> q (K, 2, B)``: head ``h`` of agent ``k``
    is member ``2k + h`` of the stack. Agent ``k``'s two heads are initialised from its generator,
    head 1 first, layer by layer.
    """

    def __init__(self, generators, obs_dim: int, act_dim: int, hidden: Sequence[int] = (256, 256),
                 heads: int = 2):
        super().__init__()
        self.heads = heads
        members = [g for g in generators for _ in range(heads)]
        self.net = StackedMLP(members, [obs_dim + act_dim, *hidden, 1])

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        k, b, _ = obs.shape
        x = torch.cat([obs, action], dim=-1)
        x = x.unsqueeze(1).expand(k, self.heads, b, x.shape[-1]).reshape(k * self.heads, b, -1)
        return self.net(x).view(k, self.heads, b)


# --------------------------------------------------------------------------- baselines: IQL

#: IQL's Gaussian policy clamps its state-independent log-std to this range: the original's
#: ``log_std_min=-5.0`` (learner.py) and ``LOG_STD_MAX = 2.0`` (policy.py). CORL uses [-20, 2].
IQL_LOG_STD_MIN, IQL_LOG_STD_MAX = -5.0, 2.0


class ValueNet(nn.Module):
    """IQL's state-value net :math:`V_\\psi(s)`: 2 x 256 ReLU, one output.

    ``forward(obs (K, B, obs_dim)) -> v (K, B)``.
    """

    def __init__(self, generators, obs_dim: int, hidden: Sequence[int] = (256, 256)):
        super().__init__()
        self.net = StackedMLP(generators, [obs_dim, *hidden, 1])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs).squeeze(-1)


def gaussian_log_prob(x: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """Log-density of a diagonal Gaussian, summed over the last (action) dim.

    log N(x; mean, std) = sum_j [ -(x_j - mean_j)^2 / (2 std_j^2) - log std_j - log(2 pi) / 2 ].

    Args:
      x, mean: ``(..., A)``; log_std: broadcastable to them.
    Returns:
      ``(...)``.
    """
    z = (x - mean) * torch.exp(-log_std)
    return (-0.5 * z.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


class GaussianActor(nn.Module):
    """IQL's policy: a Gaussian with a ``tanh``-bounded mean and a state-independent log-std.

    Mean ``max_action * tanh(MLP(s))`` (2 x 256 ReLU), log-std one trainable vector per agent,
    initialised to 0 and clamped to ``[log_std_min, log_std_max]``; *no* tanh squashing of the
    samples (the original's ``NormalTanhPolicy(state_dependent_std=False,
    tanh_squash_distribution=False)``, which applies ``tanh`` to the means only; CORL's
    ``GaussianPolicy`` likewise). Its log-density is therefore defined at the data's actions,
    including those on the boundary of the action box.

    Shapes: log_std parameter ``(K, A)``.
    """

    def __init__(self, generators, obs_dim: int, act_dim: int, hidden: Sequence[int] = (256, 256),
                 max_action: float = 1.0, log_std_min: float = IQL_LOG_STD_MIN, log_std_max: float = IQL_LOG_STD_MAX):
        super().__init__()
        self.max_action = float(max_action)
        self.log_std_min, self.log_std_max = float(log_std_min), float(log_std_max)
        self.net = StackedMLP(generators, [obs_dim, *hidden, act_dim])
        self.log_std = nn.Parameter(torch.zeros(len(generators), act_dim, device=generators[0].device))

    def clamped_log_std(self) -> torch.Tensor:
        """The log-std parameter clamped to ``[log_std_min, log_std_max]``, ``(K, A)``."""
        return self.log_std.clamp(self.log_std_min, self.log_std_max)

    def distribution(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean ``(K, B, A)`` and clamped log-std ``(K, 1, A)``."""
        mean = self.max_action * torch.tanh(self.net(obs))
        return mean, self.clamped_log_std().unsqueeze(1)

    def log_prob(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``log pi(action | obs)``, ``(K, B)``."""
        mean, log_std = self.distribution(obs)
        return gaussian_log_prob(action, mean, log_std)

    def forward(self, obs: torch.Tensor, generator=None, deterministic: bool = False) -> torch.Tensor:
        """An action ``(K, B, A)``: the mean if ``deterministic``, else a sample from each
        agent's generator; clipped to ``[-max_action, max_action]`` as the original's
        ``sample_actions`` (``np.clip(actions, -1, 1)``)."""
        mean, log_std = self.distribution(obs)
        action = mean if deterministic else mean + torch.exp(log_std) * standard_normal_like(mean, generator)
        return action.clamp(-self.max_action, self.max_action)


# --------------------------------------------------------------------------- baselines: BCQ

#: BCQ's VAE clamps the encoder's log-std to this range, "for numerical stability" (sfujim/BCQ).
VAE_LOG_STD_MIN, VAE_LOG_STD_MAX = -4.0, 15.0
#: BCQ's VAE clips the prior's latent samples to this box when generating actions.
VAE_LATENT_CLIP = 0.5


class PerturbationActor(nn.Module):
    """BCQ's perturbation model :math:`\\xi_\\phi(s, a, \\Phi)`: 400-300 ReLU on ``concat(s, a)``.

    ``forward(obs (K, B, obs_dim), action (K, B, A)) -> perturb_action(action, tanh(MLP(s, a)),
    phi, max_action)``, the perturbed action (sfujim/BCQ's ``Actor``).
    """

    def __init__(self, generators, obs_dim: int, act_dim: int, hidden: Sequence[int] = (400, 300),
                 max_action: float = 1.0, phi: float = 0.05):
        super().__init__()
        self.max_action, self.phi = float(max_action), float(phi)
        self.net = StackedMLP(generators, [obs_dim + act_dim, *hidden, act_dim])

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        xi = torch.tanh(self.net(torch.cat([obs, action], dim=-1)))
        return perturb_action(action, xi, self.phi, self.max_action)


class ConditionalVAE(nn.Module):
    """BCQ's generative model :math:`G_\\omega(s)`: a VAE of the action conditioned on the state.

    Encoder 750-750 ReLU on ``concat(s, a)`` to the latent mean and log-std (one output layer of
    ``2 L`` units, split in halves; log-std clamped to ``[VAE_LOG_STD_MIN, VAE_LOG_STD_MAX]``);
    decoder 750-750 ReLU on ``concat(s, z)`` to ``max_action * tanh``. Latent size ``L`` is
    ``2 |A|`` in BCQ. Agent ``k``'s encoder is initialised before its decoder, from its generator.
    """

    def __init__(self, generators, obs_dim: int, act_dim: int, latent_dim: int,
                 hidden: Sequence[int] = (750, 750), max_action: float = 1.0):
        super().__init__()
        self.max_action, self.latent_dim = float(max_action), int(latent_dim)
        self.encoder = StackedMLP(generators, [obs_dim + act_dim, *hidden, 2 * latent_dim])
        self.decoder = StackedMLP(generators, [obs_dim + latent_dim, *hidden, act_dim])

    def encode(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior mean and clamped log-std, each ``(K, B, L)``."""
        out = self.encoder(torch.cat([obs, action], dim=-1))
        mean, log_std = out[..., : self.latent_dim], out[..., self.latent_dim:]
        return mean, log_std.clamp(VAE_LOG_STD_MIN, VAE_LOG_STD_MAX)

    def decode(self, obs: torch.Tensor, z: torch.Tensor | None = None, generator=None) -> torch.Tensor:
        """Actions ``(K, B, A)`` for latents ``z (K, B, L)``; without ``z``, latents drawn from
        :math:`N(0, I)` (each agent's generator) and clipped to ``[-0.5, 0.5]``, as the original."""
        if z is None:
            shape = torch.empty(*obs.shape[:-1], self.latent_dim, dtype=self.decoder.layers[-1].weight.dtype,
                                device=obs.device)
            z = standard_normal_like(shape, generator).clamp(-VAE_LATENT_CLIP, VAE_LATENT_CLIP)
        return self.max_action * torch.tanh(self.decoder(torch.cat([obs, z.to(obs.dtype)], dim=-1)))

    def forward(self, obs: torch.Tensor, action: torch.Tensor, generator=None):
        """Reconstruct with the reparameterisation trick, :math:`z = \\mu + \\sigma \\epsilon`.

        Returns:
          ``(recon (K, B, A), mean (K, B, L), log_std (K, B, L))``.
        """
        mean, log_std = self.encode(obs, action)
        z = mean + torch.exp(log_std) * standard_normal_like(mean, generator)
        return self.decode(obs, z), mean, log_std
