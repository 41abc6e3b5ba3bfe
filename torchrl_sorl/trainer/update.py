"""One SORL gradient update in the reference order, with either of two optimisers and optional compile.

Espinosa-Dice et al., arXiv 2505.22866 (reference ``agents/sorl.py`` and ``utils/flax_utils.py``): critic step,
critic target update, actor step, actor target update; Adam with global-norm clipping.
"""

from __future__ import annotations

from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.objectives import SoftUpdate

from torchrl_sorl.compiling import allow_compiled_graphs
from torchrl_sorl.objectives import SORLLoss
from torchrl_sorl.trainer.fast_update import PRECISIONS, FusedUpdate, adam_options

__all__ = ["OPTIMIZER_MODES", "OptimizerStates", "SORLUpdater", "clip_global_norm_"]

OPTIMIZER_MODES = ("reference", "separate")


def clip_global_norm_(grads: list[torch.Tensor], max_norm: float) -> torch.Tensor:
    """Scale ``grads`` in place to global norm ``max_norm`` if above it, as ``optax.clip_by_global_norm``.

    Unlike ``torch.nn.utils.clip_grad_norm_`` there is no ``+ 1e-6`` in the scale and a norm below the
    threshold leaves the gradients bit-identical. Returns the norm before clipping.

    Examples:
        >>> g = [torch.tensor([3.0]), torch.tensor([4.0])]
        >>> clip_global_norm_(g, 1.0), g
        (tensor(5.), [tensor([0.6000]), tensor([0.8000])])
    """
    norm = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))
    scale = torch.where(norm < max_norm, torch.ones_like(norm), max_norm / norm)
    torch._foreach_mul_(grads, scale)
    return norm


def _trainable(params: TensorDictBase) -> list[torch.Tensor]:
    """The leaves that take gradients (a ``ShortcutActor``'s action bounds are buffers, not parameters)."""
    return [p for p in params.values(True, True) if p.requires_grad]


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

    ``compile=True`` compiles the two loss-and-backward computations; the step counts ``k`` are drawn outside
    and passed as Python ints, so each ``k`` gets its own graph and nothing syncs with the device.

    ``fused=True`` runs the same update (same modes, order, random draws and arithmetic, tested to 1e-5 in
    fp32) on plain tensors: the Q ensemble as stacked weights, fused Adam, ``_foreach_lerp_`` target updates
    (:class:`~torchrl_sorl.trainer.fast_update.FusedUpdate`; it needs a ``ShortcutNet`` actor, critics from
    ``make_sorl_critic`` and ``reduction="mean"``). On that path ``precision="bf16"`` runs the networks under
    bf16 autocast with fp32 weights, Adam state and losses, and ``cudagraph=True`` (CUDA only) captures the
    whole update in one CUDA graph per pair of step counts (see ``docs/fast_path.md``).

    Examples:
        >>> from torchrl_sorl import ShortcutActor, ShortcutNet, SORLLoss, make_sorl_critic
        >>> actor = ShortcutActor(ShortcutNet(3, 2, hidden_sizes=(8,)))
        >>> loss = SORLLoss(actor, make_sorl_critic(3, 2, hidden_sizes=(8,)), detach_next_action=False)
        >>> updater = SORLUpdater(loss, lr=1e-4, optimizer="reference")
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
        fused: bool = False,
        precision: Literal["fp32", "bf16"] = "fp32",
        cudagraph: bool = False,
    ) -> None:
        if optimizer not in OPTIMIZER_MODES:
            raise ValueError(f"optimizer must be one of {OPTIMIZER_MODES}, got {optimizer!r}.")
        _check_fast_options(loss, fused, precision, cudagraph)
        if grad_clip_norm is not None and not grad_clip_norm > 0:
            raise ValueError(f"grad_clip_norm must be > 0, or None for no clipping; got {grad_clip_norm!r}.")
        self.loss = loss
        self.mode = optimizer
        self.tau = tau
        self.actor_params = _trainable(loss.actor_network_params)
        self.critic_params = _trainable(loss.qvalue_network_params)
        self.joint_params = self.actor_params + self.critic_params
        self._adam_options = adam_options(fused, cudagraph)
        if optimizer == "reference":
            self.optimizers = {"optimizer": self._adam(self.joint_params, lr, betas)}
        else:
            self.optimizers = {
                "actor_optimizer": self._adam(self.actor_params, lr, betas),
                "critic_optimizer": self._adam(self.critic_params, lr, betas),
            }
        # registered in both modes (TorchRL warns about a loss with targets and no updater); stepped only by the
        # separate mode, the reference mode averages towards its pre-step snapshot itself
        self.target_updater = SoftUpdate(loss, tau=tau)
        self.grad_clip_norm = grad_clip_norm
        self._critic_backward = self._critic_loss_backward
        self._actor_backward = self._actor_loss_backward
        self._fused = FusedUpdate(self, compile=compile, precision=precision, cudagraph=cudagraph) if fused else None
        if compile and not fused:
            allow_compiled_graphs(32)
            self._critic_backward = torch.compile(self._critic_loss_backward)
            self._actor_backward = torch.compile(self._actor_loss_backward)

    def _adam(self, params: list[torch.Tensor], lr: float, betas: tuple[float, float]) -> torch.optim.Adam:
        return torch.optim.Adam(params, lr=lr, betas=betas, **self._adam_options)

    def _critic_loss_backward(self, batch: TensorDictBase, num_steps: int) -> tuple[torch.Tensor, dict]:
        value, info = self.loss.qvalue_loss(batch, num_steps=num_steps)
        value.backward()
        info.pop("td_error")
        return value.detach(), info

    def _actor_loss_backward(
        self, batch: TensorDictBase, num_steps: int, qvalue_params: TensorDictBase | None = None
    ) -> tuple[torch.Tensor, dict]:
        value, info = self.loss.actor_loss(batch, num_steps=num_steps, qvalue_params=qvalue_params)
        value.backward()
        return value.detach(), info

    def step(self, batch: TensorDictBase) -> TensorDict:
        """One full update on ``batch``; returns detached metrics (``critic/...``, ``actor/...``)."""
        if self._fused is not None:
            _refuse_weighted_batch(self.loss, batch)
        critic_k, actor_k = self.loss.draw_num_steps(), self.loss.draw_num_steps()
        owner = self if self._fused is None else self._fused
        step = owner._reference_step if self.mode == "reference" else owner._separate_step
        critic_loss, critic_info, critic_norm, actor_loss, actor_info, actor_norm = step(batch, critic_k, actor_k)
        metrics = {"critic/loss": critic_loss, "critic/grad_norm": critic_norm.detach()}
        metrics.update({f"critic/{k}": v for k, v in critic_info.items()})
        metrics.update({"actor/loss": actor_loss, "actor/grad_norm": actor_norm.detach()})
        metrics.update({f"actor/{k}": v for k, v in actor_info.items()})
        return TensorDict(metrics, batch_size=[])

    # -- the reference's joint optimiser ------------------------------------------------------------------
    def _zero_filled_grads(self) -> list[torch.Tensor]:
        """Every parameter's gradient, a zero tensor where the loss did not reach it (Adam then still steps)."""
        for p in self.joint_params:
            if p.grad is None:
                p.grad = torch.zeros_like(p)
        return [p.grad for p in self.joint_params]

    def _joint_step(self) -> torch.Tensor:
        grads = self._zero_filled_grads()
        norm = torch.zeros(()) if self.grad_clip_norm is None else clip_global_norm_(grads, self.grad_clip_norm)
        self.optimizers["optimizer"].step()
        self.optimizers["optimizer"].zero_grad(set_to_none=False)  # zeros stay allocated for the next loss
        return norm

    def _reference_step(self, batch: TensorDictBase, critic_k: int, actor_k: int) -> tuple:
        loss = self.loss
        pre_actor = loss.actor_network_params.detach().clone()
        pre_critic = loss.qvalue_network_params.detach().clone()
        self.optimizers["optimizer"].zero_grad(set_to_none=False)
        critic_loss, critic_info = self._critic_backward(batch, critic_k)
        critic_norm = self._joint_step()
        actor_loss, actor_info = self._actor_backward(batch, actor_k, pre_critic)
        actor_norm = self._joint_step()
        for target, source in (
            (loss.target_actor_network_params, pre_actor), (loss.target_qvalue_network_params, pre_critic)
        ):
            keys = list(source.keys(True, True))
            torch._foreach_lerp_([target[k] for k in keys], [source[k] for k in keys], self.tau)
        return critic_loss, critic_info, critic_norm, actor_loss, actor_info, actor_norm

    # -- one optimiser per network ------------------------------------------------------------------------
    def _clip(self, params: list[torch.Tensor]) -> torch.Tensor:
        if self.grad_clip_norm is None:
            return torch.zeros(())
        return torch.nn.utils.clip_grad_norm_(params, self.grad_clip_norm)

    def _separate_step(self, batch: TensorDictBase, critic_k: int, actor_k: int) -> tuple:
        actor_opt, critic_opt = self.optimizers["actor_optimizer"], self.optimizers["critic_optimizer"]
        critic_opt.zero_grad(set_to_none=True)
        actor_opt.zero_grad(set_to_none=True)
        critic_loss, critic_info = self._critic_backward(batch, critic_k)
        critic_norm = self._clip(self.critic_params)
        critic_opt.step()
        if not self.loss.detach_next_action:
            self._clip(self.actor_params)
            actor_opt.step()
            actor_opt.zero_grad(set_to_none=True)
        critic_opt.zero_grad(set_to_none=True)
        actor_loss, actor_info = self._actor_backward(batch, actor_k)
        actor_norm = self._clip(self.actor_params)
        actor_opt.step()
        self.target_updater.step()
        return critic_loss, critic_info, critic_norm, actor_loss, actor_info, actor_norm

    # -- checkpoints --------------------------------------------------------------------------------------
    def _restorable(self, saved: dict) -> dict:
        # keep this updater's Adam implementation (fused or not) whatever saved it
        return {**saved, "param_groups": [{**group, **self._adam_options} for group in saved["param_groups"]]}


def _refuse_weighted_batch(loss: SORLLoss, batch: TensorDictBase) -> None:
    """The fused path reduces by a plain mean: refuse a batch that SORLLoss would weight or mask instead."""
    keys = set(batch.keys(True))
    if loss.use_prioritized_weights and loss.tensor_keys.priority_weight in keys:
        raise ValueError(f"fused=True does not apply prioritized-replay weights, but the batch holds "
                         f"{loss.tensor_keys.priority_weight!r}: use fused=False, or "
                         f"SORLLoss(use_prioritized_weights=False) to ignore them.")
    masks = [key for key in loss._loss_mask_keys() if key in keys]
    if masks:
        raise ValueError(f"fused=True does not apply loss masks, but the batch holds {masks}: use fused=False, "
                         f"or set loss.loss_mask_key = None to ignore them.")


def _check_fast_options(loss: SORLLoss, fused: bool, precision: str, cudagraph: bool) -> None:
    """Refuse fast-path options that do not go together, naming the fix."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}.")
    if not fused and (precision != "fp32" or cudagraph):
        raise ValueError("precision='bf16' and cudagraph=True need the fused path: pass fused=True.")
    if cudagraph:
        device = next(loss.parameters()).device
        if device.type != "cuda":
            raise ValueError(f"cudagraph=True captures CUDA graphs: the loss's parameters are on {device}.")
