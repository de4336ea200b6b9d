"""Tests of the baselines IQL and BCQ: their equations (hand-worked values in the comments), their
networks, what each update moves and in which order, stacking, exact resume, and short runs."""

import math

import pytest
import torch
from torch import distributions as D

from znsac import equations as E
from znsac.networks import ConditionalVAE, GaussianActor, PerturbationActor, ValueNet, make_generators

torch.set_num_threads(1)

OBS, ACT = 4, 2


def t(x):
    return torch.tensor(x, dtype=torch.float64)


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
