"""One SORL gradient update in the reference order, with either of two optimisers, on modules or plain tensors.

Espinosa-Dice et al., arXiv 2505.22866 (reference ``agents/sorl.py`` and ``utils/flax_utils.py``): critic step,
critic target update, actor step, actor target update; Adam with global-norm clipping. Each optimiser mode is
written once, for every method, in :class:`Updater` (whose target update is TorchRL's ``SoftUpdate``,
:class:`PolyakUpdate`); SORL's two losses (:class:`SORLUpdater`) are the loss's own :meth:`~torchrl_sorl.SORLLoss.critic_terms` / :meth:`~torchrl_sorl.SORLLoss.actor_terms`, called
either through the TorchRL modules or, on the fast path, through the networks' plain-tensor forms.

Both paths first run one batch check (:func:`batch_entries`: keys, widths, dtypes) and, unless
``check_finite=False``, refuse an update whose batch, losses or gradient norms are non-finite with
:class:`NonFiniteUpdateError`, leaving parameters, targets and optimiser state as they were.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable, Mapping
from functools import partial
from typing import Any, Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule, SoftUpdate

from torchrl_sorl.checkpoint import NonFiniteLossError
from torchrl_sorl.compiling import (
    allow_compiled_graphs,
    compile_pays,
    resolve_precision,
    say_if_bf16_is_slow,
)
from torchrl_sorl.modules.ensemble import q_inputs
from torchrl_sorl.modules.inputs import check_last_dim, require_keys
from torchrl_sorl.modules.stacked import FunctionalCritic, FunctionalShortcut
from torchrl_sorl.objectives import SORLLoss
from torchrl_sorl.objectives.sorl import SORLNetworks, _next, summed_actor_terms

__all__ = ["OPTIMIZER_MODES", "PRECISIONS", "NonFiniteUpdateError", "PolyakUpdate", "SORLUpdater", "StateCopy", "Updater",
           "adam_options",
           "batch_entries", "clip_global_norm_", "global_norm", "plain_tensor_networks", "refuse_non_finite",
           "trainable"]

OPTIMIZER_MODES = ("reference", "separate")
PRECISIONS = ("fp32", "bf16")
_clock = time.perf_counter  # what compile="auto" times its first updates with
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
    Rows a loss mask marks invalid are returned as zeros (:meth:`~torchrl_sorl.SORLLoss.without_masked_rows`), as
    the losses read them: a NaN in a collector's padding is not a non-finite batch.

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
    checked = loss.without_masked_rows(batch.reshape(-1)).reshape(batch.batch_size)  # padding is no data
    for key in keys:
        value = checked.get(key)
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


class PolyakUpdate(SoftUpdate):
    """TorchRL's :class:`~torchrl.objectives.SoftUpdate`, stepped as one fused lerp over every target leaf, towards
    the live sources or towards a snapshot of them (the reference's pre-step parameters).

    The one target-update rule of every updater here (``SORLUpdater``, ``FQLUpdater``): ``step()`` is
    ``target <- (1 - tau) * target + tau * source`` for the sources TorchRL's updater found (the trainable leaves
    behind each ``target_*_params``); ``step(sources)`` reads ``sources`` (aligned with ``keys``) instead.

    Examples:
        >>> from torchrl_sorl import ShortcutActor, ShortcutNet, SORLLoss, make_sorl_critic
        >>> loss = SORLLoss(ShortcutActor(ShortcutNet(3, 2, hidden_sizes=(8,))), make_sorl_critic(3, 2, hidden_sizes=(8,)))
        >>> updater = PolyakUpdate(loss, tau=0.5)
        >>> with torch.no_grad():
        ...     _ = [source.fill_(1.0) for source in updater.sources], [target.zero_() for target in updater.targets]
        >>> updater.step()
        >>> float(updater.targets[0].mean()), len(updater.keys)  # half-way; actor and critic leaves
        (0.5, 10)
    """

    def __init__(self, loss_module: LossModule, *, tau: float) -> None:
        super().__init__(loss_module, tau=tau)
        self.keys: list[tuple[str, ...]] = list(self._sources.keys(True, True))
        self.sources = [getattr(loss_module, key[0]).get(key[1:]) for key in self.keys]
        self.targets = [getattr(loss_module, f"target_{key[0]}").get(key[1:]) for key in self.keys]

    def step(self, sources: list[torch.Tensor] | None = None) -> None:
        """Average every target towards its source (or towards ``sources``) by ``tau``."""
        with torch.no_grad():
            torch._foreach_lerp_(self.targets, self.sources if sources is None else sources, 1.0 - self.eps)


class Updater:
    """The one optimiser step of every method (:class:`SORLUpdater`, :class:`~torchrl_sorl.baselines.FQLUpdater`).

    A method names its networks (``name -> parameter container``) and writes its update as one or more calls of
    ``_apply`` (one per loss, in the method's order) inside ``_phases``; this class owns what is the same for
    every method, each written once:

    - ``optimizer="reference"`` (the authors' code): ONE Adam over all networks; each ``_apply`` sets a
      gradient on every parameter (zero, not absent, where the loss does not reach it, so Adam's moments still
      move it), clips over their union (optax's rule, :func:`clip_global_norm_`) and steps it. The targets
      average towards the parameters from before the update (a snapshot taken at its start: the reference's
      one-step lag).
    - ``optimizer="separate"``: one Adam per network, each clipped on its own (``torch.nn.utils.clip_grad_norm_``);
      ``_apply`` steps only the networks it names. The targets average towards the updated parameters.
    - the target update: :class:`PolyakUpdate` (TorchRL's ``SoftUpdate``), stepped once at the end of the update;
    - the finite-update guard (``check_finite``): the update runs on a copy-protected state (:class:`StateCopy`);
      a non-finite batch entry, loss or gradient norm puts parameters, targets and Adam states back and raises
      :class:`NonFiniteUpdateError`;
    - checkpoints of the optimiser states (``state_dict`` / ``load_state_dict``, refusing the other mode's).

    ``completed_updates`` reads the Adam step counter (so it is restored with a checkpoint): in the reference
    mode the joint Adam steps ``PHASES`` times per update, in the separate mode the ``COUNTED`` network's once.
    """

    PHASES: int = 1
    COUNTED: str = ""

    def __init__(self, loss: LossModule, networks: Mapping[str, TensorDictBase], *, lr: float,
                 betas: tuple[float, float], grad_clip_norm: float | None, tau: float, optimizer: str,
                 adam: Mapping[str, Any], check_finite: bool) -> None:
        if optimizer not in OPTIMIZER_MODES:
            raise ValueError(f"optimizer must be one of {OPTIMIZER_MODES}, got {optimizer!r}.")
        if grad_clip_norm is not None and not grad_clip_norm > 0:
            raise ValueError(f"grad_clip_norm must be > 0, or None for no clipping; got {grad_clip_norm!r}.")
        self.loss, self.mode, self.tau, self.grad_clip_norm = loss, optimizer, tau, grad_clip_norm
        self.params = {name: trainable(params) for name, params in networks.items()}
        self.joint_params = [p for params in self.params.values() for p in params]
        self._adam_options = dict(adam)
        groups = ({"optimizer": self.joint_params} if optimizer == "reference"
                  else {f"{name}_optimizer": params for name, params in self.params.items()})
        self.optimizers = {name: torch.optim.Adam(params, lr=lr, betas=betas, **self._adam_options)
                           for name, params in groups.items()}
        self.target_updater = PolyakUpdate(loss, tau=tau)
        names = dict.fromkeys(key[0] for key in self.target_updater.keys)
        # the reference mode's pre-step snapshot of the target sources' networks (every leaf), kept between steps
        self._pre = {name: getattr(loss, name).detach().clone() for name in names}
        self._live = [p for name in names for p in getattr(loss, name).values(True, True)]
        self._pre_leaves = [p for name in names for p in self._pre[name].values(True, True)]
        self._pre_sources = [self._pre[key[0]].get(key[1:]) for key in self.target_updater.keys]
        self._zeros = {id(p): torch.zeros_like(p) for p in self.joint_params} if optimizer == "reference" else {}
        self.check_finite = check_finite
        leaves = [p for params in networks.values() for p in params.values(True, True)]
        self._saved = StateCopy(leaves + self.target_updater.targets, list(self.optimizers.values()))

    # -- what a method writes -----------------------------------------------------------------------------
    def _batch_entries(self, batch: TensorDictBase) -> dict[NestedKey, torch.Tensor]:
        """The batch's checked floating entries (the guard tests them); refuses a batch that does not fit."""
        raise NotImplementedError

    def _draws(self) -> tuple:
        """The update's random draws made outside any graph (e.g. SORL's step counts); none by default."""
        return ()

    def _inputs(self, batch: TensorDictBase) -> Any:
        return batch

    def _phases(self, inputs: Any, *draws: Any) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """The method's losses, each applied with ``_apply``; returns (metrics, the terms the guard checks)."""
        raise NotImplementedError

    def _run(self, inputs: Any, draws: tuple) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        return self._update(inputs, *draws)

    # -- the one step ---------------------------------------------------------------------------------------
    def step(self, batch: TensorDictBase) -> TensorDict:
        """One update on ``batch``; returns the detached metrics.

        Raises :class:`NonFiniteUpdateError` (state unchanged) on a non-finite batch, loss or gradient norm when
        ``check_finite``; ``ValueError`` / ``KeyError`` naming the key for a batch that does not fit.
        """
        entries = self._batch_entries(batch)
        draws = self._draws()
        inputs = self._inputs(batch)
        if self.check_finite:
            self._saved.save()
        metrics, checked = self._run(inputs, draws)
        if self.check_finite:
            refuse_non_finite(batch, entries, checked, self._undo, lambda: self.completed_updates,
                              type(self).__name__)
        return TensorDict(metrics, batch_size=[])

    def _update(self, inputs: Any, *draws: Any) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """Snapshot (reference mode), the method's phases, the target update: what a CUDA graph captures."""
        if self.mode == "reference":
            with torch.no_grad():
                torch._foreach_copy_(self._pre_leaves, self._live)
        out = self._phases(inputs, *draws)
        self.target_updater.step(self._pre_sources if self.mode == "reference" else None)
        return out

    def _apply(self, value: torch.Tensor, networks: list[str]) -> dict[str, torch.Tensor]:
        """Step on the gradient of ``value``; returns the gradient norm(s) before clipping, by optimiser name.

        Reference mode: every parameter's gradient (zero where ``value`` does not reach), the joint clip, one step
        of the joint Adam. Separate mode: the gradients of ``networks`` only, each clipped and stepped on its own,
        in the order given.
        """
        if self.mode == "reference":
            self._set_grads(value, self.joint_params)
            grads = [p.grad for p in self.joint_params]
            clip = self.grad_clip_norm
            norm = global_norm(grads) if clip is None else clip_global_norm_(grads, clip)
            self.optimizers["optimizer"].step()
            return {"optimizer": norm}
        self._set_grads(value, [p for name in networks for p in self.params[name]])
        norms = {}
        for name in networks:
            params = self.params[name]
            if self.grad_clip_norm is None:
                norms[f"{name}_optimizer"] = global_norm([p.grad for p in params if p.grad is not None])
            else:
                norms[f"{name}_optimizer"] = torch.nn.utils.clip_grad_norm_(params, self.grad_clip_norm)
            self.optimizers[f"{name}_optimizer"].step()
        return norms

    def _set_grads(self, value: torch.Tensor, params: list[torch.Tensor]) -> None:
        """``p.grad`` for ``params``; where ``value`` does not reach ``p``: the reference's zero, else ``None``."""
        grads = torch.autograd.grad(value, params, allow_unused=True)
        for p, g in zip(params, grads, strict=True):
            p.grad = self._zeros.get(id(p)) if g is None else g.contiguous()  # fused Adam reads p's layout

    def _undo(self) -> None:
        self._saved.restore()
        for zero in self._zeros.values():  # the joint clip scaled them in place (NaN * 0)
            zero.zero_()

    @property
    def completed_updates(self) -> int:
        """Updates this updater's Adam state has taken (restored with it from a checkpoint)."""
        name, per_update = ("optimizer", self.PHASES) if self.mode == "reference" else (f"{self.COUNTED}_optimizer", 1)
        opt = self.optimizers[name]
        state = opt.state.get(opt.param_groups[0]["params"][0])
        return int(state["step"]) // per_update if state else 0

    # -- checkpoints ----------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Optimiser states by name (the loss's own ``state_dict`` holds networks and targets)."""
        return {name: opt.state_dict() for name, opt in self.optimizers.items()}

    def load_state_dict(self, state: dict) -> None:
        """Restore optimiser states (keeping this updater's Adam implementation flags); refuses a state saved by
        the other optimiser mode."""
        if set(state) != set(self.optimizers):
            raise ValueError(
                f"optimiser state holds {sorted(state)} but this updater (optimizer={self.mode!r}) has "
                f"{sorted(self.optimizers)}: it was saved with the other optimizer mode."
            )
        for name, opt in self.optimizers.items():
            saved = dict(state[name])
            groups = [{**group, **self._adam_options} for group in saved["param_groups"]]
            opt.load_state_dict({**saved, "param_groups": groups})


class SORLUpdater(Updater):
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
    masks). ``compile="auto"`` (with ``planned_updates``) times the first ``AUTO_PROBE`` updates eager and compiles
    when the rest would save more than a cold compile costs (:func:`~torchrl_sorl.compiling.compile_pays`, logged
    with its reason); ``precision="auto"`` is bf16 only where the hardware has bf16 units. ``compile=True`` compiles the two loss computations (one graph per step count ``k``, drawn outside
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

    PHASES = 2  # the reference mode's joint Adam steps once per loss
    COUNTED = "critic"  # the separate mode's critic Adam steps once per update (the actor's twice with the leak)

    def __init__(
        self,
        loss: SORLLoss,
        *,
        lr: float = 1e-4,
        betas: tuple[float, float] = (0.9, 0.999),
        grad_clip_norm: float | None = 1.0,
        tau: float = 0.005,
        optimizer: Literal["reference", "separate"] = "separate",
        compile: bool | Literal["auto"] = False,
        fused: bool | Literal["auto"] = "auto",
        precision: Literal["fp32", "bf16", "auto"] = "fp32",
        cudagraph: bool = False,
        check_finite: bool = True,
        planned_updates: int | None = None,
    ) -> None:
        if loss.reduction == "none":
            raise ValueError("SORLUpdater steps on a scalar loss: the loss has reduction='none' (use 'mean' or 'sum').")
        if compile not in (True, False, "auto"):
            raise ValueError(f"compile must be True, False or 'auto', got {compile!r}.")
        if compile == "auto" and (planned_updates is None or planned_updates < 1):
            raise ValueError(f"compile='auto' weighs the run's updates: pass planned_updates >= 1, got {planned_updates!r}.")
        if precision == "auto":  # bf16 only where the hardware has the units and the path can use them
            precision = resolve_precision(precision, next(loss.parameters()).device, fused is not False)
        self.fused = _fast_path(loss, fused, precision, cudagraph)
        self.precision, self.cudagraph = precision, cudagraph
        if precision == "bf16":
            say_if_bf16_is_slow("SORLUpdater", next(loss.parameters()).device)
        super().__init__(loss, {"actor": loss.actor_network_params, "critic": loss.qvalue_network_params}, lr=lr,
                         betas=betas, grad_clip_norm=grad_clip_norm, tau=tau, optimizer=optimizer,
                         adam=adam_options(self.fused, cudagraph), check_finite=check_finite)
        self.actor_params, self.critic_params = self.params["actor"], self.params["critic"]
        self._pre_critic = self._pre["qvalue_network_params"]  # the reference mode's actor Q term reads it
        forwards = (self._module_critic_forward, self._module_actor_forward)
        if self.fused:
            forwards = self._plain_tensor_forwards()
        self._critic_forward, self._actor_forward = forwards
        self._graphs: dict[tuple[str, int, int], object] = {}
        self.compiled = False
        # compile="auto": time the first AUTO_PROBE updates eager, then compile if it pays (compile_pays)
        self._probe: list[float] | None = [] if compile == "auto" else None
        self._planned = planned_updates
        if compile is True:
            self._compile()

    #: The eager updates ``compile="auto"`` times (the first few warm up and are not counted) before it decides.
    AUTO_PROBE, AUTO_WARM = 20, 4

    def _compile(self) -> None:
        allow_compiled_graphs(64)
        self._critic_forward = torch.compile(self._critic_forward, dynamic=False)
        self._actor_forward = torch.compile(self._actor_forward, dynamic=False)
        self._graphs.clear()  # CUDA graphs captured over the eager forwards
        self.compiled = True

    def step(self, batch: TensorDictBase) -> TensorDict:
        """One update on ``batch`` (:meth:`Updater.step`); with ``compile="auto"`` the first ones are timed and
        the update compiled once it is known to pay (logged with the reason)."""
        if self._probe is None:
            return super().step(batch)
        start = _clock()
        metrics = super().step(batch)
        if self.loss_device.type == "cuda":
            torch.cuda.synchronize(self.loss_device)
        self._probe.append(_clock() - start)
        if len(self._probe) == self.AUTO_PROBE:
            eager = min(self._probe[self.AUTO_WARM:])  # the least disturbed update: a busy machine inflates the rest
            # the updates left (a resumed run's Adam state counts the checkpoint's), not the whole budget
            pays, why = compile_pays(max(self._planned - self.completed_updates, 0), eager)
            _log.info("SORLUpdater compile='auto': %s; %s", why, "compiling the update" if pays else "staying eager")
            self._probe = None
            if pays:
                self._compile()
        return metrics

    @property
    def loss_device(self) -> torch.device:
        return next(self.loss.parameters()).device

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
            return critic(weights, q_inputs({observation_key: states[observation_key]}, action, num_steps,
                                            action_key=keys.action, num_steps_key=keys.num_steps))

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
        flat = loss.without_masked_rows(batch.reshape(-1))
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

    # -- the update: critic step, then actor step (Updater._update adds the snapshot and the target step) -----
    def _batch_entries(self, batch: TensorDictBase) -> dict[NestedKey, torch.Tensor]:
        return batch_entries(self.loss, batch)

    def _draws(self) -> tuple[int, int]:
        return self.loss.draw_num_steps(), self.loss.draw_num_steps()

    def _phases(self, inputs, critic_k: int, actor_k: int) -> tuple[dict, dict]:
        """Critic loss -> its step; actor loss (its Q term on the pre-step critic in the reference mode) -> its
        step. With the TD loss's actor gradient kept (``detach_next_action=False``) the critic step also steps
        the actor: jointly clipped (reference), or clipped on its own (separate, ``critic/actor_grad_norm``)."""
        leak = not self.loss.detach_next_action
        critic_loss, critic_info = self._critic_forward(inputs, critic_k)
        critic_norms = self._apply(critic_loss, ["critic", "actor"] if leak else ["critic"])
        actor_loss, actor_info = self._actor_forward(inputs, actor_k, self._policy_critic(pre=self.mode == "reference"))
        actor_norms = self._apply(actor_loss, ["actor"])
        critic_norm, actor_norm = next(iter(critic_norms.values())), next(iter(actor_norms.values()))
        metrics = {"critic/loss": critic_loss.detach(), "critic/grad_norm": critic_norm.detach()}
        metrics.update({f"critic/{k}": v for k, v in critic_info.items()})
        metrics.update({"actor/loss": actor_loss.detach(), "actor/grad_norm": actor_norm.detach()})
        metrics.update({f"actor/{k}": v for k, v in actor_info.items()})
        checked = {key: metrics[key] for key in ("critic/loss", "actor/loss", "critic/grad_norm", "actor/grad_norm")}
        if leak and self.mode == "separate":
            checked["critic/actor_grad_norm"] = critic_norms["actor_optimizer"]  # the TD loss's actor gradient
        return metrics, checked

    def _run(self, inputs, draws: tuple[int, int]) -> tuple[dict, dict]:
        """The update, eagerly or (``cudagraph=True``) replayed from one CUDA graph per pair of step counts."""
        if not self.cudagraph:
            return self._update(inputs, *draws)
        key = (self.mode, *draws)
        if key not in self._graphs:
            from tensordict.nn import CudaGraphModule

            self._graphs[key] = CudaGraphModule(lambda data: self._update(_unpack(data), *draws),
                                                warmup=3, in_keys=[], out_keys=[])
        return self._graphs[key](_pack(inputs))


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
