"""Policy evaluation on Gymnasium MuJoCo tasks: many seeded episodes stepped in lockstep.

``evaluate_episodes`` runs ``n_agents * episodes`` environments side by side, each reset once with
its own fixed seed, with one batched call of the policy per step, and returns every environment's
undiscounted return and length of its *first* episode (``evaluate_policy``: the returns alone).
The same seeds are used at every call, so two evaluations of the same policy give the same numbers
(the original TD3-BC seeds its evaluation env with ``seed + 100``: the caller passes that).

The environments are made with ``gymnasium.make`` and stepped through ``env.unwrapped`` with the
time limit (the spec's ``max_episode_steps``, at most ``max_steps``) counted here: the wrappers
that ``gymnasium.make`` adds only check call order and count steps, so the observations and
rewards are those of the wrapped env (a test compares them with a plain ``gymnasium.make`` loop),
and skipping them makes each step ~30 % cheaper on HalfCheetah. An environment whose episode has
ended is no longer stepped: there are no autoreset continuations to ignore.

``make_env`` is the single place where the project makes an environment; ``LockstepEnvs`` is the
stepping machinery shared with ``znsac.generate``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from znsac.config import EPISODE_STEPS
from znsac.errors import ConfigError

#: ``act_fn(obs (n_agents, episodes, obs_dim) float32) -> actions (n_agents, episodes, act_dim)``.
ActFn = Callable[[np.ndarray], np.ndarray]


def resolve_env_id(env: str) -> str:
    """The Gymnasium id for a task key (``"hopper"`` -> ``"Hopper-v5"``) or a Gymnasium id as is.

    Raises:
      ConfigError: ``env`` is neither a task of ``znsac.data.TASKS`` nor a registered Gymnasium id.
    """
    from znsac.data import TASKS  # lazily: data is a sibling layer

    key = str(env).strip()
    if key.lower() in TASKS:
        return TASKS[key.lower()].gym_id
    if key in gym.registry:
        return key
    raise ConfigError(
        f"env: unknown task {env!r}; use one of {', '.join(TASKS)} or a registered Gymnasium id"
    )


def make_env(env_id: str, env_kwargs: dict[str, Any] | None = None, seed: int | None = None) -> gym.Env:
    """Make one environment: ``gymnasium.make(env_id, **env_kwargs)``.

    Args:
      env_id: a Gymnasium id (``"Hopper-v5"``) or a task key (``"hopper"``).
      env_kwargs: keyword arguments for ``gymnasium.make`` (e.g. Ant-v5's
        ``include_cfrc_ext_in_observation``).
      seed: if given, the env is reset once with it and its action space seeded with it.

    Returns:
      The wrapped Gymnasium environment.
    """
    env = gym.make(resolve_env_id(env_id), **(env_kwargs or {}))
    if seed is not None:
        env.reset(seed=int(seed))
        env.action_space.seed(int(seed))
    return env


class LockstepEnvs:
    """``n`` environments stepped in lockstep through ``env.unwrapped``, time limit counted here.

    Each lane ``i`` holds one episode at a time. ``reset(i, seed)`` starts a new episode in lane
    ``i``; ``step(actions, lanes)`` steps the given lanes only. Observations are returned as the
    environment produces them (float64); callers cast.

    Args:
      env_id, env_kwargs: as for ``make_env``.
      n: number of lanes.
      max_steps: episode length limit; the env spec's ``max_episode_steps`` if that is smaller.
    """

    def __init__(self, env_id: str, n: int, env_kwargs: dict[str, Any] | None = None,
                 max_steps: int | None = None):
        if n < 1:
            raise ConfigError(f"n: need at least one environment, got {n}")
        self.env_id = resolve_env_id(env_id)
        self.env_kwargs = dict(env_kwargs or {})
        self.envs = [make_env(self.env_id, self.env_kwargs) for _ in range(n)]
        self.raw = [e.unwrapped for e in self.envs]
        spec_limit = self.envs[0].spec.max_episode_steps if self.envs[0].spec else None
        limits = [x for x in (spec_limit, max_steps) if x is not None]
        self.max_steps = int(min(limits)) if limits else None
        self.obs_dim = int(np.prod(self.envs[0].observation_space.shape))
        self.act_dim = int(np.prod(self.envs[0].action_space.shape))
        self.t = np.zeros(n, dtype=np.int64)  # steps taken in each lane's current episode

    def __len__(self) -> int:
        return len(self.raw)

    def reset(self, i: int, seed: int) -> np.ndarray:
        """Start a new episode in lane ``i`` with ``reset(seed=seed)``; returns its first observation."""
        obs, _ = self.raw[i].reset(seed=int(seed))
        self.t[i] = 0
        return obs

    def step(self, i: int, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool]:
        """Step lane ``i``: ``(next_obs, reward, terminated, truncated)``.

        ``truncated`` is True when the time limit ends the episode and the task did not.
        """
        obs, reward, terminated, _, _ = self.raw[i].step(action)
        self.t[i] += 1
        truncated = (not terminated) and self.max_steps is not None and self.t[i] >= self.max_steps
        return obs, float(reward), bool(terminated), bool(truncated)

    def state(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """``(qpos, qvel)`` copies of lane ``i``'s current MuJoCo state."""
        data = self.raw[i].data
        return data.qpos.copy(), data.qvel.copy()

    def close(self) -> None:
        for env in self.envs:
            env.close()


def episode_seeds(seed: int | Sequence[int], n_agents: int, episodes: int) -> np.ndarray:
    """The reset seed of every evaluation episode, ``(n_agents, episodes)`` int64.

    An int ``seed`` gives environment ``i = agent * episodes + episode`` the seed ``seed + i``; a
    sequence of ``n_agents`` seeds gives agent ``k``'s episode ``j`` the seed ``seed[k] + j`` (so
    agent ``k`` of a stack is evaluated on the episodes a single run with seed ``seed[k]`` sees).
    """
    if np.ndim(seed) == 0:
        return int(seed) + np.arange(n_agents * episodes, dtype=np.int64).reshape(n_agents, episodes)
    seeds = np.asarray(seed, dtype=np.int64)
    if seeds.shape != (n_agents,):
        raise ConfigError(f"seed: need one seed per agent ({n_agents}), got {seeds.shape[0]}")
    return seeds[:, None] + np.arange(episodes, dtype=np.int64)[None, :]


@dataclass(frozen=True)
class Episodes:
    """What ``evaluate_episodes`` measured, ``(n_agents, episodes)`` each: ``returns`` (float64, undiscounted)
    and ``lengths`` (int64, the steps each episode lasted: below the time limit when the task terminated it,
    e.g. a fall)."""

    returns: np.ndarray
    lengths: np.ndarray


def evaluate_episodes(
    act_fn: ActFn,
    env_id: str,
    episodes: int = 10,
    seed: int | Sequence[int] = 0,
    n_agents: int = 1,
    env_kwargs: dict[str, Any] | None = None,
    max_steps: int = EPISODE_STEPS,
) -> Episodes:
    """Returns and lengths of ``episodes`` seeded episodes for each of ``n_agents`` policies.

    Args:
      act_fn: ``act_fn(obs) -> actions``, ``obs`` float32 ``(n_agents, episodes, obs_dim)``, actions
        ``(n_agents, episodes, act_dim)``. Called once per step with every environment's latest
        observation (environments whose episode has ended keep their last one; their actions are
        ignored). Actions are cast to float32 and passed to the env unclipped (tanh policies are
        inside the [-1, 1] action space of all four tasks).
      env_id: a Gymnasium id or a task key (``"hopper"``).
      episodes: episodes per agent.
      seed: reset seeds, see ``episode_seeds``; the same at every call, so results reproduce.
      n_agents: number of stacked policies ``act_fn`` evaluates at once.
      env_kwargs: keyword arguments for ``gymnasium.make``.
      max_steps: episode length limit (at most the task's own, ``config.EPISODE_STEPS`` for the four tasks).

    Returns:
      ``Episodes``: the return and length of each environment's first episode, ``(n_agents, episodes)``.
    """
    if episodes < 1 or n_agents < 1:
        raise ConfigError(f"episodes, n_agents: need >= 1, got {episodes}, {n_agents}")
    seeds = episode_seeds(seed, n_agents, episodes).reshape(-1)
    envs = LockstepEnvs(env_id, n_agents * episodes, env_kwargs, max_steps)
    try:
        obs = np.stack([envs.reset(i, s) for i, s in enumerate(seeds)]).astype(np.float32)
        returns = np.zeros(len(envs), dtype=np.float64)
        lengths = np.zeros(len(envs), dtype=np.int64)
        alive = np.ones(len(envs), dtype=bool)
        shape = (n_agents, episodes, envs.obs_dim)
        while alive.any():
            actions = np.asarray(act_fn(obs.reshape(shape)), dtype=np.float32)
            actions = actions.reshape(len(envs), envs.act_dim)
            for i in np.flatnonzero(alive):
                next_obs, reward, terminated, truncated = envs.step(i, actions[i])
                returns[i] += reward
                lengths[i] += 1
                obs[i] = next_obs
                if terminated or truncated:
                    alive[i] = False
        return Episodes(returns.reshape(n_agents, episodes), lengths.reshape(n_agents, episodes))
    finally:
        envs.close()


def evaluate_policy(act_fn: ActFn, env_id: str, *args, **kwargs) -> np.ndarray:
    """``(n_agents, episodes)`` float64: the undiscounted returns of ``evaluate_episodes`` (same arguments)."""
    return evaluate_episodes(act_fn, env_id, *args, **kwargs).returns


def actor_act_fn(actor, deterministic: bool = True, seed: int = 0, obs_transform=None) -> ActFn:
    """An ``act_fn`` for ``evaluate_policy`` from a stacked ``TanhGaussianActor``.

    Args:
      actor: ``znsac.networks.TanhGaussianActor`` (or anything with its ``forward(obs, generator,
        deterministic)``) of ``K = n_agents`` stacked policies.
      deterministic: act with ``tanh(mean)``; otherwise sample, with noise from one
        ``torch.Generator`` seeded with ``seed`` when the act_fn is made (never the agent's own
        generators, so evaluating does not move a training run's random streams).
      obs_transform: optional function applied to the float32 observation tensor first (e.g.
        state normalization).
    """
    import torch

    generator = None
    if not deterministic:
        param = next(actor.parameters())
        generator = torch.Generator(device=param.device)
        generator.manual_seed(int(seed))

    def act(obs: np.ndarray) -> np.ndarray:
        param = next(actor.parameters())
        with torch.no_grad():
            x = torch.as_tensor(obs, dtype=torch.float32, device=param.device)
            if obs_transform is not None:
                x = obs_transform(x)
            action, _ = actor(x, generator=generator, deterministic=deterministic)
        return action.cpu().numpy()

    return act


__all__ = ["ActFn", "Episodes", "LockstepEnvs", "actor_act_fn", "episode_seeds", "evaluate_episodes", "evaluate_policy",
           "make_env", "resolve_env_id"]
