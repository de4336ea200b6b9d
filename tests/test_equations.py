"""Tests of znsac.equations, one class per function, in the rlax manner: literal inputs, the
arithmetic in comments, gradients against the paper's closed forms, invariances."""

import math

import pytest
import torch
from torch import nn

from znsac import equations as E



@pytest.fixture(autouse=True)
def float64_default():
    """Hand-worked values are checked in float64; the default is restored for other modules."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


def t(x):
    return torch.tensor(x, dtype=torch.float64)


def grad_of(fn, *xs):
    xs = [x.clone().requires_grad_(True) for x in xs]
    fn(*xs).sum().backward()
    return [x.grad for x in xs]


class TestStateStats:
    def test_values(self):
        # column 0: 1, 3 -> mean 2, population std 1; column 1: 2, 2 -> mean 2, std 0
        mean, std = E.state_stats(t([[1.0, 2.0], [3.0, 2.0]]))
        torch.testing.assert_close(mean, t([2.0, 2.0]))
        torch.testing.assert_close(std, t([1.0, 0.0]))

    def test_population_not_unbiased(self):
        # 0, 2, 4: population variance 8/3 (unbiased would be 4)
        _, std = E.state_stats(t([[0.0], [2.0], [4.0]]))
        torch.testing.assert_close(std, t([math.sqrt(8 / 3)]))

    def test_needs_2d(self):
        with pytest.raises(ValueError, match="states"):
            E.state_stats(t([1.0, 2.0]))


class TestNormalizeStates:
    def test_values(self):
        # (3 - 2) / (1 + 1e-3) and (2 - 2) / (0 + 1e-3)
        out = E.normalize_states(t([[3.0, 2.0]]), t([2.0, 2.0]), t([1.0, 0.0]))
        torch.testing.assert_close(out, t([[1 / 1.001, 0.0]]))

    def test_dataset_becomes_standard(self):
        s = torch.randn(1000, 3) * t([1.0, 5.0, 0.1]) + t([4.0, -2.0, 0.0])
        z = E.normalize_states(s, *E.state_stats(s), eps=0.0)
        torch.testing.assert_close(z.mean(0), torch.zeros(3), atol=1e-10, rtol=0)
        torch.testing.assert_close(z.std(0, correction=0), torch.ones(3))

    def test_shape_mismatch_names_argument(self):
        with pytest.raises(ValueError, match="mean"):
            E.normalize_states(torch.zeros(2, 3), torch.zeros(2), torch.ones(2))


class TestTd3bcLambda:
    def test_value(self):
        # mean |q| = (1 + 3 + 2) / 3 = 2 -> lambda = 2.5 / 2 = 1.25
        torch.testing.assert_close(E.td3bc_lambda(t([1.0, -3.0, 2.0]), rho=2.5), t(1.25))

    def test_per_agent(self):
        # agent 0: mean|q| = 1 -> 2.5; agent 1: mean|q| = 5 -> 0.5
        torch.testing.assert_close(E.td3bc_lambda(t([[1.0, -1.0], [5.0, 5.0]])), t([2.5, 0.5]))

    def test_per_agent_rho(self):
        torch.testing.assert_close(E.td3bc_lambda(t([[1.0], [2.0]]), rho=t([1.0, 4.0])), t([1.0, 2.0]))

    def test_no_gradient(self):
        q = t([1.0, 2.0]).requires_grad_(True)
        assert not E.td3bc_lambda(q).requires_grad

    def test_lambda_q_invariant_to_scale(self):
        # lambda * Q is unchanged when Q is scaled by c > 0
        q = t([0.5, -1.5, 4.0])
        for c in (0.01, 3.0, 1e4):
            torch.testing.assert_close(E.td3bc_lambda(c * q) * (c * q), E.td3bc_lambda(q) * q)


class TestRlBcActorLoss:
    def test_value(self):
        # -lam * mean(q) + mean((pi - a)^2) = -2 * (1 + 3)/2 + (0.25 + 0.25 + 1 + 0)/4
        #                                  = -4 + 0.375
        q = t([1.0, 3.0])
        pi = t([[0.5, 0.0], [1.0, -1.0]])
        a = t([[0.0, 0.5], [0.0, -1.0]])
        torch.testing.assert_close(E.rl_bc_actor_loss(q, pi, a, 2.0), t(-3.625))

    def test_bc_vanishes_when_pi_equals_a(self):
        pi = t([[0.3, -0.2]])
        torch.testing.assert_close(E.rl_bc_actor_loss(t([0.0]), pi, pi.clone(), 1.0), t(0.0))

    def test_per_agent(self):
        q = t([[1.0], [2.0]])
        pi = a = torch.zeros(2, 1, 1)
        torch.testing.assert_close(E.rl_bc_actor_loss(q, pi, a, t([1.0, 3.0])), t([-1.0, -6.0]))

    def test_shapes(self):
        with pytest.raises(ValueError, match="data_action"):
            E.rl_bc_actor_loss(t([1.0]), torch.zeros(1, 2), torch.zeros(1, 3), 1.0)
        with pytest.raises(ValueError, match="q_pi"):
            E.rl_bc_actor_loss(t([1.0, 2.0]), torch.zeros(1, 2), torch.zeros(1, 2), 1.0)

    def test_gradient_matches_exact_action_gradient(self):
        # d(-loss)/d pi with q = w . pi (so dQ/da = w) equals rl_bc_action_gradient / (B) with
        # bc_scale 1/A, because the loss averages over B and A.
        w = t([[0.7, -1.2], [0.1, 2.0], [-0.4, 0.3]])
        pi = t([[0.2, -0.5], [0.9, 0.1], [-0.3, -0.8]])
        a = t([[0.0, 0.1], [0.5, 0.5], [-0.9, 0.0]])
        lam = 1.7
        (g,) = grad_of(lambda p: -E.rl_bc_actor_loss((w * p).sum(-1), p, a, lam), pi)
        exact = E.rl_bc_action_gradient(w, pi, a, lam, bc_scale=1 / 2)
        torch.testing.assert_close(g, exact / 3)


class TestActionGradients:
    # one sample, one action dim: dQ/da = 3, pi = 0.5, a = 0, lam = 1
    def test_exact(self):
        # lam * dQ/da - 2 (pi - a) = 3 - 1 = 2
        torch.testing.assert_close(E.rl_bc_action_gradient(t([[3.0]]), t([[0.5]]), t([[0.0]]), 1.0), t([[2.0]]))

    def test_paper_eq4_differs(self):
        # printed (4): dQ/da (lam - 2 (pi - a)) = 3 * (1 - 1) = 0, while the exact gradient is 2
        torch.testing.assert_close(E.paper_eq4_gradient(t([[3.0]]), t([[0.5]]), t([[0.0]]), 1.0), t([[0.0]]))

    def test_agree_where_they_should(self):
        # pi = a: exact = lam dQ/da = eq4; dQ/da = 1: exact = lam - 2(pi - a) = eq4
        for dq, pi, a in ((t([[-2.0]]), t([[0.4]]), t([[0.4]])), (t([[1.0]]), t([[0.9]]), t([[-0.3]]))):
            torch.testing.assert_close(E.rl_bc_action_gradient(dq, pi, a, 2.5), E.paper_eq4_gradient(dq, pi, a, 2.5))

    def test_per_agent_lambda(self):
        dq = torch.ones(2, 1, 1)
        zero = torch.zeros(2, 1, 1)
        torch.testing.assert_close(E.rl_bc_action_gradient(dq, zero, zero, t([1.0, 2.0])), t([[[1.0]], [[2.0]]]))

    def test_shapes(self):
        with pytest.raises(ValueError, match="pi_action"):
            E.paper_eq4_gradient(torch.zeros(2, 3), torch.zeros(2, 2), torch.zeros(2, 3), 1.0)


class TestSignAgreement:
    def test_value(self):
        # signs of g: +, -, +, 0; of dq: +, +, +, 0 -> agree in 3 of 4
        torch.testing.assert_close(E.sign_agreement(t([[1.0, -2.0], [0.5, 0.0]]), t([[3.0, 1.0], [2.0, 0.0]])), t(0.75))

    def test_per_agent(self):
        g = t([[[1.0]], [[-1.0]]])
        torch.testing.assert_close(E.sign_agreement(g, torch.ones(2, 1, 1)), t([1.0, 0.0]))

    def test_lambda_two_claim_on_printed_eq4(self):
        # Section 4: with lam >= 2 and |pi - a| <= 2... the printed (4) keeps dQ/da's sign only
        # while lam - 2 (pi - a) > 0, i.e. pi - a < lam / 2; at pi - a = 1.5 > lam/2 = 1 it flips.
        dq = t([[1.0, -1.0]])
        pi, a = t([[0.5, 0.5]]), t([[-1.0, -1.0]])
        assert E.sign_agreement(E.paper_eq4_gradient(dq, pi, a, 2.0), dq) == 0.0
        assert E.sign_agreement(E.paper_eq4_gradient(dq, pi, a, 4.0), dq) == 1.0


class TestSoftQ:
    def test_value(self):
        # q - alpha log pi = 1 - 0.2 * (-2) = 1.4 ; 0 - 0.2 * 1 = -0.2
        torch.testing.assert_close(E.soft_q(t([1.0, 0.0]), t([-2.0, 1.0]), 0.2), t([1.4, -0.2]))

    def test_alpha_zero_is_q(self):
        q = t([0.3, -4.0])
        torch.testing.assert_close(E.soft_q(q, t([5.0, -5.0]), 0.0), q)

    def test_per_agent_alpha(self):
        torch.testing.assert_close(E.soft_q(torch.zeros(2, 1), torch.ones(2, 1), t([1.0, 2.0])), t([[-1.0], [-2.0]]))

    def test_shapes(self):
        with pytest.raises(ValueError, match="log_prob"):
            E.soft_q(torch.zeros(3), torch.zeros(2), 0.1)


class TestSacbcLambda:
    def test_value(self):
        # mean |Q^alpha| = (2 + 6) / 2 = 4 -> 2.5 / 4 = 0.625
        torch.testing.assert_close(E.sacbc_lambda(t([-2.0, 6.0])), t(0.625))

    def test_equals_eq2_on_soft_values(self):
        x = t([0.3, -1.0, 7.0])
        torch.testing.assert_close(E.sacbc_lambda(x, 1.3), E.td3bc_lambda(x, 1.3))

    def test_no_gradient(self):
        assert not E.sacbc_lambda(t([1.0]).requires_grad_(True)).requires_grad


class TestZscore:
    def test_value(self):
        # x = 1, 2, 3: mean 2, population std sqrt(2/3) -> (-1, 0, 1) / sqrt(2/3)
        s = math.sqrt(2 / 3)
        torch.testing.assert_close(E.zscore(t([1.0, 2.0, 3.0]), eps=0.0), t([-1 / s, 0.0, 1 / s]))

    def test_invariant_to_affine(self):
        x = t([0.4, -1.0, 2.2, 5.0])
        for a, b in ((3.0, -7.0), (1e-3, 100.0)):
            torch.testing.assert_close(E.zscore(a * x + b, eps=0.0), E.zscore(x, eps=0.0))

    def test_per_agent(self):
        z = E.zscore(t([[1.0, 3.0], [10.0, 30.0]]), eps=0.0)
        torch.testing.assert_close(z, t([[-1.0, 1.0], [-1.0, 1.0]]))

    def test_mean_detached_std_not(self):
        # d z_i / d x_j = (delta_ij - (x_i - mu)(x_j - mu)/(B sigma^2)) / sigma (mean detached:
        # no -1/B term). x = (1, 3): mu 2, sigma 1: dz_0/dx = (1 - 1/2, 0 + 1/2) = (0.5, 0.5)
        x = t([1.0, 3.0]).requires_grad_(True)
        E.zscore(x, eps=0.0)[0].backward()
        torch.testing.assert_close(x.grad, t([0.5, 0.5]))

    def test_gradient_through_sigma_is_zero(self):
        # The finding: grad of mean(zscore(x)) = grad of mean(x) / sigma, nothing through sigma.
        x = t([0.2, -1.3, 4.0, 2.5, 0.0])
        (g,) = grad_of(lambda v: E.zscore(v, eps=0.0).mean(), x)
        sigma = x.std(correction=0)
        torch.testing.assert_close(g, torch.full_like(x, 1 / (5 * sigma)))


class TestZnsacActorLoss:
    def test_value(self):
        # zscore(1, 3) = (-1, 1): mean 0 -> loss = -rho * 0 + BC = (0.5^2 + 0.5^2) / 2 = 0.25
        loss = E.znsac_actor_loss(t([1.0, 3.0]), t([[0.5], [0.0]]), t([[0.0], [0.5]]), rho=2.5, eps=0.0)
        torch.testing.assert_close(loss, t(0.25))

    def test_gradient_is_eq13(self):
        # Closed form (13): d(-loss)/d theta = rho grad Q^alpha / sigma - 2 grad pi (pi - a)
        # (batch and action means as in the loss). A linear "policy" pi = theta * s with Q^alpha
        # = c . pi gives dQ/d theta = c s, d pi / d theta = s.
        s = t([[1.0], [2.0], [-1.0], [0.5]])
        c = t([0.7])
        a = t([[0.1], [0.9], [-0.2], [0.0]])
        theta = t(0.3)
        rho = 2.5

        def neg_loss(th):
            pi = th * s
            return -E.znsac_actor_loss((c * pi).sum(-1), pi, a, rho=rho, eps=0.0)

        (g,) = grad_of(neg_loss, theta)
        q = (c * theta * s).sum(-1)
        sigma = q.std(correction=0)
        closed = (rho * (c * s).sum(-1) / sigma).mean() - (2 * s * (theta * s - a)).mean()
        torch.testing.assert_close(g, closed)

    def test_zscore_acts_as_lambda_rho_over_sigma(self):
        q = t([0.5, 1.5, -2.0]).requires_grad_(True)
        pi = t([[0.1], [0.2], [0.3]])
        a = torch.zeros(3, 1)
        E.znsac_actor_loss(q, pi, a, rho=2.0, eps=0.0).backward()
        g_z = q.grad.clone()
        q.grad = None
        lam = 2.0 / q.detach().std(correction=0)
        E.rl_bc_actor_loss(q, pi, a, lam).backward()
        torch.testing.assert_close(g_z, q.grad)


class TestSoftTdTarget:
    def test_value(self):
        # r + gamma (1 - d) Q' = 1 + 0.9 * 10 = 10 ; 2 + 0 = 2
        y = E.soft_td_target(t([1.0, 2.0]), t([0.0, 1.0]), t([10.0, 10.0]), gamma=0.9)
        torch.testing.assert_close(y, t([10.0, 2.0]))

    def test_no_gradient(self):
        assert not E.soft_td_target(t([0.0]), t([0.0]), t([1.0]).requires_grad_(True)).requires_grad

    def test_shapes(self):
        with pytest.raises(ValueError, match="next_soft_q"):
            E.soft_td_target(torch.zeros(2), torch.zeros(2), torch.zeros(3))


class TestCriticLoss:
    def test_value(self):
        # head 1 errors (1, -1): 1/2 mean(1, 1) = 0.5; head 2 errors (2, 0): 1/2 mean(4, 0) = 1
        loss = E.critic_loss(t([[1.0, 1.0], [2.0, 2.0]]), t([0.0, 2.0]))
        torch.testing.assert_close(loss, t(1.5))

    def test_sequence_of_heads(self):
        y = t([0.0, 2.0])
        torch.testing.assert_close(E.critic_loss([t([1.0, 1.0]), t([2.0, 2.0])], y), t(1.5))

    def test_gradient_is_eq11(self):
        # eq (11): grad = mean_i grad Q (Q - y); with Q = w * x, dL/dw = mean(x (w x - y))
        x = t([1.0, 2.0, -1.0])
        y = t([0.5, 3.0, 1.0])
        w = t(0.8)
        (g,) = grad_of(lambda v: E.critic_loss((v * x).unsqueeze(0), y), w)
        torch.testing.assert_close(g, (x * (w * x - y)).mean())

    def test_shapes(self):
        with pytest.raises(ValueError, match="target"):
            E.critic_loss(torch.zeros(2, 3), torch.zeros(2))


class TestTd3Target:
    def test_value(self):
        # 1 + 0.5 * min(4, 2) = 2
        torch.testing.assert_close(E.td3_target(t([1.0]), t([0.0]), t([4.0]), t([2.0]), gamma=0.5), t([2.0]))

    def test_equals_soft_target_at_alpha_zero(self):
        r, d = t([0.3, -1.0]), t([0.0, 1.0])
        q1, q2 = t([5.0, 1.0]), t([2.0, 3.0])
        soft = E.soft_td_target(r, d, E.soft_q(torch.minimum(q1, q2), t([9.0, 9.0]), 0.0))
        torch.testing.assert_close(E.td3_target(r, d, q1, q2), soft)


class TestSmoothedTargetAction:
    def test_clips_noise_and_action(self):
        g = torch.Generator().manual_seed(0)
        a = torch.full((2000, 1), 0.9)
        out = E.smoothed_target_action(a, noise_std=0.2, noise_clip=0.5, generator=g)
        assert out.max() <= 1.0 and out.min() >= 0.4 - 1e-12
        # noise with std 0.2: about 31% of |noise| > 0.2 (normal tail), all inside 0.5
        assert (out < 0.4 + 1e-9).float().mean() < 0.02

    def test_scales_with_max_action(self):
        g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
        a = torch.zeros(50, 2)
        torch.testing.assert_close(E.smoothed_target_action(a, max_action=2.0, generator=g1),
                                   2.0 * E.smoothed_target_action(a, max_action=1.0, generator=g2))

    def test_per_agent_generators_match_single(self):
        gens = [torch.Generator().manual_seed(s) for s in (1, 2)]
        out = E.smoothed_target_action(torch.zeros(2, 4, 3), generator=gens)
        single = E.smoothed_target_action(torch.zeros(1, 4, 3), generator=[torch.Generator().manual_seed(2)])
        torch.testing.assert_close(out[1:], single)


class TestTemperatureLoss:
    def test_value_and_gradient(self):
        # -(log_alpha * mean(log_prob + H)) ; log_prob (-1, -3), H = -1 -> mean(-2, -4) = -3
        log_alpha = t(0.5).requires_grad_(True)
        loss = E.temperature_loss(log_alpha, t([-1.0, -3.0]), target_entropy=-1.0)
        torch.testing.assert_close(loss, t(1.5))
        loss.backward()
        torch.testing.assert_close(log_alpha.grad, t(3.0))  # entropy 2 > target 1 -> decrease alpha

    def test_shapes(self):
        with pytest.raises(ValueError, match="log_prob"):
            E.temperature_loss(torch.zeros(2), torch.zeros(3, 4), -1.0)


class TestSoftUpdate:
    def _pair(self):
        torch.manual_seed(0)
        return nn.Linear(3, 2), nn.Linear(3, 2)

    def test_tau_zero_and_one(self):
        target, source = self._pair()
        before = [p.clone() for p in target.parameters()]
        E.soft_update(target=target, source=source, tau=0.0)
        assert all(torch.equal(a, b) for a, b in zip(target.parameters(), before))
        E.soft_update(target=target, source=source, tau=1.0)
        assert all(torch.equal(a, b) for a, b in zip(target.parameters(), source.parameters()))

    def test_formula_on_linear_layer(self):
        target, source = self._pair()
        expected = [0.1 * s + 0.9 * p for p, s in zip(target.parameters(), source.parameters())]
        E.soft_update(target=target, source=source, tau=0.1)
        for p, e in zip(target.parameters(), expected):
            torch.testing.assert_close(p, e)

    def test_no_graph_and_keyword_only(self):
        target, source = self._pair()
        E.soft_update(target=target, source=source, tau=0.5)
        assert all(p.grad_fn is None for p in target.parameters())
        with pytest.raises(TypeError):
            E.soft_update(target, source, 0.5)

    def test_bad_tau(self):
        target, source = self._pair()
        with pytest.raises(ValueError, match="tau"):
            E.soft_update(target=target, source=source, tau=1.5)
