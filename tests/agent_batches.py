"""Synthetic stacked batches shared by the agent tests (tests/test_agents.py, tests/test_baselines.py)."""

import torch

from znsac.agents import Batch

OBS, ACT = 4, 2


def random_batch(k: int, b: int = 32, seed: int = 0) -> Batch:
    """A ``(K, B, ...)`` batch of random transitions; actions in [-1, 1], about 30% terminal."""
    g = torch.Generator().manual_seed(seed)
    return Batch(
        obs=torch.randn(k, b, OBS, generator=g),
        action=torch.rand(k, b, ACT, generator=g) * 2 - 1,
        reward=torch.randn(k, b, generator=g),
        next_obs=torch.randn(k, b, OBS, generator=g),
        done=(torch.rand(k, b, generator=g) < 0.3).float(),
    )


def agent_batch(batch: Batch, k: int) -> Batch:
    """Agent k's slice of a stacked batch, as a K = 1 batch."""
    return Batch(*(x[k:k + 1] for x in batch))
