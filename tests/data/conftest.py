from __future__ import annotations

import pytest

from torchrl_sorl.data import generate_ogbench_dataset


@pytest.fixture(scope="session")
def cube_npz(tmp_path_factory):
    """A tiny cube-single play dataset (2 train + 1 val episodes of 60 steps) from our generator."""
    out = tmp_path_factory.mktemp("ogbench") / "cube-single-play-v0.npz"
    generate_ogbench_dataset(
        "cube-single-play-v0", out, num_episodes=2, num_val_episodes=1, max_episode_steps=60,
        seed=0, progress=False,
    )  # fmt: skip
    return out


@pytest.fixture(scope="session")
def maze_npz(tmp_path_factory):
    """A tiny pointmaze-medium navigate dataset (3 train + 1 val episodes of 200 steps)."""
    out = tmp_path_factory.mktemp("ogbench") / "pointmaze-medium-navigate-v0.npz"
    generate_ogbench_dataset(
        "pointmaze-medium-navigate-v0", out, num_episodes=3, num_val_episodes=1,
        max_episode_steps=200, seed=0, progress=False,
    )  # fmt: skip
    return out
