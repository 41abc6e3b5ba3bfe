"""Low-latency inference for SORL's actors: a plain-tensor sampler, compiled once per (M, N, batch shape).

Espinosa-Dice et al., arXiv 2505.22866: sampling is ``M`` Euler steps of the shortcut model, best-of-N scores
``N`` candidates per state with the Q ensemble. :class:`FastPolicy` wraps a :class:`ShortcutActor` or
:class:`BestOfNActor` and computes the same actions for the same noise (the noise is drawn by the wrapped
policy's own ``initial_noise``, so exploration types behave as there) without building TensorDicts or
vmapping over a functional call inside the sampler. The weights are read from the wrapped policy's modules
(the same tensors, so training in place is seen; tensors replaced after construction, as by
``load_state_dict(..., assign=True)``, are not: build a new FastPolicy then, a check per call would cost the
latency this class exists for); with ``compile=True`` the sampler is ``torch.compile``-d and
each ``(M, N, batch shape)`` gets its own graph with a fixed loop count (torch's recompile limit is raised so
that all of them stay compiled; at its default of 8 a best-of-N sweep silently ran eagerly).
"""

from __future__ import annotations

from functools import partial

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_sorl.compiling import allow_compiled_graphs, say_if_bf16_is_slow
from torchrl_sorl.modules.actors import BestOfNActor, ShortcutActor, euler_sample
from torchrl_sorl.modules.ensemble import per_candidate, q_inputs
from torchrl_sorl.modules.inputs import check_finite_observation, check_last_dim, require_keys
from torchrl_sorl.modules.stacked import FunctionalCritic, FunctionalShortcut
from torchrl_sorl.modules.verifier import Verifier

__all__ = ["FastPolicy"]

_DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}
_COMPILED_GRAPHS = 256  # one per (M, N, batch shape) across all FastPolicy instances: the trainer's M x N sweep is 20


class _CastWeights:
    """Copies of weight tensors in ``dtype``, remade only when a tensor was replaced or written in place."""

    def __init__(self, dtype: torch.dtype) -> None:
        self.dtype, self.key, self.value = dtype, None, None

    def __call__(self, weights: list[torch.Tensor]) -> list[torch.Tensor]:
        if self.dtype == torch.float32:
            return weights
        key = tuple((id(w), w._version) for w in weights)
        if key != self.key:
            self.key, self.value = key, [w.detach().to(self.dtype) for w in weights]
        return self.value


class FastPolicy(TensorDictModuleBase):
    """A ``ShortcutActor`` or ``BestOfNActor`` with a fast sampler; same keys, spec and outputs as the policy.

    Args:
        policy: the actor to speed up (its network a ``ShortcutNet``; a best-of-N critic from
            ``make_sorl_critic``). ``num_steps``, ``num_samples`` and ``verifier`` are read from it at every call.

    Keyword Args:
        compile: ``torch.compile`` the sampler (default True); ``False`` runs the plain-tensor sampler eagerly.
        mode: ``torch.compile``'s mode (e.g. ``"reduce-overhead"`` for CUDA graphs on a GPU).
        precision: ``"fp32"`` (default: the plain actor's actions) or ``"bf16"``: the networks run on bf16
            copies of the weights (remade when training changes them), inputs and outputs stay fp32. Faster
            for many rows (best-of-N, large batches) on bf16 matrix units, close but not equal to fp32, so
            best-of-N may pick another candidate where two score alike.

    Examples:
        >>> from torchrl_sorl.modules import ShortcutNet
        >>> actor = ShortcutActor(ShortcutNet(3, 2, hidden_sizes=(8,)), num_steps=4)
        >>> fast = FastPolicy(actor, compile=False)
        >>> td = TensorDict(observation=torch.zeros(5, 3), batch_size=[5])
        >>> _ = torch.manual_seed(0)
        >>> a = actor(td.clone())["action"]
        >>> _ = torch.manual_seed(0)
        >>> b = fast(td.clone())["action"]
        >>> torch.allclose(a, b, atol=1e-6)
        True
    """

    def __init__(self, policy: ShortcutActor | BestOfNActor, *, compile: bool = True, mode: str | None = None,
                 precision: str = "fp32") -> None:
        super().__init__()
        if not isinstance(policy, (ShortcutActor, BestOfNActor)):
            raise TypeError(f"FastPolicy wraps a ShortcutActor or a BestOfNActor, got {type(policy).__name__}.")
        if precision not in _DTYPES:
            raise ValueError(f"precision must be one of {tuple(_DTYPES)}, got {precision!r}.")
        self._actor_cast, self._critic_cast = _CastWeights(_DTYPES[precision]), _CastWeights(_DTYPES[precision])
        if precision == "bf16":
            say_if_bf16_is_slow("FastPolicy", next(policy.parameters()).device)
        self.policy = policy
        self.actor = policy.actor if isinstance(policy, BestOfNActor) else policy
        self.velocity = FunctionalShortcut(self.actor.network)
        self._actor_params = TensorDict.from_module(self.actor.network)
        self.critic = None
        if isinstance(policy, BestOfNActor):
            if policy._state_keys != [self.actor.in_keys[0]]:
                raise ValueError(f"FastPolicy scores candidates at the observation only, the critic reads "
                                 f"{policy._state_keys}.")
            self.critic = FunctionalCritic(policy.qvalue_network)
            params = policy.qvalue_params
            self._critic_params = TensorDict.from_module(policy.qvalue_network) if params is None else params
        self.in_keys, self.out_keys = list(policy.in_keys), list(policy.out_keys)
        self.spec = policy.spec
        self._sample = self.plain_sample
        if compile:
            allow_compiled_graphs(_COMPILED_GRAPHS)
            self._sample = torch.compile(self.plain_sample, dynamic=False, mode=mode)

    def weights(self) -> tuple[list[torch.Tensor], list[torch.Tensor] | None]:
        """The actor's and (best-of-N) the critic's tensors in call order, as :meth:`plain_sample` takes them (the
        policy's own tensors, not copies, in fp32 whatever ``precision``)."""
        critic = None if self.critic is None else self.critic.weights(self._critic_params)
        return self.velocity.weights(self._actor_params), critic

    def plain_sample(self, actor_w: list, critic_w: list | None, observation: torch.Tensor, noise: torch.Tensor,
                     num_steps: int, verifier: Verifier) -> tuple[torch.Tensor, ...]:
        """``ShortcutActor.sample`` (and best-of-N's scoring and argmax) on flattened plain tensors.

        ``noise`` is ``[*B, A]`` (``critic_w=None``: returns ``(action,)``) or ``[N, *B, A]`` (returns the chosen
        action ``[*B, A]``, its value ``[*B, 1]`` and every candidate's ``[*B, N]``). The one plain-tensor sampler:
        ``forward`` calls it (compiled or not) and :mod:`torchrl_sorl.export` traces it."""
        shape = noise.shape[:-1]
        if noise.dim() > observation.dim():
            observation = per_candidate(observation, noise.shape[0])
        obs = observation.reshape(-1, observation.shape[-1])
        x = euler_sample(partial(self.velocity, actor_w), obs, noise.reshape(-1, noise.shape[-1]), num_steps)
        action = self.actor.from_model_space(x)
        if critic_w is None:
            return (action.reshape(noise.shape),)
        policy = self.policy
        inputs = q_inputs({self.actor.in_keys[0]: obs}, action, num_steps, action_key=policy.action_key,
                          num_steps_key=policy.num_steps_key)
        members = self.critic(critic_w, inputs)
        chosen_action, chosen, values = verifier.choose(action.reshape(noise.shape),
                                                        members.reshape(members.shape[0], *shape))
        return chosen_action, chosen, values.movedim(0, -1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        require_keys(tensordict, self.in_keys, caller="FastPolicy")
        key = self.actor.in_keys[0]
        observation = tensordict.get(key)
        check_last_dim(f"key {key!r}", observation, self.actor.network.obs_dim)  # else a bare matmul shape error
        if self.actor.check_observations:
            check_finite_observation(observation, key)
        actor_w = self._actor_cast(self.velocity.weights(self._actor_params))
        if self.critic is None:
            noise = self.actor.initial_noise(observation)
            (action,) = self._sample(actor_w, None, observation, noise, self.actor.num_steps, Verifier())
            tensordict.set(self.out_keys[0], action)
            return tensordict
        policy = self.policy
        critic_w = self._critic_cast(self.critic.weights(self._critic_params))
        noise = self.actor.initial_noise(observation, policy.num_samples)
        action, chosen, values = self._sample(actor_w, critic_w, observation, noise, policy.num_steps, policy.verifier)
        tensordict.set(policy.action_key, action)
        tensordict.set(policy.chosen_action_value_key, chosen)
        if policy.return_all_values:
            tensordict.set(policy.action_value_key, values)
        return tensordict
