"""The fused SORL update behind ``SORLUpdater(fused=True)``: plain tensors, stacked ensemble, fused Adam.

Espinosa-Dice et al., arXiv 2505.22866 (reference ``agents/sorl.py``). Same optimiser modes, same order, same
random draws and the same arithmetic as :class:`~torchrl_sorl.trainer.SORLUpdater`'s plain path (tested to
1e-5 in fp32, ``tests/core/test_fused.py``); what changes is how it is computed:

- the losses are :class:`~torchrl_sorl.objectives.fused.FusedSORLTerms` (no TensorDict per call, the Q ensemble
  as one ``baddbmm`` per layer, the actor loss's three online passes as one), gradients by ``autograd.grad``;
- Adam runs fused (one kernel over all tensors; ``capturable`` under CUDA graphs), the target networks move by
  one ``torch._foreach_lerp_`` per network, the reference mode's pre-step snapshot is a ``_foreach_copy_`` into
  buffers kept between steps;
- ``compile=True`` compiles each loss (forward and backward) once per step count ``k``;
  ``precision="bf16"`` runs the networks under ``torch.autocast(dtype=torch.bfloat16)`` (weights, Adam state,
  losses and targets stay fp32); ``cudagraph=True`` (CUDA only) captures the whole update, Adam and target
  updates included, in one CUDA graph per ``(critic k, actor k)`` with ``tensordict.nn.CudaGraphModule``.
"""

from __future__ import annotations

import contextlib
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_sorl.compiling import allow_compiled_graphs
from torchrl_sorl.objectives.fused import FusedSORLTerms, SORLNoise

__all__ = ["PRECISIONS", "FusedUpdate", "adam_options"]

PRECISIONS = ("fp32", "bf16")
_NOISE_FIELDS = tuple(SORLNoise.__dataclass_fields__)


def adam_options(fused: bool, cudagraph: bool) -> dict:
    """The ``torch.optim.Adam`` implementation flags of a path (the plain one: torch's defaults).

    Also applied to a loaded optimiser state, so that a checkpoint moves between the paths.

    Examples:
        >>> adam_options(True, False)
        {'fused': True, 'foreach': None, 'capturable': False}
    """
    return {"fused": True if fused else None, "foreach": None, "capturable": cudagraph}


def _leaves(params: TensorDictBase) -> list[torch.Tensor]:
    return list(params.values(True, True))


def _set_grads(params: list[torch.Tensor], grads: tuple[torch.Tensor, ...]) -> None:
    for p, g in zip(params, grads, strict=True):
        p.grad = g.contiguous()  # fused Adam reads the gradient with the parameter's (contiguous) layout


class FusedUpdate:
    """Runs ``SORLUpdater``'s two optimiser modes on the fused path (built by ``SORLUpdater(fused=True)``).

    Examples:
        >>> from torchrl_sorl import ShortcutActor, ShortcutNet, SORLLoss, make_sorl_critic
        >>> from torchrl_sorl.trainer import SORLUpdater
        >>> loss = SORLLoss(ShortcutActor(ShortcutNet(3, 2, hidden_sizes=(8,))), make_sorl_critic(3, 2, hidden_sizes=(8,)))
        >>> _ = loss.make_value_estimator(gamma=0.99)  # returns the loss
        >>> type(SORLUpdater(loss, fused=True)._fused).__name__
        'FusedUpdate'
    """

    def __init__(
        self, updater, *, compile: bool = False, precision: Literal["fp32", "bf16"] = "fp32", cudagraph: bool = False
    ) -> None:
        loss = updater.loss
        self.updater = updater
        self.terms = terms = FusedSORLTerms(loss)
        self.actor_w, self.critic_w = terms.actor_weights(), terms.critic_weights()
        self.target_actor_w, self.target_critic_w = terms.actor_weights(target=True), terms.critic_weights(target=True)
        for name, weights, params in (("actor", self.actor_w, updater.actor_params),
                                      ("critic", self.critic_w, updater.critic_params)):
            if {id(w) for w in weights} != {id(p) for p in params}:
                raise ValueError(f"the {name}'s trainable parameters are not exactly its network's layers: "
                                 "the fused path would miss some; use fused=False.")
        self.device = self.actor_w[0].device
        self.precision = precision
        # every leaf (buffers too), as SoftUpdate and the reference's snapshot do
        sources = (loss.actor_network_params, loss.qvalue_network_params)
        targets = (loss.target_actor_network_params, loss.target_qvalue_network_params)
        self.sources = [p for params in sources for p in _leaves(params)]
        self.targets = [t for params, target in zip(sources, targets, strict=True)
                        for t in (target.get(k) for k in params.keys(True, True))]
        # the reference mode's pre-step snapshot, kept between steps; its actor's Q term reads the critic part
        pre_critic = loss.qvalue_network_params.detach().clone()
        self.pre = _leaves(loss.actor_network_params.detach().clone()) + _leaves(pre_critic)
        self.pre_critic_w = terms.critic.weights(pre_critic)
        # the separate mode moves targets by SoftUpdate's weight (1 - eps), the reference mode by tau
        self.separate_weight = 1.0 - updater.target_updater.eps
        self.zeros = {id(p): torch.zeros_like(p) for p in updater.joint_params}
        self._critic_loss, self._actor_loss = self._critic_forward, self._actor_forward
        if compile:
            allow_compiled_graphs(64)
            self._critic_loss = torch.compile(self._critic_forward, dynamic=False)
            self._actor_loss = torch.compile(self._actor_forward, dynamic=False)
        self.cudagraph = cudagraph
        self._graphs: dict[tuple[str, int, int], object] = {}

    # -- forward passes (what compile sees) ---------------------------------------------------------------
    def _autocast(self):
        if self.precision == "bf16":
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _critic_forward(self, batch: dict, noise: SORLNoise, k: int) -> tuple[torch.Tensor, dict]:
        with self._autocast():
            return self.terms.critic_loss(self.actor_w, self.critic_w, self.target_critic_w, batch, noise, k)

    def _actor_forward(self, batch: dict, noise: SORLNoise, k: int, critic: list) -> tuple[torch.Tensor, dict]:
        with self._autocast():
            return self.terms.actor_loss(self.actor_w, self.target_actor_w, critic, batch, noise, k)

    # -- gradients ----------------------------------------------------------------------------------------
    def _grads(self, value: torch.Tensor, reached: list[torch.Tensor], params: list[torch.Tensor]) -> None:
        """Set ``p.grad`` for ``params``: the gradient for the ``reached`` ones, a kept zero tensor otherwise."""
        grads = dict(zip(map(id, reached), torch.autograd.grad(value, reached), strict=True))
        _set_grads(params, tuple(grads.get(id(p), self.zeros[id(p)]) for p in params))

    def _critic_reached(self) -> list[torch.Tensor]:
        return self.critic_w if self.terms.detach_next_action else self.critic_w + self.actor_w

    # -- the two modes, on tensors ------------------------------------------------------------------------
    def _separate_core(self, batch: dict, noise: SORLNoise, critic_k: int, actor_k: int) -> tuple:
        u = self.updater
        actor_opt, critic_opt = u.optimizers["actor_optimizer"], u.optimizers["critic_optimizer"]
        critic_loss, critic_info = self._critic_loss(batch, noise, critic_k)
        if self.terms.detach_next_action:
            self._grads(critic_loss, self.critic_w, u.critic_params)
        else:
            self._grads(critic_loss, self._critic_reached(), u.critic_params + u.actor_params)
        critic_norm = u._clip(u.critic_params)
        critic_opt.step()
        if not self.terms.detach_next_action:
            u._clip(u.actor_params)
            actor_opt.step()
        actor_loss, actor_info = self._actor_loss(batch, noise, actor_k, self.critic_w)
        self._grads(actor_loss, self.actor_w, u.actor_params)
        actor_norm = u._clip(u.actor_params)
        actor_opt.step()
        with torch.no_grad():
            torch._foreach_lerp_(self.targets, self.sources, self.separate_weight)
        return critic_loss.detach(), critic_info, critic_norm, actor_loss.detach(), actor_info, actor_norm

    def _reference_core(self, batch: dict, noise: SORLNoise, critic_k: int, actor_k: int) -> tuple:
        u = self.updater
        with torch.no_grad():
            torch._foreach_copy_(self.pre, self.sources)
        critic_loss, critic_info = self._critic_loss(batch, noise, critic_k)
        self._grads(critic_loss, self._critic_reached(), u.joint_params)
        critic_norm = u._joint_step()
        actor_loss, actor_info = self._actor_loss(batch, noise, actor_k, self.pre_critic_w)
        self._grads(actor_loss, self.actor_w, u.joint_params)
        actor_norm = u._joint_step()
        with torch.no_grad():
            torch._foreach_lerp_(self.targets, self.pre, u.tau)
        return critic_loss.detach(), critic_info, critic_norm, actor_loss.detach(), actor_info, actor_norm

    # -- entry points (same signature as SORLUpdater's plain steps) ---------------------------------------
    def _run(self, mode: str, batch: TensorDictBase, critic_k: int, actor_k: int) -> tuple:
        tensors = self.terms.batch_tensors(batch)
        noise = self.terms.draw_noise(tensors["observation"])
        core = self._reference_core if mode == "reference" else self._separate_core
        if not self.cudagraph:
            out = core(tensors, noise, critic_k, actor_k)
        else:
            out = self._graphed(mode, core, critic_k, actor_k)(
                TensorDict({**tensors, **{f: getattr(noise, f) for f in _NOISE_FIELDS}}, batch_size=[])
            )
        critic_loss, critic_info, critic_norm, actor_loss, actor_info, actor_norm = out
        critic_info = {**critic_info, "critic_num_steps": torch.tensor(float(critic_k))}
        actor_info = {**actor_info, "actor_num_steps": torch.tensor(float(actor_k))}
        return critic_loss, critic_info, critic_norm, actor_loss, actor_info, actor_norm

    def _graphed(self, mode: str, core, critic_k: int, actor_k: int):
        """One ``CudaGraphModule`` per ``(mode, critic k, actor k)``, built on first use."""
        key = (mode, critic_k, actor_k)
        if key not in self._graphs:
            from tensordict.nn import CudaGraphModule

            batch_keys = ("observation", "action", "next_observation", "reward", "terminated")

            def update(data: TensorDictBase) -> tuple:
                batch = {k: data.get(k) for k in batch_keys}
                noise = SORLNoise(*(data.get(f) for f in _NOISE_FIELDS))
                return core(batch, noise, critic_k, actor_k)

            self._graphs[key] = CudaGraphModule(update, warmup=3, in_keys=[], out_keys=[])
        return self._graphs[key]

    def _separate_step(self, batch: TensorDictBase, critic_k: int, actor_k: int) -> tuple:
        return self._run("separate", batch, critic_k, actor_k)

    def _reference_step(self, batch: TensorDictBase, critic_k: int, actor_k: int) -> tuple:
        return self._run("reference", batch, critic_k, actor_k)
