"""One SORL gradient update in the reference order, with optional ``torch.compile``.

Espinosa-Dice et al., arXiv 2505.22866 (reference ``agents/sorl.py``): critic step, critic target update, actor
step, actor target update; Adam, global-norm clipping.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.objectives import SoftUpdate

from torchrl_sorl.objectives import SORLLoss

__all__ = ["SORLUpdater"]


class SORLUpdater:
    """Owns the optimisers and target updater of a :class:`~torchrl_sorl.SORLLoss` and performs updates.

    ``step(batch)`` runs: ``qvalue_loss`` -> clip -> critic Adam step -> ``actor_loss`` -> clip -> actor Adam
    step -> Polyak update of both targets. Updating both targets together after the actor step equals the
    reference's order, because the critic target is not used by the actor loss and the actor target (the
    consistency teacher) is not used by the critic loss. With ``loss.detach_next_action=False`` the critic
    loss's gradient on the actor is applied too (the reference's behaviour).

    ``compile=True`` compiles the two loss-and-backward computations; the step counts ``k`` are drawn outside
    and passed as Python ints, so each ``k`` gets its own graph and nothing syncs with the device.

    Examples:
        >>> from torchrl_sorl import ShortcutActor, ShortcutNet, SORLLoss, make_sorl_critic
        >>> actor = ShortcutActor(ShortcutNet(3, 2, hidden_sizes=(8,)))
        >>> updater = SORLUpdater(SORLLoss(actor, make_sorl_critic(3, 2, hidden_sizes=(8,))), lr=1e-4)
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
        compile: bool = False,
    ) -> None:
        self.loss = loss
        self.actor_params = list(loss.actor_network_params.values(True, True))
        self.critic_params = list(loss.qvalue_network_params.values(True, True))
        self.actor_optimizer = torch.optim.Adam(self.actor_params, lr=lr, betas=betas)
        self.critic_optimizer = torch.optim.Adam(self.critic_params, lr=lr, betas=betas)
        self.target_updater = SoftUpdate(loss, tau=tau)
        self.grad_clip_norm = grad_clip_norm
        self._critic_backward = self._critic_loss_backward
        self._actor_backward = self._actor_loss_backward
        if compile:
            torch._dynamo.config.cache_size_limit = max(torch._dynamo.config.cache_size_limit, 32)
            self._critic_backward = torch.compile(self._critic_loss_backward)
            self._actor_backward = torch.compile(self._actor_loss_backward)

    def _critic_loss_backward(self, batch: TensorDictBase, num_steps: int) -> tuple[torch.Tensor, dict]:
        value, info = self.loss.qvalue_loss(batch, num_steps=num_steps)
        value.backward()
        info.pop("td_error")
        return value.detach(), info

    def _actor_loss_backward(self, batch: TensorDictBase, num_steps: int) -> tuple[torch.Tensor, dict]:
        value, info = self.loss.actor_loss(batch, num_steps=num_steps)
        value.backward()
        return value.detach(), info

    def _clip(self, params: list[torch.Tensor]) -> torch.Tensor:
        if self.grad_clip_norm is None:
            return torch.zeros(())
        return torch.nn.utils.clip_grad_norm_(params, self.grad_clip_norm)

    def step(self, batch: TensorDictBase) -> TensorDict:
        """One full update on ``batch``; returns detached metrics (``critic/...``, ``actor/...``)."""
        critic_k, actor_k = self.loss.draw_num_steps(), self.loss.draw_num_steps()
        self.critic_optimizer.zero_grad(set_to_none=True)
        self.actor_optimizer.zero_grad(set_to_none=True)
        critic_loss, critic_info = self._critic_backward(batch, critic_k)
        critic_norm = self._clip(self.critic_params)
        self.critic_optimizer.step()
        if not self.loss.detach_next_action:
            self._clip(self.actor_params)
            self.actor_optimizer.step()
            self.actor_optimizer.zero_grad(set_to_none=True)
        self.critic_optimizer.zero_grad(set_to_none=True)
        actor_loss, actor_info = self._actor_backward(batch, actor_k)
        actor_norm = self._clip(self.actor_params)
        self.actor_optimizer.step()
        self.target_updater.step()
        metrics = {"critic/loss": critic_loss, "critic/grad_norm": critic_norm.detach()}
        metrics.update({f"critic/{k}": v for k, v in critic_info.items()})
        metrics.update({"actor/loss": actor_loss, "actor/grad_norm": actor_norm.detach()})
        metrics.update({f"actor/{k}": v for k, v in actor_info.items()})
        return TensorDict(metrics, batch_size=[])

    def state_dict(self) -> dict:
        """Optimiser states (the loss's own ``state_dict`` holds networks and targets)."""
        return {"actor_optimizer": self.actor_optimizer.state_dict(), "critic_optimizer": self.critic_optimizer.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
