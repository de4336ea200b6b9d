"""Tests of the baselines IQL and BCQ: their equations (hand-worked values in the comments), their
networks, what each update moves and in which order, stacking, exact resume, and short runs."""

import copy
import io
import math

import pytest
import torch
from torch import distributions as D

from znsac import equations as E
from znsac.agents import (
    BCQ_METRICS,
    IQL_METRICS,
    BCQAgent,
    Batch,
    IQLAgent,
    make_agent,
    merge_states,
    split_state,
)
from znsac.config import _AUTO_VALUES, ALGOS, BASELINE_SOURCES, Config, config_fields
from znsac.errors import ConfigError
from znsac.networks import ConditionalVAE, GaussianActor, PerturbationActor, ValueNet, make_generators

torch.set_num_threads(1)

from agent_batches import ACT, OBS, agent_batch, random_batch  # noqa: E402
BASELINES = ("iql", "bcq")
SMALL_NETS = {"iql": dict(hidden=32), "bcq": dict(bcq_hidden1=32, bcq_hidden2=24, vae_hidden=32)}


def t(x):
    return torch.tensor(x, dtype=torch.float64)


def small(algo: str, **kw) -> Config:
    return Config(algo=algo, **{**SMALL_NETS[algo], **kw})


MODULES = {"iql": ("actor", "critic", "value", "critic_target"),
           "bcq": ("actor", "critic", "vae", "actor_target", "critic_target")}


def params(agent) -> dict[str, list[torch.Tensor]]:
    return {name: [p.detach().clone() for p in getattr(agent, name).parameters()] for name in MODULES[agent.config.algo]}


def same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


# =========================================================================== equations: IQL


class TestExpectileLoss:
    def test_both_sides(self):
        # u = (2, -1), tau 0.7: weights 0.7 (u > 0) and 0.3 (u < 0); (0.7 * 4 + 0.3 * 1) / 2 = 1.55
        torch.testing.assert_close(E.expectile_loss(t([2.0, -1.0]), 0.7), t(1.55))
        # tau 0.9: (0.9 * 4 + 0.1 * 1) / 2 = 1.85
        torch.testing.assert_close(E.expectile_loss(t([2.0, -1.0]), 0.9), t(1.85))

    def test_half_is_half_mse(self):
        u = t([0.3, -1.2, 2.0])
        torch.testing.assert_close(E.expectile_loss(u, 0.5), 0.5 * u.pow(2).mean())

    def test_per_agent(self):
        # agent 0: u = 1 -> 0.9; agent 1: u = -1 -> 0.1 (same tau); tau per agent: 0.2 * 1, 0.4 * 1
        u = t([[1.0], [-1.0]])
        torch.testing.assert_close(E.expectile_loss(u, 0.9), t([0.9, 0.1]))
        torch.testing.assert_close(E.expectile_loss(t([[1.0], [1.0]]), t([0.2, 0.4])), t([0.2, 0.4]))

    def test_gradient(self):
        # dL/du_i = 2 w_i u_i / B: (2 * 0.7 * 2 / 2, 2 * 0.3 * -1 / 2) = (1.4, -0.3)
        u = t([2.0, -1.0]).requires_grad_()
        E.expectile_loss(u, 0.7).backward()
        torch.testing.assert_close(u.grad, t([1.4, -0.3]))

    def test_minimiser_is_the_expectile(self):
        # data q = (0, 1), tau 0.7: d/dv [0.3 v^2 + 0.7 (1 - v)^2] / 2 = 0 at v = 0.7 (the mean is 0.5)
        v = t(0.7).requires_grad_()
        E.expectile_loss(t([0.0, 1.0]) - v, 0.7).backward()
        torch.testing.assert_close(v.grad, t(0.0))

    def test_needs_a_batch_dim(self):
        with pytest.raises(ValueError, match="diff"):
            E.expectile_loss(t(1.0))


class TestIqlAdvantageWeights:
    def test_values_and_clip(self):
        # beta 3: exp(0) = 1, exp(3 * ln(2) / 3) = 2, exp(6) = 403.4 -> clipped to 100
        w = E.iql_advantage_weights(t([0.0, math.log(2.0) / 3, 2.0]), beta=3.0, max_weight=100.0)
        torch.testing.assert_close(w, t([1.0, 2.0, 100.0]))

    def test_other_clip_and_overflow(self):
        # exp(3) = 20.09 -> 10; exp(3e4) overflows to inf -> clipped to 100
        torch.testing.assert_close(E.iql_advantage_weights(t([1.0]), 3.0, max_weight=10.0), t([10.0]))
        torch.testing.assert_close(E.iql_advantage_weights(t([1e4]), 3.0), t([100.0]))

    def test_beta_zero_is_behavioural_cloning(self):
        torch.testing.assert_close(E.iql_advantage_weights(t([-5.0, 0.0, 5.0]), beta=0.0), torch.ones(3, dtype=torch.float64))

    def test_per_agent_beta(self):
        # exp(1 * ln 2) = 2, exp(2 * ln 2) = 4
        adv = t([[math.log(2.0)], [math.log(2.0)]])
        torch.testing.assert_close(E.iql_advantage_weights(adv, beta=t([1.0, 2.0])), t([[2.0], [4.0]]))

    def test_no_gradient(self):
        assert not E.iql_advantage_weights(t([0.5]).requires_grad_()).requires_grad


class TestAwrActorLoss:
    def test_value_and_gradient(self):
        # -(1 * -1 + 3 * -2) / 2 = 3.5; d/d log_prob = -w / B = (-0.5, -1.5)
        log_prob, w = t([-1.0, -2.0]).requires_grad_(), t([1.0, 3.0]).requires_grad_()
        loss = E.awr_actor_loss(log_prob, w)
        torch.testing.assert_close(loss, t(3.5))
        loss.backward()
        torch.testing.assert_close(log_prob.grad, t([-0.5, -1.5]))
        assert w.grad is None  # the weights carry no gradient

    def test_unit_weights_are_negative_log_likelihood(self):
        lp = t([[-0.2, -0.4], [-1.0, -3.0]])
        torch.testing.assert_close(E.awr_actor_loss(lp, torch.ones_like(lp)), t([0.3, 2.0]))

    def test_shapes(self):
        with pytest.raises(ValueError, match="weights"):
            E.awr_actor_loss(t([1.0, 2.0]), t([1.0]))


class TestIqlQTarget:
    def test_values(self):
        # 1 + 0.9 * 10 = 10; done: 2 + 0 = 2
        y = E.iql_q_target(t([1.0, 2.0]), t([0.0, 1.0]), t([10.0, 10.0]).requires_grad_(), gamma=0.9)
        torch.testing.assert_close(y, t([10.0, 2.0]))
        assert not y.requires_grad

    def test_equals_soft_td_target(self):
        r, d, v = t([0.5, -1.0, 2.0]), t([0.0, 0.0, 1.0]), t([3.0, -2.0, 7.0])
        torch.testing.assert_close(E.iql_q_target(r, d, v), E.soft_td_target(r, d, v))


class TestCosineLr:
    def test_values(self):
        # 0.5 (1 + cos(pi t / 4)): t = 0 -> 1, 1 -> 0.853553, 2 -> 0.5, 3 -> 0.146447, 4 -> 0, 10 -> 0
        got = [E.cosine_lr(1.0, s, 4) for s in (0, 1, 2, 3, 4, 10)]
        assert got == pytest.approx([1.0, 0.8535533905932737, 0.5, 0.14644660940672627, 0.0, 0.0], abs=1e-15)
        assert E.cosine_lr(3e-4, 0, 10**6) == 3e-4

    def test_errors(self):
        with pytest.raises(ValueError, match="total_steps"):
            E.cosine_lr(1.0, 0, 0)
        with pytest.raises(ValueError, match="step"):
            E.cosine_lr(1.0, -1, 5)


class TestTrajectoryReturns:
    def test_split_at_terminals_discontinuities_and_end(self):
        # rows 0-1: s'_0 = s_1 (continues), row 1 terminal -> trajectory (1 + 2) = 3;
        # row 2: s'_2 != s_3 (a dropped timeout) -> trajectory 4; rows 3-4 continue, the last row
        # always ends one (the trailing piece counts) -> 8 + 16 = 24.
        obs = t([[0.0], [1.0], [10.0], [20.0], [21.0]])
        next_obs = t([[1.0], [2.0], [11.0], [21.0], [22.0]])
        r, d = t([1.0, 2.0, 4.0, 8.0, 16.0]), t([0.0, 1.0, 0.0, 0.0, 0.0])
        torch.testing.assert_close(E.trajectory_returns(r, d, obs, next_obs), t([3.0, 4.0, 24.0]))

    def test_one_trajectory(self):
        obs = t([[0.0], [1.0]])
        torch.testing.assert_close(E.trajectory_returns(t([1.0, 2.0]), t([0.0, 0.0]), obs, obs + 1), t([3.0]))

    def test_shapes(self):
        with pytest.raises(ValueError, match="trajectory_returns"):
            E.trajectory_returns(t([1.0]), t([0.0]), t([[0.0], [1.0]]), t([[0.0], [1.0]]))


class TestIqlRewardScale:
    def test_value(self):
        # 1000 / (600 - 100) = 2
        assert E.iql_reward_scale(t([100.0, 600.0, 300.0])) == 2.0

    def test_scaled_returns_span_1000(self):
        returns = t([-3.5, 12.0, 801.25, 40.0])
        scaled = returns * E.iql_reward_scale(returns)
        assert float(scaled.max() - scaled.min()) == pytest.approx(1000.0)

    def test_errors(self):
        with pytest.raises(ValueError, match="two"):
            E.iql_reward_scale(t([5.0]))
        with pytest.raises(ValueError, match="spread"):
            E.iql_reward_scale(t([5.0, 5.0]))


# =========================================================================== equations: BCQ


class TestVaeKl:
    def test_standard_normal_is_zero(self):
        torch.testing.assert_close(E.vae_kl(torch.zeros(3, 2, dtype=torch.float64), torch.zeros(3, 2, dtype=torch.float64)),
                                   t(0.0))

    def test_value(self):
        # element (mu 1, log sigma 0): 1 + 0 - 1 - 1 = -1; element (mu 0, sigma 2):
        # 1 + 2 ln 2 - 0 - 4 = -1.613706; -0.5 * mean = -0.5 * (-2.613706 / 2) = 0.653426
        kl = E.vae_kl(t([[1.0, 0.0]]), t([[0.0, math.log(2.0)]]))
        torch.testing.assert_close(kl, t(1.0 - 0.5 * math.log(2.0)))  # = 0.25 (1 + 3 - 2 ln 2)
        torch.testing.assert_close(kl, t(0.6534264097200273))

    def test_is_the_kl_averaged_over_batch_and_latent_dims(self):
        g = torch.Generator().manual_seed(0)
        mean, log_std = torch.randn(2, 5, 3, generator=g, dtype=torch.float64), torch.randn(2, 5, 3, generator=g, dtype=torch.float64)
        ref = D.kl_divergence(D.Normal(mean, log_std.exp()), D.Normal(0.0, 1.0)).mean((-2, -1))
        torch.testing.assert_close(E.vae_kl(mean, log_std), ref)


class TestVaeLoss:
    def test_value(self):
        # recon MSE (0.25 + 0) / 2 = 0.125, plus 0.5 * 0.653426 = 0.451713
        loss = E.vae_loss(t([[0.5, 0.0]]), t([[0.0, 0.0]]), t([[1.0, 0.0]]), t([[0.0, math.log(2.0)]]))
        torch.testing.assert_close(loss, t(0.125 + 0.5 * 0.6534264097200273))

    def test_kl_weight(self):
        recon, action, z = t([[0.5, 0.0]]), t([[0.0, 0.0]]), t([[1.0, 0.0]])
        torch.testing.assert_close(E.vae_loss(recon, action, z, z, kl_weight=0.0), t(0.125))

    def test_shapes(self):
        with pytest.raises(ValueError, match="recon"):
            E.vae_loss(torch.zeros(1, 2), torch.zeros(1, 3), torch.zeros(1, 2), torch.zeros(1, 2))


class TestPerturbAction:
    def test_values_and_clip(self):
        # 0.5 + 0.05 = 0.55; 0.98 + 0.05 = 1.03 -> clipped to 1; -0.2 - 0.05 = -0.25
        out = E.perturb_action(t([0.5, 0.98, -0.2]), t([1.0, 1.0, -1.0]), phi=0.05)
        torch.testing.assert_close(out, t([0.55, 1.0, -0.25]))

    def test_scaled_by_max_action(self):
        # 1 + 0.05 * 2 * 0.5 = 1.05 (inside [-2, 2])
        torch.testing.assert_close(E.perturb_action(t([1.0]), t([0.5]), 0.05, max_action=2.0), t([1.05]))

    def test_gradient(self):
        # d/dxi = phi * max_action = 0.1, except where clipped (0)
        xi = t([0.5, 1.0]).requires_grad_()
        E.perturb_action(t([0.0, 1.95]), xi, phi=0.05, max_action=2.0).sum().backward()
        torch.testing.assert_close(xi.grad, t([0.1, 0.0]))

    def test_phi_zero_is_identity(self):
        a = t([0.3, -0.9])
        torch.testing.assert_close(E.perturb_action(a, t([1.0, 1.0]), phi=0.0), a)


class TestBcqTarget:
    def test_lambda_mix(self):
        # one sample: 0.75 * min(2, 4) + 0.25 * max(2, 4) = 2.5; y = 1 + 0.9 * 2.5 = 3.25
        y = E.bcq_target(t([1.0]), t([0.0]), t([[2.0]]), t([[4.0]]), lam=0.75, gamma=0.9)
        torch.testing.assert_close(y, t([3.25]))

    def test_max_of_the_mix_over_samples(self):
        # sample 0: 0.75 * 1 + 0.25 * 2 = 1.25; sample 1: 0.75 * 0 + 0.25 * 3 = 0.75 -> max 1.25
        # (the max of Q1 alone would pick sample 1); y = 0 + 1.0 * 1.25
        y = E.bcq_target(t([0.0]), t([0.0]), t([[1.0, 3.0]]), t([[2.0, 0.0]]), lam=0.75, gamma=1.0)
        torch.testing.assert_close(y, t([1.25]))

    def test_done_masks(self):
        y = E.bcq_target(t([1.0, 1.0]), t([1.0, 0.0]), t([[5.0], [5.0]]), t([[5.0], [5.0]]), gamma=0.5)
        torch.testing.assert_close(y, t([1.0, 3.5]))

    def test_lambda_one_one_sample_is_td3_target(self):
        g = torch.Generator().manual_seed(0)
        r, q1, q2 = (torch.randn(6, generator=g, dtype=torch.float64) for _ in range(3))
        d = t([0.0, 1.0, 0.0, 0.0, 1.0, 0.0])
        torch.testing.assert_close(E.bcq_target(r, d, q1[:, None], q2[:, None], lam=1.0), E.td3_target(r, d, q1, q2))

    def test_per_agent_lambda(self):
        # agent 0 lam 1: min 1; agent 1 lam 0: max 3 (gamma 1, r 0)
        y = E.bcq_target(t([[0.0], [0.0]]), t([[0.0], [0.0]]), t([[[1.0]], [[1.0]]]), t([[[3.0]], [[3.0]]]),
                         lam=t([1.0, 0.0]), gamma=1.0)
        torch.testing.assert_close(y, t([[1.0], [3.0]]))

    def test_no_gradient_and_shapes(self):
        q = t([[1.0, 2.0]]).requires_grad_()
        assert not E.bcq_target(t([0.0]), t([0.0]), q, q).requires_grad
        with pytest.raises(ValueError, match="q1_next"):
            E.bcq_target(t([0.0, 1.0]), t([0.0, 0.0]), q, q)


class TestSelectByQ:
    def test_values(self):
        # state 0: q (0, 5, 1) -> candidate 1; state 1: q (7, 7, 0) -> the first of the tie
        actions = t([[[0.1], [0.2], [0.3]], [[-1.0], [-2.0], [-3.0]]])
        torch.testing.assert_close(E.select_by_q(actions, t([[0.0, 5.0, 1.0], [7.0, 7.0, 0.0]])), t([[0.2], [-1.0]]))

    def test_leading_agent_dim(self):
        g = torch.Generator().manual_seed(0)
        actions, q = torch.randn(3, 4, 5, 2, generator=g), torch.randn(3, 4, 5, generator=g)
        out = E.select_by_q(actions, q)
        idx = q.argmax(-1)
        for k in range(3):
            for i in range(4):
                assert torch.equal(out[k, i], actions[k, i, idx[k, i]])

    def test_shapes(self):
        with pytest.raises(ValueError, match="q"):
            E.select_by_q(torch.zeros(2, 3, 1), torch.zeros(2, 4))


# =========================================================================== networks


class TestGaussianActor:
    def test_log_prob_is_a_diagonal_normal(self):
        actor = GaussianActor(make_generators([0, 1]), OBS, ACT, (16, 16))
        with torch.no_grad():
            actor.log_std.copy_(torch.tensor([[-0.5, 0.3], [0.1, -1.0]]))
        obs, a = torch.randn(2, 7, OBS), torch.rand(2, 7, ACT) * 2 - 1
        mean = torch.tanh(actor.net(obs))
        ref = D.Normal(mean, actor.log_std.exp()[:, None]).log_prob(a).sum(-1)
        torch.testing.assert_close(actor.log_prob(obs, a), ref)

    def test_mean_bounded_log_std_clamped_and_act(self):
        actor = GaussianActor(make_generators([0]), OBS, ACT, (16,), max_action=2.0)
        with torch.no_grad():
            actor.log_std.fill_(-10.0)
        obs = 50 * torch.randn(1, 9, OBS)
        mean, log_std = actor.distribution(obs)
        assert mean.abs().max() <= 2.0 and torch.equal(log_std, torch.full((1, 1, ACT), -5.0))
        with torch.no_grad():
            actor.log_std.copy_(torch.tensor([[3.0, 0.25]]))
        assert torch.equal(actor.clamped_log_std(), torch.tensor([[2.0, 0.25]]))
        assert torch.equal(actor.distribution(obs)[1], torch.tensor([[[2.0, 0.25]]]))
        assert torch.equal(actor(obs, deterministic=True), mean)
        assert actor(obs, generator=make_generators([3])).abs().max() <= 2.0


class TestConditionalVAE:
    def test_sampling_clips_the_latent_and_reconstruction_reparameterises(self):
        vae = ConditionalVAE(make_generators([0]), OBS, ACT, latent_dim=3, hidden=(16, 16), max_action=1.0)
        obs, a = torch.randn(1, 6, OBS), torch.rand(1, 6, ACT) * 2 - 1
        gen, mirror = make_generators([5]), make_generators([5])[0]
        z = torch.randn(6, 3, generator=mirror).clamp(-0.5, 0.5)[None]
        torch.testing.assert_close(vae.decode(obs, generator=gen), vae.decode(obs, z))
        recon, mean, log_std = vae(obs, a, generator=gen)
        eps = torch.randn(6, 3, generator=mirror)[None]
        torch.testing.assert_close(recon, vae.decode(obs, mean + log_std.exp() * eps))
        assert recon.abs().max() <= 1.0 and mean.shape == (1, 6, 3)

    def test_log_std_clamped(self):
        vae = ConditionalVAE(make_generators([0]), OBS, ACT, latent_dim=2, hidden=(8, 8))
        with torch.no_grad():
            vae.encoder.layers[-1].bias[..., 2:] = 100.0
        _, log_std = vae.encode(torch.randn(1, 3, OBS), torch.zeros(1, 3, ACT))
        assert torch.equal(log_std, torch.full((1, 3, 2), 15.0))


def test_perturbation_actor_stays_within_phi_and_the_box():
    actor = PerturbationActor(make_generators([0, 1]), OBS, ACT, (16, 8), max_action=1.0, phi=0.05)
    a = torch.rand(2, 50, ACT) * 2 - 1
    out = actor(torch.randn(2, 50, OBS), a)
    assert (out - a).abs().max() <= 0.05 + 1e-6 and out.abs().max() <= 1.0


@pytest.mark.parametrize("make", [
    lambda g: ValueNet(g, OBS, (8, 8)),
    lambda g: GaussianActor(g, OBS, ACT, (8, 8)),
    lambda g: PerturbationActor(g, OBS, ACT, (8, 6)),
    lambda g: ConditionalVAE(g, OBS, ACT, 4, (8, 8)),
], ids=["value", "gaussian", "perturbation", "vae"])
def test_member_k_of_a_stack_is_the_single_network(make):
    stack = make(make_generators([3, 4, 5]))
    for k, seed in enumerate((3, 4, 5)):
        single = make(make_generators([seed]))
        for p_stack, p_single in zip(stack.parameters(), single.parameters(), strict=True):
            assert torch.equal(p_stack[k:k + 1], p_single)


# =========================================================================== config


def test_auto_values_keep_the_existing_algorithms_and_give_the_baselines_theirs():
    shared = dict(batch_size=256, actor_lr=3e-4, critic_lr=3e-4, actor_schedule="constant", reward_normalization="none")
    for algo in ("td3_bc", "sac_bc", "znsac_bc", "sac"):
        c = Config(algo=algo)
        assert {k: getattr(c, k) for k in shared} == shared, algo
    iql, bcq = Config(algo="iql"), Config(algo="bcq")
    assert (iql.batch_size, iql.actor_lr, iql.critic_lr, iql.value_lr) == (256, 3e-4, 3e-4, 3e-4)
    assert (iql.expectile, iql.beta, iql.max_weight, iql.tau, iql.hidden, iql.depth) == (0.7, 3.0, 100.0, 0.005, 256, 2)
    assert (iql.actor_schedule, iql.reward_normalization) == ("cosine", "return_range")
    assert (bcq.batch_size, bcq.actor_lr, bcq.critic_lr, bcq.vae_lr, bcq.tau) == (100, 1e-3, 1e-3, 1e-3, 0.005)
    assert (bcq.bcq_phi, bcq.bcq_lambda, bcq.bcq_n_target, bcq.bcq_n_act) == (0.05, 0.75, 10, 10)
    assert (bcq.bcq_hidden1, bcq.bcq_hidden2, bcq.vae_hidden, bcq.vae_latent, bcq.vae_kl_weight) == (400, 300, 750, None, 0.5)
    assert set(_AUTO_VALUES) == set(ALGOS) and len({frozenset(v) for v in _AUTO_VALUES.values()}) == 1


def test_replace_re_resolves_the_baselines_auto_fields():
    c = Config(algo="td3_bc").replace(algo="bcq")
    assert (c.batch_size, c.actor_lr, c.rho, c.policy_freq) == (100, 1e-3, 1.0, 1)
    assert Config(algo="bcq", batch_size=64).batch_size == 64


@pytest.mark.parametrize("algo", BASELINES)
@pytest.mark.parametrize("change", [dict(rho=2.5), dict(q_normalization="zscore"), dict(bc_weight=1.0),
                                    dict(policy_freq=2)])
def test_rl_bc_settings_are_refused_for_the_baselines(algo, change):
    with pytest.raises(ConfigError, match=f"{algo} has no such setting"):
        Config(algo=algo, **change)


@pytest.mark.parametrize("change,name", [
    (dict(algo="td3_bc", actor_schedule="cosine"), "actor_schedule"), (dict(reward_normalization="max"), "reward_normalization"),
    (dict(expectile=1.0), "expectile"), (dict(beta=-1.0), "beta"), (dict(max_weight=0.0), "max_weight"),
    (dict(bcq_lambda=1.5), "bcq_lambda"), (dict(bcq_phi=-0.1), "bcq_phi"), (dict(bcq_n_act=0), "bcq_n_act"),
    (dict(vae_latent=0), "vae_latent"), (dict(iql_log_std_min=3.0), "iql_log_std_min"), (dict(value_lr=0.0), "value_lr"),
])
def test_baseline_fields_are_validated(change, name):
    with pytest.raises(ConfigError, match=name):
        Config(**{"algo": "iql", **change})


def test_every_baseline_field_has_its_source():
    new = ["expectile", "beta", "max_weight", "value_lr", "iql_log_std_min", "actor_schedule", "reward_normalization",
           "bcq_phi", "bcq_lambda", "bcq_n_target", "bcq_n_act", "bcq_hidden1", "bcq_hidden2", "vae_hidden",
           "vae_latent", "vae_lr", "vae_kl_weight", "batch_size", "actor_lr", "critic_lr"]
    names = {f.name for f in config_fields()}
    keys = " ".join(BASELINE_SOURCES)
    for name in new:
        assert name in names and name in keys, name
    assert "log_std_min=-5.0" in BASELINE_SOURCES["iql: policy, iql_log_std_min"]


def test_cli_reads_the_new_fields():
    from znsac.cli import parse_field_value

    assert parse_field_value("batch_size", "100") == 100 and parse_field_value("batch_size", "auto") == "auto"
    assert parse_field_value("reward_normalization", "return_range") == "return_range"
    assert parse_field_value("vae_latent", "none") is None and parse_field_value("bcq_lambda", "0.5") == 0.5


# =========================================================================== agents: what moves, in which order


def test_make_agent_builds_the_baselines():
    assert isinstance(make_agent(small("iql"), OBS, ACT, [0]), IQLAgent)
    assert isinstance(make_agent(small("bcq"), OBS, ACT, [0]), BCQAgent)
    assert make_agent(small("bcq"), OBS, ACT, [0]).latent_dim == 2 * ACT
    assert make_agent(small("bcq", vae_latent=3), OBS, ACT, [0]).latent_dim == 3


@pytest.mark.parametrize("algo", BASELINES)
def test_one_update_moves_every_network_and_soft_updates_the_targets(algo):
    tau = 0.3
    big = dict(actor_lr=0.1, critic_lr=0.1, tau=tau) | (dict(value_lr=0.1) if algo == "iql" else dict(vae_lr=0.1))
    agent = make_agent(small(algo, **big), OBS, ACT, [0])
    s0 = params(agent)
    m = agent.update(random_batch(1))
    s1 = params(agent)
    trained = ("actor", "critic", "value") if algo == "iql" else ("actor", "critic", "vae")
    for name in trained:
        for i, (p, q) in enumerate(zip(s0[name], s1[name], strict=True)):
            assert not torch.equal(p, q), f"{name} tensor {i} did not move"
    targets = [("critic_target", "critic")] + ([("actor_target", "actor")] if algo == "bcq" else [])
    for target, source in targets:
        for t0, s, t1 in zip(s0[target], s1[source], s1[target], strict=True):
            torch.testing.assert_close(t1, tau * s + (1 - tau) * t0, rtol=1e-6, atol=1e-7)
        assert all(p.grad is None and not p.requires_grad for p in getattr(agent, target).parameters())
    assert all(p.requires_grad for p in agent.critic.parameters())  # unfrozen after BCQ's actor step
    assert set(m) == set(IQL_METRICS if algo == "iql" else BCQ_METRICS)
    if algo == "iql":
        assert not hasattr(agent, "actor_target")  # IQL keeps no target actor and no target V


def _after_one_update(algo, **lrs):
    agent = make_agent(small(algo, **lrs), OBS, ACT, [0])
    agent.update(random_batch(1))
    return params(agent)


@pytest.mark.parametrize("algo,changed,independent,dependent", [
    # IQL: V step first (reads the target critic only), then the actor (reads the updated V),
    # then Q (bootstraps the updated V), so: V depends on no other lr, the actor on value_lr,
    # Q on value_lr and not on actor_lr.
    ("iql", "actor_lr", ("value", "critic", "critic_target"), ("actor",)),
    ("iql", "critic_lr", ("value", "actor"), ("critic", "critic_target")),
    ("iql", "value_lr", (), ("value", "actor", "critic")),
    # BCQ: VAE step, critic step (updated VAE, target actor), actor step (updated critic).
    ("bcq", "actor_lr", ("vae", "critic", "critic_target"), ("actor", "actor_target")),
    ("bcq", "critic_lr", ("vae",), ("critic", "actor")),
    ("bcq", "vae_lr", (), ("vae", "critic", "actor")),
])
def test_update_order_through_what_each_network_reads(algo, changed, independent, dependent):
    """Changing one network's learning rate changes, after one update, exactly the networks whose
    step comes after it and reads it: the update order of the original code."""
    base = _after_one_update(algo, **{changed: 1e-3})
    other = _after_one_update(algo, **{changed: 0.1})
    for name in independent:
        assert same(base[name], other[name]), f"{name} depends on {changed}"
    for name in dependent:
        assert not same(base[name], other[name]), f"{name} does not depend on {changed}"


# =========================================================================== agents: reference values


def test_iql_update_matches_the_original_arithmetic():
    agent = make_agent(small("iql", hidden=16, actor_lr=1e-2, value_lr=1e-2, critic_lr=1e-2), OBS, ACT, [1])
    before = copy.deepcopy(agent)
    batch = random_batch(1, b=16, seed=3)
    s, a, r, s2, d = (x[0:1] for x in batch)
    m = agent.update(batch)
    with torch.no_grad():
        qt = before.critic_target(s, a)
        q_data = torch.minimum(qt[:, 0], qt[:, 1])
        u = q_data - before.value(s)
        value_loss = (torch.where(u < 0, 0.3, 0.7) * u ** 2).mean()          # expectile 0.7
        adv = q_data - agent.value(s)                                         # the updated V
        w = torch.exp(3.0 * adv).clamp(max=100.0)
        mean, log_std = torch.tanh(before.actor.net(s)), before.actor.log_std[:, None]
        logp = D.Normal(mean, log_std.exp()).log_prob(a).sum(-1)
        actor_loss = -(w * logp).mean()
        y = r + 0.99 * (1 - d) * agent.value(s2)
        q = before.critic(s, a)
        critic_loss = ((q[:, 0] - y) ** 2).mean() + ((q[:, 1] - y) ** 2).mean()
    for name, ref in (("value_loss", value_loss), ("actor_loss", actor_loss), ("critic_loss", critic_loss),
                      ("adv_mean", adv.mean()), ("awr_weight_mean", w.mean()), ("q_mean", q.mean())):
        torch.testing.assert_close(m[name][0], ref, rtol=1e-5, atol=1e-6, msg=name)


def test_iql_unlogged_update_trains_the_same_and_leaves_out_only_bc_mse():
    cfg = small("iql", hidden=16, actor_lr=1e-2, value_lr=1e-2, critic_lr=1e-2, iql_log_std_min=-0.5)
    logged, unlogged = (make_agent(cfg, OBS, ACT, [1, 2]) for _ in range(2))
    for i in range(3):
        batch = random_batch(2, b=16, seed=i)
        m, u = logged.update(batch), unlogged.update(batch, logged=False)
    assert set(m) == set(IQL_METRICS) and set(u) == set(IQL_METRICS) - {"bc_mse"}
    assert all(torch.equal(m[name], u[name]) for name in u)
    assert all(same(a, b) for a, b in zip(params(logged).values(), params(unlogged).values(), strict=True))
    # both are of the policy after its step: its mean's squared distance from the data's actions, and
    # its clamped log-std (near 0 after 3 Adam steps of 1e-2; set to -3, one more step leaves it clamped at -0.5)
    with torch.no_grad():
        mean = torch.tanh(logged.actor.net(batch.obs))
        torch.testing.assert_close(m["bc_mse"], ((mean - batch.action) ** 2).mean((-2, -1)))
        torch.testing.assert_close(m["policy_log_std"], logged.actor.log_std.clamp(-0.5, 2.0).mean(-1))
        logged.actor.log_std.fill_(-3.0)
    assert logged.update(random_batch(2, b=16, seed=9))["policy_log_std"].tolist() == pytest.approx([-0.5, -0.5])


def test_bcq_update_matches_the_original_arithmetic():
    agent = make_agent(small("bcq", actor_lr=1e-2, critic_lr=1e-2, vae_lr=1e-2, bcq_n_target=3), OBS, ACT, [2])
    before = copy.deepcopy(agent)
    b, n, lat = 8, 3, 2 * ACT
    batch = random_batch(1, b=b, seed=4)
    s, a, r, s2, d = (x[0:1] for x in batch)
    g = torch.Generator()
    g.set_state(agent.generators[0].get_state())
    eps = torch.randn(b, lat, generator=g)[None]                                  # VAE's reparameterisation
    z_next = torch.randn(b * n, lat, generator=g).clamp(-0.5, 0.5)[None]         # target's samples
    z_pi = torch.randn(b, lat, generator=g).clamp(-0.5, 0.5)[None]               # actor step's samples
    m = agent.update(batch)
    with torch.no_grad():
        mean, log_std = before.vae.encode(s, a)
        recon = before.vae.decode(s, mean + log_std.exp() * eps)
        kl = -0.5 * (1 + torch.log(log_std.exp() ** 2) - mean ** 2 - log_std.exp() ** 2).mean()
        vae_loss = ((recon - a) ** 2).mean() + 0.5 * kl
        s2_rep = torch.repeat_interleave(s2, n, dim=1)
        a2 = before.actor_target(s2_rep, agent.vae.decode(s2_rep, z_next))      # the updated VAE
        q2 = before.critic_target(s2_rep, a2)
        mix = 0.75 * torch.minimum(q2[:, 0], q2[:, 1]) + 0.25 * torch.maximum(q2[:, 0], q2[:, 1])
        y = r + 0.99 * (1 - d) * mix.view(1, b, n).max(-1).values
        q = before.critic(s, a)
        critic_loss = ((q[:, 0] - y) ** 2).mean() + ((q[:, 1] - y) ** 2).mean()
        pert = before.actor(s, agent.vae.decode(s, z_pi))
        actor_loss = -agent.critic(s, pert)[:, 0].mean()                          # the updated critic
    for name, ref in (("vae_loss", vae_loss), ("vae_kl", kl), ("critic_loss", critic_loss), ("target_mean", y.mean()),
                      ("actor_loss", actor_loss)):
        torch.testing.assert_close(m[name][0], ref, rtol=1e-5, atol=1e-6, msg=name)


def test_iql_cosine_schedule_of_the_actor():
    agent = make_agent(small("iql", steps=4), OBS, ACT, [0])
    lrs = [agent.update(random_batch(1, seed=i))["actor_lr"].item() for i in range(4)]
    assert lrs == pytest.approx([3e-4 * x for x in (1.0, 0.8535533905932737, 0.5, 0.14644660940672627)])
    assert agent.actor_opt.param_groups[0]["lr"] == pytest.approx(3e-4 * 0.14644660940672627)
    assert agent.value_opt.param_groups[0]["lr"] == 3e-4 and agent.critic_opt.param_groups[0]["lr"] == 3e-4
    flat = make_agent(small("iql", actor_schedule="constant"), OBS, ACT, [0])
    assert [flat.update(random_batch(1, seed=i))["actor_lr"].item() for i in range(2)] == pytest.approx([3e-4, 3e-4])


# =========================================================================== agents: stacking, resume, act


@pytest.mark.parametrize("algo", BASELINES)
def test_stack_of_three_equals_three_single_agents(algo):
    seeds = [0, 1, 2]
    stack = make_agent(small(algo), OBS, ACT, seeds)
    singles = [make_agent(small(algo), OBS, ACT, [s]) for s in seeds]
    for step in range(3):
        batch = random_batch(3, seed=step)
        m_stack = stack.update(batch)
        m_singles = [agent.update(agent_batch(batch, k)) for k, agent in enumerate(singles)]
        for name in m_stack:
            torch.testing.assert_close(m_stack[name], torch.cat([m[name] for m in m_singles]), rtol=1e-5, atol=1e-5,
                                       msg=name)
    obs = torch.randn(3, 5, OBS)
    a_stack = stack.act(obs)
    for k, agent in enumerate(singles):
        for name, tensors in params(agent).items():
            members = slice(2 * k, 2 * k + 2) if name.startswith("critic") else slice(k, k + 1)
            for p_stack, p_single in zip(params(stack)[name], tensors, strict=True):
                torch.testing.assert_close(p_stack[members], p_single, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(a_stack[k:k + 1], agent.act(obs[k:k + 1]), rtol=1e-5, atol=1e-5)


def _save_load(state: dict) -> dict:
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    return torch.load(buffer, weights_only=True)


@pytest.mark.parametrize("algo", BASELINES)
def test_state_dict_resume_is_bit_identical(algo):
    cfg = small(algo, steps=8)  # IQL's cosine schedule moves visibly over 8 steps
    uninterrupted, first = make_agent(cfg, OBS, ACT, [0, 1]), make_agent(cfg, OBS, ACT, [0, 1])
    batches = [random_batch(2, seed=i) for i in range(6)]
    for b in batches[:3]:
        uninterrupted.update(b)
        first.update(b)
    obs = torch.randn(2, 4, OBS)
    uninterrupted.act(obs), first.act(obs)  # an evaluation before the checkpoint
    resumed = make_agent(cfg, OBS, ACT, [7, 8])
    resumed.load_state_dict(_save_load(first.state_dict()))
    assert resumed.steps == 3
    for b in batches[3:]:
        m_u, m_r = uninterrupted.update(b), resumed.update(b)
        for name in m_u:
            assert torch.equal(m_u[name], m_r[name]), name
    for name, tensors in params(uninterrupted).items():
        assert same(tensors, params(resumed)[name]), name
    assert torch.equal(uninterrupted.act(obs), resumed.act(obs))


@pytest.mark.parametrize("algo", BASELINES)
def test_split_and_merged_states_resume_alone_or_together(algo):
    cfg = small(algo)
    stack = make_agent(cfg, OBS, ACT, [0, 1])
    for i in range(3):
        stack.update(random_batch(2, seed=i))
    state = _save_load(stack.state_dict())
    parts = [split_state(state, k, 2) for k in range(2)]
    regrouped = make_agent(cfg, OBS, ACT, [5, 6])
    regrouped.load_state_dict(merge_states(parts))
    alone = make_agent(cfg, OBS, ACT, [9])
    alone.load_state_dict(parts[1])
    for i in range(3, 5):
        batch = random_batch(2, seed=i)
        m_stack, m_regrouped, m_alone = stack.update(batch), regrouped.update(batch), alone.update(agent_batch(batch, 1))
        for name in m_stack:
            assert torch.equal(m_stack[name], m_regrouped[name]), name  # merged: bit for bit
            torch.testing.assert_close(m_alone[name], m_stack[name][1:], rtol=1e-5, atol=1e-5, msg=name)
    obs = torch.randn(2, 3, OBS)
    a_stack = stack.act(obs)  # BCQ's act draws noise: once per agent
    assert torch.equal(a_stack, regrouped.act(obs))
    torch.testing.assert_close(alone.act(obs[1:]), a_stack[1:], rtol=1e-5, atol=1e-5)


def test_iql_act():
    agent = make_agent(small("iql"), OBS, ACT, [0, 1], max_action=2.0)
    obs = torch.randn(2, 7, OBS)
    a = agent.act(obs)
    mean, _ = agent.actor.distribution(obs)
    assert a.shape == (2, 7, ACT) and not a.requires_grad and torch.equal(a, mean.clamp(-2, 2))
    sample = agent.act(obs, deterministic=False)
    assert sample.shape == (2, 7, ACT) and sample.abs().max() <= 2.0 and not torch.equal(sample, a)


def test_bcq_act_uses_its_own_noise():
    agent = make_agent(small("bcq"), OBS, ACT, [0, 1])
    train_noise = [g.get_state() for g in agent.generators]
    obs = torch.randn(2, 7, OBS)
    a1, a2 = agent.act(obs), agent.act(obs)
    assert a1.shape == (2, 7, ACT) and a1.abs().max() <= 1.0 and not a1.requires_grad
    assert not torch.equal(a1, a2)  # fresh VAE samples at each call
    assert all(torch.equal(g.get_state(), s) for g, s in zip(agent.generators, train_noise))
    with pytest.raises(ValueError, match="deterministic"):
        agent.act(obs, deterministic=False)


def test_bcq_act_is_the_best_of_its_candidates():
    """With bcq_n_act candidates, the chosen action's Q1 is the highest among the candidates drawn
    from the same evaluation noise."""
    agent = make_agent(small("bcq", bcq_n_act=6), OBS, ACT, [0])
    obs = torch.randn(1, 5, OBS)
    mirror = copy.deepcopy(agent)
    chosen = agent.act(obs)
    with torch.no_grad():
        rep, cand = mirror._perturbed_samples(obs, 6, mirror.act_generators, mirror.actor)
        q = mirror.critic(rep, cand)[:, 0].view(1, 5, 6)
        q_chosen = mirror.critic(obs, chosen)[:, 0]
    torch.testing.assert_close(q_chosen, q.max(-1).values)


# =========================================================================== short runs


def _bc_data(n=256, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, OBS, generator=g)
    action = 0.8 * torch.tanh(obs @ (0.7 * torch.randn(OBS, ACT, generator=g)))
    return (obs, action, torch.randn(n, generator=g), torch.randn(n, OBS, generator=g),
            (torch.rand(n, generator=g) < 0.05).float())


@pytest.mark.parametrize("algo", BASELINES)
def test_1500_steps_finite_and_learning(algo):
    data = _bc_data()
    g = torch.Generator().manual_seed(1)
    agent = make_agent(small(algo, steps=1500, batch_size=32), OBS, ACT, [0])
    history = []
    for _ in range(1500):
        idx = torch.randint(0, 256, (1, 32), generator=g)
        history.append(agent.update(Batch(*(x[idx] for x in data))))
    last = history[-1]
    assert set(last) == set(IQL_METRICS if algo == "iql" else BCQ_METRICS) and agent.steps == 1500
    for name, value in last.items():
        assert value.shape == (1,) and not value.requires_grad and torch.isfinite(value).all(), name
    assert all(torch.isfinite(m[name]).all() for m in history for name in ("critic_loss", "actor_loss", "q_mean"))
    obs, action = data[0][None], data[1][None]
    if algo == "iql":  # the weighted BC fits the data's actions; the schedule ends near 0
        assert history[0]["bc_mse"].item() > 0.05 and last["bc_mse"].item() < 0.02
        assert last["actor_lr"].item() < 1e-8
    else:  # the VAE learns to reconstruct, and the policy stays near the data
        assert last["vae_recon"].item() < 0.5 * history[0]["vae_recon"].item()
        assert (agent.act(obs) - action).pow(2).mean().item() < 0.1
