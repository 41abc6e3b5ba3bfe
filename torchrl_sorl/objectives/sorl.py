"""The SORL loss as a TorchRL ``LossModule``.

Espinosa-Dice et al., "Scaling Offline RL via Efficient and Expressive Shortcut Models", arXiv 2505.22866.
Every term follows the authors' reference (``agents/sorl.py``); deviations are named options.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModuleBase, TensorDictSequential, dispatch
from tensordict.utils import NestedKey
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import ValueEstimators, _cache_values, dispatch_value_estimator
from torchrl.objectives.value import TD0Estimator, ValueEstimatorBase
from torchrl.objectives.value.functional import td0_return_estimate

from torchrl_sorl.modules.actors import ShortcutActor, euler_sample, validate_num_steps
from torchrl_sorl.modules.ensemble import (
    aggregate_members,
    mark_copied_by_loss,
    step_conditioned_values,
    validate_q_agg,
)
from torchrl_sorl.modules.inputs import require_keys

__all__ = ["SORLLoss", "SORLNetworks", "consistency_target", "flow_path", "summed_actor_terms"]


def _scalar(x: torch.Tensor) -> torch.Tensor:
    return x.detach().mean()


class SORLLoss(LossModule):
    r"""SORL: flow-matching BC + self-consistency + Q maximisation through the sampler, and a TD critic.

    Terms for a batch (``T = denoise_timesteps``, ``K = {1, 2, 4, ..., max_k_backprop}``, ``eps = t_epsilon``):

    - ``loss_qvalue``: one ``k ~ U(K)`` for the batch; ``a' = sample(obs', k)`` from the current actor
      (detached unless ``detach_next_action=False``); ``y = r + gamma (1 - terminated) agg_i Qbar_i(obs', a', k)``;
      mean over members and batch of ``(Q_i(obs, a, k) - y)^2``. ``agg`` is ``q_agg``.
    - ``loss_flow`` = ``bc_flow_coef`` x MSE of ``s(obs, x_t, t, log2 T)`` against ``a - (1 - eps) x_0``, with
      ``t`` on the grid ``{0, 1/T, ...}`` and ``x_t = (1 - (1 - eps) t) x_0 + t a``.
    - ``loss_consistency`` = ``consistency_coef`` x MSE of ``s(obs, x_t, t, d)`` against the target actor's two
      half jumps ``(v_1 + v_2) / 2``; the batch is split evenly over ``log2(1/d) = log2 T - 1, ..., 0``
      (the remainder uses ``d = 1``) and ``t`` lies on the grid of the step ``d``.
    - ``loss_q`` = ``q_loss_coef`` x ``-mean(q) / stopgrad(mean |q|)`` (normalisation off with
      ``normalize_q_loss=False``), ``q = mean_i Q_i(obs, sample(obs, k), k)`` back-propagated through all ``k``
      Euler steps into the actor only, with a fresh ``k ~ U(K)``.

    The Q network receives the step count ``k`` under ``tensor_keys.num_steps`` when its ``in_keys`` contain
    that key (the reference critic), so a plain ``ValueOperator(in_keys=["observation", "action"])`` works too.
    Dataset actions are mapped to the actor's [-1, 1] model space and clipped to ``1 - action_clip_eps``.

    Prioritized replay and masks follow TorchRL's losses (``TD3BCLoss``, ``FQLLoss``): every per-sample term is
    weighted by the input's ``tensor_keys.priority_weight`` entry when present (``use_prioritized_weights``) and
    positions marked invalid by the entries of ``loss_mask_key`` (``"auto"``: ``("collector", "mask")`` and
    ``"shifted_valid"``) are left out of the reduction, their inputs set to zero first
    (:meth:`without_masked_rows`: a NaN in a collector's padding reaches neither the loss nor a gradient). :meth:`forward` writes the per-sample squared TD error
    (max over members) to ``tensor_keys.priority``, which ``update_tensordict_priority`` reads.

    The actor may be a :class:`~tensordict.nn.TensorDictSequential` whose last module is the
    :class:`~torchrl_sorl.modules.ShortcutActor` (e.g. a pixel encoder writing the shortcut actor's observation
    key first): the encoder is trained by the actor loss, its target copy feeds the consistency teacher, as in
    the reference. The Q network reads its own inputs (give it its own encoder the same way).

    Update order of the reference: :meth:`qvalue_loss` -> critic step -> target update -> :meth:`actor_loss`
    -> actor step -> target update (``SoftUpdate(loss, tau=0.005)`` moves both targets). :meth:`forward` returns
    every term (summable ``loss_*`` names) plus diagnostics. Each public loss method accepts ``num_steps=`` to fix
    ``k`` (a Python int, so that ``torch.compile`` specialises on it); by default it is drawn from torch's
    global CPU generator, so ``torch.manual_seed`` makes a run reproducible.

    Args:
        actor_network: the :class:`~torchrl_sorl.modules.ShortcutActor` to train, or a ``TensorDictSequential``
            ending in one.
        qvalue_network: one Q ``TensorDictModule`` (expanded into ``num_qvalue_nets`` re-initialised copies, as
            in TorchRL) or a list of them (e.g. :func:`~torchrl_sorl.modules.make_sorl_critic`).

    Keyword Args:
        num_qvalue_nets: ensemble size (defaults to the list's length, else 2).
        denoise_timesteps: ``T``, a power of two >= 2 (default 8).
        max_k_backprop: largest ``k`` in ``K`` (a power of two, default 8).
        bc_flow_coef, consistency_coef, q_loss_coef: 10, 10, 100 as in the reference.
        q_agg: ``"mean"`` or ``"min"`` over target members in the TD target (default ``"mean"``).
        normalize_q_loss: divide the Q term by ``stopgrad(mean |q|)`` (default True).
        t_epsilon: ``eps`` of the flow path (default 1e-5). action_clip_eps: dataset action clip (1e-5).
        detach_next_action: build the TD target's ``a'`` without gradient (default True, as FQL). ``False``
            reproduces the reference, whose critic loss also back-propagates into the actor.
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"`` (per-sample terms of the batch's shape).
        use_prioritized_weights: ``"auto"``/``True`` (default ``"auto"``): weight by ``priority_weight`` when the
            input holds it; ``False``: ignore it.
        deactivate_vmap: call the Q ensemble's members in a Python loop instead of one ``torch.vmap`` (default
            False), as TorchRL's IQL, CQL and TD3 losses do, for a Q network that ``torch.vmap`` cannot run
            (same values and gradients; ``E`` calls instead of one; vmap randomness ``"same"`` is refused).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.objectives import SoftUpdate
        >>> from torchrl_sorl.modules import ShortcutNet, ShortcutActor, make_sorl_critic
        >>> actor = ShortcutActor(ShortcutNet(3, 2, hidden_sizes=(16,)))
        >>> loss = SORLLoss(actor, make_sorl_critic(3, 2, hidden_sizes=(16,))).make_value_estimator(gamma=0.99)
        >>> updater = SoftUpdate(loss, tau=0.005)
        >>> n = 6
        >>> data = TensorDict({
        ...     "observation": torch.randn(n, 3), "action": torch.rand(n, 2) * 2 - 1,
        ...     ("next", "observation"): torch.randn(n, 3), ("next", "reward"): torch.randn(n, 1),
        ...     ("next", "done"): torch.zeros(n, 1, dtype=torch.bool),
        ...     ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool)}, batch_size=[n])
        >>> out = loss(data)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_consistency', 'loss_flow', 'loss_q', 'loss_qvalue']
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys of the loss, remappable with ``set_keys``.

        Attributes:
            action: dataset action. state_action_value: the Q network's output. num_steps: where the step
            count ``k`` is written for a step-conditioned Q network. priority: where ``forward`` writes the
            per-sample squared TD error. priority_weight: the importance weights a prioritized replay buffer
            writes. reward, done, terminated: read under ``"next"`` by the value estimator.
        """

        action: NestedKey = "action"
        state_action_value: NestedKey = "state_action_value"
        num_steps: NestedKey = "num_steps"
        priority: NestedKey = "td_error"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        priority_weight: NestedKey = "priority_weight"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    default_value_estimator = ValueEstimators.TD0
    SUPPORTED_VALUE_ESTIMATORS = (ValueEstimators.TD0,)
    out_keys = [
        "loss_qvalue",
        "loss_flow",
        "loss_consistency",
        "loss_q",
        "q_data_mean",
        "target_value_mean",
        "td_error_mean",
        "td_error_std",
        "flow_mse",
        "consistency_mse",
        "q_policy_mean",
        "q_normalizer",
        "policy_data_mse",
        "critic_num_steps",
        "actor_num_steps",
    ]

    actor_network: ShortcutActor | TensorDictSequential
    qvalue_network: TensorDictModuleBase
    actor_network_params: TensorDictParams
    qvalue_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    target_qvalue_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: ShortcutActor | TensorDictSequential,
        qvalue_network: TensorDictModuleBase | list[TensorDictModuleBase],
        *,
        num_qvalue_nets: int | None = None,
        denoise_timesteps: int = 8,
        max_k_backprop: int = 8,
        bc_flow_coef: float = 10.0,
        consistency_coef: float = 10.0,
        q_loss_coef: float = 100.0,
        q_agg: Literal["mean", "min"] = "mean",
        normalize_q_loss: bool = True,
        t_epsilon: float = 1e-5,
        action_clip_eps: float = 1e-5,
        detach_next_action: bool = True,
        reduction: str | None = None,
        use_prioritized_weights: str | bool = "auto",
        deactivate_vmap: bool = False,
    ) -> None:
        super().__init__()
        shortcut_actor, actor_encoder = _split_actor(actor_network)
        if isinstance(qvalue_network, (list, tuple)):
            if num_qvalue_nets is not None and num_qvalue_nets != len(qvalue_network):
                raise ValueError(f"num_qvalue_nets={num_qvalue_nets} but {len(qvalue_network)} Q networks given.")
            num_qvalue_nets = len(qvalue_network)
        else:
            num_qvalue_nets = 2 if num_qvalue_nets is None else num_qvalue_nets
        if num_qvalue_nets < 1:
            raise ValueError(f"num_qvalue_nets must be >= 1, got {num_qvalue_nets}.")
        validate_num_steps(denoise_timesteps)
        if denoise_timesteps < 2:
            raise ValueError(f"denoise_timesteps must be a power of two >= 2, got {denoise_timesteps}.")
        validate_num_steps(max_k_backprop)
        validate_q_agg(q_agg)
        if reduction is None:
            reduction = "mean"
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"reduction must be 'mean', 'sum' or 'none', got {reduction!r}.")

        self._in_keys = None
        self.use_prioritized_weights = use_prioritized_weights
        # Not registered as submodules: they share actor_network's modules, whose parameters live in the params.
        self.__dict__["shortcut_actor"] = shortcut_actor
        self.__dict__["_actor_encoder"] = actor_encoder
        self.convert_to_functional(actor_network, "actor_network", create_target_params=True)
        self.convert_to_functional(
            qvalue_network, "qvalue_network", num_qvalue_nets, create_target_params=True
        )
        mark_copied_by_loss(qvalue_network)  # their own weights are not trained: policies must read the loss's
        self.num_qvalue_nets = num_qvalue_nets
        self.denoise_timesteps = denoise_timesteps
        self.max_k_backprop = max_k_backprop
        self.k_values = [2**i for i in range(int(math.log2(max_k_backprop)) + 1)]
        self.bc_flow_coef = bc_flow_coef
        self.consistency_coef = consistency_coef
        self.q_loss_coef = q_loss_coef
        self.q_agg = q_agg
        self.normalize_q_loss = normalize_q_loss
        self.t_epsilon = t_epsilon
        self.action_clip_eps = action_clip_eps
        self.detach_next_action = detach_next_action
        self.reduction = reduction
        self.deactivate_vmap = deactivate_vmap

    # -- keys ---------------------------------------------------------------------------------------------
    @property
    def _q_state_keys(self) -> list[NestedKey]:
        skip = (self.tensor_keys.action, self.tensor_keys.num_steps)
        return [k for k in self.qvalue_network.in_keys if k not in skip]

    @property
    def _state_keys(self) -> list[NestedKey]:
        """Root keys the actor and the critic read: the actor's inputs and the Q network's state keys."""
        return list(dict.fromkeys([*self.actor_network.in_keys, *self._q_state_keys]))

    def _set_in_keys(self) -> None:
        state_keys = self._state_keys
        keys = [
            self.tensor_keys.action,
            *state_keys,
            *[_next(k) for k in state_keys],
            _next(self.tensor_keys.reward),
            _next(self.tensor_keys.done),
            _next(self.tensor_keys.terminated),
        ]
        self._in_keys = list(dict.fromkeys(keys))

    @property
    def in_keys(self) -> list[NestedKey]:
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values) -> None:
        self._in_keys = values

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        if self._value_estimator is not None:
            self._value_estimator.set_keys(
                value=self._tensor_keys.state_action_value,
                reward=self.tensor_keys.reward,
                done=self.tensor_keys.done,
                terminated=self.tensor_keys.terminated,
            )
        self._set_in_keys()

    def make_value_estimator(self, value_type: ValueEstimators | None = None, **hyperparams) -> SORLLoss:
        """Build the TD(0) estimator (``gamma`` as a keyword, e.g. ``make_value_estimator(gamma=0.995)``); returns ``self``.

        The TD target is TorchRL's ``td0_return_estimate`` with the estimator's ``gamma`` (raised to the batch's
        ``steps_to_next_obs`` when present, as ``TD0Estimator`` does); other estimators and ``average_rewards``
        are refused.
        """
        if value_type is None:
            value_type = self.default_value_estimator
        if isinstance(value_type, ValueEstimatorBase) or (
            isinstance(value_type, type) and issubclass(value_type, ValueEstimatorBase)
        ):
            LossModule.make_value_estimator(self, value_type, **hyperparams)
            self._forward_value_estimator_keys()
        else:
            dispatch_value_estimator(
                self, value_type, supported=self.SUPPORTED_VALUE_ESTIMATORS,
                tensor_keys={"value": self.tensor_keys.state_action_value, "reward": self.tensor_keys.reward,
                             "done": self.tensor_keys.done, "terminated": self.tensor_keys.terminated},
                value_network=None, **hyperparams,
            )
        estimator = self._value_estimator
        if not isinstance(estimator, TD0Estimator) or estimator.average_rewards:
            raise ValueError(f"SORLLoss computes TD(0) targets: got {type(estimator).__name__}"
                             f"{' with average_rewards=True' if getattr(estimator, 'average_rewards', False) else ''}.")
        return self

    def _make_vmap(self) -> None:
        """Nothing to cache: every ensemble call passes :attr:`vmap_randomness` and :attr:`deactivate_vmap` itself."""

    # -- helpers ------------------------------------------------------------------------------------------
    @property
    @_cache_values
    def _cached_detach_qvalue_network_params(self) -> TensorDictBase:
        return self.qvalue_network_params.detach()

    def draw_num_steps(self) -> int:
        """``k ~ U({1, 2, ..., max_k_backprop})`` from torch's CPU generator (no device sync)."""
        return self.k_values[int(torch.randint(len(self.k_values), ()))]

    def _resolve_num_steps(self, num_steps: int | None) -> int:
        return self.draw_num_steps() if num_steps is None else validate_num_steps(num_steps)

    def draw_critic_noise(self, action: torch.Tensor) -> dict[str, torch.Tensor]:
        """The TD loss's random draw for a flat batch of data actions ``[N, A]``: the next action's ``x_0``."""
        return {"next_x0": torch.randn(action.shape, device=action.device, dtype=action.dtype)}

    def draw_actor_noise(self, action: torch.Tensor) -> dict[str, torch.Tensor]:
        """The actor loss's random draws for ``[N, A]`` data actions, in the order the loss has always made them.

        Flow-matching time index and ``x_0``, consistency time draw and ``x_0``, the Q term's sampling ``x_0``.
        """
        n, like = action.shape[0], action
        return {
            "flow_t": torch.randint(self.denoise_timesteps, (n, 1), device=like.device),
            "flow_x0": torch.randn_like(like),
            "consistency_u": torch.rand(n, 1, device=like.device, dtype=like.dtype),
            "consistency_x0": torch.randn_like(like),
            "policy_x0": torch.randn_like(like),
        }

    def _reduce(self, loss: torch.Tensor, reduction_inputs: TensorDictBase | None,
                reduction: str | None = None) -> torch.Tensor:
        """Reduce per-sample ``loss`` with TorchRL's masks and prioritized-replay weights (``_reduction_inputs``)."""
        weights = None if reduction_inputs is None else self._maybe_get_priority_weight(reduction_inputs)
        return self._reduce_loss(loss, reduction_inputs, reduction=reduction, weights=weights)

    def _reduction_inputs(self, flat: TensorDictBase) -> TensorDictBase | None:
        """The entries of a flat batch that weight or mask the reduction (``None`` when it holds none)."""
        keys = [*self._loss_mask_keys()]
        if self.use_prioritized_weights in (True, "auto"):
            keys.append(self.tensor_keys.priority_weight)
        present = [key for key in keys if key in flat.keys(True)]
        return flat.select(*present) if present else None

    def without_masked_rows(self, flat: TensorDictBase) -> TensorDictBase:
        """``flat`` (a flat batch) with every floating entry of the rows ``loss_mask_key`` marks invalid set to 0.

        A collector's padding may hold NaN or inf, and ``0 x NaN`` is NaN: leaving such a row out of the
        reduction alone keeps the loss finite but not its gradients. ``torch.where`` on the inputs, before any
        network or arithmetic reads them, keeps the batch's shape (one compiled graph); the masks themselves
        stay. Returns ``flat`` itself when it holds no mask.

        Examples:
            >>> from torchrl_sorl import ShortcutActor, ShortcutNet, make_sorl_critic
            >>> loss = SORLLoss(ShortcutActor(ShortcutNet(3, 2, hidden_sizes=(8,))), make_sorl_critic(3, 2, hidden_sizes=(8,)))
            >>> flat = TensorDict({"observation": torch.tensor([[1.0], [float("nan")]]),
            ...                    "shifted_valid": torch.tensor([[True], [False]])}, batch_size=[2])
            >>> loss.without_masked_rows(flat)["observation"]
            tensor([[1.],
                    [0.]])
        """
        valid = None
        n = flat.batch_size[0]
        for key in self._loss_mask_keys():
            mask = flat.get(key, None)
            if mask is not None:
                mask = mask.reshape(n, -1).all(-1)
                valid = mask if valid is None else valid & mask
        if valid is None:
            return flat

        def zero_masked_rows(value: torch.Tensor) -> torch.Tensor:
            if not value.is_floating_point():
                return value
            return torch.where(valid.reshape(n, *([1] * (value.dim() - 1))), value, value.new_zeros(()))

        return flat.apply(zero_masked_rows)

    def _actor_observation(self, tensordict: TensorDictBase, prefix: tuple = ()) -> torch.Tensor:
        """The shortcut actor's observation from ``tensordict[prefix]``, through the actor's encoder if any.

        Call it inside a ``to_module`` context: the encoder runs with whichever parameters are swapped in.
        """
        source = tensordict.get(prefix) if prefix else tensordict
        if self._actor_encoder is not None:
            source = self._actor_encoder(source.select(*self._actor_encoder.in_keys))
        return source.get(self.shortcut_actor.in_keys[0])

    def _q_values(self, params: TensorDictBase) -> Callable[..., torch.Tensor]:
        """``q(states, action, k) -> [E, N]``: the Q ensemble called with ``params`` (its functional form)."""

        def q(states: dict, action: torch.Tensor, num_steps: int) -> torch.Tensor:
            return step_conditioned_values(
                self.qvalue_network, params, states, action, num_steps, action_key=self.tensor_keys.action,
                num_steps_key=self.tensor_keys.num_steps, value_key=self.tensor_keys.state_action_value,
                randomness=self.vmap_randomness, deactivate_vmap=self.deactivate_vmap,
            )

        return q

    def _target_velocity(self, *args: torch.Tensor) -> torch.Tensor:
        with self.target_actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            return self.shortcut_actor.velocity(*args)

    def module_networks(self, policy_qvalue_params: TensorDictBase | None = None) -> SORLNetworks:
        """The loss's networks called as TorchRL modules (any actor and Q network; encoders, vmap randomness).

        The live velocity is the shortcut actor's own call: use it inside ``actor_network_params.to_module``.
        """
        policy_params = (self._cached_detach_qvalue_network_params if policy_qvalue_params is None
                         else policy_qvalue_params.detach())
        return SORLNetworks(
            velocity=self.shortcut_actor.velocity, target_velocity=self._target_velocity,
            q=self._q_values(self.qvalue_network_params), target_q=self._q_values(self.target_qvalue_network_params),
            policy_q=self._q_values(policy_params),
        )

    def _data_action(self, tensordict: TensorDictBase) -> torch.Tensor:
        action = tensordict.get(self.tensor_keys.action)
        if action.shape[-1] != self.shortcut_actor.action_dim:
            raise ValueError(
                f"key {self.tensor_keys.action!r} has shape {tuple(action.shape)}, but the actor's action_dim is "
                f"{self.shortcut_actor.action_dim}: the batch's actions do not fit the actor"
            )
        return action

    def _model_space_data_action(self, tensordict: TensorDictBase) -> torch.Tensor:
        action = self.shortcut_actor.to_model_space(self._data_action(tensordict))
        bound = 1.0 - self.action_clip_eps
        return action.clamp(-bound, bound)

    def _states(self, flat: TensorDictBase, prefix: tuple = ()) -> dict[NestedKey, torch.Tensor]:
        return {k: flat.get((*prefix, *_as_tuple(k))) for k in self._q_state_keys}

    def critic_batch(self, flat: TensorDictBase, next_observation: torch.Tensor) -> dict:
        """What the TD loss reads from a flat batch, as tensors; ``next_observation`` is the actor's input at ``s'``."""
        reward = flat.get(_next(self.tensor_keys.reward)).reshape(-1)
        return {
            "next_observation": next_observation, "state": self._states(flat), "next_state": self._states(flat, ("next",)),
            "action": self._data_action(flat), "reward": reward,
            "terminated": flat.get(_next(self.tensor_keys.terminated)).reshape(-1),
            "gamma": self._discount(flat, reward), "reduction": self._reduction_inputs(flat),
        }

    def _discount(self, flat: TensorDictBase, reward: torch.Tensor) -> torch.Tensor:
        """``gamma``, or ``gamma ** steps_to_next_obs`` per sample where the batch holds it (multi-step returns)."""
        estimator = self.value_estimator
        gamma = estimator.gamma.to(reward.device)
        steps = flat.get(estimator.tensor_keys.steps_to_next_obs, None)
        return gamma if steps is None else gamma ** steps.reshape(-1)

    def actor_batch(self, flat: TensorDictBase, observation: torch.Tensor, teacher_observation: torch.Tensor) -> dict:
        """What the actor loss reads from a flat batch; the observations are the live and the target actor's inputs."""
        return {
            "observation": observation, "teacher_observation": teacher_observation, "state": self._states(flat),
            "action": self._model_space_data_action(flat), "reduction": self._reduction_inputs(flat),
        }

    # -- the two losses on tensors (one definition, called by the TorchRL methods and the fused update) ------
    def critic_terms(self, nets: SORLNetworks, batch: dict, noise: dict, k: int) -> tuple[torch.Tensor, dict]:
        """The reduced TD loss of the Q ensemble at step count ``k``, and diagnostics.

        The metadata's ``td_error`` is the per-sample squared TD error ``[N]`` (max over members, the priority).
        """
        grad = torch.no_grad() if self.detach_next_action else contextlib.nullcontext()
        with grad:
            next_x = euler_sample(nets.velocity, batch["next_observation"], noise["next_x0"], k)
        next_action = self.shortcut_actor.from_model_space(next_x)
        next_value = aggregate_members(nets.target_q(batch["next_state"], next_action, k), self.q_agg)
        if self.detach_next_action:
            next_value = next_value.detach()
        target = td0_return_estimate(batch["gamma"], next_value, batch["reward"], batch["terminated"])
        current = nets.q(batch["state"], batch["action"], k)
        td_error = current - target.unsqueeze(0)
        d = td_error.detach()
        info = {
            "q_data_mean": _scalar(current), "target_value_mean": _scalar(target), "td_error_mean": d.mean(),
            "td_error_std": d.std() if d.numel() > 1 else d.sum() * 0, "critic_num_steps": torch.tensor(float(k)),
        }
        squared_error = td_error.pow(2)
        info["td_error"] = squared_error.detach().amax(0)
        return self._reduce(squared_error.mean(0), batch["reduction"]), info

    def actor_terms(self, nets: SORLNetworks, batch: dict, noise: dict, k: int) -> dict[str, torch.Tensor]:
        """Flow matching, self-consistency and the Q term through ``k`` Euler steps, reduced; and diagnostics.

        The three live-actor passes at the batch's observations (flow matching, consistency, the sampler's first
        step) run as one pass over three times the batch.
        """
        observation, action = batch["observation"], batch["action"]
        n, dtype = action.shape[0], action.dtype
        flow_t = noise["flow_t"].to(dtype) / self.denoise_timesteps
        flow_x, flow_velocity = flow_path(action, flow_t, noise["flow_x0"], self.t_epsilon)
        log2_d = self.consistency_log2_steps(n, action.device).to(dtype).unsqueeze(-1)
        sections = torch.exp2(log2_d)
        cons_t = torch.floor(noise["consistency_u"] * sections) / sections
        cons_x, _ = flow_path(action, cons_t, noise["consistency_x0"], self.t_epsilon)
        with torch.no_grad():
            cons_target = consistency_target(nets.target_velocity, batch["teacher_observation"], cons_x, cons_t, log2_d)
        log2_k = action.new_full((n, 1), math.log2(k))
        joint = nets.velocity(
            observation.repeat(3, *([1] * (observation.dim() - 1))),
            torch.cat([flow_x, cons_x, noise["policy_x0"]]), torch.cat([flow_t, cons_t, torch.zeros_like(log2_k)]),
            torch.cat([action.new_full((n, 1), math.log2(self.denoise_timesteps)), log2_d, log2_k]),
        )
        flow_pred, cons_pred, first_velocity = joint.split(n)
        flow_error = (flow_pred - flow_velocity).pow(2).mean(-1)
        consistency_error = (cons_pred - cons_target).pow(2).mean(-1)
        policy_x = euler_sample(nets.velocity, observation, noise["policy_x0"], k, first_velocity)
        q = nets.policy_q(batch["state"], self.shortcut_actor.from_model_space(policy_x), k).mean(0)
        reduction = batch["reduction"]
        if self.normalize_q_loss:
            normalizer = 1.0 / self._reduce(q.detach().abs(), reduction, reduction="mean")
        else:
            normalizer = q.new_ones(())
        return {
            "loss_flow": self.bc_flow_coef * self._reduce(flow_error, reduction),
            "loss_consistency": self.consistency_coef * self._reduce(consistency_error, reduction),
            "loss_q": self.q_loss_coef * self._reduce(-q * normalizer, reduction),
            "flow_mse": _scalar(flow_error),
            "consistency_mse": _scalar(consistency_error),
            "q_policy_mean": _scalar(q),
            "q_normalizer": normalizer.detach(),
            "policy_data_mse": _scalar((policy_x - action).pow(2)),
            "actor_num_steps": torch.tensor(float(k)),
        }

    def consistency_log2_steps(self, batch_size: int, device: torch.device | None = None) -> torch.Tensor:
        """The reference's ladder: ``log2(1/d)`` = ``log2 T - 1, ..., 0`` in equal blocks, remainder 0."""
        sections = int(math.log2(self.denoise_timesteps))
        ladder = torch.arange(sections - 1, -1, -1, device=device).repeat_interleave(batch_size // sections)
        return torch.cat([ladder, ladder.new_zeros(batch_size - ladder.numel())])

    # -- the TorchRL methods ------------------------------------------------------------------------------
    def qvalue_loss(self, tensordict: TensorDictBase, num_steps: int | None = None) -> tuple[torch.Tensor, dict]:
        """TD loss of the step-conditioned Q ensemble; returns ``(loss, metadata)``."""
        require_keys(tensordict, self.in_keys, caller="SORLLoss.qvalue_loss")
        k = self._resolve_num_steps(num_steps)
        flat = self.without_masked_rows(tensordict.reshape(-1))
        grad = torch.no_grad() if self.detach_next_action else contextlib.nullcontext()
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            with grad:
                next_observation = self._actor_observation(flat, ("next",))
            batch = self.critic_batch(flat, next_observation)
            loss, info = self.critic_terms(self.module_networks(), batch, self.draw_critic_noise(batch["action"]), k)
        if self.reduction == "none":
            loss = loss.reshape(tensordict.batch_size)
        info["td_error"] = info["td_error"].reshape(tensordict.batch_size)
        return loss, info

    def _actor_loss_terms(
        self, tensordict: TensorDictBase, num_steps: int | None, qvalue_params: TensorDictBase | None = None
    ) -> dict[str, torch.Tensor]:
        require_keys(tensordict, [self.tensor_keys.action, *self._state_keys], caller="SORLLoss.actor_loss")
        k = self._resolve_num_steps(num_steps)
        flat = self.without_masked_rows(tensordict.reshape(-1))
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            observation = self._actor_observation(flat)
            if self._actor_encoder is None:
                teacher_observation = observation
            else:
                with torch.no_grad(), self.target_actor_network_params.to_module(
                    self.actor_network, preserve_module_state=False
                ):
                    teacher_observation = self._actor_observation(flat)
            batch = self.actor_batch(flat, observation, teacher_observation)
            terms = self.actor_terms(
                self.module_networks(qvalue_params), batch, self.draw_actor_noise(batch["action"]), k)
        if self.reduction == "none":
            for key in ("loss_flow", "loss_consistency", "loss_q"):
                terms[key] = terms[key].reshape(tensordict.batch_size)
        return terms

    def actor_loss(
        self, tensordict: TensorDictBase, num_steps: int | None = None, qvalue_params: TensorDictBase | None = None
    ) -> tuple[torch.Tensor, dict]:
        """Weighted flow + consistency + Q loss of the actor; returns ``(loss, metadata)``.

        ``qvalue_params`` (stacked ``[E, ...]`` like ``qvalue_network_params``) makes the Q term read another
        critic, e.g. the one from before this batch's critic step, as the reference does (see
        :class:`~torchrl_sorl.trainer.SORLUpdater`); by default it reads the live critic, detached.
        The metadata holds the three weighted terms (``loss_flow``, ``loss_consistency``, ``loss_q``, detached)
        and the diagnostics.
        """
        return summed_actor_terms(self._actor_loss_terms(tensordict, num_steps, qvalue_params))

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """All terms for one batch: ``loss_qvalue``, ``loss_flow``, ``loss_consistency``, ``loss_q`` + diagnostics.

        Writes the per-sample squared TD error (max over members, as TorchRL's losses) to
        ``tensor_keys.priority`` of the input, so ``PrioritizedReplayBuffer.update_tensordict_priority`` works.
        """
        loss_qvalue, critic_info = self.qvalue_loss(tensordict)
        tensordict.set(self.tensor_keys.priority, critic_info.pop("td_error"))
        actor_terms = self._actor_loss_terms(tensordict, None)
        return TensorDict({"loss_qvalue": loss_qvalue, **critic_info, **actor_terms}, batch_size=[])


@dataclass(frozen=True)
class SORLNetworks:
    """How :meth:`SORLLoss.critic_terms` / :meth:`SORLLoss.actor_terms` call the networks.

    ``velocity`` / ``target_velocity``: ``(observation, x, t, log2_steps) -> velocity`` of the live and the target
    actor; ``q`` / ``target_q`` / ``policy_q``: ``(states, action, k) -> [E, N]`` of the live critic, the target
    critic and the (detached) critic the actor's Q term reads. :meth:`SORLLoss.module_networks` gives the TorchRL
    modules' form, :func:`~torchrl_sorl.update.plain_tensor_networks` the fused update's.
    """

    velocity: Callable[..., torch.Tensor]
    target_velocity: Callable[..., torch.Tensor]
    q: Callable[..., torch.Tensor]
    target_q: Callable[..., torch.Tensor]
    policy_q: Callable[..., torch.Tensor]


def summed_actor_terms(terms: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The actor loss ``loss_flow + loss_consistency + loss_q`` of :meth:`SORLLoss.actor_terms`, and every term detached.

    Examples:
        >>> summed_actor_terms({"loss_flow": torch.tensor(1.0), "loss_consistency": torch.tensor(2.0),
        ...                     "loss_q": torch.tensor(-1.0)})[0]
        tensor(2.)
    """
    return terms["loss_flow"] + terms["loss_consistency"] + terms["loss_q"], {k: v.detach() for k, v in terms.items()}


def flow_path(action: torch.Tensor, t: torch.Tensor, x0: torch.Tensor, eps: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``x_t = (1 - (1 - eps) t) x_0 + t a`` on the reference's flow path, and its velocity ``a - (1 - eps) x_0``.

    Examples:
        >>> flow_path(torch.ones(1, 1), torch.full((1, 1), 0.5), torch.zeros(1, 1), 0.0)
        (tensor([[0.5000]]), tensor([[1.]]))
    """
    return (1.0 - (1.0 - eps) * t) * x0 + t * action, action - (1.0 - eps) * x0


def consistency_target(
    velocity: Callable[..., torch.Tensor], observation: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor,
    log2_steps: torch.Tensor,
) -> torch.Tensor:
    """Self-consistency teacher: the mean velocity of two jumps of ``d/2`` from ``x_t`` (``d = 2^-log2_steps``).

    ``v_1 = velocity(obs, x_t, t, log2 + 1)``, ``v_2 = velocity(obs, x_t + (d/2) v_1, t + d/2, log2 + 1)``,
    target ``(v_1 + v_2) / 2`` (Frans et al., "One Step Diffusion via Shortcut Models"; SORL Sec. 4).

    Examples:
        >>> velocity = lambda obs, x, t, log2: x
        >>> consistency_target(velocity, None, torch.ones(1, 1), torch.zeros(1, 1), torch.zeros(1, 1))
        tensor([[1.2500]])
    """
    half = 0.5 / torch.exp2(log2_steps)
    v1 = velocity(observation, x_t, t, log2_steps + 1)
    v2 = velocity(observation, x_t + half * v1, t + half, log2_steps + 1)
    return (v1 + v2) / 2


def _split_actor(
    actor_network: ShortcutActor | TensorDictSequential,
) -> tuple[ShortcutActor, TensorDictSequential | None]:
    """The shortcut actor and the modules before it (``None`` for a bare ``ShortcutActor``)."""
    if isinstance(actor_network, ShortcutActor):
        return actor_network, None
    if isinstance(actor_network, TensorDictSequential) and isinstance(actor_network[-1], ShortcutActor):
        encoder = actor_network[:-1] if len(actor_network) > 1 else None
        return actor_network[-1], encoder
    raise TypeError(
        f"actor_network must be a ShortcutActor or a TensorDictSequential whose last module is one, got "
        f"{type(actor_network).__name__}."
    )


def _as_tuple(key: NestedKey) -> tuple:
    return key if isinstance(key, tuple) else (key,)


def _next(key: NestedKey) -> tuple:
    return ("next", *_as_tuple(key))
