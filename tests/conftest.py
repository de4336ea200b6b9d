"""Shared fixtures: small datasets made by the project's own generator."""

import pytest
import torch


@pytest.fixture(scope="session")
def hopper_random(tmp_path_factory):
    """A 3,000-sample hopper-random dataset of ours (uniform random actions on Hopper-v5)."""
    from znsac import generate

    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("datasets")
    return generate.make_dataset("hopper-random", out_dir=out, size=3000, progress=False,
                                 manifest=out / "manifest.json")
