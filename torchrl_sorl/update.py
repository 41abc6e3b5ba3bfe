"""One SORL gradient update in the reference order, with either of two optimisers, on modules or plain tensors.

Espinosa-Dice et al., arXiv 2505.22866 (reference ``agents/sorl.py`` and ``utils/flax_utils.py``): critic step,
critic target update, actor step, actor target update; Adam with global-norm clipping. Each optimiser mode is
written once (:meth:`SORLUpdater._reference_update`, :meth:`SORLUpdater._separate_update`); the losses are the
loss's own :meth:`~torchrl_sorl.SORLLoss.critic_terms` / :meth:`~torchrl_sorl.SORLLoss.actor_terms`, called
either through the TorchRL modules or, on the fast path, through the networks' plain-tensor forms.

Both paths first run one batch check (:func:`batch_entries`: keys, widths, dtypes) and, unless
``check_finite=False``, refuse an update whose batch, losses or gradient norms are non-finite with
:class:`NonFiniteUpdateError`, leaving parameters, targets and optimiser state as they were.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable
from functools import partial
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import SoftUpdate

from torchrl_sorl.checkpoint import NonFiniteLossError
from torchrl_sorl.compiling import allow_compiled_graphs, say_if_bf16_is_slow
from torchrl_sorl.modules.inputs import check_last_dim, require_keys
from torchrl_sorl.modules.stacked import FunctionalCritic, FunctionalShortcut
from torchrl_sorl.objectives import SORLLoss
from torchrl_sorl.objectives.sorl import SORLNetworks, _next, summed_actor_terms

__all__ = ["OPTIMIZER_MODES", "PRECISIONS", "NonFiniteUpdateError", "OptimizerStates", "SORLUpdater", "StateCopy", "adam_options",
           "batch_entries", "clip_global_norm_", "global_norm", "plain_tensor_networks", "refuse_non_finite",
           "trainable"]

OPTIMIZER_MODES = ("reference", "separate")
PRECISIONS = ("fp32", "bf16")
_log = logging.getLogger(__name__)


class NonFiniteUpdateError(NonFiniteLossError):
    """An update refused because its batch, a loss or a gradient norm was NaN or infinite.

    Raised by :meth:`SORLUpdater.step` after it has put back the parameters, targets and optimiser states as
    they were before the call; the message names the key and first bad row (batch) or the term (losses).
    """


def global_norm(grads: list[torch.Tensor]) -> torch.Tensor:
    """The 2-norm of all of ``grads`` together (NaN or inf when any element is).

    Examples:
        >>> global_norm([torch.tensor([3.0]), torch.tensor([4.0])])
        tensor(5.)
    """
    return torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))


def clip_global_norm_(grads: list[torch.Tensor], max_norm: float) -> torch.Tensor:
    """Scale ``grads`` in place to global norm ``max_norm`` if above it, as ``optax.clip_by_global_norm``.

    Unlike ``torch.nn.utils.clip_grad_norm_`` there is no ``+ 1e-6`` in the scale and a norm below the
    threshold leaves the gradients bit-identical. Returns the norm before clipping.

    Examples:
        >>> g = [torch.tensor([3.0]), torch.tensor([4.0])]
        >>> clip_global_norm_(g, 1.0), g
        (tensor(5.), [tensor([0.6000]), tensor([0.8000])])
    """
    norm = global_norm(grads)
    scale = torch.where(norm < max_norm, torch.ones_like(norm), max_norm / norm)
    torch._foreach_mul_(grads, scale)
    return norm


def adam_options(fused: bool, cudagraph: bool) -> dict:
    """The ``torch.optim.Adam`` implementation flags of a path (the module path: torch's defaults).

    Also applied to a loaded optimiser state, so that a checkpoint moves between the paths.

    Examples:
        >>> adam_options(True, False)
        {'fused': True, 'foreach': None, 'capturable': False}
    """
    return {"fused": True if fused else None, "foreach": None, "capturable": cudagraph}


def trainable(params: TensorDictBase) -> list[torch.Tensor]:
    """The leaves that take gradients (a ``ShortcutActor``'s action bounds are buffers, not parameters); the
    tensors an updater steps and its finite-update guard copies (``SORLUpdater``, ``FQLUpdater``).

    Examples:
        >>> trainable(TensorDict({"w": torch.ones(2, requires_grad=True), "low": torch.zeros(2)}))[0].shape
        torch.Size([2])
    """
    return [p for p in params.values(True, True) if p.requires_grad]


def _leaves(params: TensorDictBase) -> list[torch.Tensor]:
    return list(params.values(True, True))


def plain_tensor_networks(loss: SORLLoss) -> tuple[FunctionalShortcut, FunctionalCritic]:
    """The plain-tensor forms of a loss's shortcut net and Q ensemble, or ``ValueError`` naming what does not fit.

    They need a bare ``ShortcutActor`` over a ``ShortcutNet`` (no encoder), critics from ``make_sorl_critic``
    reading the actor's observation, and the TD(0) estimator.

    Examples:
        >>> from torchrl_sorl import ShortcutActor, ShortcutNet, make_sorl_critic
        >>> loss = SORLLoss(ShortcutActor(ShortcutNet(3, 2, hidden_sizes=(8,))), make_sorl_critic(3, 2, hidden_sizes=(8,)))
        >>> velocity, critic = plain_tensor_networks(loss)
        >>> len(critic.weights(loss.qvalue_network_params))  # two Linear + one LayerNorm per hidden layer, output Linear
        6
    """
    if loss._actor_encoder is not None or loss.actor_network is not loss.shortcut_actor:
        raise ValueError("the actor has an encoder before its ShortcutActor")
    try:
        velocity = FunctionalShortcut(loss.shortcut_actor.network, ("network",))
        critic = FunctionalCritic(loss.qvalue_network)
    except TypeError as error:
        raise ValueError(str(error)) from None
    if loss._q_state_keys != [loss.shortcut_actor.in_keys[0]]:
        raise ValueError(f"the Q network reads {loss._q_state_keys}, not only the actor's observation")
    return velocity, critic


def batch_entries(loss: SORLLoss, batch: TensorDictBase) -> dict[NestedKey, torch.Tensor]:
    """The floating-point entries of ``batch`` that an update of ``loss`` reads, by key, once they are checked.

    Refuses (naming the key) a missing key, a floating entry of another dtype than the networks' (a float64
    batch is refused, not cast), an observation or next observation whose width is not the actor's (when the
    actor reads the batch directly, without an encoder) and rewards or flags that are not one value per
    transition. Both update paths call it first (the action width is the loss's own check,
    ``SORLLoss.critic_batch``), so they refuse the same batches with the same words. Metadata only: no sync.

    Examples:
        >>> from torchrl_sorl import ShortcutActor, ShortcutNet, make_sorl_critic
        >>> loss = SORLLoss(ShortcutActor(ShortcutNet(3, 2, hidden_sizes=(8,))), make_sorl_critic(3, 2, hidden_sizes=(8,)))
        >>> batch = TensorDict({"observation": torch.zeros(4, 3), "action": torch.zeros(4, 2),
        ...                     ("next", "observation"): torch.zeros(4, 3), ("next", "reward"): torch.zeros(4, 1),
        ...                     ("next", "done"): torch.zeros(4, 1, dtype=torch.bool),
        ...                     ("next", "terminated"): torch.zeros(4, 1, dtype=torch.bool)}, batch_size=[4])
        >>> sorted(map(str, batch_entries(loss, batch)))
        ["('next', 'observation')", "('next', 'reward')", 'action', 'observation']
    """
    require_keys(batch, loss.in_keys, caller="SORLUpdater.step")
    dtype = next(iter(loss.actor_network_params.values(True, True))).dtype
    keys = list(loss.in_keys)
    extra = loss._reduction_inputs(batch)  # priority weights and loss masks, where present
    keys += [] if extra is None else list(extra.keys(True, True))
    steps_key = loss.value_estimator.tensor_keys.steps_to_next_obs
    keys += [steps_key] if steps_key in batch.keys(True) else []
    entries = {}
    for key in keys:
        value = batch.get(key)
        if value.is_floating_point():
            if value.dtype != dtype:
                raise ValueError(f"key {key!r} is {value.dtype}, the networks are {dtype}: convert the batch "
                                 f"(e.g. batch.to({dtype})); it is not cast silently.")
            entries[key] = value
    tensor_keys = loss.tensor_keys
    for key in (_next(tensor_keys.reward), _next(tensor_keys.terminated)):
        if batch.get(key).numel() != batch.numel():
            raise ValueError(f"key {key!r} has shape {tuple(batch.get(key).shape)}: one value per transition "
                             f"expected (batch size {tuple(batch.batch_size)}, shape [*batch, 1]).")
    obs_dim = getattr(loss.shortcut_actor.network, "obs_dim", None)
    if loss._actor_encoder is None and obs_dim is not None:
        observation_key = loss.shortcut_actor.in_keys[0]
        for key in (observation_key, _next(observation_key)):
            check_last_dim(f"key {key!r}", batch.get(key), obs_dim)
    return entries


class StateCopy:
    """A copy of what an update writes (parameters, buffers, targets, optimiser states), to put back in place.

    ``save`` copies into buffers kept between updates (remade only when the optimisers' state tensors were
    replaced, e.g. by ``load_state_dict``); ``restore`` copies them back and drops the optimiser states that the
    update created.

    Examples:
        >>> weight = torch.zeros(2)
        >>> copy = StateCopy([weight], [])
        >>> copy.save()
        >>> _ = weight.add_(1.0)
        >>> copy.restore()
        >>> weight
        tensor([0., 0.])
    """

    def __init__(self, tensors: list[torch.Tensor], optimizers: list[torch.optim.Optimizer]) -> None:
        self._tensors, self._optimizers = tensors, optimizers
        self._live: list[torch.Tensor] = []
        self._copies: list[torch.Tensor] = []
        self._fresh: list[tuple[torch.optim.Optimizer, torch.Tensor]] = []

    def save(self) -> None:
        live, self._fresh = list(self._tensors), []
        for opt in self._optimizers:
            for group in opt.param_groups:
                for p in group["params"]:
                    state = opt.state.get(p)
                    if state:
                        live += [state[k] for k in sorted(state) if isinstance(state[k], torch.Tensor)]
                    else:
                        self._fresh.append((opt, p))
        with torch.no_grad():
            if len(live) == len(self._live) and all(a is b for a, b in zip(live, self._live, strict=True)):
                torch._foreach_copy_(self._copies, live)
            else:
                self._live, self._copies = live, [t.detach().clone() for t in live]

    def restore(self) -> None:
        with torch.no_grad():
            torch._foreach_copy_(self._live, self._copies)
        for opt, p in self._fresh:
            opt.state.pop(p, None)


class OptimizerStates:
    """Checkpointing of an updater's ``optimizers`` (a dict by name), refusing a state of another ``mode``.

    Shared by :class:`SORLUpdater` and :class:`~torchrl_sorl.baselines.FQLUpdater`; ``_restorable`` adapts a
    saved optimiser state before it is loaded.
    """

    optimizers: dict[str, torch.optim.Optimizer]
    mode: str

    def state_dict(self) -> dict:
        """Optimiser states by name (the loss's own ``state_dict`` holds networks and targets)."""
        return {name: opt.state_dict() for name, opt in self.optimizers.items()}

    def load_state_dict(self, state: dict) -> None:
        """Restore optimiser states; refuses a state saved by the other optimiser mode."""
        if set(state) != set(self.optimizers):
            raise ValueError(
                f"optimiser state holds {sorted(state)} but this updater (optimizer={self.mode!r}) has "
                f"{sorted(self.optimizers)}: it was saved with the other optimizer mode."
            )
        for name, opt in self.optimizers.items():
            opt.load_state_dict(self._restorable(dict(state[name])))

    def _restorable(self, saved: dict) -> dict:
        return saved


class SORLUpdater(OptimizerStates):
    """Owns the optimiser(s) and target updates of a :class:`~torchrl_sorl.SORLLoss` and performs updates.

    ``step(batch)`` runs the reference order: critic loss -> clip -> Adam step -> actor loss -> clip -> Adam
    step -> Polyak update of both targets. ``optimizer`` picks how (the default ``"separate"`` did at least as
    well as ``"reference"`` in the matched-budget study, ``docs/trainer.md``; ``"reference"`` with
    ``SORLLoss(..., detach_next_action=False)`` is the authors' update exactly):

    - ``"reference"`` (the authors' code): ONE Adam over actor and critic together, applied twice per batch
      (once per loss). In each application the other network's gradient is zero, not absent, so Adam's moments
      still move it and every step counter advances by 2 per batch; clipping is over the union of all
      parameters (optax's rule, :func:`clip_global_norm_`). The actor's Q term reads the critic from *before*
      this batch's critic step, and both targets average towards the pre-step online parameters (the
      reference's one-step lag). With ``loss.detach_next_action=False`` the TD loss's gradient on the actor
      enters the critic step's update, jointly clipped, exactly as in the reference.
    - ``"separate"``: one Adam per network, each clipped on its own (``torch.nn.utils.clip_grad_norm_``); the
      actor's Q term reads the freshly stepped critic and the targets average towards the post-step
      parameters. With ``detach_next_action=False`` the TD loss's actor gradient is applied as an extra actor
      step, clipped on its own.

    ``fused`` picks how the losses are called (``docs/fast_path.md``): on plain tensors (the Q ensemble as
    stacked weights, one batched matmul per layer; fused Adam) or through the TorchRL modules (any actor,
    encoder and Q network). ``"auto"`` (default) takes the plain-tensor path wherever the loss's networks have
    a plain-tensor form (a ``ShortcutNet`` actor without encoder, critics from ``make_sorl_critic``) and
    otherwise the module path, saying so once in the log; ``True`` requires it, ``False`` never takes it. Both
    paths compute the same losses (the loss's one definition; tested equal to 1e-5 in fp32, with weights and
    masks). ``compile=True`` compiles the two loss computations (one graph per step count ``k``, drawn outside
    as Python ints). On the plain-tensor path ``precision="bf16"`` runs the networks under bf16 autocast with
    fp32 weights, Adam state and losses, and ``cudagraph=True`` (CUDA only) captures the whole update in one
    CUDA graph per pair of step counts.

    ``check_finite=True`` (default) guards the weights: before either path, :func:`batch_entries` checks the
    batch's keys, widths and dtypes; then the update runs on a copy-protected state and one fused check (one
    host sync, after the update, none inside a compiled or CUDA graph) covers the batch's floating entries,
    both losses and every gradient norm. If any is NaN or inf, the parameters, targets and optimiser states
    are put back exactly as before the call and :class:`NonFiniteUpdateError` names the key and first bad row,
    or the term. The copy is made because the actor's loss is computed after the critic's step; it costs a copy
    of the parameters, targets and Adam moments per update (``benchmarks/RESULTS.md`` measures guarded against
    ``check_finite=False``, which skips both the copy and the check but not the batch's key, width and dtype
    checks).

    Examples:
        >>> from torchrl_sorl import ShortcutActor, ShortcutNet, SORLLoss, make_sorl_critic
        >>> actor = ShortcutActor(ShortcutNet(3, 2, hidden_sizes=(8,)))
        >>> loss = SORLLoss(actor, make_sorl_critic(3, 2, hidden_sizes=(8,)), detach_next_action=False)
        >>> _ = loss.make_value_estimator(gamma=0.99)  # returns the loss
        >>> updater = SORLUpdater(loss, lr=1e-4, optimizer="reference")
        >>> updater.fused
        True
        >>> metrics = updater.step(batch)  # doctest: +SKIP
    """

    def __init__(
        self,
        loss: SORLLoss,
        *,
        lr: float = 1e-4,
        betas: tuple[float, float] = (0.9, 0.999),
        grad_clip_norm: float | None = 1.0,
        tau: float = 0.005,
        optimizer: Literal["reference", "separate"] = "separate",
        compile: bool = False,
        fused: bool | Literal["auto"] = "auto",
        precision: Literal["fp32", "bf16"] = "fp32",
        cudagraph: bool = False,
        check_finite: bool = True,
    ) -> None:
        if optimizer not in OPTIMIZER_MODES:
            raise ValueError(f"optimizer must be one of {OPTIMIZER_MODES}, got {optimizer!r}.")
        if grad_clip_norm is not None and not grad_clip_norm > 0:
            raise ValueError(f"grad_clip_norm must be > 0, or None for no clipping; got {grad_clip_norm!r}.")
        if loss.reduction == "none":
            raise ValueError("SORLUpdater steps on a scalar loss: the loss has reduction='none' (use 'mean' or 'sum').")
        self.loss = loss
        self.mode = optimizer
        self.tau = tau
        self.grad_clip_norm = grad_clip_norm
        self.fused = _fast_path(loss, fused, precision, cudagraph)
        self.precision, self.cudagraph = precision, cudagraph
        if precision == "bf16":
            say_if_bf16_is_slow("SORLUpdater", next(loss.parameters()).device)
        self.actor_params = trainable(loss.actor_network_params)
        self.critic_params = trainable(loss.qvalue_network_params)
        self.joint_params = self.actor_params + self.critic_params
        self._adam_options = adam_options(self.fused, cudagraph)
        if optimizer == "reference":
            self.optimizers = {"optimizer": self._adam(self.joint_params, lr, betas)}
        else:
            self.optimizers = {
                "actor_optimizer": self._adam(self.actor_params, lr, betas),
                "critic_optimizer": self._adam(self.critic_params, lr, betas),
            }
        # registered in both modes (TorchRL warns about a loss with targets and no updater); its weight 1 - eps
        # moves the separate mode's targets, the reference mode averages towards its pre-step snapshot by tau
        self.target_updater = SoftUpdate(loss, tau=tau)
        online = (loss.actor_network_params, loss.qvalue_network_params)
        targets = (loss.target_actor_network_params, loss.target_qvalue_network_params)
        self._sources = [p for params in online for p in _leaves(params)]  # every leaf (buffers too), as SoftUpdate
        self._targets = [target.get(k) for params, target in zip(online, targets, strict=True)
                         for k in params.keys(True, True)]
        # the reference mode's pre-step snapshot, kept between steps; its actor's Q term reads the critic part
        self._pre_critic = loss.qvalue_network_params.detach().clone()
        self._pre = _leaves(loss.actor_network_params.detach().clone()) + _leaves(self._pre_critic)
        self._zeros = {id(p): torch.zeros_like(p) for p in self.joint_params} if optimizer == "reference" else {}
        forwards = (self._module_critic_forward, self._module_actor_forward)
        if self.fused:
            forwards = self._plain_tensor_forwards()
        self._critic_forward, self._actor_forward = forwards
        if compile:
            allow_compiled_graphs(64)
            self._critic_forward = torch.compile(self._critic_forward, dynamic=False)
            self._actor_forward = torch.compile(self._actor_forward, dynamic=False)
        self._graphs: dict[tuple[str, int, int], object] = {}
        self.check_finite = check_finite
        self._saved = StateCopy(self._sources + self._targets, list(self.optimizers.values()))

    def _adam(self, params: list[torch.Tensor], lr: float, betas: tuple[float, float]) -> torch.optim.Adam:
        return torch.optim.Adam(params, lr=lr, betas=betas, **self._adam_options)

    # -- the losses: through the TorchRL modules, or on plain tensors ------------------------------------
    def _module_critic_forward(self, batch: TensorDictBase, num_steps: int) -> tuple[torch.Tensor, dict]:
        value, info = self.loss.qvalue_loss(batch, num_steps=num_steps)
        info.pop("td_error")
        return value, info

    def _module_actor_forward(self, batch: TensorDictBase, num_steps: int,
                              qvalue_params: TensorDictBase | None = None) -> tuple[torch.Tensor, dict]:
        return self.loss.actor_loss(batch, num_steps=num_steps, qvalue_params=qvalue_params)

    def _plain_tensor_forwards(self) -> tuple:
        loss = self.loss
        velocity, critic = plain_tensor_networks(loss)
        actor_w = velocity.weights(loss.actor_network_params)
        critic_w = critic.weights(loss.qvalue_network_params)
        for name, weights, params in (("actor", actor_w, self.actor_params), ("critic", critic_w, self.critic_params)):
            if {id(w) for w in weights} != {id(p) for p in params}:
                raise ValueError(f"the {name}'s trainable parameters are not exactly its network's layers")
        observation_key = loss.shortcut_actor.in_keys[0]
        keys = loss.tensor_keys

        def q(weights: list[torch.Tensor], states, action: torch.Tensor, num_steps: int) -> torch.Tensor:
            inputs = {observation_key: states[observation_key], keys.action: action,
                      keys.num_steps: action.new_full((action.shape[0], 1), float(num_steps))}
            return critic(weights, inputs)

        target_critic_w = critic.weights(loss.target_qvalue_network_params)
        self._policy_critic_w = {"live": [w.detach() for w in critic_w],
                                 "pre": critic.weights(self._pre_critic)}
        nets = {
            name: SORLNetworks(
                velocity=partial(velocity, actor_w),
                target_velocity=partial(velocity, velocity.weights(loss.target_actor_network_params)),
                q=partial(q, critic_w), target_q=partial(q, target_critic_w),
                policy_q=partial(q, policy_w),
            )
            for name, policy_w in self._policy_critic_w.items()
        }
        autocast = (partial(torch.autocast, actor_w[0].device.type, dtype=torch.bfloat16)
                    if self.precision == "bf16" else contextlib.nullcontext)

        def critic_forward(inputs: dict, num_steps: int) -> tuple[torch.Tensor, dict]:
            with autocast():
                value, info = loss.critic_terms(nets["live"], inputs["critic"], inputs["critic_noise"], num_steps)
            info.pop("td_error")
            return value, info

        def actor_forward(inputs: dict, num_steps: int, qvalue: str) -> tuple[torch.Tensor, dict]:
            with autocast():
                return summed_actor_terms(loss.actor_terms(nets[qvalue], inputs["actor"], inputs["actor_noise"],
                                                           num_steps))

        return critic_forward, actor_forward

    def _inputs(self, batch: TensorDictBase):
        """What the losses read: the batch itself (module path), or its tensors and this update's draws."""
        if not self.fused:
            return batch
        loss = self.loss
        flat = batch.reshape(-1)
        observation = loss._actor_observation(flat)  # no encoder on this path: the batch's own entries
        critic = loss.critic_batch(flat, loss._actor_observation(flat, ("next",)))
        actor = loss.actor_batch(flat, observation, observation)
        return {"critic": critic, "actor": actor, "critic_noise": loss.draw_critic_noise(critic["action"]),
                "actor_noise": loss.draw_actor_noise(actor["action"])}

    def _policy_critic(self, pre: bool):
        """The critic the actor's Q term reads: the pre-step snapshot (reference) or the live one."""
        if self.fused:
            return "pre" if pre else "live"
        return self._pre_critic if pre else None

    # -- gradients ----------------------------------------------------------------------------------------
    def _set_grads(self, value: torch.Tensor, params: list[torch.Tensor]) -> None:
        """``p.grad`` for ``params``; where ``value`` does not reach ``p``: the reference's zero, else ``None``.

        A zero gradient still moves Adam's moments (the reference's joint optimiser); ``None`` skips the
        parameter (one Adam per network).
        """
        grads = torch.autograd.grad(value, params, allow_unused=True)
        for p, g in zip(params, grads, strict=True):
            p.grad = self._zeros.get(id(p)) if g is None else g.contiguous()  # fused Adam reads p's layout

    def _clip(self, params: list[torch.Tensor]) -> torch.Tensor:
        """Clip ``params``' gradients (unless ``grad_clip_norm=None``); their norm before clipping."""
        if self.grad_clip_norm is None:
            return global_norm([p.grad for p in params if p.grad is not None])
        return torch.nn.utils.clip_grad_norm_(params, self.grad_clip_norm)

    def _joint_step(self) -> torch.Tensor:
        grads = [p.grad for p in self.joint_params]
        norm = global_norm(grads) if self.grad_clip_norm is None else clip_global_norm_(grads, self.grad_clip_norm)
        self.optimizers["optimizer"].step()
        return norm

    # -- the two optimiser modes, each once -------------------------------------------------------------
    def _reference_update(self, inputs, critic_k: int, actor_k: int) -> tuple:
        """The authors' update: one Adam stepped twice, joint clipping, pre-step critic and target sources."""
        with torch.no_grad():
            torch._foreach_copy_(self._pre, self._sources)
        critic_loss, critic_info = self._critic_forward(inputs, critic_k)
        self._set_grads(critic_loss, self.joint_params)
        critic_norm = self._joint_step()
        actor_loss, actor_info = self._actor_forward(inputs, actor_k, self._policy_critic(pre=True))
        self._set_grads(actor_loss, self.joint_params)
        actor_norm = self._joint_step()
        with torch.no_grad():
            torch._foreach_lerp_(self._targets, self._pre, self.tau)
        return critic_loss.detach(), critic_info, critic_norm, actor_loss.detach(), actor_info, actor_norm, {}

    def _separate_update(self, inputs, critic_k: int, actor_k: int) -> tuple:
        """One Adam per network, each clipped on its own; the actor reads the stepped critic."""
        actor_opt, critic_opt = self.optimizers["actor_optimizer"], self.optimizers["critic_optimizer"]
        leak = not self.loss.detach_next_action
        critic_loss, critic_info = self._critic_forward(inputs, critic_k)
        self._set_grads(critic_loss, self.critic_params + (self.actor_params if leak else []))
        critic_norm = self._clip(self.critic_params)
        critic_opt.step()
        checked = {}
        if leak:
            checked["critic/actor_grad_norm"] = self._clip(self.actor_params)  # the TD loss's actor gradient
            actor_opt.step()
        actor_loss, actor_info = self._actor_forward(inputs, actor_k, self._policy_critic(pre=False))
        self._set_grads(actor_loss, self.actor_params)
        actor_norm = self._clip(self.actor_params)
        actor_opt.step()
        with torch.no_grad():
            torch._foreach_lerp_(self._targets, self._sources, 1.0 - self.target_updater.eps)
        return critic_loss.detach(), critic_info, critic_norm, actor_loss.detach(), actor_info, actor_norm, checked

    def step(self, batch: TensorDictBase) -> TensorDict:
        """One full update on ``batch``; returns detached metrics (``critic/...``, ``actor/...``).

        Raises :class:`NonFiniteUpdateError` (state unchanged) on a non-finite batch, loss or gradient norm
        when ``check_finite``; ``ValueError`` / ``KeyError`` naming the key for a batch that does not fit.
        """
        entries = batch_entries(self.loss, batch)
        critic_k, actor_k = self.loss.draw_num_steps(), self.loss.draw_num_steps()
        update = self._reference_update if self.mode == "reference" else self._separate_update
        inputs = self._inputs(batch)
        if self.check_finite:
            self._saved.save()
        if self.cudagraph:
            out = self._graphed(update, critic_k, actor_k)(_pack(inputs))
        else:
            out = update(inputs, critic_k, actor_k)
        critic_loss, critic_info, critic_norm, actor_loss, actor_info, actor_norm, checked = out
        metrics = {"critic/loss": critic_loss, "critic/grad_norm": critic_norm.detach()}
        metrics.update({f"critic/{k}": v for k, v in critic_info.items()})
        metrics.update({"actor/loss": actor_loss, "actor/grad_norm": actor_norm.detach()})
        metrics.update({f"actor/{k}": v for k, v in actor_info.items()})
        if self.check_finite:
            terms = {key: metrics[key] for key in ("critic/loss", "actor/loss", "critic/grad_norm", "actor/grad_norm")}
            self._refuse_non_finite(batch, entries, {**terms, **checked})
        return TensorDict(metrics, batch_size=[])

    @property
    def completed_updates(self) -> int:
        """Updates this updater's optimiser state has taken (restored with it from a checkpoint).

        The critic's Adam (``"separate"``) steps once per update, the joint one (``"reference"``) twice.
        """
        name, per_update = ("optimizer", 2) if self.mode == "reference" else ("critic_optimizer", 1)
        opt = self.optimizers[name]
        state = opt.state.get(opt.param_groups[0]["params"][0])
        return int(state["step"]) // per_update if state else 0

    def _refuse_non_finite(self, batch: TensorDictBase, entries: dict, terms: dict[str, torch.Tensor]) -> None:
        def undo() -> None:
            self._saved.restore()
            for zero in self._zeros.values():  # the joint clip scaled them in place (NaN * 0)
                zero.zero_()

        refuse_non_finite(batch, entries, terms, undo, lambda: self.completed_updates, "SORLUpdater")

    def _graphed(self, update, critic_k: int, actor_k: int):
        """One ``CudaGraphModule`` per ``(mode, critic k, actor k)``, built on first use."""
        key = (self.mode, critic_k, actor_k)
        if key not in self._graphs:
            from tensordict.nn import CudaGraphModule

            self._graphs[key] = CudaGraphModule(lambda data: update(_unpack(data), critic_k, actor_k),
                                                warmup=3, in_keys=[], out_keys=[])
        return self._graphs[key]

    # -- checkpoints --------------------------------------------------------------------------------------
    def _restorable(self, saved: dict) -> dict:
        # keep this updater's Adam implementation (fused or not) whatever saved it
        return {**saved, "param_groups": [{**group, **self._adam_options} for group in saved["param_groups"]]}


def refuse_non_finite(batch: TensorDictBase, entries: dict[NestedKey, torch.Tensor], terms: dict[str, torch.Tensor],
                      undo: Callable[[], None], completed: Callable[[], int], updater: str) -> None:
    """The finite-update guard's check, one fused test (one host sync) of the batch's ``entries`` and the update's
    ``terms`` (losses, gradient norms); on failure ``undo()`` puts the saved state back and
    :class:`NonFiniteUpdateError` names the update (``completed()`` after the undo, plus one), the first bad row of
    each bad key, or each bad term.

    Examples:
        >>> batch = TensorDict({"observation": torch.tensor([[0.0], [float("nan")]])}, batch_size=[2])
        >>> refuse_non_finite(batch, {"observation": batch["observation"]}, {}, lambda: None, lambda: 0, "SORLUpdater")
        Traceback (most recent call last):
        ...
        torchrl_sorl.update.NonFiniteUpdateError: non-finite batch at step 1: key 'observation' row 1 holds nan ...
    """
    values = [*entries.values(), *terms.values()]
    if bool(torch.stack([v.isfinite().all() for v in values]).all()):
        return
    undo()
    step = completed() + 1
    rows = [_first_bad_row(key, value, batch.batch_size) for key, value in entries.items()
            if not bool(value.isfinite().all())]
    undone = ("; the update was undone: parameters, targets and optimiser states are as before it "
              f"({updater}(check_finite=False) skips this check)")
    if rows:
        raise NonFiniteUpdateError(f"non-finite batch at step {step}: " + ", ".join(rows) + undone)
    bad = [f"{key}={float(value):g}" for key, value in terms.items() if not bool(value.isfinite().all())]
    raise NonFiniteUpdateError(f"non-finite loss at step {step}: " + ", ".join(bad) + undone)


def _first_bad_row(key: NestedKey, value: torch.Tensor, batch_size: torch.Size) -> str:
    """The first transition of ``value`` holding NaN/inf, e.g. ``key 'observation' row 3 holds nan (...)``."""
    bad = ~value.isfinite().reshape(batch_size.numel(), -1)
    index = int(bad.any(-1).nonzero()[0, 0])
    row = index if len(batch_size) == 1 else tuple(int(i) for i in torch.unravel_index(torch.tensor(index), batch_size))
    first = float(value.reshape(batch_size.numel(), -1)[index][bad[index]][0])
    return f"key {key!r} row {row} holds {first:g} ({int(bad.sum())} non-finite value(s) of {value.numel()})"


def _pack(inputs: dict) -> TensorDict:
    """The plain-tensor path's inputs as one TensorDict (a CUDA graph's input); weighted batches are refused."""
    if inputs["critic"]["reduction"] is not None:
        raise ValueError("cudagraph=True does not take prioritized-replay weights or loss masks; use cudagraph=False.")
    return TensorDict({name: {k: v for k, v in part.items() if k != "reduction"} for name, part in inputs.items()},
                      batch_size=[])


def _unpack(data: TensorDictBase) -> dict:
    parts = {name: {k: data.get((name, k)) for k in data.get(name).keys()} for name in data.keys()}
    for name in ("critic", "actor"):
        parts[name]["reduction"] = None
    return parts


def _fast_path(loss: SORLLoss, fused: bool | str, precision: str, cudagraph: bool) -> bool:
    """Whether the update runs on plain tensors; refuses options that do not go together, naming the fix."""
    if fused not in (True, False, "auto"):
        raise ValueError(f"fused must be True, False or 'auto', got {fused!r}.")
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}.")
    if fused is False and (precision != "fp32" or cudagraph):
        raise ValueError("precision='bf16' and cudagraph=True need the fused path: pass fused=True.")
    if cudagraph:
        device = next(loss.parameters()).device
        if device.type != "cuda":
            raise ValueError(f"cudagraph=True captures CUDA graphs: the loss's parameters are on {device}.")
    if fused is False:
        return False
    try:
        plain_tensor_networks(loss)
    except ValueError as error:
        if fused is True or precision != "fp32" or cudagraph:
            raise ValueError(f"the fused path cannot run this loss: {error}; use fused=False.") from None
        _log.warning("SORLUpdater: the loss's networks have no plain-tensor form (%s); using the module path.", error)
        return False
    return True
