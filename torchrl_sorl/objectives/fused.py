"""SORL's loss terms on plain tensors: what :class:`~torchrl_sorl.SORLLoss` computes, for the fused update.

Espinosa-Dice et al., arXiv 2505.22866. :class:`FusedSORLTerms` reads a ``SORLLoss``'s configuration, keys and
parameter tensors once and then computes ``qvalue_loss`` and ``actor_loss`` as pure functions of tensors (no
TensorDict built per call, no key checks, the Q ensemble as one batched matmul per layer, the three
online-actor passes of the actor loss that share the observation as one pass over 3 x the batch). The random
draws are made by :meth:`FusedSORLTerms.draw_noise` with the same calls, in the same order, as ``SORLLoss``
makes them, so that for the same seed both compute the same thing (``tests/core/test_fused.py``); drawing them
outside also keeps the loss functions free of random ops for ``torch.compile`` and CUDA graphs.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase

from torchrl_sorl.modules.actors import ShortcutActor
from torchrl_sorl.modules.ensemble import aggregate_members
from torchrl_sorl.modules.stacked import FunctionalCritic, FunctionalShortcut

__all__ = ["FusedSORLTerms", "SORLNoise", "Weights"]

Weights = list[torch.Tensor]


@dataclass
class SORLNoise:
    """The random draws of one update, in ``SORLLoss``'s order (critic's ``x_0``, then the actor loss's)."""

    critic_x0: torch.Tensor
    flow_t: torch.Tensor
    flow_x0: torch.Tensor
    consistency_u: torch.Tensor
    consistency_x0: torch.Tensor
    policy_x0: torch.Tensor


class FusedSORLTerms:
    """The TD loss and the actor loss of a ``SORLLoss`` as functions of weight lists and batch tensors.

    Supports what the fused update needs: a ``ShortcutNet`` actor, ``make_sorl_critic`` critics, TD(0) and
    ``reduction="mean"``; anything else raises ``ValueError``/``TypeError`` naming it.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_sorl import ShortcutActor, ShortcutNet, SORLLoss, make_sorl_critic
        >>> loss = SORLLoss(ShortcutActor(ShortcutNet(3, 2, hidden_sizes=(8,))), make_sorl_critic(3, 2, hidden_sizes=(8,)))
        >>> _ = loss.make_value_estimator(gamma=0.99)  # returns the loss
        >>> from torchrl.objectives import SoftUpdate
        >>> _ = SoftUpdate(loss, tau=0.005)
        >>> terms = FusedSORLTerms(loss)
        >>> batch = terms.batch_tensors(TensorDict({"observation": torch.zeros(4, 3), "action": torch.zeros(4, 2),
        ...     ("next", "observation"): torch.zeros(4, 3), ("next", "reward"): torch.zeros(4, 1),
        ...     ("next", "done"): torch.zeros(4, 1, dtype=torch.bool),
        ...     ("next", "terminated"): torch.zeros(4, 1, dtype=torch.bool)}, batch_size=[4]))
        >>> noise = terms.draw_noise(batch["observation"])
        >>> value, info = terms.critic_loss(terms.actor_weights(), terms.critic_weights(),
        ...                                 terms.critic_weights(target=True), batch, noise, 2)
        >>> value.shape, sorted(info)[:2]
        (torch.Size([]), ['critic_num_steps', 'q_data_mean'])
    """

    def __init__(self, loss) -> None:
        if loss.reduction != "mean":
            raise ValueError(f"the fused update supports reduction='mean' only, the loss has {loss.reduction!r}.")
        estimator = loss.value_estimator
        if type(estimator).__name__ != "TD0Estimator":
            raise ValueError(f"the fused update supports the TD(0) value estimator, got {type(estimator).__name__}.")
        self.loss = loss
        actor = loss.actor_network
        if not isinstance(actor, ShortcutActor):
            raise ValueError(f"the fused update needs a plain ShortcutActor as the actor (no encoder before it), "
                             f"got {type(actor).__name__}: use fused=False.")
        self.actor = actor
        self.velocity = FunctionalShortcut(actor.network, ("network",))
        self.critic = FunctionalCritic(loss.qvalue_network)
        keys = loss.tensor_keys
        self.observation_key = actor.in_keys[0]
        self.action_key, self.num_steps_key = keys.action, keys.num_steps
        self.state_keys = loss._q_state_keys
        unknown = [k for k in self.state_keys if k != self.observation_key]
        if unknown:
            raise ValueError(f"the fused update reads the Q network's state from the observation only, not {unknown}.")
        self.reward_key, self.terminated_key = ("next", keys.reward), ("next", keys.terminated)
        self.gamma = estimator.gamma
        self.steps = loss.denoise_timesteps
        self.eps = loss.t_epsilon
        self.bound = 1.0 - loss.action_clip_eps
        self.detach_next_action = loss.detach_next_action

    # -- the module boundary ------------------------------------------------------------------------------
    def actor_weights(self, target: bool = False) -> Weights:
        """The (target) actor's tensors, the loss's own objects."""
        return self.velocity.weights(self.loss.target_actor_network_params if target else self.loss.actor_network_params)

    def critic_weights(self, target: bool = False) -> Weights:
        """The (target) Q ensemble's stacked tensors, the loss's own objects."""
        params = self.loss.target_qvalue_network_params if target else self.loss.qvalue_network_params
        return self.critic.weights(params)

    def batch_tensors(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        """The batch's tensors the losses read, flattened to one batch dimension."""
        flat = batch.reshape(-1)
        action = flat.get(self.action_key)
        if action.shape[-1] != self.actor.action_dim:
            raise ValueError(f"the batch's actions have shape {tuple(action.shape)}, the actor's action_dim is "
                             f"{self.actor.action_dim}.")
        return {
            "observation": flat.get(self.observation_key), "action": action,
            "next_observation": flat.get(("next", *_as_tuple(self.observation_key))),
            "reward": flat.get(self.reward_key), "terminated": flat.get(self.terminated_key),
        }

    def draw_noise(self, observation: torch.Tensor) -> SORLNoise:
        """This update's random draws, with ``SORLLoss``'s calls in its order."""
        n, a = observation.shape[0], self.actor.action_dim
        like = observation.new_empty(n, a)
        critic_x0 = torch.randn(n, a, device=observation.device, dtype=observation.dtype)
        flow_t = torch.randint(self.steps, (n, 1), device=observation.device)
        flow_x0 = torch.randn_like(like)
        consistency_u = torch.rand(n, 1, device=observation.device, dtype=observation.dtype)
        consistency_x0 = torch.randn_like(like)
        policy_x0 = torch.randn(n, a, device=observation.device, dtype=observation.dtype)
        return SORLNoise(critic_x0, flow_t, flow_x0, consistency_u, consistency_x0, policy_x0)

    # -- pieces -------------------------------------------------------------------------------------------
    def _euler(self, weights: Weights, observation: torch.Tensor, x: torch.Tensor, k: int,
               first_velocity: torch.Tensor | None = None) -> torch.Tensor:
        """``k`` Euler steps of ``ShortcutActor.sample_model_space`` (the first velocity may be given)."""
        step = 1.0 / k
        log2_steps = x.new_full((x.shape[0], 1), float(math.log2(k)))
        for i in range(k):
            v = first_velocity if i == 0 and first_velocity is not None else self.velocity(
                weights, observation, x, torch.full_like(log2_steps, i * step), log2_steps)
            x = x + step * v
        return x.clamp(-1.0, 1.0)

    def _q(self, weights: Weights, observation: torch.Tensor, action: torch.Tensor, k: int) -> torch.Tensor:
        inputs = {self.observation_key: observation, self.action_key: action,
                  self.num_steps_key: action.new_full((action.shape[0], 1), float(k))}
        return self.critic(weights, inputs)

    def _flow_path(self, action: torch.Tensor, t: torch.Tensor, x0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return (1.0 - (1.0 - self.eps) * t) * x0 + t * action, action - (1.0 - self.eps) * x0

    # -- the two losses -----------------------------------------------------------------------------------
    def critic_loss(self, actor: Weights, critic: Weights, target_critic: Weights, batch: dict,
                    noise: SORLNoise, k: int) -> tuple[torch.Tensor, dict]:
        """``SORLLoss.qvalue_loss`` at ``num_steps=k`` (without the per-sample ``td_error``)."""
        grad = contextlib.nullcontext() if not self.detach_next_action else torch.no_grad()
        next_observation = batch["next_observation"]
        with grad:
            next_action = self.actor.from_model_space(self._euler(actor, next_observation, noise.critic_x0, k))
        next_value = aggregate_members(self._q(target_critic, next_observation, next_action, k), self.loss.q_agg)
        not_terminated = (~batch["terminated"]).int().squeeze(-1)
        target = batch["reward"].squeeze(-1) + self.gamma * not_terminated * next_value
        current = self._q(critic, batch["observation"], batch["action"], k)
        td_error = current - target.unsqueeze(0)
        loss = td_error.pow(2).mean(0).mean()
        d = td_error.detach()
        info = {
            "q_data_mean": current.detach().mean(), "target_value_mean": target.detach().mean(),
            "td_error_mean": d.mean(), "td_error_std": d.std() if d.numel() > 1 else d.sum() * 0,
            "critic_num_steps": torch.tensor(float(k)),
        }
        return loss, info

    def actor_loss(self, actor: Weights, target_actor: Weights, critic: Weights, batch: dict, noise: SORLNoise,
                   k: int) -> tuple[torch.Tensor, dict]:
        """``SORLLoss.actor_loss`` at ``num_steps=k`` with the Q term read through ``critic`` (detached)."""
        observation = batch["observation"]
        action = self.actor.to_model_space(batch["action"]).clamp(-self.bound, self.bound)
        n = action.shape[0]
        flow_t = noise.flow_t.to(action.dtype) / self.steps
        flow_x, flow_v = self._flow_path(action, flow_t, noise.flow_x0)
        log2_d = self.loss.consistency_log2_steps(n, action.device).to(action.dtype).unsqueeze(-1)
        sections = torch.exp2(log2_d)
        cons_t = torch.floor(noise.consistency_u * sections) / sections
        half = 0.5 / sections
        cons_x, _ = self._flow_path(action, cons_t, noise.consistency_x0)
        with torch.no_grad():
            v1 = self.velocity(target_actor, observation, cons_x, cons_t, log2_d + 1)
            v2 = self.velocity(target_actor, observation, cons_x + half * v1, cons_t + half, log2_d + 1)
            cons_target = (v1 + v2) / 2
        # the three online passes at the batch's observations in one: flow, consistency, first Euler step
        log2_k = action.new_full((n, 1), float(math.log2(k)))
        joint = self.velocity(
            actor, observation.repeat(3, 1), torch.cat([flow_x, cons_x, noise.policy_x0]),
            torch.cat([flow_t, cons_t, torch.zeros_like(log2_k)]),
            torch.cat([action.new_full((n, 1), math.log2(self.steps)), log2_d, log2_k]),
        )
        flow_pred, cons_pred, first_velocity = joint.split(n)
        flow_error = (flow_pred - flow_v).pow(2).mean(-1)
        cons_error = (cons_pred - cons_target).pow(2).mean(-1)
        policy_x = self._euler(actor, observation, noise.policy_x0, k, first_velocity)
        q = self._q([w.detach() for w in critic], observation, self.actor.from_model_space(policy_x), k).mean(0)
        normalizer = 1.0 / q.abs().mean().detach() if self.loss.normalize_q_loss else q.new_ones(())
        loss = self.loss
        info = {
            "loss_flow": loss.bc_flow_coef * flow_error.mean(),
            "loss_consistency": loss.consistency_coef * cons_error.mean(),
            "loss_q": loss.q_loss_coef * (-q * normalizer).mean(),
        }
        value = info["loss_flow"] + info["loss_consistency"] + info["loss_q"]
        info = {key: v.detach() for key, v in info.items()}
        info.update({
            "flow_mse": flow_error.detach().mean(), "consistency_mse": cons_error.detach().mean(),
            "q_policy_mean": q.detach().mean(), "q_normalizer": normalizer.detach(),
            "policy_data_mse": (policy_x - action).detach().pow(2).mean(), "actor_num_steps": torch.tensor(float(k)),
        })
        return value, info


def _as_tuple(key) -> tuple:
    return key if isinstance(key, tuple) else (key,)
