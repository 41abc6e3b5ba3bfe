"""FQL, SORL's nearest baseline, on TorchRL's own :class:`~torchrl.objectives.FQLLoss`.

Park, Li and Levine, "Flow Q-Learning", arXiv 2502.02538 (reference: github.com/seohongpark/fql,
``agents/fql.py``): a flow BC policy (10 Euler steps), a one-step policy distilled from it that maximises Q, and
a critic ensemble. This module builds the loss with the reference's networks, performs the reference's update
(:class:`FQLUpdater`) and makes the acting policy (the one-step policy, optionally best-of-N over the critic).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.modules import FlowMatchingPolicy, OneStepPolicy, ValueOperator
from torchrl.objectives import FQLLoss

from torchrl_sorl.modules.ensemble import (
    aggregate_members,
    per_candidate,
    step_conditioned_values,
    validate_q_agg,
)
from torchrl_sorl.modules.networks import MLP, make_sorl_critic
from torchrl_sorl.modules.verifier import select_best
from torchrl_sorl.update import Updater

__all__ = ["FQLBestOfN", "FQLUpdater", "fql_loss_terms", "fql_policy", "make_fql_actor", "make_fql_critic",
           "make_fql_flow", "make_fql_loss"]

REFERENCE_HIDDEN = (512, 512, 512, 512)

#: The three networks of an FQL loss, by the names of their parameter containers.
NETWORKS = ("flow_policy", "actor_network", "qvalue_network")


def make_fql_flow(obs_dim: int, action_dim: int, *, hidden_sizes: Sequence[int] = REFERENCE_HIDDEN,
                  layer_norm: bool = False, num_steps: int = 10) -> FlowMatchingPolicy:
    """The BC flow ``v(obs, x_t, t)``: an MLP (GELU, tanh form, as Flax's) integrated in ``num_steps`` Euler steps.

    >>> make_fql_flow(3, 2, hidden_sizes=(8,)).module.num_steps
    10
    """
    mlp = MLP(obs_dim + action_dim + 1, action_dim, hidden_sizes=tuple(hidden_sizes), layer_norm=layer_norm)
    return FlowMatchingPolicy(mlp, action_dim, num_steps=num_steps)


def make_fql_actor(obs_dim: int, action_dim: int, *, hidden_sizes: Sequence[int] = REFERENCE_HIDDEN,
                   layer_norm: bool = False) -> OneStepPolicy:
    """The one-step policy ``mu(obs, z)``, an MLP like the flow's; actions clipped to [-1, 1].

    >>> make_fql_actor(3, 2, hidden_sizes=(8,)).in_keys
    ['observation', 'noise']
    """
    mlp = MLP(obs_dim + action_dim, action_dim, hidden_sizes=tuple(hidden_sizes), layer_norm=layer_norm)
    return OneStepPolicy(mlp, action_dim)


def make_fql_critic(obs_dim: int, action_dim: int, *, num_qvalue_nets: int = 2,
                    hidden_sizes: Sequence[int] = REFERENCE_HIDDEN, layer_norm: bool = True) -> list[ValueOperator]:
    """``num_qvalue_nets`` critics on ``[obs, action]``, LayerNorm after each GELU: SORL's critic without ``k``.

    >>> len(make_fql_critic(3, 2, hidden_sizes=(8,)))
    2
    """
    return make_sorl_critic(obs_dim, action_dim, num_qvalue_nets=num_qvalue_nets, hidden_sizes=tuple(hidden_sizes),
                            layer_norm=layer_norm, step_conditioned=False)


def make_fql_loss(
    obs_dim: int,
    action_dim: int,
    *,
    actor_hidden: Sequence[int] = REFERENCE_HIDDEN,
    critic_hidden: Sequence[int] = REFERENCE_HIDDEN,
    actor_layer_norm: bool = False,
    critic_layer_norm: bool = True,
    num_qvalue_nets: int = 2,
    flow_steps: int = 10,
    alpha: float = 10.0,
    q_agg: Literal["mean", "min"] = "mean",
    normalize_q_loss: bool = False,
    discount: float = 0.99,
) -> FQLLoss:
    """TorchRL's ``FQLLoss`` with the reference's networks and defaults, and a TD(0) estimator at ``discount``.

    The flow (:func:`make_fql_flow`) and the one-step policy (:func:`make_fql_actor`) are ``actor_hidden`` MLPs,
    the critics (:func:`make_fql_critic`) ``critic_hidden`` ones; the same :class:`~torchrl_sorl.modules.MLP` as
    SORL's (Glorot-uniform init, zero biases). Actions in [-1, 1].

    Examples:
        >>> loss = make_fql_loss(3, 2, actor_hidden=(8,), critic_hidden=(8,), alpha=300.0)
        >>> loss.alpha, loss.flow_policy.module.num_steps, loss.qvalue_network.in_keys
        (300.0, 10, ['observation', 'action'])
    """
    flow = make_fql_flow(obs_dim, action_dim, hidden_sizes=actor_hidden, layer_norm=actor_layer_norm,
                         num_steps=flow_steps)
    actor = make_fql_actor(obs_dim, action_dim, hidden_sizes=actor_hidden, layer_norm=actor_layer_norm)
    critics = make_fql_critic(obs_dim, action_dim, num_qvalue_nets=num_qvalue_nets, hidden_sizes=critic_hidden,
                              layer_norm=critic_layer_norm)
    loss = FQLLoss(flow, actor, critics, num_qvalue_nets=num_qvalue_nets, alpha=alpha, q_aggregation=q_agg,
                   normalize_q_loss=normalize_q_loss)
    return loss.make_value_estimator(gamma=discount)


def fql_loss_terms(loss: FQLLoss, batch: TensorDictBase) -> dict[str, torch.Tensor]:
    """The three loss terms (``flow/loss``, ``actor/loss``, ``critic/loss``, each with gradient) and diagnostics.

    Their sum is the reference's ``total_loss``: ``bc_flow + alpha * distill - Q(mu) + critic TD``.
    """
    flow = loss.flow_loss(batch)
    actor, actor_info = loss.actor_loss(batch)
    critic, critic_info = loss.qvalue_loss(batch)
    return {
        "flow/loss": flow,
        "actor/loss": actor,
        "actor/distillation_loss": actor_info["distillation_loss"].mean(),
        "actor/q_loss": actor_info["q_loss"].mean(),
        "critic/loss": critic,
        "critic/target_value_mean": critic_info["target_value"].mean(),
    }


class FQLUpdater(Updater):
    """The optimiser step of an ``FQLLoss`` (:class:`~torchrl_sorl.update.Updater`'s, as SORL's): ``step(batch)``
    updates once.

    The gradient of ``flow + actor + critic`` (:func:`fql_loss_terms`) is taken at the pre-step parameters; each
    term reaches only its own network (the actor's Q term reads detached critic weights, the TD target's next
    action is sampled without gradient). ``optimizer`` picks what happens next:

    - ``"reference"`` (the FQL authors' ``update``): ONE Adam over all three networks, clipping (if any) over
      their union, and the target critic averages towards the critic's *pre-step* parameters, as the reference's
      ``target_update`` reads ``self.network`` (TorchRL's ``FQLTrainer`` uses the updated critic instead).
    - ``"separate"``: one Adam per network, each clipped on its own, the target averages towards the updated
      critic. Without clipping the Adam steps are the same as above.

    ``grad_clip_norm=None`` (the reference) does not clip. ``check_finite=True`` (default) is the finite-update
    guard: an update whose batch, losses or gradient norms are non-finite is undone (parameters, target and Adam
    states as before it) and refused with ``NonFiniteUpdateError``.

    Examples:
        >>> loss = make_fql_loss(3, 2, actor_hidden=(8,), critic_hidden=(8,))
        >>> updater = FQLUpdater(loss, lr=3e-4)
        >>> sorted(updater.state_dict())
        ['optimizer']
    """

    COUNTED = "qvalue_network"

    def __init__(
        self,
        loss: FQLLoss,
        *,
        lr: float = 3e-4,
        betas: tuple[float, float] = (0.9, 0.999),
        grad_clip_norm: float | None = None,
        tau: float = 0.005,
        optimizer: Literal["reference", "separate"] = "reference",
        check_finite: bool = True,
    ) -> None:
        super().__init__(loss, {name: getattr(loss, f"{name}_params") for name in NETWORKS}, lr=lr, betas=betas,
                         grad_clip_norm=grad_clip_norm, tau=tau, optimizer=optimizer, adam={},
                         check_finite=check_finite)

    def _batch_entries(self, batch: TensorDictBase) -> dict:
        return {key: batch.get(key) for key in self.loss.in_keys if batch.get(key).is_floating_point()}

    def _phases(self, batch: TensorDictBase) -> tuple[dict, dict]:
        terms = fql_loss_terms(self.loss, batch)
        norms = self._apply(terms["flow/loss"] + terms["actor/loss"] + terms["critic/loss"], list(NETWORKS))
        metrics = {name: value.detach() for name, value in terms.items()}
        metrics.update({f"grad_norm/{name}": norm.detach() for name, norm in norms.items()})
        return metrics, metrics


class FQLBestOfN(TensorDictModuleBase):
    """Best-of-N over FQL's one-step policy: N noises per state, the critic ensemble keeps the best action.

    The candidates are ``mu(obs, z_i)``, ``z_i ~ N(0, I)``, clipped to [-1, 1], scored by the loss's live critics
    aggregated by ``q_agg``; writes ``action`` and ``chosen_action_value`` (``[*B, 1]``), like
    :class:`~torchrl_sorl.BestOfNActor`.

    Examples:
        >>> loss = make_fql_loss(3, 2, actor_hidden=(8,), critic_hidden=(8,))
        >>> from tensordict import TensorDict
        >>> out = FQLBestOfN(loss, num_samples=4)(TensorDict(observation=torch.zeros(5, 3), batch_size=[5]))
        >>> out["action"].shape, out["chosen_action_value"].shape
        (torch.Size([5, 2]), torch.Size([5, 1]))
    """

    def __init__(self, loss: FQLLoss, *, num_samples: int, q_agg: Literal["mean", "min"] | None = None) -> None:
        super().__init__()
        if isinstance(num_samples, bool) or not isinstance(num_samples, int) or num_samples < 1:
            raise ValueError(f"num_samples must be an int >= 1, got {num_samples!r}.")
        self.loss = loss
        self.num_samples = num_samples
        self.q_agg = validate_q_agg(q_agg or loss.q_aggregation)
        self.observation_key = loss.actor_network.in_keys[0]
        self.action_key = loss.tensor_keys.action
        self.in_keys = [self.observation_key]
        self.out_keys = [self.action_key, "chosen_action_value"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        loss = self.loss
        observation = tensordict.get(self.observation_key)
        obs_n = per_candidate(observation, self.num_samples)
        noise = torch.randn(*obs_n.shape[:-1], loss.actor_network.module.action_dim, device=observation.device,
                            dtype=observation.dtype)
        with loss.actor_network_params.to_module(loss.actor_network):
            candidates = loss.actor_network.module(obs_n, noise)
        values = step_conditioned_values(
            loss.qvalue_network, loss.qvalue_network_params, {self.observation_key: obs_n}, candidates, 1,
            action_key=self.action_key, num_steps_key="num_steps", value_key=loss.tensor_keys.value,
        )
        action, value = select_best(candidates, aggregate_members(values, self.q_agg))
        tensordict.set(self.action_key, action)
        tensordict.set("chosen_action_value", value)
        return tensordict


def fql_policy(loss: FQLLoss, num_samples: int = 1) -> TensorDictModuleBase:
    """FQL's acting policy: the one-step policy (``num_samples=1``, as the reference acts), else best-of-N.

    Examples:
        >>> loss = make_fql_loss(3, 2, actor_hidden=(8,), critic_hidden=(8,))
        >>> from tensordict import TensorDict
        >>> fql_policy(loss)(TensorDict(observation=torch.zeros(4, 3), batch_size=[4]))["action"].shape
        torch.Size([4, 2])
    """
    if num_samples == 1:
        return _OneStep(loss)
    return FQLBestOfN(loss, num_samples=num_samples)


class _OneStep(TensorDictModuleBase):
    """The loss's one-step policy called with its live parameters (noise drawn at every call)."""

    def __init__(self, loss: FQLLoss) -> None:
        super().__init__()
        self.loss = loss
        self.in_keys = list(loss.actor_network.in_keys[:1])
        self.out_keys = list(loss.actor_network.out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        with self.loss.actor_network_params.to_module(self.loss.actor_network):
            return self.loss.actor_network(tensordict)
