"""Adaptive steps per state: a shortcut-model policy that picks its number of Euler steps M state by state.

SORL's shortcut model (Espinosa-Dice et al., arXiv 2505.22866) samples an action in any M of its trained
ladder {1, 2, 4, ..., max M}. :class:`AdaptiveActor` samples every level of that ladder from the SAME ``x_0`` and
keeps, per state, the first level where going one level finer no longer changes things by more than ``tol``:

- ``"agree"``: level ``M`` is accepted when the action at ``2M`` lies closer than ``tol`` to it (the L2 distance
  between the two actions in the model's ``[-1, 1]`` action space, so ``tol`` does not depend on the env's
  bounds; ``distance="max"`` uses the largest per-dimension difference instead).
- ``"q"``: level ``M`` is accepted when the critic (conditioned on the step count that produced each action, as
  SORL's critic is) does not score the action at ``2M`` higher by more than ``tol * |Q(a_M, M)|``:
  ``Q(a_2M, 2M) - Q(a_M, M) < tol * |Q(a_M, M)|`` (members aggregated by ``q_agg``).

Both comparisons are strict, so ``tol = inf`` accepts M = 1 and ``tol = 0`` (agree) or ``tol = -inf`` (q) never
accepts: a state that accepts no level acts at the largest M. The state acts with the accepted (coarser) level's
action, ``act_with="coarse"`` (the pair's agreement says M has converged), or with the finer one of the pair,
``act_with="fine"`` (it was computed anyway). Every level is computed for the whole batch and the choice is made
with a gather (a fixed loop count: no data-dependent shapes, no ``.item()``).

Compute per state (``num_evaluations``, :func:`network_evaluations`: actor forward passes plus critic-member
forward passes, each on one state-action pair): deciding at level ``M`` needs the levels ``1, 2, ..., 2M`` (up to
the largest), each a separate integration from ``x_0``, so the actor count is ``1 + 2 + ... + 2M`` (``2^(e+1) - 1``
for the last level ``2^e`` evaluated), and ``"q"`` adds one critic call per evaluated level and member. A fixed
(M, N) cell costs ``M * N`` actor passes plus, for best-of-N (N > 1), ``N`` critic calls per member
(:func:`fixed_cell_compute`). The count is what an early-exit implementation needs; this module computes every
level for the batch (its wall time is the largest M's).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from torchrl_sorl.modules.actors import ShortcutActor, validate_num_steps
from torchrl_sorl.modules.ensemble import (
    aggregate_members,
    check_qvalue_keys,
    ensemble_of,
    step_conditioned_values,
    validate_q_agg,
)
from torchrl_sorl.modules.inputs import check_finite_observation, require_keys

__all__ = ["ADAPTIVE_FORMS", "NUM_EVALUATIONS_KEY", "NUM_STEPS_USED_KEY", "AdaptiveActor", "AdaptiveSteps",
           "fixed_cell_compute", "is_adaptive", "network_evaluations", "step_entry", "step_name"]

RULES = ("agree", "q")
ACT_WITH = ("coarse", "fine")
#: The text form :meth:`AdaptiveSteps.parse` reads (the configs' ``sweep.num_steps`` entries beside fixed M's).
ADAPTIVE_FORMS = ("'adaptive:<rule>:<tol>' or 'adaptive:<rule>:<tol>:<act_with>' (rule 'agree' or 'q', tol a "
                  "number, not NaN; act_with 'coarse' (default) or 'fine'), e.g. 'adaptive:agree:0.05'")
NUM_STEPS_USED_KEY = "num_steps_used"
NUM_EVALUATIONS_KEY = "num_evaluations"
_PREFIX = "adaptive"


def network_evaluations(actor_passes: Any, critic_calls: Any, num_critics: int) -> Any:
    """Network forward passes per state: ``actor_passes`` actor passes plus ``critic_calls`` calls of a
    ``num_critics``-member Q ensemble (each member one pass): the one definition of the compute count.

    Examples:
        >>> network_evaluations(8 * 4, 4, num_critics=2)  # M = 8, best-of-4, 2 critics
        40
    """
    return actor_passes + critic_calls * num_critics


def fixed_cell_compute(num_steps: int, num_samples: int, num_critics: int) -> tuple[int, int]:
    """Steps per state and network evaluations per state of a fixed (M, N) cell: ``M`` and ``M N`` actor passes,
    plus ``N`` critic calls (per member) when best-of-N ranks ``N > 1`` candidates.

    Examples:
        >>> fixed_cell_compute(4, 1, 2), fixed_cell_compute(4, 8, 2)
        ((4, 4), (4, 48))
    """
    critic_calls = num_samples if num_samples > 1 else 0
    return num_steps, network_evaluations(num_steps * num_samples, critic_calls, num_critics)


@dataclass(frozen=True)
class AdaptiveSteps:
    """A stopping rule over the step ladder (module docstring): ``rule``, ``tol`` and which action of the
    accepted pair acts.

    Examples:
        >>> AdaptiveSteps.parse("adaptive:agree:0.05")
        AdaptiveSteps(rule='agree', tol=0.05, act_with='coarse')
        >>> AdaptiveSteps("q", 0.01, "fine").name
        'adaptive:q:0.01:fine'
    """

    rule: Literal["agree", "q"]
    tol: float
    act_with: Literal["coarse", "fine"] = "coarse"

    def __post_init__(self) -> None:
        if self.rule not in RULES:
            raise ValueError(f"adaptive rule must be one of {RULES}, got {self.rule!r}.")
        if isinstance(self.tol, bool) or not isinstance(self.tol, (int, float)) or math.isnan(self.tol):
            raise ValueError(f"adaptive tol must be a number (not NaN), got {self.tol!r}.")
        if self.act_with not in ACT_WITH:
            raise ValueError(f"adaptive act_with must be one of {ACT_WITH}, got {self.act_with!r}.")

    @classmethod
    def parse(cls, text: str) -> AdaptiveSteps:
        """One of ``ADAPTIVE_FORMS``; a malformed entry raises ``ValueError`` naming what is wrong."""
        parts = str(text).split(":")
        if parts[0] != _PREFIX or len(parts) not in (3, 4):
            raise ValueError(f"{text!r} is not {ADAPTIVE_FORMS}.")
        try:
            tol = float(parts[2])
        except ValueError:
            raise ValueError(f"{text!r}: tol {parts[2]!r} is not a number ({ADAPTIVE_FORMS}).") from None
        try:
            return cls(parts[1], tol, *parts[3:])
        except ValueError as error:
            raise ValueError(f"{text!r}: {error}") from None

    @property
    def name(self) -> str:
        """The :meth:`parse` form (``act_with`` written only when ``"fine"``)."""
        return f"{_PREFIX}:{self.rule}:{self.tol:g}" + (":fine" if self.act_with == "fine" else "")


def is_adaptive(value: Any) -> bool:
    """Whether ``value`` is an :class:`AdaptiveSteps` or text that starts like one (``"adaptive:..."``).

    >>> is_adaptive("adaptive:q:0.01"), is_adaptive(4)
    (True, False)
    """
    return isinstance(value, AdaptiveSteps) or (isinstance(value, str) and value.split(":")[0] == _PREFIX)


def step_entry(value: Any) -> int | AdaptiveSteps:
    """One entry of a list of step counts: a fixed M (an int power of two) or an adaptive rule (its text form or
    an :class:`AdaptiveSteps`); anything else raises ``ValueError`` / ``TypeError`` naming the entry. The one parser
    of ``sweep.num_steps``' entries (the config check and the sweep both call it).

    >>> step_entry(8), step_entry("adaptive:agree:0.1").rule
    (8, 'agree')
    """
    if isinstance(value, AdaptiveSteps):
        return value
    if is_adaptive(value):
        return AdaptiveSteps.parse(value)
    if isinstance(value, str):
        raise ValueError(f"step count {value!r}: allowed: a power of two or {ADAPTIVE_FORMS}.")
    return validate_num_steps(value)


def step_name(entry: int | AdaptiveSteps) -> int | str:
    """How a report or a metric names a step entry: the M itself, or the rule's text form.

    >>> step_name(4), step_name(AdaptiveSteps("agree", 0.05))
    (4, 'adaptive:agree:0.05')
    """
    return entry.name if isinstance(entry, AdaptiveSteps) else entry


class AdaptiveActor(TensorDictModuleBase):
    """A TorchRL policy that picks the Euler steps M per state within the ladder {1, 2, ..., ``max_steps``}.

    Writes the action, the steps of the action taken (``num_steps_used``, float ``[*B, 1]``) and the network
    evaluations the decision needed (``num_evaluations``, float ``[*B, 1]``; :func:`network_evaluations`). Any
    batch shape (``[]``, ``[B]``, ``[B, T]``); usable by ``env.rollout`` and ``evaluate_policy``.

    Args:
        actor: the :class:`~torchrl_sorl.modules.ShortcutActor` (its network, spec, keys and noise rule).
        steps: the rule, an :class:`AdaptiveSteps` or its text form (``"adaptive:agree:0.05"``).

    Keyword Args:
        max_steps: the largest M (a power of two; :meth:`from_loss` uses the loss's ``max_k_backprop``).
        qvalue_network / qvalue_params: the Q ensemble (as :class:`~torchrl_sorl.modules.BestOfNActor` takes them);
            needed by ``"q"``, unused by ``"agree"``. q_agg: ``"mean"`` or ``"min"`` over members.
        distance: ``"l2"`` (default) or ``"max"`` (max-abs): how ``"agree"`` measures two actions.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_sorl.modules import ShortcutNet
        >>> actor = ShortcutActor(ShortcutNet(3, 2, hidden_sizes=(16,)))
        >>> policy = AdaptiveActor(actor, "adaptive:agree:inf", max_steps=8)
        >>> out = policy(TensorDict(observation=torch.zeros(5, 3), batch_size=[5]))
        >>> out["num_steps_used"].squeeze(-1).tolist(), out["num_evaluations"][0].item()
        ([1.0, 1.0, 1.0, 1.0, 1.0], 3.0)
    """

    def __init__(
        self,
        actor: ShortcutActor,
        steps: AdaptiveSteps | str,
        *,
        max_steps: int = 8,
        qvalue_network: TensorDictModuleBase | Sequence[TensorDictModuleBase] | None = None,
        qvalue_params: TensorDictBase | None = None,
        q_agg: Literal["mean", "min"] = "mean",
        distance: Literal["l2", "max"] = "l2",
        num_steps_key: NestedKey = "num_steps",
        state_action_value_key: NestedKey = "state_action_value",
        num_steps_used_key: NestedKey = NUM_STEPS_USED_KEY,
        num_evaluations_key: NestedKey = NUM_EVALUATIONS_KEY,
    ) -> None:
        super().__init__()
        if not isinstance(actor, ShortcutActor):
            raise TypeError(f"actor must be a ShortcutActor, got {type(actor).__name__}.")
        self.steps = steps if isinstance(steps, AdaptiveSteps) else AdaptiveSteps.parse(steps)
        if distance not in ("l2", "max"):
            raise ValueError(f"distance must be 'l2' or 'max', got {distance!r}.")
        self.actor, self.distance, self.q_agg = actor, distance, validate_q_agg(q_agg)
        self.ladder = [2**i for i in range(int(math.log2(validate_num_steps(max_steps))) + 1)]
        self.num_steps_key, self.state_action_value_key = num_steps_key, state_action_value_key
        self.action_key = actor.out_keys[0]
        qvalue_network, qvalue_params = ensemble_of(qvalue_network, qvalue_params, "AdaptiveActor")
        self._state_keys: list[NestedKey] = []
        if self.steps.rule == "q":
            if qvalue_network is None:
                raise ValueError(f"rule 'q' ({self.steps.name}) scores each level with the critic: "
                                 "pass qvalue_network=.")
            check_qvalue_keys(qvalue_network, self.action_key, state_action_value_key)
            self._state_keys = [k for k in qvalue_network.in_keys if k not in (self.action_key, num_steps_key)]
        self.qvalue_network, self.qvalue_params = qvalue_network, qvalue_params
        self.in_keys = list(dict.fromkeys([*actor.in_keys, *self._state_keys]))
        self.out_keys = [self.action_key, num_steps_used_key, num_evaluations_key]
        self.spec = actor.spec

    @classmethod
    def from_loss(cls, loss: nn.Module, steps: AdaptiveSteps | str, **kwargs) -> AdaptiveActor:
        """The rule over a ``SORLLoss``'s actor and live Q ensemble, up to its ``max_k_backprop`` (the ladder the
        Q term trained), with its key names and aggregation.

        Examples:
            >>> # policy = AdaptiveActor.from_loss(loss, "adaptive:q:0.01")
        """
        kwargs.setdefault("max_steps", int(loss.max_k_backprop))
        kwargs.setdefault("q_agg", loss.q_agg)
        kwargs.setdefault("num_steps_key", loss.tensor_keys.num_steps)
        kwargs.setdefault("state_action_value_key", loss.tensor_keys.state_action_value)
        return cls(loss.actor_network, steps, qvalue_network=loss.qvalue_network,
                   qvalue_params=loss.qvalue_network_params, **kwargs)

    @property
    def num_critics(self) -> int:
        """Members of the Q ensemble the rule calls (0 for ``"agree"``)."""
        if self.steps.rule != "q":
            return 0
        return 1 if self.qvalue_params is None else int(self.qvalue_params.batch_size[0])

    def _stop(self, tensordict: TensorDictBase, levels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``[L - 1, *B]``: whether each level is accepted against the next, and (``"q"``) the values ``[L, *B]``."""
        tol = self.steps.tol
        if self.steps.rule == "agree":
            diff = levels[1:] - levels[:-1]
            gap = diff.norm(dim=-1) if self.distance == "l2" else diff.abs().amax(-1)
            return gap < tol, None
        states = {key: tensordict.get(key) for key in self._state_keys}
        values = torch.stack([
            aggregate_members(step_conditioned_values(
                self.qvalue_network, self.qvalue_params, states, self.actor.from_model_space(levels[i]), m,
                action_key=self.action_key, num_steps_key=self.num_steps_key, value_key=self.state_action_value_key,
            ), self.q_agg)
            for i, m in enumerate(self.ladder)
        ])
        threshold = tol if math.isinf(tol) else tol * values[:-1].abs()  # inf * |0| would be NaN
        return values[1:] - values[:-1] < threshold, values

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        require_keys(tensordict, self.in_keys, caller="AdaptiveActor")
        observation = tensordict.get(self.actor.in_keys[0])
        if self.actor.check_observations:
            check_finite_observation(observation, self.actor.in_keys[0])
        noise = self.actor.initial_noise(observation)  # one x_0 for every level
        levels = torch.stack([self.actor.sample_model_space(observation, m, noise) for m in self.ladder])  # [L, *B, A]
        stop, _ = self._stop(tensordict, levels)
        last = torch.ones_like(stop[:1])  # a state that accepts no level stops at the largest
        accepted = torch.cat([stop, last]).to(torch.uint8).argmax(0)  # the first accepted level, [*B]
        top = len(self.ladder) - 1
        evaluated = (accepted + 1).clamp(max=top)  # the last level the decision needed
        chosen = accepted if self.steps.act_with == "coarse" else evaluated
        index = chosen.reshape(1, *chosen.shape, 1).expand(1, *levels.shape[1:])
        action = self.actor.from_model_space(levels.gather(0, index).squeeze(0))
        dtype = observation.dtype
        used = torch.ldexp(torch.ones_like(chosen, dtype=dtype), chosen).unsqueeze(-1)
        actor_passes = torch.ldexp(torch.ones_like(evaluated, dtype=dtype), evaluated + 1) - 1  # 1 + 2 + ... + 2^e
        critic_calls = (evaluated + 1).to(dtype) if self.steps.rule == "q" else torch.zeros_like(actor_passes)
        tensordict.set(self.action_key, action)
        tensordict.set(self.out_keys[1], used)
        evaluations = network_evaluations(actor_passes, critic_calls, self.num_critics)
        tensordict.set(self.out_keys[2], evaluations.unsqueeze(-1))
        return tensordict
