"""Tiny, hand-analysable networks and batches, and a tiny checkpointing trainer, for the tests."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

OBS_DIM, ACTION_DIM = 3, 2


class AffineVelocity(nn.Module):
    """``v = alpha * x + beta * t + gamma * log2_steps + c``: a shortcut network whose outputs are easy to hand-compute."""

    def __init__(self, alpha: float = 0.0, beta: float = 0.0, gamma: float = 0.0, c: float = 0.0) -> None:
        super().__init__()
        self.alpha = nn.Parameter(torch.tensor(alpha))
        self.beta = nn.Parameter(torch.tensor(beta))
        self.gamma = nn.Parameter(torch.tensor(gamma))
        self.c = nn.Parameter(torch.tensor(c))
        self.action_dim = ACTION_DIM

    def forward(self, observation, x, t, log2_steps):
        return self.alpha * x + self.beta * t + self.gamma * log2_steps + self.c + 0.0 * observation.sum(-1, keepdim=True)


class LinearQ(nn.Module):
    """``Q = w_o . obs + w_a . action + w_k * k + b`` with fixed, chosen weights."""

    def __init__(self, w_obs, w_act, w_k: float = 0.0, b: float = 0.0) -> None:
        super().__init__()
        self.w_obs = nn.Parameter(torch.as_tensor(w_obs, dtype=torch.float32))
        self.w_act = nn.Parameter(torch.as_tensor(w_act, dtype=torch.float32))
        self.w_k = nn.Parameter(torch.tensor(float(w_k)))
        self.b = nn.Parameter(torch.tensor(float(b)))

    def forward(self, observation, action, num_steps):
        return (observation @ self.w_obs + action @ self.w_act).unsqueeze(-1) + self.w_k * num_steps + self.b


def linear_q(w_obs, w_act, w_k=0.0, b=0.0) -> TensorDictModule:
    return TensorDictModule(
        LinearQ(w_obs, w_act, w_k, b), in_keys=["observation", "action", "num_steps"], out_keys=["state_action_value"]
    )


def make_batch(n: int = 6, obs_dim: int = OBS_DIM, action_dim: int = ACTION_DIM, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": torch.randn(n, obs_dim, generator=g),
            "action": torch.rand(n, action_dim, generator=g) * 2 - 1,
            ("next", "observation"): torch.randn(n, obs_dim, generator=g),
            ("next", "reward"): torch.randn(n, 1, generator=g),
            ("next", "done"): torch.zeros(n, 1, dtype=torch.bool),
            ("next", "terminated"): torch.rand(n, 1, generator=g) < 0.3,
        },
        batch_size=[n],
    )


def transitions(n: int = 32) -> TensorDict:
    """``n`` random transitions of 3-wide observations and 2-wide actions in [-1, 1], never done."""
    g = torch.Generator().manual_seed(0)
    nxt = TensorDict(observation=torch.randn(n, 3, generator=g), reward=-torch.rand(n, 1, generator=g),
                     done=torch.zeros(n, 1, dtype=torch.bool), terminated=torch.zeros(n, 1, dtype=torch.bool),
                     batch_size=[n])
    return TensorDict(observation=torch.randn(n, 3, generator=g), action=torch.rand(n, 2, generator=g) * 2 - 1,
                      next=nxt, batch_size=[n])


def checkpointing_trainer(directory, steps: int, *, seed: int = 0, interval: int = 2, **kwargs):
    """A SORLTrainer over 8-unit networks and :func:`transitions`, checkpointing every ``interval`` updates into
    ``directory`` (TorchRL's rotation, the newest 2 kept)."""
    from torchrl.checkpoint import Checkpoint, CheckpointRotation

    from torchrl_sorl import ShortcutActor, ShortcutNet, SORLLoss, make_sorl_critic
    from torchrl_sorl.algorithms import SORLTrainer
    from torchrl_sorl.data.arrays import buffer_from_tensordict

    torch.manual_seed(seed)
    loss = SORLLoss(ShortcutActor(ShortcutNet(3, 2, hidden_sizes=(8,))), make_sorl_critic(3, 2, hidden_sizes=(8,)))
    loss.make_value_estimator(gamma=0.99)
    return SORLTrainer(loss_module=loss, replay_buffer=buffer_from_tensordict(transitions(), batch_size=8),
                       offline_steps=steps, lr=1e-2, checkpoint=Checkpoint(),
                       checkpoint_rotation=CheckpointRotation(directory, keep_last=2), save_trainer_interval=interval,
                       **kwargs)
