"""Calling a Q network over a stacked ensemble of parameters (one vmapped pass)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

__all__ = ["aggregate_members", "check_qvalue_keys", "ensemble_of", "ensemble_values", "mark_copied_by_loss",
           "per_candidate", "q_inputs", "step_conditioned_values", "validate_q_agg"]

#: Set on the Q networks a loss stacked into parameters of its own: their own weights stay the initial ones.
COPIED_BY_LOSS = "_sorl_copied_by_loss"


def per_candidate(value: torch.Tensor, num_samples: int) -> torch.Tensor:
    """``value`` ``[*B, D]`` once per candidate, ``[N, *B, D]`` (a view, candidate-major as
    :func:`~torchrl_sorl.modules.actors.draw_initial_noise` lays out best-of-N's noise): the one expansion of the
    states that best-of-N's candidates are sampled at and scored at.

    Examples:
        >>> per_candidate(torch.zeros(5, 3), 4).shape
        torch.Size([4, 5, 3])
    """
    return value.expand(num_samples, *value.shape)


def q_inputs(states: Mapping[NestedKey, torch.Tensor], action: torch.Tensor, num_steps: int, *,
             action_key: NestedKey, num_steps_key: NestedKey) -> dict[NestedKey, torch.Tensor]:
    """The Q network's inputs: ``states``, ``action`` and the step count that produced it, ``k`` as a float
    ``[*B, 1]`` (SORL's critic is conditioned on k, Espinosa-Dice et al., arXiv 2505.22866): the one place the
    k tag is made, for the module and the plain-tensor critics alike.

    Examples:
        >>> q_inputs({"observation": torch.zeros(2, 3)}, torch.zeros(2, 1), 4, action_key="action",
        ...          num_steps_key="num_steps")["num_steps"]
        tensor([[4.],
                [4.]])
    """
    return {**states, action_key: action, num_steps_key: action.new_full((*action.shape[:-1], 1), float(num_steps))}


def ensemble_values(
    qvalue_network: TensorDictModuleBase,
    params: TensorDictBase | None,
    tensordict: TensorDictBase,
    value_key,
    randomness: Literal["error", "same", "different"] = "different",
    deactivate_vmap: bool = False,
) -> torch.Tensor:
    """Q values of every ensemble member, shape ``[E, *B, 1]``.

    ``params`` holds the members' parameters stacked along a leading dimension ``E`` (as
    ``LossModule.convert_to_functional(..., expand_dim=E)`` builds them); ``None`` calls the network with its
    own parameters (``E = 1``). ``randomness`` is ``torch.vmap``'s: what random ops (dropout) do across members
    (``SORLLoss`` passes its ``vmap_randomness``). ``deactivate_vmap=True`` calls the members one after the
    other and stacks their values (TorchRL's ``deactivate_vmap``, for a Q network ``torch.vmap`` cannot run);
    each member then draws its own random numbers, so ``randomness="same"`` is refused.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_sorl.modules import make_sorl_critic
        >>> critics = make_sorl_critic(3, 2, hidden_sizes=(8,))
        >>> params = TensorDict.from_modules(*critics, as_module=True)
        >>> td = TensorDict(observation=torch.zeros(4, 3), action=torch.zeros(4, 2),
        ...                 num_steps=torch.ones(4, 1), batch_size=[4])
        >>> ensemble_values(critics[0], params, td, "state_action_value").shape
        torch.Size([2, 4, 1])
        >>> looped = ensemble_values(critics[0], params, td, "state_action_value", deactivate_vmap=True)
        >>> torch.allclose(looped, ensemble_values(critics[0], params, td, "state_action_value"))
        True
    """
    if params is None:
        return qvalue_network(tensordict.copy()).get(value_key).unsqueeze(0)

    def member(member_params: TensorDictBase, td: TensorDictBase) -> torch.Tensor:
        with member_params.to_module(qvalue_network, preserve_module_state=False):
            return qvalue_network(td.copy()).get(value_key)

    if deactivate_vmap:
        if randomness == "same":
            raise ValueError("deactivate_vmap=True calls the ensemble's members one by one, each drawing its own "
                             "random numbers: vmap randomness 'same' is not possible (use 'different' or 'error').")
        return torch.stack([member(member_params, tensordict) for member_params in params.unbind(0)])
    return torch.vmap(member, in_dims=(0, None), randomness=randomness)(params, tensordict)


def mark_copied_by_loss(qvalue_network: TensorDictModuleBase | Sequence[TensorDictModuleBase]) -> None:
    """Mark the Q networks a loss has just copied into its stacked parameters (``SORLLoss`` does), so that
    :func:`ensemble_of` refuses to rank with their own, untrained, weights."""
    for module in qvalue_network if isinstance(qvalue_network, (list, tuple)) else [qvalue_network]:
        module.__dict__[COPIED_BY_LOSS] = True  # a plain attribute: no parameter, buffer or submodule


def ensemble_of(qvalue_network: TensorDictModuleBase | Sequence[TensorDictModuleBase] | None,
                qvalue_params: TensorDictBase | None, caller: str) -> tuple[TensorDictModuleBase | None,
                                                                         TensorDictBase | None]:
    """A policy's Q ensemble as (the functional module, its stacked weights or ``None`` for the module's own): a
    list of members is stacked here. Refuses members a loss copied (:func:`mark_copied_by_loss`) when no
    ``qvalue_params`` are given: the loss trains its copy, so their own weights are the untrained initial ones.

    Examples:
        >>> from torchrl_sorl.modules import make_sorl_critic
        >>> module, params = ensemble_of(make_sorl_critic(3, 2, hidden_sizes=(8,)), None, "BestOfNActor")
        >>> params.batch_size
        torch.Size([2])
    """
    members = qvalue_network if isinstance(qvalue_network, (list, tuple)) else [qvalue_network]
    if qvalue_params is None and any(getattr(m, COPIED_BY_LOSS, False) for m in members if m is not None):
        raise ValueError(f"{caller}: these Q networks were copied into a loss when it was built; the loss trains "
                         "its copy (loss.qvalue_network_params), not them, so their own weights are not the trained "
                         f"ones (unless copied back by hand). Build the policy with {caller}.from_loss(loss, ...), "
                         "or pass qvalue_params= (e.g. loss.qvalue_network_params).")
    if isinstance(qvalue_network, (list, tuple)):
        if qvalue_params is None and len(qvalue_network) > 1:
            qvalue_params = TensorDict.from_modules(*qvalue_network, as_module=True)
        qvalue_network = qvalue_network[0]
    return qvalue_network, qvalue_params


def check_qvalue_keys(qvalue_network: TensorDictModuleBase, action_key: NestedKey, value_key: NestedKey) -> None:
    """Raise a ``KeyError`` naming the missing key unless the Q network reads actions and writes values."""
    q_in = list(getattr(qvalue_network, "in_keys", []))
    q_out = list(getattr(qvalue_network, "out_keys", []))
    if action_key not in q_in:
        raise KeyError(f"the Q network's in_keys {q_in} lack the action key {action_key!r}.")
    if value_key not in q_out:
        raise KeyError(f"the Q network's out_keys {q_out} lack {value_key!r}.")


def step_conditioned_values(
    qvalue_network: TensorDictModuleBase,
    params: TensorDictBase | None,
    states: Mapping[NestedKey, torch.Tensor],
    action: torch.Tensor,
    num_steps: int,
    *,
    action_key: NestedKey,
    num_steps_key: NestedKey,
    value_key: NestedKey,
    randomness: Literal["error", "same", "different"] = "different",
    deactivate_vmap: bool = False,
) -> torch.Tensor:
    """Q of every member at ``(states, action)``, ``[E, *B]``; the step count goes in if the network reads it.

    ``num_steps`` (the Euler steps that produced ``action``) is written as a float under ``num_steps_key`` only
    when that key is among the network's ``in_keys``, so plain ``(observation, action)`` critics work too.
    ``randomness`` and ``deactivate_vmap`` are :func:`ensemble_values`'.

    Examples:
        >>> from torchrl_sorl.modules import make_sorl_critic
        >>> critics = make_sorl_critic(3, 2, hidden_sizes=(8,))
        >>> params = TensorDict.from_modules(*critics, as_module=True)
        >>> step_conditioned_values(critics[0], params, {"observation": torch.zeros(4, 3)}, torch.zeros(4, 2), 8,
        ...     action_key="action", num_steps_key="num_steps", value_key="state_action_value").shape
        torch.Size([2, 4])
    """
    check_qvalue_keys(qvalue_network, action_key, value_key)
    inputs = q_inputs(states, action, num_steps, action_key=action_key, num_steps_key=num_steps_key)
    if num_steps_key not in qvalue_network.in_keys:
        del inputs[num_steps_key]
    q_input = TensorDict(inputs, batch_size=action.shape[:-1])
    return ensemble_values(qvalue_network, params, q_input, value_key, randomness, deactivate_vmap).squeeze(-1)


def validate_q_agg(q_agg: str) -> str:
    """Check that ``q_agg`` is ``"mean"`` or ``"min"`` and return it.

    Examples:
        >>> validate_q_agg("min")
        'min'
    """
    if q_agg not in ("mean", "min"):
        raise ValueError(f"q_agg must be 'mean' or 'min', got {q_agg!r}.")
    return q_agg


def aggregate_members(values: torch.Tensor, q_agg: str) -> torch.Tensor:
    """Mean or min over the leading ensemble dimension of ``[E, ...]`` values.

    Examples:
        >>> aggregate_members(torch.tensor([[1.0], [3.0]]), "min")
        tensor([1.])
    """
    return values.mean(0) if q_agg == "mean" else values.amin(0)
