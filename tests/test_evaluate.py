"""Tests of znsac.evaluate: lockstep evaluation equals a plain sequential Gymnasium loop."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from znsac.errors import ConfigError
from znsac.evaluate import (LockstepEnvs, actor_act_fn, episode_seeds, evaluate_episodes, evaluate_policy, make_env,
                            resolve_env_id)
from znsac.networks import TanhGaussianActor, make_generators

torch.set_num_threads(1)

RNG = np.random.default_rng(0)
W_HOPPER = RNG.normal(scale=0.5, size=(11, 3)).astype(np.float32)


def linear_policy(obs: np.ndarray) -> np.ndarray:
    """tanh(obs @ W) row by row (an elementwise product and a sum, so batching cannot change bits)."""
    return np.tanh((obs[..., :, None] * W_HOPPER).sum(-2))


def falling_policy(obs: np.ndarray) -> np.ndarray:
    """Full torque on every joint: the hopper falls within a few dozen steps."""
    return np.ones(obs.shape[:-1] + (3,), dtype=np.float32)


def sequential_returns(policy, env_id, seeds, max_steps, env_kwargs=None):
    """The reference: one gymnasium.make env per episode, reset with its seed, stepped to the end."""
    returns, lengths = [], []
    for s in seeds:
        env = gym.make(env_id, max_episode_steps=max_steps, **(env_kwargs or {}))
        obs, _ = env.reset(seed=int(s))
        total, t = 0.0, 0
        while True:
            action = policy(obs.astype(np.float32)[None, None])[0, 0]
            obs, reward, terminated, truncated, _ = env.step(action.astype(np.float32))
            total += reward
            t += 1
            if terminated or truncated:
                break
        returns.append(total)
        lengths.append(t)
        env.close()
    return np.array(returns), np.array(lengths)


class TestEvaluatePolicy:
    def test_equals_sequential_gymnasium_loop(self):
        got = evaluate_policy(linear_policy, "Hopper-v5", episodes=4, seed=100, max_steps=120)
        want, _ = sequential_returns(linear_policy, "Hopper-v5", 100 + np.arange(4), 120)
        np.testing.assert_array_equal(got[0], want)

    def test_reproducible_and_seed_dependent(self):
        a = evaluate_policy(linear_policy, "hopper", episodes=3, seed=7, max_steps=60)
        b = evaluate_policy(linear_policy, "hopper", episodes=3, seed=7, max_steps=60)
        c = evaluate_policy(linear_policy, "hopper", episodes=3, seed=8, max_steps=60)
        np.testing.assert_array_equal(a, b)
        # seed 8's episodes are seed 7's shifted by one
        np.testing.assert_array_equal(a[0, 1:], c[0, :2])
        assert a[0, 0] != c[0, 0]

    def test_shape_and_seed_layout(self):
        seen = []

        def policy(obs):
            seen.append(obs.shape)
            return linear_policy(obs)

        r = evaluate_policy(policy, "Hopper-v5", episodes=3, seed=0, n_agents=2, max_steps=20)
        assert r.shape == (2, 3) and r.dtype == np.float64
        assert set(seen) == {(2, 3, 11)}
        flat = evaluate_policy(linear_policy, "Hopper-v5", episodes=6, seed=0, max_steps=20)
        np.testing.assert_array_equal(r.reshape(-1), flat[0])
        # per-agent seeds: agent k sees seeds[k] + j, as a single run with that seed would
        per_agent = evaluate_policy(linear_policy, "Hopper-v5", episodes=3, seed=[0, 0], n_agents=2,
                                    max_steps=20)
        np.testing.assert_array_equal(per_agent[0], per_agent[1])
        np.testing.assert_array_equal(episode_seeds([5, 9], 2, 2), [[5, 6], [9, 10]])

    def test_early_termination_counts_first_episode_only(self):
        seeds = 3 + np.arange(3)
        want, lengths = sequential_returns(falling_policy, "Hopper-v5", seeds, 1000)
        assert (lengths < 200).all()  # it really fell
        got = evaluate_episodes(falling_policy, "Hopper-v5", episodes=3, seed=3)
        np.testing.assert_array_equal(got.returns[0], want)
        np.testing.assert_array_equal(got.lengths[0], lengths)  # the steps until the fall
        assert got.lengths.dtype == np.int64
        np.testing.assert_array_equal(evaluate_policy(falling_policy, "Hopper-v5", episodes=3, seed=3), got.returns)

    def test_max_steps_truncates(self):
        env = gym.make("HalfCheetah-v5")
        obs, _ = env.reset(seed=0)
        total = 0.0
        for _ in range(25):
            obs, reward, *_ = env.step(np.zeros(6, np.float32))
            total += reward
        got = evaluate_episodes(lambda o: np.zeros(o.shape[:-1] + (6,)), "HalfCheetah-v5", episodes=1,
                                seed=0, max_steps=25)
        assert got.returns[0, 0] == total and got.lengths[0, 0] == 25

    def test_actor_act_fn_shapes_and_sampling(self):
        actor = TanhGaussianActor(make_generators([0, 1]), 11, 3, hidden=(8, 8))
        det = evaluate_policy(actor_act_fn(actor), "Hopper-v5", episodes=2, n_agents=2, max_steps=30)
        s1 = evaluate_policy(actor_act_fn(actor, deterministic=False, seed=3), "Hopper-v5",
                             episodes=2, n_agents=2, max_steps=30)
        s2 = evaluate_policy(actor_act_fn(actor, deterministic=False, seed=3), "Hopper-v5",
                             episodes=2, n_agents=2, max_steps=30)
        assert det.shape == (2, 2)
        np.testing.assert_array_equal(s1, s2)
        assert not np.array_equal(s1, det)

    def test_bad_arguments(self):
        with pytest.raises(ConfigError, match="unknown task"):
            resolve_env_id("pogo")
        with pytest.raises(ConfigError, match="episodes"):
            evaluate_policy(linear_policy, "hopper", episodes=0)
        with pytest.raises(ConfigError, match="one seed per agent"):
            episode_seeds([1, 2, 3], 2, 4)


def test_make_env_and_lockstep_time_limit():
    env = make_env("walker2d", seed=1)
    assert env.spec.id == "Walker2d-v5"
    envs = LockstepEnvs("HalfCheetah-v5", 1, max_steps=3)
    envs.reset(0, seed=0)
    flags = [envs.step(0, np.zeros(6, np.float32))[3] for _ in range(3)]
    assert flags == [False, False, True]
    qpos, qvel = envs.state(0)
    assert qpos.shape == (9,) and qvel.shape == (9,)
