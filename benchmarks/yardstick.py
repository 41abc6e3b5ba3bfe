"""The benchmarks' yardstick: a minimal plain-PyTorch eager SORL update (detached TD target), no TensorDict.

Espinosa-Dice et al., arXiv 2505.22866, written the way a short port would be: one ``nn.Sequential`` actor,
two ``nn.Sequential`` critics, one Adam per network, ``clip_grad_norm_`` per network, Polyak targets tensor by
tensor. Same shapes and FLOPs as ``SORLUpdater(optimizer="separate")`` with ``detach_next_action=True``; it is
timed in the same run as our update so that ratios, not absolute rates, carry across machines.

>>> update = YardstickUpdate(3, 2, hidden=8, num_layers=1)
>>> batch = random_tensors(4, 3, 2, torch.device("cpu"))
>>> update.step(*batch)
"""

from __future__ import annotations

import contextlib
import copy
import math

import torch
from torch import nn


def mlp(inp: int, out: int, hidden: int, num_layers: int, layer_norm: bool) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(num_layers):
        layers += [nn.Linear(inp if i == 0 else hidden, hidden), nn.GELU(approximate="tanh")]
        layers += [nn.LayerNorm(hidden, eps=1e-6)] if layer_norm else []
    return nn.Sequential(*layers, nn.Linear(hidden, out))


def random_tensors(n: int, obs_dim: int, action_dim: int, device: torch.device) -> tuple[torch.Tensor, ...]:
    """obs, action, next_obs, reward, mask."""
    return (torch.randn(n, obs_dim, device=device), torch.rand(n, action_dim, device=device) * 2 - 1,
            torch.randn(n, obs_dim, device=device), -torch.rand(n, device=device), torch.ones(n, device=device))


class YardstickUpdate:
    """One SORL update (critic step, actor step, both targets) in plain PyTorch."""

    def __init__(self, obs_dim: int, action_dim: int, hidden: int = 512, num_layers: int = 4,
                 bf16: bool = False, device: str | torch.device = "cpu") -> None:
        self.actor = mlp(obs_dim + action_dim + 2, action_dim, hidden, num_layers, False).to(device)
        self.critics = nn.ModuleList(mlp(obs_dim + action_dim + 1, 1, hidden, num_layers, True) for _ in range(2))
        self.critics.to(device)
        self.target_actor, self.target_critics = copy.deepcopy(self.actor), copy.deepcopy(self.critics)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=1e-4)
        self.critic_opt = torch.optim.Adam(self.critics.parameters(), lr=1e-4)
        self.action_dim = action_dim
        self.device = torch.device(device)
        self.bf16 = bf16

    def _autocast(self):
        return torch.autocast(self.device.type, dtype=torch.bfloat16) if self.bf16 else contextlib.nullcontext()

    def _v(self, net, obs, x, t, d):
        return net(torch.cat([obs, x, t, d], -1)).float()

    def _sample(self, net, obs, k):
        x = torch.randn(obs.shape[0], self.action_dim, device=obs.device)
        d = torch.full((obs.shape[0], 1), math.log2(k), device=obs.device)
        for i in range(k):
            x = x + self._v(net, obs, x, torch.full_like(d, i / k), d) / k
        return x.clamp(-1, 1)

    def _q(self, critics, obs, a, k):
        inp = torch.cat([obs, a, torch.full((obs.shape[0], 1), float(k), device=obs.device)], -1)
        return torch.stack([c(inp).squeeze(-1).float() for c in critics])

    def step(self, obs, action, next_obs, reward, mask) -> None:
        ks = [1, 2, 4, 8]
        k_c, k_a = ks[int(torch.randint(4, ()))], ks[int(torch.randint(4, ()))]
        with self._autocast():
            with torch.no_grad():
                next_a = self._sample(self.actor, next_obs, k_c)
                y = reward + 0.99 * mask * self._q(self.target_critics, next_obs, next_a, k_c).mean(0)
            critic_loss = (self._q(self.critics, obs, action, k_c) - y).pow(2).mean()
        self.critic_opt.zero_grad()
        critic_loss.backward()
        nn.utils.clip_grad_norm_(self.critics.parameters(), 1.0)
        self.critic_opt.step()

        n = obs.shape[0]
        with self._autocast():
            t = torch.randint(8, (n, 1), device=obs.device) / 8
            x0 = torch.randn_like(action)
            x_t = (1 - (1 - 1e-5) * t) * x0 + t * action
            flow = (self._v(self.actor, obs, x_t, t, torch.full_like(t, 3.0)) - (action - (1 - 1e-5) * x0)).pow(2).mean()
            d = torch.arange(2, -1, -1, device=obs.device).repeat_interleave(n // 3)
            d = torch.cat([d, d.new_zeros(n - d.numel())]).float().unsqueeze(-1)
            sec = torch.exp2(d)
            t = torch.floor(torch.rand_like(sec) * sec) / sec
            x0 = torch.randn_like(action)
            x_t = (1 - (1 - 1e-5) * t) * x0 + t * action
            with torch.no_grad():
                v1 = self._v(self.target_actor, obs, x_t, t, d + 1)
                v2 = self._v(self.target_actor, obs, x_t + 0.5 / sec * v1, t + 0.5 / sec, d + 1)
            cons = (self._v(self.actor, obs, x_t, t, d) - (v1 + v2) / 2).pow(2).mean()
            self.critics.requires_grad_(False)  # the Q term trains the actor only: no critic weight gradients
            q = self._q(self.critics, obs, self._sample(self.actor, obs, k_a), k_a).mean(0)
            self.critics.requires_grad_(True)
            actor_loss = 10 * flow + 10 * cons - 100 * q.mean() / q.abs().mean().detach()
        self.actor_opt.zero_grad()
        actor_loss.backward()
        nn.utils.clip_grad_norm_(self.actor.parameters(), 1.0)
        self.actor_opt.step()
        with torch.no_grad():
            for net, target in ((self.actor, self.target_actor), (self.critics, self.target_critics)):
                for p, tp in zip(net.parameters(), target.parameters(), strict=True):
                    tp.lerp_(p, 0.005)
