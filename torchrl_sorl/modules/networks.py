"""Reference networks of SORL: the shortcut velocity net and the step-conditioned critic.

Espinosa-Dice et al., "Scaling Offline RL via Efficient and Expressive Shortcut Models", arXiv 2505.22866.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import nn
from torchrl.modules import ValueOperator

from torchrl_sorl.modules.inputs import check_last_dim

__all__ = ["MLP", "ShortcutNet", "ConcatCritic", "make_sorl_critic", "reference_gelu"]

#: Flax's ``nn.LayerNorm`` default epsilon (torch's default is 1e-5).
FLAX_LAYER_NORM_EPS = 1e-6


def reference_gelu() -> nn.Module:
    """Flax's ``nn.gelu``: the tanh approximation of GELU (torch's ``nn.GELU()`` is the exact erf form).

    Examples:
        >>> reference_gelu()
        GELU(approximate='tanh')
    """
    return nn.GELU(approximate="tanh")


def _glorot_uniform_(module: nn.Module) -> None:
    """Variance scaling 1.0, fan_avg, uniform (the reference's Flax default); zero biases."""
    if isinstance(module, nn.Linear):
        nn.init.xavier_uniform_(module.weight)
        nn.init.zeros_(module.bias)


class MLP(nn.Sequential):
    """MLP ``in -> hidden... -> out`` in the reference's (Flax ``utils/networks.py``) layout.

    Each hidden layer is ``Linear -> activation -> LayerNorm`` (the LayerNorm after the activation, epsilon
    1e-6, only with ``layer_norm=True``); the output layer is a plain ``Linear``. The activation defaults to the
    tanh-approximated GELU that Flax's ``nn.gelu`` computes; pass ``activation=nn.GELU`` for the exact one.

    Examples:
        >>> net = MLP(4, 2, hidden_sizes=(8, 8), layer_norm=True)
        >>> net(torch.zeros(3, 4)).shape
        torch.Size([3, 2])
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        *,
        hidden_sizes: Sequence[int] = (512, 512, 512, 512),
        layer_norm: bool = False,
        layer_norm_eps: float = FLAX_LAYER_NORM_EPS,
        activation: Callable[[], nn.Module] = reference_gelu,
    ) -> None:
        layers: list[nn.Module] = []
        width = in_features
        for hidden in hidden_sizes:
            layers.append(nn.Linear(width, hidden))
            layers.append(activation())
            if layer_norm:
                layers.append(nn.LayerNorm(hidden, eps=layer_norm_eps))
            width = hidden
        layers.append(nn.Linear(width, out_features))
        super().__init__(*layers)
        self.apply(_glorot_uniform_)


class ShortcutNet(nn.Module):
    """Shortcut velocity network ``s(observation, x, t, log2_steps) -> velocity``.

    The input is the plain concatenation ``[observation, x, t, log2_steps]`` as in the reference: ``t`` is the
    raw flow time in [0, 1) and ``log2_steps = log2(1/d)`` the step size as ``log2`` of the number of steps.

    Shapes: ``[*B, obs_dim]``, ``[*B, action_dim]``, ``[*B, 1]``, ``[*B, 1]`` -> ``[*B, action_dim]``.

    Examples:
        >>> net = ShortcutNet(obs_dim=3, action_dim=2, hidden_sizes=(16, 16))
        >>> obs, x = torch.zeros(5, 3), torch.zeros(5, 2)
        >>> net(obs, x, torch.zeros(5, 1), torch.full((5, 1), 3.0)).shape
        torch.Size([5, 2])
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        *,
        hidden_sizes: Sequence[int] = (512, 512, 512, 512),
        layer_norm: bool = False,
    ) -> None:
        super().__init__()
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.mlp = MLP(obs_dim + action_dim + 2, action_dim, hidden_sizes=hidden_sizes, layer_norm=layer_norm)

    def forward(
        self, observation: torch.Tensor, x: torch.Tensor, t: torch.Tensor, log2_steps: torch.Tensor
    ) -> torch.Tensor:
        check_last_dim("observation", observation, self.obs_dim)
        check_last_dim("x (noisy action)", x, self.action_dim)
        return self.mlp(torch.cat([observation, x, t, log2_steps], dim=-1))


class ConcatCritic(nn.Module):
    """Q network on the concatenation of its inputs, e.g. ``[observation, action, num_steps]``.

    Examples:
        >>> q = ConcatCritic(in_features=3 + 2 + 1, hidden_sizes=(16,))
        >>> q(torch.zeros(4, 3), torch.zeros(4, 2), torch.ones(4, 1)).shape
        torch.Size([4, 1])
    """

    def __init__(
        self, in_features: int, *, hidden_sizes: Sequence[int] = (512, 512, 512, 512), layer_norm: bool = True
    ) -> None:
        super().__init__()
        self.in_features = in_features
        self.mlp = MLP(in_features, 1, hidden_sizes=hidden_sizes, layer_norm=layer_norm)

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        x = torch.cat(inputs, dim=-1)
        check_last_dim("critic input [" + ", ".join(str(i.shape[-1]) for i in inputs) + "]", x, self.in_features)
        return self.mlp(x)


def make_sorl_critic(
    obs_dim: int,
    action_dim: int,
    *,
    num_qvalue_nets: int = 2,
    hidden_sizes: Sequence[int] = (512, 512, 512, 512),
    layer_norm: bool = True,
    step_conditioned: bool = True,
    observation_key: str = "observation",
    action_key: str = "action",
    num_steps_key: str = "num_steps",
    value_key: str = "state_action_value",
) -> list[ValueOperator]:
    """The reference critic ensemble: ``num_qvalue_nets`` independently initialised ``ValueOperator``s.

    Each member reads ``[observation, action, num_steps]`` (``num_steps`` = the number of Euler steps that
    produced the action, as a float) and writes ``value_key`` (``state_action_value``, whatever the input keys:
    TorchRL's ``ValueOperator`` would name it ``state_value`` for an action key other than ``"action"``). Pass the
    list to ``SORLLoss`` (its parameters are copied, stacked, into one ensemble that the loss trains; the list's own
    weights stay the initial ones, so a policy over the trained critics is ``BestOfNActor.from_loss(loss)``, and
    ``BestOfNActor`` refuses the list itself), or to ``BestOfNActor`` directly (an untrained critic).

    Examples:
        >>> critics = make_sorl_critic(3, 2, hidden_sizes=(16,))
        >>> len(critics), critics[0].in_keys, critics[0].out_keys
        (2, ['observation', 'action', 'num_steps'], ['state_action_value'])
    """
    if num_qvalue_nets < 1:
        raise ValueError(f"num_qvalue_nets must be >= 1, got {num_qvalue_nets}.")
    in_keys = [observation_key, action_key] + ([num_steps_key] if step_conditioned else [])
    in_features = obs_dim + action_dim + int(step_conditioned)
    return [
        ValueOperator(
            ConcatCritic(in_features, hidden_sizes=hidden_sizes, layer_norm=layer_norm),
            in_keys=in_keys, out_keys=[value_key],
        )
        for _ in range(num_qvalue_nets)
    ]
