"""Offline datasets for SORL as TorchRL replay buffers: OGBench, Minari, plain arrays, and generators.

>>> from torchrl_sorl.data import replay_buffer_from_arrays
>>> import numpy as np
>>> rb = replay_buffer_from_arrays(np.zeros((8, 3)), np.zeros((8, 2)), np.zeros(8),
...                                np.zeros((8, 3)), np.zeros(8), batch_size=4)
>>> rb.sample()["action"].shape
torch.Size([4, 2])
"""

from __future__ import annotations

from torchrl_sorl.data.arrays import (
    buffer_from_tensordict,
    load_arrays,
    replay_buffer_from_arrays,
    transitions_to_tensordict,
)
from torchrl_sorl.data.generation import generate_ogbench_dataset
from torchrl_sorl.data.minari import load_minari, make_minari_dataset
from torchrl_sorl.data.ogbench import OGBenchName, load_ogbench, register

register()  # load_dataset("ogbench:<name>") through TorchRL's dataset registry

__all__ = [
    "OGBenchName",
    "buffer_from_tensordict",
    "generate_ogbench_dataset",
    "load_arrays",
    "load_minari",
    "load_ogbench",
    "make_minari_dataset",
    "replay_buffer_from_arrays",
    "transitions_to_tensordict",
]
