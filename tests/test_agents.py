"""Tests of znsac.agents: what moves when, reference losses, learning on tiny tasks, stacking, resume."""

import io
import math

import pytest
import torch
from torch import distributions as D

from znsac.agents import (
    DIAGNOSTICS,
    METRICS,
    SAC_METRICS,
    Batch,
    SACBCAgent,
    TD3BCAgent,
    first_head,
    make_agent,
    rl_bc_loss,
)
from znsac.config import Config
from znsac.errors import ConfigError

torch.set_num_threads(1)

from agent_batches import ACT, OBS, agent_batch, random_batch  # noqa: E402
ALGOS = ("td3_bc", "sac_bc", "znsac_bc", "sac")
OFFLINE = ("td3_bc", "sac_bc", "znsac_bc")


# --------------------------------------------------------------------------- helpers


def small(algo: str, **kw) -> Config:
    return Config(algo=algo, hidden=kw.pop("hidden", 32), **kw)


class Dataset:
    """A fixed synthetic dataset and a sampler of (K, B) batches from it."""

    def __init__(self, obs, action, reward, next_obs, done, seed=0):
        self.data = (obs, action, reward, next_obs, done)
        self.g = torch.Generator().manual_seed(seed)

    def sample(self, k: int, b: int) -> Batch:
        idx = torch.randint(0, self.data[0].shape[0], (k, b), generator=self.g)
        return Batch(*(x[idx] for x in self.data))


def bc_dataset(n=256, seed=0) -> Dataset:
    """Actions a deterministic function of the state."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, OBS, generator=g)
    action = 0.8 * torch.tanh(obs @ (0.7 * torch.randn(OBS, ACT, generator=g)))
    return Dataset(obs, action, torch.randn(n, generator=g), torch.randn(n, OBS, generator=g),
                   (torch.rand(n, generator=g) < 0.05).float(), seed)


def state_tensors(agent) -> dict[str, list[torch.Tensor]]:
    out = {}
    for name in ("actor", "critic", "actor_target", "critic_target"):
        module = getattr(agent, name)
        if module is not None:
            out[name] = [p.detach().clone() for p in module.parameters()]
    if isinstance(agent, SACBCAgent):
        out["log_alpha"] = [agent.log_alpha.detach().clone()]
    return out


def assert_all_moved(before, after):
    for i, (p, q) in enumerate(zip(before, after, strict=True)):
        assert not torch.equal(p, q), f"tensor {i} did not move"


def assert_none_moved(before, after):
    for i, (p, q) in enumerate(zip(before, after, strict=True)):
        assert torch.equal(p, q), f"tensor {i} moved"


def assert_soft_updated(old_target, source, new_target, tau):
    """Eq. (14): new target = tau * source + (1 - tau) * old target."""
    for t0, s, t1 in zip(old_target, source, new_target, strict=True):
        torch.testing.assert_close(t1, tau * s + (1 - tau) * t0, rtol=1e-6, atol=1e-7)


def assert_metrics_close(a: dict, b: dict, atol=1e-5):
    assert a.keys() == b.keys()
    for name in a:
        torch.testing.assert_close(a[name], b[name], rtol=1e-5, atol=atol, equal_nan=True, msg=name)


# --------------------------------------------------------------------------- (1) what moves when


class TestWhatMoves:
    def test_td3bc_critic_every_step_actor_and_targets_on_actor_steps(self):
        tau = 0.3
        agent = make_agent(small("td3_bc", actor_lr=0.1, critic_lr=0.1, tau=tau), OBS, ACT, [0])
        batch = random_batch(1)
        s0 = state_tensors(agent)

        m1 = agent.update(batch)  # step 1: critic only (1 % 2 != 0)
        s1 = state_tensors(agent)
        assert agent.steps == 1 and m1["actor_updated"].item() == 0.0
        assert_all_moved(s0["critic"], s1["critic"])
        for name in ("actor", "actor_target", "critic_target"):
            assert_none_moved(s0[name], s1[name])
        assert all(p.grad is None for p in agent.actor.parameters())  # the critic step never touched the actor
        assert all(torch.isnan(m1[name]).all() for name in ("actor_loss", "bc_mse", "rl_weight", "q_pi_mean"))

        m2 = agent.update(batch)  # step 2: critic, actor, then both targets
        s2 = state_tensors(agent)
        assert m2["actor_updated"].item() == 1.0
        assert_all_moved(s1["critic"], s2["critic"])
        assert_all_moved(s1["actor"], s2["actor"])
        assert_soft_updated(s1["critic_target"], s2["critic"], s2["critic_target"], tau)
        assert_soft_updated(s1["actor_target"], s2["actor"], s2["actor_target"], tau)

        m3 = agent.update(batch)  # step 3: critic only; the actor's metrics are step 2's
        s3 = state_tensors(agent)
        for name in ("actor", "actor_target", "critic_target"):
            assert_none_moved(s2[name], s3[name])
        for name in ("actor_loss", "bc_mse", "rl_weight", "q_pi_mean"):
            assert torch.equal(m3[name], m2[name])
        assert not torch.equal(m3["critic_loss"], m2["critic_loss"])

    @pytest.mark.parametrize("algo", ["sac_bc", "znsac_bc", "sac"])
    def test_sac_family_everything_every_step(self, algo):
        tau = 0.3
        agent = make_agent(small(algo, actor_lr=0.1, critic_lr=0.1, alpha_lr=0.1, tau=tau), OBS, ACT, [0])
        s0 = state_tensors(agent)
        m = agent.update(random_batch(1))
        s1 = state_tensors(agent)
        assert m["actor_updated"].item() == 1.0
        assert_all_moved(s0["critic"], s1["critic"])
        assert_all_moved(s0["actor"], s1["actor"])
        assert_all_moved(s0["log_alpha"], s1["log_alpha"])
        assert_soft_updated(s0["critic_target"], s1["critic"], s1["critic_target"], tau)
        if algo == "sac":
            assert agent.actor_target is None  # standard SAC: a' from the current actor
        else:
            assert_soft_updated(s0["actor_target"], s1["actor"], s1["actor_target"], tau)
        assert torch.equal(m["alpha"], s0["log_alpha"][0].exp())  # the alpha this update used

    def test_fixed_alpha_does_not_move(self):
        agent = make_agent(small("sac_bc", auto_alpha=False, alpha_init=0.2), OBS, ACT, [0])
        m = agent.update(random_batch(1))
        assert agent.alpha_opt is None
        assert torch.equal(m["alpha"], torch.tensor([0.2]))
        assert agent.log_alpha.grad is None

    @pytest.mark.parametrize("algo", ALGOS)
    def test_actor_step_leaves_the_critic_alone(self, algo):
        """An update with an actor step leaves the critic (weights and grads) exactly as an
        update without one; the update without one leaves the actor and alpha untouched."""
        with_actor = make_agent(small(algo, policy_freq=1, actor_lr=0.1), OBS, ACT, [0])
        without_actor = make_agent(small(algo, policy_freq=10**6, actor_lr=0.1), OBS, ACT, [0])
        s0 = state_tensors(without_actor)
        batch = random_batch(1)
        with_actor.update(batch)
        without_actor.update(batch)
        for p, q in zip(with_actor.critic.parameters(), without_actor.critic.parameters(), strict=True):
            assert torch.equal(p, q) and torch.equal(p.grad, q.grad)
        assert_none_moved(s0["actor"], state_tensors(without_actor)["actor"])
        assert all(p.grad is None for p in without_actor.actor.parameters())
        if algo != "td3_bc":
            assert torch.equal(s0["log_alpha"][0], without_actor.log_alpha.detach())
            assert without_actor.log_alpha.grad is None
        assert all(p.requires_grad for p in with_actor.critic.parameters())  # unfrozen after the actor step

    @pytest.mark.parametrize("algo,reads_target", [("sac_bc", True), ("znsac_bc", True), ("sac", False)])
    def test_critic_target_reads_target_actor_iff_target_actor(self, algo, reads_target):
        a, b = (make_agent(small(algo), OBS, ACT, [0]) for _ in range(2))
        with torch.no_grad():
            for p in b.actor.parameters():
                p.add_(0.5)  # move only the *current* actor
        batch = random_batch(1)
        same = torch.equal(a.update(batch)["critic_loss"], b.update(batch)["critic_loss"])
        assert same == reads_target


# --------------------------------------------------------------------------- (2) reference losses


def _layers(net, member: int):
    """(W (in, out), b (out,)) of one member of a stacked MLP, copied out."""
    return [(l.weight[member].detach().clone(), l.bias[member, 0].detach().clone()) for l in net.layers]


def _mlp(x, layers):
    for i, (w, b) in enumerate(layers):
        x = x @ w + b
        if i < len(layers) - 1:
            x = x.clamp_min(0.0)
    return x


def _adam_first_step(params, grads, lr):
    """Adam's first step from zero moments: m_hat = g, v_hat = g^2, so p - lr g / (|g| + eps)."""
    return [p - lr * g / (g.abs() + 1e-8) for p, g in zip(params, grads)]


def _flat(layers):
    return [t for wb in layers for t in wb]


def _unflat(ts):
    return list(zip(ts[0::2], ts[1::2]))


def _agent_layers(agent, name, member):
    return _layers(getattr(agent, name).net, member)


def _assert_layers_close(net, member, layers, atol):
    for (w, b), l in zip(layers, net.net.layers, strict=True):
        torch.testing.assert_close(l.weight[member].detach(), w, rtol=0, atol=atol)
        torch.testing.assert_close(l.bias[member, 0].detach(), b, rtol=0, atol=atol)


def td3bc_reference(actor, actor_t, c1, c2, c1_t, c2_t, batch, noise, cfg):
    """One iteration of sfujim/TD3_BC's train() on plain tensors (batch of agent 0, its smoothing noise)."""
    s, a, r, s2, d = (x[0] for x in batch)
    tanh = lambda x: torch.tanh(x)  # noqa: E731  (max_action = 1)
    # critic
    with torch.no_grad():
        next_a = (tanh(_mlp(s2, actor_t)) + (noise * cfg.policy_noise).clamp(-cfg.noise_clip, cfg.noise_clip)).clamp(-1, 1)
        sa2 = torch.cat([s2, next_a], -1)
        target_q = torch.minimum(_mlp(sa2, c1_t), _mlp(sa2, c2_t))[:, 0]
        y = r + (1 - d) * cfg.gamma * target_q
    c_params = [t.clone().requires_grad_() for t in _flat(c1) + _flat(c2)]
    n = len(_flat(c1))
    sa = torch.cat([s, a], -1)
    q1, q2 = _mlp(sa, _unflat(c_params[:n]))[:, 0], _mlp(sa, _unflat(c_params[n:]))[:, 0]
    critic_loss = ((q1 - y) ** 2).mean() + ((q2 - y) ** 2).mean()  # F.mse_loss(Q1, y) + F.mse_loss(Q2, y)
    grads = torch.autograd.grad(critic_loss, c_params)
    new_c = [t.detach() for t in _adam_first_step(c_params, grads, cfg.critic_lr)]
    new_c1 = _unflat(new_c[:n])
    # actor, on the updated critic's Q1
    a_params = [t.clone().requires_grad_() for t in _flat(actor)]
    pi = tanh(_mlp(s, _unflat(a_params)))
    q = _mlp(torch.cat([s, pi], -1), new_c1)[:, 0]
    lmbda = 2.5 / q.abs().mean().detach()
    actor_loss = -lmbda * q.mean() + ((pi - a) ** 2).mean()
    new_actor = _unflat([t.detach() for t in _adam_first_step(
        a_params, torch.autograd.grad(actor_loss, a_params), cfg.actor_lr)])
    return dict(critic_loss=critic_loss.detach(), actor_loss=actor_loss.detach(), rl_weight=lmbda,
                bc_mse=((pi - a) ** 2).mean().detach(), q_pi_mean=q.mean().detach(),
                q_mean=torch.stack([q1, q2]).mean().detach(),
                new_critic=(new_c1, _unflat(new_c[n:])), new_actor=new_actor)


class TestTD3BCReference:
    def _setup(self, policy_freq):
        cfg = small("td3_bc", hidden=16, policy_freq=policy_freq, actor_lr=1e-3, critic_lr=1e-3, tau=0.1)
        agent = make_agent(cfg, OBS, ACT, [3])
        batch = random_batch(1, b=16, seed=5)
        weights = dict(actor=_agent_layers(agent, "actor", 0), actor_t=_agent_layers(agent, "actor_target", 0),
                       c1=_agent_layers(agent, "critic", 0), c2=_agent_layers(agent, "critic", 1),
                       c1_t=_agent_layers(agent, "critic_target", 0), c2_t=_agent_layers(agent, "critic_target", 1))
        g = torch.Generator()
        g.set_state(agent.generators[0].get_state())
        noise = torch.randn(16, ACT, generator=g)
        return cfg, agent, batch, weights, noise

    def test_full_iteration_matches_the_original(self):
        cfg, agent, batch, w, noise = self._setup(policy_freq=1)
        ref = td3bc_reference(**w, batch=batch, noise=noise, cfg=cfg)
        m = agent.update(batch)
        for name in ("critic_loss", "actor_loss", "rl_weight", "bc_mse", "q_pi_mean", "q_mean"):
            torch.testing.assert_close(m[name][0], ref[name], rtol=1e-5, atol=1e-6, msg=name)
        atol = 1e-5 * cfg.actor_lr * 100
        _assert_layers_close(agent.critic, 0, ref["new_critic"][0], atol)
        _assert_layers_close(agent.critic, 1, ref["new_critic"][1], atol)
        _assert_layers_close(agent.actor, 0, ref["new_actor"], atol)
        for (w_t, b_t), (w_new, b_new), l in zip(w["actor_t"], ref["new_actor"], agent.actor_target.net.layers):
            torch.testing.assert_close(l.weight[0], 0.1 * w_new + 0.9 * w_t, rtol=0, atol=atol)

    def test_critic_only_step_matches_the_original(self):
        cfg, agent, batch, w, noise = self._setup(policy_freq=2)
        ref = td3bc_reference(**w, batch=batch, noise=noise, cfg=cfg)
        m = agent.update(batch)
        torch.testing.assert_close(m["critic_loss"][0], ref["critic_loss"], rtol=1e-5, atol=1e-6)
        _assert_layers_close(agent.critic, 0, ref["new_critic"][0], 1e-6)
        _assert_layers_close(agent.actor, 0, w["actor"], 0)
        _assert_layers_close(agent.critic_target, 1, w["c2_t"], 0)


def _tanh_gaussian(out, noise):
    """Sample and log-prob of the tanh-Gaussian via torch.distributions (independent of networks.py)."""
    mean, log_std = out[:, :ACT], out[:, ACT:].clamp(-20.0, 2.0)
    tanh = D.TanhTransform(cache_size=1)
    u = mean + log_std.exp() * noise
    action = tanh(u)
    dist = D.TransformedDistribution(D.Normal(mean, log_std.exp()), [tanh], validate_args=False)
    return action, dist.log_prob(action).sum(-1)


def sac_reference(actor, c1, c2, c1_t, c2_t, batch, noise1, noise2, cfg, log_alpha0):
    """One SAC-BC / ZNSAC-BC / SAC iteration on plain tensors. At initialisation the target actor
    equals the actor, so the next action comes from ``actor`` in either case."""
    s, a, r, s2, d = (x[0] for x in batch)
    alpha = math.exp(log_alpha0) if cfg.auto_alpha else cfg.alpha_init
    with torch.no_grad():
        a2, logp2 = _tanh_gaussian(_mlp(s2, actor), noise1)
        sa2 = torch.cat([s2, a2], -1)
        v2 = torch.minimum(_mlp(sa2, c1_t), _mlp(sa2, c2_t))[:, 0]
        if cfg.entropy_in_target:
            v2 = v2 - alpha * logp2
        y = r + cfg.gamma * (1 - d) * v2
    c_params = [t.clone().requires_grad_() for t in _flat(c1) + _flat(c2)]
    n = len(_flat(c1))
    sa = torch.cat([s, a], -1)
    q1, q2 = _mlp(sa, _unflat(c_params[:n]))[:, 0], _mlp(sa, _unflat(c_params[n:]))[:, 0]
    critic_loss = 0.5 * ((q1 - y) ** 2).mean() + 0.5 * ((q2 - y) ** 2).mean()
    new_c = [t.detach() for t in _adam_first_step(c_params, torch.autograd.grad(critic_loss, c_params), cfg.critic_lr)]
    a_params = [t.clone().requires_grad_() for t in _flat(actor)]
    pi, logp = _tanh_gaussian(_mlp(s, _unflat(a_params)), noise2)
    sp = torch.cat([s, pi], -1)
    q_min = torch.minimum(_mlp(sp, _unflat(new_c[:n])), _mlp(sp, _unflat(new_c[n:])))[:, 0]
    q_alpha = q_min - alpha * logp
    mse = ((pi - a) ** 2).mean()
    if cfg.q_normalization == "mean_abs":  # eq (5), (7)
        weight = cfg.rho / q_alpha.abs().mean().detach()
        actor_loss = -weight * q_alpha.mean() + mse
    elif cfg.q_normalization == "zscore":  # eq (8), (9)
        sigma = q_alpha.std(unbiased=False)
        weight = cfg.rho / (sigma.detach() + 1e-6)
        actor_loss = -cfg.rho * ((q_alpha - q_alpha.mean().detach()) / (sigma + 1e-6)).mean() + mse
    else:  # SAC's own actor loss
        weight = torch.tensor(1.0)
        actor_loss = (alpha * logp - q_min).mean()
    new_actor = _unflat([t.detach() for t in _adam_first_step(
        a_params, torch.autograd.grad(actor_loss, a_params), cfg.actor_lr)])
    # temperature: d/dlog_alpha of -log_alpha * mean(logp + target_entropy)
    g_alpha = -(logp.detach() + (-ACT)).mean()
    new_log_alpha = log_alpha0 - cfg.alpha_lr * g_alpha / (g_alpha.abs() + 1e-8)
    return dict(critic_loss=critic_loss.detach(), actor_loss=actor_loss.detach(), rl_weight=weight,
                entropy=-logp.mean().detach(), soft_q_mu=q_alpha.mean().detach(),
                soft_q_sigma=q_alpha.std(unbiased=False).detach(), q_pi_mean=q_min.mean().detach(),
                new_actor=new_actor, new_log_alpha=new_log_alpha)


@pytest.mark.parametrize("algo,extra", [
    ("sac_bc", {}), ("znsac_bc", {}), ("sac", {}),
    ("sac_bc", dict(entropy_in_target=False, auto_alpha=False, alpha_init=0.2)),
], ids=["sac_bc", "znsac_bc", "sac", "sac_bc-fixed_alpha-no_entropy_in_target"])
def test_sac_family_iteration_matches_reference(algo, extra):
    cfg = small(algo, hidden=16, **extra)
    agent = make_agent(cfg, OBS, ACT, [2])
    batch = random_batch(1, b=16, seed=6)
    w = dict(actor=_agent_layers(agent, "actor", 0), c1=_agent_layers(agent, "critic", 0),
             c2=_agent_layers(agent, "critic", 1), c1_t=_agent_layers(agent, "critic_target", 0),
             c2_t=_agent_layers(agent, "critic_target", 1))
    g = torch.Generator()
    g.set_state(agent.generators[0].get_state())
    noise1, noise2 = torch.randn(16, ACT, generator=g), torch.randn(16, ACT, generator=g)  # a', then a_pi
    ref = sac_reference(**w, batch=batch, noise1=noise1, noise2=noise2, cfg=cfg,
                        log_alpha0=agent.log_alpha.item())
    m = agent.update(batch)
    for name in ("critic_loss", "actor_loss", "rl_weight", "entropy", "soft_q_mu", "soft_q_sigma", "q_pi_mean"):
        torch.testing.assert_close(m[name][0], ref[name].to(torch.float32), rtol=1e-4, atol=1e-5, msg=name)
    _assert_layers_close(agent.actor, 0, ref["new_actor"], atol=1e-3 * cfg.actor_lr)
    if cfg.auto_alpha:
        torch.testing.assert_close(agent.log_alpha.detach()[0], torch.tensor(ref["new_log_alpha"].item()))


class TestRLBCLoss:
    def _inputs(self):
        g = torch.Generator().manual_seed(0)
        q = torch.randn(2, 8, generator=g).requires_grad_()
        pi = (torch.rand(2, 8, ACT, generator=g) * 2 - 1).requires_grad_()
        return q, pi, torch.rand(2, 8, ACT, generator=g) * 2 - 1

    def test_sac_actor_loss_exactly(self):
        """rho 1, no normalisation, bc_weight 0: mean(alpha log pi - min Q) bit for bit."""
        g = torch.Generator().manual_seed(1)
        q_min, logp, alpha = torch.randn(2, 8, generator=g), torch.randn(2, 8, generator=g), torch.tensor([0.3, 0.7])
        _, pi, a = self._inputs()
        from znsac.equations import soft_q
        loss, weight = rl_bc_loss(soft_q(q_min, logp, alpha), pi, a, rho=torch.ones(2), normalization="none",
                                  zscore_eps=1e-6, bc_weight=0.0)
        assert torch.equal(loss, -(q_min - alpha[:, None] * logp).mean(-1))
        assert torch.equal(weight, torch.ones(2))

    def test_bc_weight_scales_only_the_bc_term(self):
        q, pi, a = self._inputs()
        rho = torch.tensor([1.0, 2.0])
        loss, lam = rl_bc_loss(q, pi, a, rho=rho, normalization="mean_abs", zscore_eps=1e-6, bc_weight=0.5)
        expected = -lam * q.mean(-1) + 0.5 * ((pi - a) ** 2).mean((-2, -1))
        torch.testing.assert_close(loss, expected)
        torch.testing.assert_close(lam, rho / q.detach().abs().mean(-1))
        (gq, gpi) = torch.autograd.grad(loss.sum(), (q, pi))
        torch.testing.assert_close(gq, -lam[:, None] / 8 * torch.ones_like(q))
        torch.testing.assert_close(gpi, 0.5 * 2 * (pi - a) / (8 * ACT))

    def test_zscore_acts_as_its_reported_weight(self):
        """The gradient of the eq (9) loss w.r.t. each Q is exactly -rl_weight / B (see equations.zscore)."""
        q, pi, a = self._inputs()
        loss, weight = rl_bc_loss(q, pi, a, rho=torch.tensor([2.5, 1.0]), normalization="zscore",
                                  zscore_eps=1e-6, bc_weight=1.0)
        (gq,) = torch.autograd.grad(loss.sum(), q)
        torch.testing.assert_close(gq, (-weight / 8)[:, None].expand_as(q), rtol=1e-5, atol=1e-7)
        torch.testing.assert_close(weight, torch.tensor([2.5, 1.0]) / (q.detach().std(-1, correction=0) + 1e-6))


@pytest.mark.parametrize("algo", ["td3_bc", "sac_bc"])
@pytest.mark.parametrize("normalization", ["mean_abs", "zscore", "none"])
def test_every_q_normalization_and_bc_weight_runs(algo, normalization):
    agent = make_agent(small(algo, q_normalization=normalization, bc_weight=0.5), OBS, ACT, [0, 1], rho=[1.0, 3.0])
    for step in range(2):
        m = agent.update(random_batch(2, seed=step), diagnostics=True)
    assert all(torch.isfinite(v).all() for v in m.values())
    if normalization == "none":
        assert torch.equal(m["rl_weight"], torch.tensor([1.0, 3.0]))
    if normalization == "zscore" and algo == "sac_bc":
        torch.testing.assert_close(m["rl_weight"], torch.tensor([1.0, 3.0]) / (m["soft_q_sigma"] + 1e-6))
    torch.testing.assert_close(m["half_lam"], m["rl_weight"] / 2)


def test_first_head_is_q1():
    agent = make_agent(small("td3_bc"), OBS, ACT, [0, 1, 2])
    obs, act = torch.randn(3, 9, OBS), torch.rand(3, 9, ACT)
    torch.testing.assert_close(first_head(agent.critic, obs, act), agent.critic(obs, act)[:, 0])


# --------------------------------------------------------------------------- (3), (4) learning


@pytest.mark.parametrize("algo", OFFLINE)
def test_rho_zero_is_behavioural_cloning(algo):
    data = bc_dataset()
    cfg = small(algo, actor_lr=3e-3, policy_freq=1)
    agent = make_agent(cfg, OBS, ACT, [0], rho=0.0)
    obs, actions = data.data[0][None], data.data[1][None]
    before = (agent.act(obs) - actions).pow(2).mean().item()
    for _ in range(600):
        m = agent.update(data.sample(1, 64))
    after = (agent.act(obs) - actions).pow(2).mean().item()
    assert m["rl_weight"].item() == 0.0
    assert before > 0.05 and after < 0.01, (before, after)


@pytest.mark.parametrize("algo", OFFLINE)
def test_one_step_task_finds_the_best_in_support_action(algo):
    """done = 1, r = 1 - |a - a*|^2 with a* = (0.5, -0.4), data actions uniform on [-0.8, 0.8]^2
    independently of the state: the policy should leave the data mean (0) for a*."""
    g = torch.Generator().manual_seed(1)
    n = 1024
    obs = torch.randn(n, OBS, generator=g)
    action = (torch.rand(n, ACT, generator=g) * 2 - 1) * 0.8
    best = torch.tensor([0.5, -0.4])
    reward = 1 - ((action - best) ** 2).sum(-1)
    data = Dataset(obs, action, reward, torch.randn(n, OBS, generator=g), torch.ones(n), seed=1)
    agent = make_agent(small(algo, hidden=64, actor_lr=1e-3, critic_lr=1e-3), OBS, ACT, [0])
    for _ in range(1000):
        agent.update(data.sample(1, 128))
    learned = agent.act(obs[None])[0]
    to_best = (learned - best).norm(dim=-1).mean()
    to_mean = (learned - action.mean(0)).norm(dim=-1).mean()
    assert to_best < 0.6 * to_mean, (to_best.item(), to_mean.item(), learned.mean(0))


# --------------------------------------------------------------------------- (5) stacking


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("rho", [None, [0.5, 2.5, 5.0]], ids=["config_rho", "rho_per_agent"])
def test_stack_of_three_equals_three_single_agents(algo, rho):
    seeds = [0, 1, 2]
    cfg = small(algo)
    stack = make_agent(cfg, OBS, ACT, seeds, rho=rho)
    singles = [make_agent(cfg, OBS, ACT, [s], rho=None if rho is None else rho[k]) for k, s in enumerate(seeds)]
    for step in range(4):
        batch = random_batch(3, seed=step)
        m_stack = stack.update(batch, diagnostics=step == 3)
        m_singles = [agent.update(agent_batch(batch, k), diagnostics=step == 3) for k, agent in enumerate(singles)]
        assert_metrics_close(m_stack, {n: torch.cat([m[n] for m in m_singles]) for n in m_stack})
    s_stack = state_tensors(stack)
    for k, agent in enumerate(singles):
        for name, tensors in state_tensors(agent).items():
            members = slice(2 * k, 2 * k + 2) if name.startswith("critic") else slice(k, k + 1)
            for p_stack, p_single in zip(s_stack[name], tensors, strict=True):
                torch.testing.assert_close(p_stack[members], p_single, rtol=1e-5, atol=1e-5)


def test_stochastic_act_of_a_stack_equals_single_agents():
    stack = make_agent(small("sac_bc"), OBS, ACT, [0, 1])
    singles = [make_agent(small("sac_bc"), OBS, ACT, [s]) for s in (0, 1)]
    obs = torch.randn(2, 5, OBS)
    a = stack.act(obs, deterministic=False)
    for k, agent in enumerate(singles):
        torch.testing.assert_close(a[k:k + 1], agent.act(obs[k:k + 1], deterministic=False))
    assert not torch.allclose(stack.act(obs, deterministic=False), a)  # fresh noise each call
    assert torch.equal(stack.act(obs), stack.act(obs))
    assert a.shape == (2, 5, ACT) and a.abs().max() <= 1.0


def test_td3bc_act():
    agent = make_agent(small("td3_bc"), OBS, ACT, [0, 1], max_action=2.0)
    a = agent.act(torch.randn(2, 7, OBS))
    assert a.shape == (2, 7, ACT) and not a.requires_grad and a.abs().max() <= 2.0
    with pytest.raises(ValueError, match="deterministic"):
        agent.act(torch.randn(2, 7, OBS), deterministic=False)


# --------------------------------------------------------------------------- (6) exact resume


@pytest.mark.parametrize("algo", ALGOS)
def test_state_dict_resume_is_bit_identical(algo):
    cfg = small(algo)
    uninterrupted = make_agent(cfg, OBS, ACT, [0, 1])
    first = make_agent(cfg, OBS, ACT, [0, 1])
    batches = [random_batch(2, seed=i) for i in range(7)]
    for b in batches[:4]:  # resume after an actor step: TD3-BC's update 5 reports update 4's actor metrics
        uninterrupted.update(b)
        first.update(b)
    buffer = io.BytesIO()
    torch.save(first.state_dict(), buffer)
    buffer.seek(0)
    resumed = make_agent(cfg, OBS, ACT, [7, 8], rho=1.0)  # other seeds, other rho: all overwritten
    resumed.load_state_dict(torch.load(buffer, weights_only=True))
    assert resumed.steps == 4
    for b in batches[4:]:
        m_u, m_r = uninterrupted.update(b, diagnostics=True), resumed.update(b, diagnostics=True)
        for name in m_u:
            torch.testing.assert_close(m_r[name], m_u[name], rtol=0, atol=0, equal_nan=True, msg=name)
    for name, tensors in state_tensors(uninterrupted).items():
        for p, q in zip(tensors, state_tensors(resumed)[name], strict=True):
            assert torch.equal(p, q), name
    assert torch.equal(uninterrupted.act(batches[0].obs, deterministic=algo == "td3_bc"),
                       resumed.act(batches[0].obs, deterministic=algo == "td3_bc"))


def test_load_refuses_another_algorithm_or_k():
    d = make_agent(small("sac_bc"), OBS, ACT, [0]).state_dict()
    with pytest.raises(ConfigError, match="checkpoint"):
        make_agent(small("znsac_bc"), OBS, ACT, [0]).load_state_dict(d)
    with pytest.raises(ConfigError, match="K=1"):
        make_agent(small("sac_bc"), OBS, ACT, [0, 1]).load_state_dict(d)


def test_make_agent_validates_rho_and_seeds():
    with pytest.raises(ConfigError, match="rho"):
        make_agent(small("td3_bc"), OBS, ACT, [0, 1], rho=[1.0])
    with pytest.raises(ConfigError, match="rho"):
        make_agent(small("td3_bc"), OBS, ACT, [0], rho=-1.0)
    with pytest.raises(ConfigError, match="seeds"):
        make_agent(small("td3_bc"), OBS, ACT, [])
    assert isinstance(make_agent(small("td3_bc"), OBS, ACT, [0]), TD3BCAgent)
    assert all(isinstance(make_agent(small(a), OBS, ACT, [0]), SACBCAgent) for a in ("sac_bc", "znsac_bc", "sac"))
    assert torch.equal(make_agent(small("sac"), OBS, ACT, [0, 1]).rho, torch.tensor([1.0, 1.0]))


def test_update_checks_batch_shapes():
    agent = make_agent(small("td3_bc"), OBS, ACT, [0, 1])
    with pytest.raises(ValueError, match="batch.obs"):
        agent.update(random_batch(1))


# --------------------------------------------------------------------------- (7) long runs


@pytest.mark.parametrize("algo", ALGOS)
def test_2000_steps_finite(algo):
    data = bc_dataset()
    agent = make_agent(small(algo), OBS, ACT, [0])
    for _ in range(2000):
        m = agent.update(data.sample(1, 32))
    expected = set(METRICS) | (set(SAC_METRICS) if algo != "td3_bc" else set())
    assert set(m) == expected
    for name, value in m.items():
        assert value.shape == (1,) and not value.requires_grad and torch.isfinite(value).all(), name
    assert agent.steps == 2000


# --------------------------------------------------------------------------- (8) diagnostics


@pytest.mark.parametrize("algo", ALGOS)
def test_diagnostics_present_bounded_and_harmless(algo):
    cfg = small(algo, policy_freq=2)
    plain, diag = make_agent(cfg, OBS, ACT, [0, 1]), make_agent(cfg, OBS, ACT, [0, 1])
    for step in range(3):  # steps 1 and 3 without, step 2 with an actor step
        batch = random_batch(2, seed=step)
        m_plain, m = plain.update(batch), diag.update(batch, diagnostics=True)
        assert set(DIAGNOSTICS) <= set(m) and not set(DIAGNOSTICS) & set(m_plain)
        for name in DIAGNOSTICS:
            assert m[name].shape == (2,) and torch.isfinite(m[name]).all(), name
        for name in ("sign_agree_exact", "sign_agree_eq4"):
            assert ((0 <= m[name]) & (m[name] <= 1)).all()
        assert (m["pi_minus_a_q10"] <= m["pi_minus_a_q50"]).all() and (m["pi_minus_a_q50"] <= m["pi_minus_a_q90"]).all()
        for name in m_plain:
            torch.testing.assert_close(m[name], m_plain[name], rtol=0, atol=0, equal_nan=True)
    for name, tensors in state_tensors(plain).items():  # asking for diagnostics changed nothing
        for p, q in zip(tensors, state_tensors(diag)[name]):
            assert torch.equal(p, q), name


def test_diagnostics_values_td3bc():
    """On TD3-BC's first (critic-only) update the diagnostics use the current actor and the
    just-updated critic: recompute them here by hand."""
    agent = make_agent(small("td3_bc"), OBS, ACT, [0])
    batch = random_batch(1)
    m = agent.update(batch, diagnostics=True)
    pi = agent.actor(batch.obs).detach().requires_grad_()
    q1 = agent.critic(batch.obs, pi)[:, 0]
    (dq,) = torch.autograd.grad(q1.sum(), pi)
    lam = 2.5 / q1.detach().abs().mean()
    diff = pi.detach() - batch.action
    exact = lam * dq - 2.0 / ACT * diff
    eq4 = dq * (lam - 2.0 * diff)
    torch.testing.assert_close(m["half_lam"][0], lam / 2)
    torch.testing.assert_close(m["dq_da_abs_mean"][0], dq.abs().mean())
    torch.testing.assert_close(m["sign_agree_exact"][0], (exact.sign() == dq.sign()).float().mean())
    torch.testing.assert_close(m["sign_agree_eq4"][0], (eq4.sign() == dq.sign()).float().mean())
    torch.testing.assert_close(m["pi_minus_a_mean"][0], diff.mean())
    torch.testing.assert_close(m["pi_minus_a_q50"][0], diff.flatten().quantile(0.5))


# --------------------------------------------------------------------------- (9) bf16


@pytest.mark.parametrize("algo", ALGOS)
def test_bf16_close_to_fp32(algo):
    fp32 = make_agent(small(algo, hidden=64), OBS, ACT, [0])
    bf16 = make_agent(small(algo, hidden=64, precision="bf16"), OBS, ACT, [0])
    assert all(p.dtype == torch.float32 for p in bf16.actor.parameters())  # weights stay fp32
    batch = random_batch(1, b=64)
    for _ in range(2):  # the second update has TD3-BC's actor step
        m32, m16 = fp32.update(batch), bf16.update(batch)
    for name in ("critic_loss", "actor_loss", "q_mean", "bc_mse"):
        assert torch.isfinite(m16[name]).all() and m16[name].dtype == torch.float32
        torch.testing.assert_close(m16[name], m32[name], rtol=5e-2, atol=5e-2, msg=name)
    for _ in range(20):
        m16 = bf16.update(batch)
    assert all(torch.isfinite(v).all() for v in m16.values())
