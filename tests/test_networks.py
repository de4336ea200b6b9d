"""Tests of znsac.networks: stacked layers, per-agent initialisation, the tanh-Gaussian actor, twin critics."""

import math

import pytest
import torch
from torch import distributions as D

from znsac.networks import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    DeterministicActor,
    StackedLinear,
    StackedMLP,
    TanhGaussianActor,
    TwinCritic,
    make_generators,
    tanh_gaussian_log_prob,
)

torch.set_num_threads(1)

OBS, ACT, HID = 5, 3, (16, 16)


def _all_params_equal(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    return all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters(), strict=True))


class TestStackedLinear:
    def test_equals_k_separate_linear_maps(self):
        layer = StackedLinear(make_generators([0, 1, 2]), 4, 6)
        x = torch.randn(3, 7, 4, generator=torch.Generator().manual_seed(9))
        y = layer(x)
        assert y.shape == (3, 7, 6)
        for k in range(3):
            # nn.functional.linear takes the weight as (out, in): ours is stored (in, out).
            expected = torch.nn.functional.linear(x[k], layer.weight[k].T, layer.bias[k, 0])
            torch.testing.assert_close(y[k], expected, rtol=1e-6, atol=1e-6)

    def test_init_within_nn_linear_bounds(self):
        fan_in = 64
        layer = StackedLinear(make_generators([0, 1]), fan_in, 128)
        bound = 1.0 / math.sqrt(fan_in)
        for p in (layer.weight, layer.bias):
            assert p.abs().max() <= bound
            assert p.abs().max() > 0.95 * bound  # uniform over the whole range, not a narrower one
            assert abs(p.mean().item()) < 0.1 * bound
        assert layer.weight.shape == (2, fan_in, 128) and layer.bias.shape == (2, 1, 128)

    def test_agents_of_a_stack_differ(self):
        layer = StackedLinear(make_generators([0, 1]), 4, 4)
        assert not torch.equal(layer.weight[0], layer.weight[1])

    def test_mlp_output_is_fp32_under_bf16_autocast(self):
        mlp = StackedMLP(make_generators([0]), [4, 8, 2])
        x = torch.randn(1, 3, 4)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            y = mlp(x)
            assert mlp.layers[0](x).dtype == torch.bfloat16  # the matmuls do run in bf16
        assert y.dtype == torch.float32


@pytest.mark.parametrize("build", [
    lambda g: DeterministicActor(g, OBS, ACT, HID),
    lambda g: TanhGaussianActor(g, OBS, ACT, HID),
    lambda g: TwinCritic(g, OBS, ACT, HID),
], ids=["deterministic_actor", "tanh_gaussian_actor", "twin_critic"])
def test_agent_k_of_a_stack_is_the_single_agent_with_its_seed(build):
    seeds = [3, 11, 5]
    stack = build(make_generators(seeds))
    for k, seed in enumerate(seeds):
        single = build(make_generators([seed]))
        members = slice(k, k + 1) if not isinstance(stack, TwinCritic) else slice(2 * k, 2 * k + 2)
        for p_stack, p_single in zip(stack.parameters(), single.parameters(), strict=True):
            assert torch.equal(p_stack[members], p_single)


def test_networks_built_in_sequence_match_across_stack_sizes():
    """Actor then critic from the same generators (as the agents build them)."""
    seeds = [0, 1, 2]
    gens = make_generators(seeds)
    actor, critic = TanhGaussianActor(gens, OBS, ACT, HID), TwinCritic(gens, OBS, ACT, HID)
    g1 = make_generators([seeds[2]])
    actor1, critic1 = TanhGaussianActor(g1, OBS, ACT, HID), TwinCritic(g1, OBS, ACT, HID)
    assert all(torch.equal(p[2:3], q) for p, q in zip(actor.parameters(), actor1.parameters()))
    assert all(torch.equal(p[4:6], q) for p, q in zip(critic.parameters(), critic1.parameters()))
    # ... and the generators are left in the same state, so later noise matches too.
    assert torch.equal(torch.randn(4, generator=gens[2]), torch.randn(4, generator=g1[0]))


class TestTanhGaussian:
    def test_log_prob_equals_torch_distributions(self):
        # Literal values, including a large |u| where the naive log(1 - tanh^2) loses precision.
        u = torch.tensor([[0.3, -1.2, 2.0], [-0.05, 0.9, -4.0]], dtype=torch.float64)
        mean = torch.tensor([[0.1, -1.0, 1.5], [0.0, 0.5, -3.0]], dtype=torch.float64)
        log_std = torch.tensor([[-0.5, 0.2, 0.0], [-1.0, -0.3, 0.4]], dtype=torch.float64)
        tanh = D.TanhTransform(cache_size=1)
        a = tanh(u)
        dist = D.TransformedDistribution(D.Normal(mean, log_std.exp()), [tanh])
        expected = dist.log_prob(a).sum(-1)
        torch.testing.assert_close(tanh_gaussian_log_prob(u, mean, log_std), expected, rtol=1e-10, atol=1e-10)

    def test_log_prob_literal(self):
        # One dim, u = mean = 0, std = 1: log N(0; 0, 1) - log(1 - tanh(0)^2) = -0.5 log(2 pi).
        zero = torch.zeros(1, 1)
        torch.testing.assert_close(tanh_gaussian_log_prob(zero, zero, zero), torch.tensor([-0.5 * math.log(2 * math.pi)]))

    def test_deterministic_action_is_max_action_tanh_mean(self):
        actor = TanhGaussianActor(make_generators([0, 1]), OBS, ACT, HID, max_action=2.0)
        obs = torch.randn(2, 6, OBS)
        action, log_prob = actor(obs, deterministic=True)
        mean, log_std = actor.distribution(obs)
        torch.testing.assert_close(action, 2.0 * torch.tanh(mean))
        torch.testing.assert_close(log_prob, tanh_gaussian_log_prob(mean, mean, log_std))

    def test_sample_reparameterised_with_per_agent_generators(self):
        actor = TanhGaussianActor(make_generators([0, 1]), OBS, ACT, HID)
        obs = torch.randn(2, 6, OBS)
        action, log_prob = actor(obs, generator=make_generators([7, 8]))
        mean, log_std = actor.distribution(obs)
        gens = make_generators([7, 8])
        noise = torch.stack([torch.randn(6, ACT, generator=g) for g in gens])
        u = mean + log_std.exp() * noise
        torch.testing.assert_close(action, torch.tanh(u))
        torch.testing.assert_close(log_prob, tanh_gaussian_log_prob(u, mean, log_std))
        action.sum().backward()
        assert all(p.grad is not None for p in actor.parameters())

    def test_log_std_clamped(self):
        actor = TanhGaussianActor(make_generators([0]), OBS, ACT, HID)
        last = actor.net.layers[-1]
        with torch.no_grad():
            last.weight.zero_()
            last.bias[..., ACT:] = 100.0
        _, log_std = actor.distribution(torch.randn(1, 4, OBS))
        assert torch.all(log_std == LOG_STD_MAX)
        with torch.no_grad():
            last.bias[..., ACT:] = -100.0
        _, log_std = actor.distribution(torch.randn(1, 4, OBS))
        assert torch.all(log_std == LOG_STD_MIN)


class TestTwinCritic:
    def test_shape(self):
        critic = TwinCritic(make_generators([0, 1, 2]), OBS, ACT, HID)
        q = critic(torch.randn(3, 10, OBS), torch.randn(3, 10, ACT))
        assert q.shape == (3, 2, 10)

    def test_heads_have_different_weights(self):
        critic = TwinCritic(make_generators([0]), OBS, ACT, HID)
        for p in critic.parameters():
            assert not torch.equal(p[0], p[1])
        q = critic(torch.randn(1, 10, OBS), torch.randn(1, 10, ACT))
        assert not torch.allclose(q[:, 0], q[:, 1])

    def test_heads_are_independent(self):
        critic = TwinCritic(make_generators([0, 1]), OBS, ACT, HID)
        obs, action = torch.randn(2, 10, OBS), torch.randn(2, 10, ACT)
        before = critic(obs, action)
        with torch.no_grad():
            for p in critic.parameters():
                p[3] += 1.0  # agent 1, head 2
        after = critic(obs, action)
        assert torch.equal(after[0], before[0])
        assert torch.equal(after[1, 0], before[1, 0])
        assert not torch.allclose(after[1, 1], before[1, 1])

    def test_each_head_equals_a_plain_mlp_on_concat(self):
        critic = TwinCritic(make_generators([4]), OBS, ACT, HID)
        obs, action = torch.randn(1, 10, OBS), torch.randn(1, 10, ACT)
        q = critic(obs, action)
        for h in range(2):
            x = torch.cat([obs[0], action[0]], -1)
            layers = critic.net.layers
            for i, layer in enumerate(layers):
                x = x @ layer.weight[h] + layer.bias[h]
                if i < len(layers) - 1:
                    x = x.clamp_min(0)
            torch.testing.assert_close(q[0, h], x[:, 0])
