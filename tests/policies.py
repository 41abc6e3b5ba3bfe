"""Scripted TorchRL policies for the trainer-infrastructure tests."""

from __future__ import annotations

import numpy as np
import torch
from ogbench.manipspace.oracles.markov.cube_markov import CubeMarkovOracle
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import RandomPolicy


class CubeOraclePolicy(TensorDictModuleBase):
    """OGBench's closed-loop cube oracle (its 'noisy' dataset generator, without the noise) as a TorchRL policy.

    The oracle reads privileged simulator state, so it holds the single underlying gym env; in task mode the
    target is the env's goal marker, which OGBench's data-collection info would otherwise provide.
    """

    def __init__(self, env: EnvBase) -> None:
        super().__init__()
        self.in_keys = ["observation"]
        self.out_keys = ["action"]
        gym_env = env.base_env._env
        self._sim = gym_env.unwrapped
        self._oracle = CubeMarkovOracle(env=gym_env, min_norm=0.4)
        self._oracle.reset(None, None)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        sim = self._sim
        info = sim.compute_ob_info()
        info["privileged/target_block"] = 0
        info["privileged/target_block_pos"] = sim._data.mocap_pos[
            sim._cube_target_mocap_ids[0]
        ].copy()
        info["privileged/target_block_yaw"] = np.zeros(1)
        action = self._oracle.select_action(None, info)
        tensordict.set("action", torch.as_tensor(action, dtype=torch.float32))
        return tensordict


class CountingPolicy(TensorDictModuleBase):
    """Zero actions; counts the states it was called on."""

    def __init__(self, action_dim: int) -> None:
        super().__init__()
        self.in_keys = ["observation"]
        self.out_keys = ["action"]
        self.action_dim = action_dim
        self.states = 0

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        self.states += batch.numel() if batch else 1
        tensordict.set("action", torch.zeros(*batch, self.action_dim))
        return tensordict


class RecordingRandomPolicy(RandomPolicy):
    """A random policy that keeps every observation it is called on."""

    def __init__(self, action_spec):
        super().__init__(action_spec)
        self.seen: list[torch.Tensor] = []

    def __call__(self, tensordict):
        self.seen.append(tensordict["observation"].clone())
        return super().__call__(tensordict)
