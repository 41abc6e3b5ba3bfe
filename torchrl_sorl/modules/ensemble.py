"""Calling a Q network over a stacked ensemble of parameters (one vmapped pass)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = ["ensemble_values"]


def ensemble_values(
    qvalue_network: TensorDictModuleBase,
    params: TensorDictBase | None,
    tensordict: TensorDictBase,
    value_key,
) -> torch.Tensor:
    """Q values of every ensemble member, shape ``[E, *B, 1]``.

    ``params`` holds the members' parameters stacked along a leading dimension ``E`` (as
    ``LossModule.convert_to_functional(..., expand_dim=E)`` builds them); ``None`` calls the network with its
    own parameters (``E = 1``).

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_sorl.modules import make_sorl_critic
        >>> critics = make_sorl_critic(3, 2, hidden_sizes=(8,))
        >>> params = TensorDict.from_modules(*critics, as_module=True)
        >>> td = TensorDict(observation=torch.zeros(4, 3), action=torch.zeros(4, 2),
        ...                 num_steps=torch.ones(4, 1), batch_size=[4])
        >>> ensemble_values(critics[0], params, td, "state_action_value").shape
        torch.Size([2, 4, 1])
    """
    if params is None:
        return qvalue_network(tensordict.copy()).get(value_key).unsqueeze(0)

    def member(member_params: TensorDictBase, td: TensorDictBase) -> torch.Tensor:
        with member_params.to_module(qvalue_network, preserve_module_state=False):
            return qvalue_network(td.copy()).get(value_key)

    return torch.vmap(member, in_dims=(0, None), randomness="different")(params, tensordict)
