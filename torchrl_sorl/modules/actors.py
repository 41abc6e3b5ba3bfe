"""SORL's policies as TorchRL actors: the shortcut-model sampler and its best-of-N wrapper.

Espinosa-Dice et al., "Scaling Offline RL via Efficient and Expressive Shortcut Models", arXiv 2505.22866:
a shortcut model samples an action in any power-of-two number of Euler steps (sequential scaling), and
best-of-N keeps the candidate the learned Q scores highest (parallel scaling).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
from collections.abc import Callable, Iterator, Sequence
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded, Composite, TensorSpec
from torchrl.envs.utils import ExplorationType, exploration_type

from torchrl_sorl.compiling import say_once
from torchrl_sorl.modules.ensemble import (
    check_qvalue_keys,
    ensemble_of,
    per_candidate,
    step_conditioned_values,
)
from torchrl_sorl.modules.inputs import check_finite_observation, require_keys
from torchrl_sorl.modules.verifier import DEFAULT_VERIFIER, Verifier, select_best

__all__ = ["ShortcutActor", "BestOfNActor", "Verifier", "draw_initial_noise", "euler_sample", "select_best",
           "validate_num_steps"]

_log = logging.getLogger(__name__)
_MODEL_LOW, _MODEL_HIGH = -1.0, 1.0
_DETERMINISTIC_TYPES = (ExplorationType.DETERMINISTIC, ExplorationType.MODE, ExplorationType.MEAN)


def validate_num_steps(num_steps: int) -> int:
    """Check that ``num_steps`` is a power of two (1, 2, 4, ...) and return it.

    Examples:
        >>> validate_num_steps(8)
        8
    """
    if isinstance(num_steps, bool) or not isinstance(num_steps, int):
        raise TypeError(f"num_steps must be an int power of two, got {num_steps!r} ({type(num_steps).__name__}).")
    if num_steps < 1 or num_steps & (num_steps - 1):
        raise ValueError(
            f"num_steps must be a power of two (1, 2, 4, 8, ...), the step counts a shortcut model is trained "
            f"for; got {num_steps}."
        )
    return num_steps


def euler_sample(
    velocity: Callable[..., torch.Tensor],
    observation: torch.Tensor,
    noise: torch.Tensor,
    num_steps: int,
    first_velocity: torch.Tensor | None = None,
) -> torch.Tensor:
    """``num_steps`` Euler steps of a shortcut model from ``x_0 = noise``, clipped to the model's [-1, 1].

    For ``i`` in ``0..M-1``: ``x <- x + (1/M) velocity(observation, x, i/M, log2 M)`` (SORL's sampler,
    Espinosa-Dice et al., arXiv 2505.22866, Sec. 4); differentiable through every step. ``velocity`` is any
    callable with the shortcut contract (a :class:`~torchrl_sorl.modules.ShortcutNet`, or its plain-tensor form);
    ``first_velocity``, when given, is the first step's velocity already computed (the loss batches it with its
    other passes).

    Examples:
        >>> velocity = lambda obs, x, t, log2_steps: torch.ones_like(x)
        >>> euler_sample(velocity, torch.zeros(2, 3), torch.full((2, 1), -0.5), num_steps=4)
        tensor([[0.5000],
                [0.5000]])
    """
    step = 1.0 / num_steps
    log2_steps = noise.new_full((*noise.shape[:-1], 1), float(math.log2(num_steps)))
    x = noise
    for i in range(num_steps):
        if i == 0 and first_velocity is not None:
            v = first_velocity
        else:
            v = velocity(observation, x, torch.full_like(log2_steps, i * step), log2_steps)
        x = x + step * v
    return x.clamp(_MODEL_LOW, _MODEL_HIGH)


def draw_initial_noise(
    shape: Sequence[int], *, deterministic: Literal["zero_noise", "sample"], device: torch.device | str | None = None,
    dtype: torch.dtype | None = None, num_samples: int = 1,
) -> torch.Tensor:
    """The sampler's ``x_0`` of ``shape``: ``N(0, I)``, or zeros under a deterministic exploration type (``DETERMINISTIC``,
    ``MODE``, ``MEAN``) when ``deterministic="zero_noise"`` (:class:`ShortcutActor`'s rule, shared by exported policies).
    Zeros for ``num_samples > 1`` best-of-N candidates make them one action: said once in the log.

    Examples:
        >>> from torchrl.envs.utils import set_exploration_type
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     draw_initial_noise((2, 1), deterministic="zero_noise")
        tensor([[0.],
                [0.]])
    """
    if deterministic == "zero_noise" and exploration_type() in _DETERMINISTIC_TYPES:
        if num_samples > 1:
            say_once(_log, "best-of-N under zero noise", "best-of-N under a deterministic exploration type (%s) with "
                     "deterministic='zero_noise': all %d candidates start from zero noise and are the same action, so "
                     "N changes nothing but the compute; act under ExplorationType.RANDOM, or build the actor with "
                     "deterministic='sample'", exploration_type(), num_samples)
        return torch.zeros(tuple(shape), device=device, dtype=dtype)
    return torch.randn(tuple(shape), device=device, dtype=dtype)


def _leaf_action_spec(spec: TensorSpec | None, action_key: NestedKey) -> TensorSpec | None:
    if isinstance(spec, Composite):
        if action_key not in spec.keys(True, True):
            raise KeyError(f"spec is a Composite without the action key {action_key!r}: {list(spec.keys(True))}")
        return spec[action_key]
    return spec


class ShortcutActor(TensorDictModuleBase):
    """A TorchRL policy that samples actions from a shortcut model in ``num_steps`` Euler steps.

    ``x_0 ~ N(0, I)``; for ``i`` in ``0..M-1``: ``x <- x + (1/M) network(obs, x, i/M, log2 M)``; the result is
    clipped to [-1, 1] and mapped affinely onto the spec's bounds (the model always works in [-1, 1]).

    Args:
        network: any module with the shortcut contract ``network(observation, x, t, log2_steps) -> velocity``
            (shapes ``[*B, obs_dim]``, ``[*B, action_dim]``, ``[*B, 1]``, ``[*B, 1]`` -> ``[*B, action_dim]``),
            e.g. :class:`~torchrl_sorl.modules.ShortcutNet`.

    Keyword Args:
        in_keys: one observation key. out_keys: one action key.
        spec: the action spec (``Bounded``, or a ``Composite`` holding it); ``None`` means bounds [-1, 1].
        num_steps: Euler steps per action (a power of two); change it any time or with :meth:`steps`.
        action_dim: the action size; read from ``spec`` or ``network.action_dim`` when omitted.
        deterministic: what ``ExplorationType.DETERMINISTIC`` (and ``MODE``/``MEAN``) means. ``"zero_noise"``
            (default, as TorchRL's ``DiffusionActor``) starts the flow from ``x_0 = 0``: a repeatable action.
            ``"sample"`` ignores the exploration type and always draws ``x_0 ~ N(0, I)``, as the SORL
            reference evaluates. ``ExplorationType.RANDOM`` or no exploration type set (TorchRL's default)
            always samples noise.
        check_observations: raise ``ValueError`` on NaN/inf observations (default True; one device sync per call,
            skipped under ``torch.compile``; turn it off for CUDA graphs or latency-critical loops).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_sorl.modules import ShortcutNet, ShortcutActor
        >>> actor = ShortcutActor(ShortcutNet(3, 2, hidden_sizes=(16,)), num_steps=4)
        >>> actor(TensorDict(observation=torch.zeros(5, 3), batch_size=[5]))["action"].shape
        torch.Size([5, 2])
        >>> with actor.steps(8):
        ...     actor.num_steps
        8
    """

    def __init__(
        self,
        network: nn.Module,
        *,
        in_keys: Sequence[NestedKey] = ("observation",),
        out_keys: Sequence[NestedKey] = ("action",),
        spec: TensorSpec | None = None,
        num_steps: int = 1,
        action_dim: int | None = None,
        deterministic: Literal["zero_noise", "sample"] = "zero_noise",
        check_observations: bool = True,
    ) -> None:
        super().__init__()
        in_keys, out_keys = list(in_keys), list(out_keys)
        if len(in_keys) != 1 or len(out_keys) != 1:
            raise ValueError(f"ShortcutActor takes one observation key and one action key, got {in_keys} -> {out_keys}.")
        if deterministic not in ("zero_noise", "sample"):
            raise ValueError(f"deterministic must be 'zero_noise' or 'sample', got {deterministic!r}.")
        self.in_keys, self.out_keys = in_keys, out_keys
        self.network = network
        self.deterministic = deterministic
        self.check_observations = check_observations
        self.num_steps = num_steps

        leaf = _leaf_action_spec(spec, out_keys[0])
        if leaf is not None and not isinstance(leaf, Bounded):
            raise TypeError(f"the action spec must be Bounded (finite low/high), got {type(leaf).__name__}.")
        if action_dim is None:
            action_dim = leaf.shape[-1] if leaf is not None else getattr(network, "action_dim", None)
        if action_dim is None:
            raise ValueError("action_dim is unknown: pass action_dim=, a spec, or a network with .action_dim.")
        if leaf is not None and leaf.shape[-1] != action_dim:
            raise ValueError(f"spec has action size {leaf.shape[-1]} but action_dim={action_dim}.")
        self.action_dim = int(action_dim)
        low = leaf.space.low if leaf is not None else torch.full((action_dim,), _MODEL_LOW)
        high = leaf.space.high if leaf is not None else torch.full((action_dim,), _MODEL_HIGH)
        if not (low.isfinite().all() and high.isfinite().all() and (low < high).all()):
            raise ValueError(
                f"the action spec's bounds must be finite with low < high (the model's [-1, 1] is mapped onto "
                f"them), got low={low.tolist()}, high={high.tolist()}."
            )
        self.register_buffer("action_low", low.detach().clone().float(), persistent=False)
        self.register_buffer("action_high", high.detach().clone().float(), persistent=False)
        self.spec = Composite({out_keys[0]: leaf}) if leaf is not None else None

    # -- step count -------------------------------------------------------------------------------------
    @property
    def num_steps(self) -> int:
        """Euler steps per sampled action (a power of two)."""
        return self._num_steps

    @num_steps.setter
    def num_steps(self, value: int) -> None:
        self._num_steps = validate_num_steps(value)

    @contextlib.contextmanager
    def steps(self, num_steps: int) -> Iterator[ShortcutActor]:
        """Temporarily use ``num_steps`` Euler steps."""
        previous = self.num_steps
        self.num_steps = num_steps
        try:
            yield self
        finally:
            self.num_steps = previous

    # -- action space -----------------------------------------------------------------------------------
    def to_model_space(self, action: torch.Tensor) -> torch.Tensor:
        """Map an action from the spec's bounds onto the model's [-1, 1]."""
        return (action - self.action_low) / (self.action_high - self.action_low) * 2.0 - 1.0

    def from_model_space(self, x: torch.Tensor) -> torch.Tensor:
        """Map a model-space action in [-1, 1] onto the spec's bounds."""
        return self.action_low + (x + 1.0) * 0.5 * (self.action_high - self.action_low)

    # -- sampling ---------------------------------------------------------------------------------------
    def velocity(
        self, observation: torch.Tensor, x: torch.Tensor, t: torch.Tensor, log2_steps: torch.Tensor
    ) -> torch.Tensor:
        """The shortcut network's velocity at ``(observation, x, t, log2(1/d))``."""
        return self.network(observation, x, t, log2_steps)

    def sample_model_space(
        self, observation: torch.Tensor, num_steps: int | None = None, noise: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Euler-sample an action in the model's [-1, 1] space, differentiable through every step."""
        num_steps = self.num_steps if num_steps is None else validate_num_steps(num_steps)
        batch_shape = observation.shape[:-1]
        if noise is None:
            noise = torch.randn(*batch_shape, self.action_dim, device=observation.device, dtype=observation.dtype)
        elif noise.shape != (*batch_shape, self.action_dim):
            raise ValueError(
                f"noise has shape {tuple(noise.shape)}, expected {(*batch_shape, self.action_dim)} "
                f"(observation batch {tuple(batch_shape)} + action_dim {self.action_dim})."
            )
        return euler_sample(self.network, observation, noise, num_steps)

    def sample(
        self, observation: torch.Tensor, num_steps: int | None = None, noise: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Sample an action within the spec's bounds; explicit ``noise`` makes it reproducible.

        Examples:
            >>> from torchrl_sorl.modules import ShortcutNet
            >>> actor = ShortcutActor(ShortcutNet(3, 2, hidden_sizes=(8,)))
            >>> actor.sample(torch.zeros(3), num_steps=2, noise=torch.zeros(2)).shape
            torch.Size([2])
        """
        return self.from_model_space(self.sample_model_space(observation, num_steps, noise))

    def initial_noise(self, observation: torch.Tensor, *leading: int) -> torch.Tensor:
        """``x_0`` of shape ``[*leading, *B, A]``: zeros under a deterministic exploration type if so configured
        (then best-of-N's ``leading = (N,)`` candidates are all the same action, said once in the log)."""
        shape = (*leading, *observation.shape[:-1], self.action_dim)
        return draw_initial_noise(shape, deterministic=self.deterministic, device=observation.device,
                                  dtype=observation.dtype, num_samples=leading[0] if leading else 1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        require_keys(tensordict, self.in_keys, caller="ShortcutActor")
        observation = tensordict.get(self.in_keys[0])
        if self.check_observations:
            check_finite_observation(observation, self.in_keys[0])
        action = self.sample(observation, noise=self.initial_noise(observation))
        tensordict.set(self.out_keys[0], action)
        return tensordict


class BestOfNActor(TensorDictModuleBase):
    """Best-of-N sampling (parallel test-time scaling): N candidates per state, keep the highest-Q one.

    In one batched pass it samples ``num_samples`` candidates per state with ``actor`` (``num_steps`` Euler steps
    each), scores them with the Q ensemble (aggregated over members by ``q_agg``), and writes the argmax action
    and its value (``chosen_action_value``, ``[*B, 1]``) and, with ``return_all_values=True``, every candidate's
    value (``action_value``, ``[*B, N]``). Candidates are paired with their own state at any batch shape. When the
    Q network's ``in_keys`` contain ``num_steps_key``, the candidates are tagged with the step count.

    Args:
        actor: the :class:`ShortcutActor` that proposes candidates.
        qvalue_network: a Q ``TensorDictModule`` (e.g. from :func:`~torchrl_sorl.modules.make_sorl_critic`) or a
            list of them (an ensemble).

    Keyword Args:
        qvalue_params: stacked ensemble parameters ``[E, ...]`` to call ``qvalue_network`` with (as a
            ``SORLLoss`` holds them); overrides a list. :meth:`from_loss` uses the loss's live parameters.
        num_samples: N >= 1; ``N = 1`` gives the plain actor's action for the same noise.
        q_agg: ``"mean"`` or ``"min"`` over ensemble members (the verifier's aggregation; default ``"mean"``).
        verifier: the ranking rule, a :class:`~torchrl_sorl.modules.verifier.Verifier` or its text form
            (``"argmax"``, ``"lcb:<beta>"``, ``"margin:<fraction>"``); default ``"argmax"``, the authors' rule:
            the candidate with the highest aggregated Q.
        num_steps: Euler steps per candidate; ``None`` follows ``actor.num_steps``.
        deactivate_vmap: score with the ensemble's members in a loop instead of one ``torch.vmap`` (default
            False; :meth:`from_loss` takes the loss's), for a Q network ``torch.vmap`` cannot run.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_sorl.modules import ShortcutNet, ShortcutActor, make_sorl_critic
        >>> actor = ShortcutActor(ShortcutNet(3, 2, hidden_sizes=(16,)))
        >>> policy = BestOfNActor(actor, make_sorl_critic(3, 2, hidden_sizes=(16,)), num_samples=8)
        >>> out = policy(TensorDict(observation=torch.zeros(5, 3), batch_size=[5]))
        >>> out["action"].shape, out["chosen_action_value"].shape
        (torch.Size([5, 2]), torch.Size([5, 1]))
    """

    def __init__(
        self,
        actor: ShortcutActor,
        qvalue_network: TensorDictModuleBase | Sequence[TensorDictModuleBase],
        *,
        qvalue_params: TensorDictBase | None = None,
        num_samples: int = 8,
        q_agg: Literal["mean", "min"] | None = None,
        verifier: Verifier | str | None = None,
        num_steps: int | None = None,
        action_key: NestedKey | None = None,
        num_steps_key: NestedKey = "num_steps",
        state_action_value_key: NestedKey = "state_action_value",
        chosen_action_value_key: NestedKey = "chosen_action_value",
        action_value_key: NestedKey = "action_value",
        return_all_values: bool = False,
        deactivate_vmap: bool = False,
    ) -> None:
        super().__init__()
        if not isinstance(actor, ShortcutActor):
            raise TypeError(f"actor must be a ShortcutActor, got {type(actor).__name__}.")
        qvalue_network, qvalue_params = ensemble_of(qvalue_network, qvalue_params, "BestOfNActor")
        self.actor = actor
        self.qvalue_network = qvalue_network
        self.qvalue_params = qvalue_params
        self.action_key = actor.out_keys[0] if action_key is None else action_key
        self.num_steps_key = num_steps_key
        self.state_action_value_key = state_action_value_key
        self.chosen_action_value_key = chosen_action_value_key
        self.action_value_key = action_value_key
        self.return_all_values = return_all_values
        self.deactivate_vmap = deactivate_vmap
        self._check_qvalue_keys()
        self.num_samples = num_samples
        self.verifier = _verifier(verifier, q_agg)
        self.num_steps = num_steps
        self.in_keys = list(dict.fromkeys([*actor.in_keys, *self._state_keys]))
        self.out_keys = [self.action_key, chosen_action_value_key] + ([action_value_key] if return_all_values else [])
        self.spec = actor.spec

    @classmethod
    def from_loss(cls, loss: nn.Module, **kwargs) -> BestOfNActor:
        """Best-of-N over a ``SORLLoss``'s actor and live (trained) Q ensemble and its key names.

        Examples:
            >>> # policy = BestOfNActor.from_loss(loss, num_samples=16, q_agg="min")
        """
        kwargs.setdefault("num_steps_key", loss.tensor_keys.num_steps)
        kwargs.setdefault("state_action_value_key", loss.tensor_keys.state_action_value)
        kwargs.setdefault("deactivate_vmap", getattr(loss, "deactivate_vmap", False))
        if not isinstance(kwargs.get("verifier"), Verifier):  # a text rule ranks with the loss's aggregation
            kwargs.setdefault("q_agg", loss.q_agg)
        return cls(loss.actor_network, loss.qvalue_network, qvalue_params=loss.qvalue_network_params, **kwargs)

    def _check_qvalue_keys(self) -> None:
        check_qvalue_keys(self.qvalue_network, self.action_key, self.state_action_value_key)
        skip = (self.action_key, self.num_steps_key)
        self._state_keys = [k for k in self.qvalue_network.in_keys if k not in skip]

    @property
    def num_samples(self) -> int:
        """Candidates per state (N >= 1)."""
        return self._num_samples

    @num_samples.setter
    def num_samples(self, value: int) -> None:
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"num_samples must be an int >= 1, got {value!r}.")
        self._num_samples = value

    @property
    def verifier(self) -> Verifier:
        """The ranking rule (settable as a :class:`~torchrl_sorl.modules.verifier.Verifier` or its text form)."""
        return self._verifier

    @verifier.setter
    def verifier(self, value: Verifier | str) -> None:
        self._verifier = _verifier(value, self._verifier.q_agg if hasattr(self, "_verifier") else None)

    @property
    def q_agg(self) -> str:
        """The verifier's aggregation over ensemble members: ``"mean"`` or ``"min"``."""
        return self._verifier.q_agg

    @q_agg.setter
    def q_agg(self, value: str) -> None:
        self._verifier = dataclasses.replace(self._verifier, q_agg=value)

    @property
    def num_steps(self) -> int:
        """Euler steps per candidate (``actor.num_steps`` unless set)."""
        return self.actor.num_steps if self._num_steps is None else self._num_steps

    @num_steps.setter
    def num_steps(self, value: int | None) -> None:
        self._num_steps = None if value is None else validate_num_steps(value)

    def member_values(self, tensordict: TensorDictBase, candidates: torch.Tensor, num_steps: int) -> torch.Tensor:
        """Each ensemble member's Q of ``candidates`` ``[N, *B, A]`` at the states of ``tensordict``: ``[E, N, *B]``."""
        states = {key: per_candidate(tensordict.get(key), candidates.shape[0]) for key in self._state_keys}
        return step_conditioned_values(
            self.qvalue_network, self.qvalue_params, states, candidates, num_steps,
            action_key=self.action_key, num_steps_key=self.num_steps_key, value_key=self.state_action_value_key,
            deactivate_vmap=self.deactivate_vmap,
        )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        require_keys(tensordict, self.in_keys, caller="BestOfNActor")
        observation = tensordict.get(self.actor.in_keys[0])
        if self.actor.check_observations:
            check_finite_observation(observation, self.actor.in_keys[0])
        num_steps = self.num_steps
        noise = self.actor.initial_noise(observation, self.num_samples)
        candidates = self.actor.sample(per_candidate(observation, self.num_samples), num_steps=num_steps, noise=noise)
        action, value, values = self.verifier.choose(candidates, self.member_values(tensordict, candidates, num_steps))
        tensordict.set(self.action_key, action)
        tensordict.set(self.chosen_action_value_key, value)
        if self.return_all_values:
            tensordict.set(self.action_value_key, values.movedim(0, -1))
        return tensordict


def _verifier(verifier: Verifier | str | None, q_agg: str | None) -> Verifier:
    """``verifier`` as a :class:`Verifier` (text parsed with ``q_agg``); a Verifier with another ``q_agg`` than
    the one given is refused rather than one of the two silently ignored."""
    if verifier is None or isinstance(verifier, str):
        return Verifier.parse(verifier or DEFAULT_VERIFIER, q_agg or "mean")
    if not isinstance(verifier, Verifier):
        raise TypeError(f"verifier must be a Verifier or its text form, got {type(verifier).__name__}.")
    if q_agg is not None and q_agg != verifier.q_agg:
        raise ValueError(f"q_agg={q_agg!r} but the verifier aggregates by {verifier.q_agg!r}: give one of the two.")
    return verifier
