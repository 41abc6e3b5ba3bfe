"""SORLLoss honours TorchRL's prioritized-replay weights, loss masks, priorities and vmap randomness.

The conventions are TorchRL 0.15's (``TD3BCLoss``, ``FQLLoss``): ``priority_weight`` weights the per-sample terms,
``loss_mask_key`` (``("collector", "mask")`` / ``"shifted_valid"``) drops positions, ``forward`` writes the
squared TD error (max over members) to ``priority``. Expected values are computed by hand on the affine nets of
``test_loss_values``.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictPrioritizedReplayBuffer
from torchrl.objectives import SoftUpdate
from torchrl.objectives.utils import ValueEstimators
from torchrl.objectives.value import TD0Estimator

from tests.helpers import ACTION_DIM, OBS_DIM, AffineVelocity, make_batch
from tests.objectives.test_loss_values import _loss, _q0, _q1
from torchrl_sorl import ShortcutActor, ShortcutNet, SORLLoss, make_sorl_critic
from torchrl_sorl.modules import ConcatCritic

WEIGHTS = torch.tensor([0.5, 1.0, 2.0, 0.25, 3.0])
TERMS = ["loss_qvalue", "loss_flow", "loss_consistency", "loss_q"]


def _clipped_actor_loss(**kwargs) -> SORLLoss:
    # A constant velocity of 5 makes every sampled action clip to exactly 1: TD targets and Q terms are noise-free.
    return _loss(ShortcutActor(AffineVelocity(c=5.0)), **kwargs)


def _td_errors(batch: TensorDict, k: float) -> torch.Tensor:
    """``Q_i(o, a, k) - y`` for both members, ``[2, B]``, with ``y`` from the clipped policy action 1."""
    o, a = batch["observation"], batch["action"]
    o2, r = batch["next", "observation"], batch["next", "reward"].squeeze(-1)
    not_term = 1.0 - batch["next", "terminated"].float().squeeze(-1)
    ones = torch.ones_like(a)
    y = r + 0.9 * not_term * (_q0(o2, ones, k) + _q1(o2, ones, k)) / 2
    return torch.stack([_q0(o, a, k), _q1(o, a, k)]) - y


@pytest.mark.parametrize("reduction", ["mean", "sum", "none"])
def test_td_loss_is_weighted_by_priority_weight(reduction):
    loss = _clipped_actor_loss(reduction=reduction)
    batch = make_batch(n=5)
    batch["priority_weight"] = WEIGHTS
    value, _ = loss.qvalue_loss(batch, num_steps=2)
    per_sample = _td_errors(batch, 2.0).pow(2).mean(0)
    expected = {
        "mean": (WEIGHTS * per_sample).sum() / WEIGHTS.sum(),
        "sum": (WEIGHTS * per_sample).sum(),
        "none": WEIGHTS * per_sample,
    }[reduction]
    torch.testing.assert_close(value, expected)


def test_q_term_and_its_normaliser_are_weighted():
    loss = _clipped_actor_loss()
    batch = make_batch(n=5, seed=3)
    batch["observation"][:2, :2] -= 4.0  # mixed signs of q
    batch["priority_weight"] = WEIGHTS
    _, info = loss.actor_loss(batch, num_steps=4)
    o, ones = batch["observation"], torch.ones(5, 2)
    q = (_q0(o, ones, 4.0) + _q1(o, ones, 4.0)) / 2
    assert (q > 0).any() and (q < 0).any()
    torch.testing.assert_close(info["loss_q"], -100.0 * (WEIGHTS * q).sum() / (WEIGHTS * q.abs()).sum())


def test_flow_and_consistency_terms_are_weighted_means_of_their_per_sample_terms():
    actor = ShortcutActor(AffineVelocity(0.3, 0.1, 0.1, 0.2))
    per_sample_loss, weighted_loss = _loss(actor, reduction="none"), _loss(actor)
    batch = make_batch(n=5, seed=1)
    torch.manual_seed(0)
    _, per_sample = per_sample_loss.actor_loss(batch, num_steps=2)
    batch["priority_weight"] = WEIGHTS
    torch.manual_seed(0)
    _, weighted = weighted_loss.actor_loss(batch, num_steps=2)
    for key in ("loss_flow", "loss_consistency"):
        torch.testing.assert_close(weighted[key], (WEIGHTS * per_sample[key]).sum() / WEIGHTS.sum(), msg=key)


@pytest.mark.parametrize("reduction", ["mean", "sum", "none"])
def test_weights_of_one_give_the_unweighted_loss_exactly(reduction):
    loss = _loss(ShortcutActor(AffineVelocity(0.3, 0.1, 0.1, 0.2)), reduction=reduction)
    batch = make_batch(n=5, seed=2)
    torch.manual_seed(0)
    plain = loss(batch.clone())
    batch["priority_weight"] = torch.ones(5)
    torch.manual_seed(0)
    weighted = loss(batch)
    for key in TERMS:
        assert torch.equal(plain[key], weighted[key]), key


def test_use_prioritized_weights_false_ignores_the_weights():
    loss = _clipped_actor_loss(use_prioritized_weights=False)
    batch = make_batch(n=5)
    plain, _ = loss.qvalue_loss(batch, num_steps=2)
    batch["priority_weight"] = WEIGHTS
    assert torch.equal(loss.qvalue_loss(batch, num_steps=2)[0], plain)


@pytest.mark.parametrize("mask_key", [("collector", "mask"), "shifted_valid"])
def test_torchrl_validity_masks_drop_positions_from_the_reduction(mask_key):
    loss = _clipped_actor_loss()
    batch = make_batch(n=5)
    valid = torch.tensor([True, False, True, True, False])
    batch[mask_key] = valid.unsqueeze(-1)  # TorchRL's masks carry a trailing singleton dim
    value, _ = loss.qvalue_loss(batch, num_steps=2)
    per_sample = _td_errors(batch, 2.0).pow(2).mean(0)
    torch.testing.assert_close(value, per_sample[valid].mean())
    batch["priority_weight"] = WEIGHTS
    value, _ = loss.qvalue_loss(batch, num_steps=2)
    torch.testing.assert_close(value, (WEIGHTS * per_sample)[valid].sum() / WEIGHTS[valid].sum())
    loss.loss_mask_key = None  # TorchRL's switch: reduce over every position
    value, _ = loss.qvalue_loss(batch.exclude("priority_weight"), num_steps=2)
    torch.testing.assert_close(value, per_sample.mean())


def test_masked_per_sample_terms_keep_the_batch_shape_with_zeros():
    loss = _clipped_actor_loss(reduction="none")
    batch = make_batch(n=6).reshape(2, 3)
    batch["collector", "mask"] = torch.tensor([[True, False, True], [True, True, False]]).unsqueeze(-1)
    out = loss(batch)
    for key in TERMS:
        assert out[key].shape == (2, 3), key
        assert (out[key][~batch["collector", "mask"].squeeze(-1)] == 0).all(), key


def test_forward_writes_the_squared_td_error_as_priority():
    loss = _clipped_actor_loss()
    batch = make_batch(n=5)
    torch.manual_seed(0)
    k = float(loss.draw_num_steps())  # forward's first draw is the critic's k
    torch.manual_seed(0)
    loss(batch)
    torch.testing.assert_close(batch["td_error"], _td_errors(batch, k).pow(2).amax(0))


def _prioritized_buffer(**kwargs) -> TensorDictPrioritizedReplayBuffer:
    try:
        return TensorDictPrioritizedReplayBuffer(**kwargs)
    except RuntimeError as error:  # torchrl's C++ segment trees are missing when its wheel and torch disagree
        if "SegmentTree" not in str(error):
            raise
        pytest.skip(f"torchrl's compiled extension is unavailable here: {error}")


def test_a_prioritized_replay_buffer_round_trip():
    loss = _clipped_actor_loss()
    buffer = _prioritized_buffer(alpha=1.0, beta=1.0, eps=0.0, storage=LazyTensorStorage(16), batch_size=5)
    buffer.extend(make_batch(n=16))
    sample = buffer.sample()
    assert "priority_weight" in sample.keys()
    loss(sample)
    buffer.update_tensordict_priority(sample)
    priorities = buffer.sampler._sum_tree[sample["index"].tolist()]
    torch.testing.assert_close(torch.as_tensor(priorities, dtype=torch.float32), sample["td_error"])


def test_make_value_estimator_returns_self():
    loss = _clipped_actor_loss()
    assert loss.make_value_estimator(gamma=0.5) is loss
    assert loss.make_value_estimator(ValueEstimators.TD0, gamma=0.5) is loss
    assert loss.make_value_estimator(TD0Estimator, gamma=0.5, value_network=None) is loss
    assert loss.value_estimator.gamma == 0.5


class RandomQ(nn.Module):
    """A Q 'network' whose output is pure noise: the vmap randomness mode decides what members see."""

    def __init__(self) -> None:
        super().__init__()
        self.bias = nn.Parameter(torch.zeros(()))

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return torch.rand(*observation.shape[:-1], 1) + self.bias


def _random_q_loss() -> SORLLoss:
    critic = TensorDictModule(RandomQ(), in_keys=["observation", "action"], out_keys=["state_action_value"])
    loss = SORLLoss(ShortcutActor(AffineVelocity(c=5.0)), critic, num_qvalue_nets=2)
    SoftUpdate(loss, tau=0.005)
    return loss


def test_set_vmap_randomness_reaches_the_ensemble_call():
    loss = _random_q_loss()
    assert loss.vmap_randomness == "error"  # no module TorchRL knows as random
    with pytest.raises(RuntimeError, match="randomness"):
        loss.qvalue_loss(make_batch(n=5), num_steps=1)
    states = {"observation": torch.zeros(5, OBS_DIM)}
    action = torch.zeros(5, 2)
    loss.set_vmap_randomness("same")
    same = loss.module_networks().q(states, action, 1)
    assert torch.equal(same[0], same[1])
    loss.set_vmap_randomness("different")
    different = loss.module_networks().q(states, action, 1)
    assert not torch.equal(different[0], different[1])
    loss.qvalue_loss(make_batch(n=5), num_steps=1)
    with pytest.raises(ValueError, match="randomness"):
        loss.set_vmap_randomness("sometimes")


def test_a_dropout_critic_gets_different_randomness_by_default():
    critics = make_sorl_critic(OBS_DIM, 2, hidden_sizes=(8,))
    for critic in critics:
        critic.module.mlp.append(nn.Dropout(0.1))
    loss = SORLLoss(ShortcutActor(AffineVelocity()), critics)
    assert loss.vmap_randomness == "different"


def _loss_with_fixed_noise(n: int, kept: torch.Tensor) -> SORLLoss:
    """A small SORL loss whose noise is drawn once for ``n`` rows: a batch of the ``kept`` rows gets theirs."""
    torch.manual_seed(0)
    actor = ShortcutActor(ShortcutNet(OBS_DIM, ACTION_DIM, hidden_sizes=(8,)))
    loss = SORLLoss(actor, make_sorl_critic(OBS_DIM, ACTION_DIM, hidden_sizes=(8,)), denoise_timesteps=2)
    loss.make_value_estimator(gamma=0.9)
    SoftUpdate(loss, tau=0.01)
    g = torch.Generator().manual_seed(1)
    critic = {"next_x0": torch.randn(n, ACTION_DIM, generator=g)}
    actor = {"flow_t": torch.randint(2, (n, 1), generator=g), "flow_x0": torch.randn(n, ACTION_DIM, generator=g),
             "consistency_u": torch.rand(n, 1, generator=g), "consistency_x0": torch.randn(n, ACTION_DIM, generator=g),
             "policy_x0": torch.randn(n, ACTION_DIM, generator=g)}

    def rows(noise: dict, action: torch.Tensor) -> dict:
        return noise if action.shape[0] == n else {key: value[kept] for key, value in noise.items()}

    loss.draw_critic_noise = lambda action: rows(critic, action)
    loss.draw_actor_noise = lambda action: rows(actor, action)
    return loss


def _loss_and_grads(loss: SORLLoss, batch: TensorDict) -> tuple[torch.Tensor, dict]:
    loss.zero_grad()
    value = loss.qvalue_loss(batch, num_steps=2)[0] + loss.actor_loss(batch, num_steps=2)[0]
    value.backward()
    return value.detach(), {name: p.grad for name, p in loss.named_parameters() if p.grad is not None}


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
@pytest.mark.parametrize("key", ["observation", ("next", "observation"), ("next", "reward"), "action",
                                 "priority_weight"])
@pytest.mark.parametrize("mask_key", [("collector", "mask"), "shifted_valid"])
def test_a_non_finite_masked_row_is_left_out_of_the_loss_and_every_gradient(key, bad, mask_key):
    """A collector's padding may hold anything: 0 x NaN is NaN, so the row must not reach any arithmetic."""
    valid = torch.tensor([True, True, False, True, True])
    batch = make_batch(n=5)
    batch["priority_weight"] = WEIGHTS
    batch[mask_key] = valid.unsqueeze(-1)
    batch[key][2] = bad
    value, grads = _loss_and_grads(_loss_with_fixed_noise(5, valid), batch)
    expected, expected_grads = _loss_and_grads(_loss_with_fixed_noise(5, valid), batch[valid].exclude(mask_key))
    torch.testing.assert_close(value, expected, rtol=1e-5, atol=1e-5)
    assert grads.keys() == expected_grads.keys() and grads
    for name, grad in grads.items():
        assert torch.isfinite(grad).all(), name
        torch.testing.assert_close(grad, expected_grads[name], rtol=1e-5, atol=1e-5, msg=name)


class UnvmappableCritic(nn.Module):
    """A Q network ``torch.vmap`` refuses: data-dependent Python control flow on a tensor."""

    def __init__(self) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(OBS_DIM + ACTION_DIM + 1, 8), nn.Tanh(), nn.Linear(8, 1))

    def forward(self, observation: torch.Tensor, action: torch.Tensor, num_steps: torch.Tensor) -> torch.Tensor:
        value = self.mlp(torch.cat([observation, action, num_steps], -1))
        if bool(value.abs().amax() > 1e6):
            raise ValueError("Q out of range")
        return value


def _critic_loss(critic: nn.Module, **kwargs) -> SORLLoss:
    torch.manual_seed(0)
    actor = ShortcutActor(ShortcutNet(OBS_DIM, ACTION_DIM, hidden_sizes=(8,)))
    q = TensorDictModule(critic, in_keys=["observation", "action", "num_steps"], out_keys=["state_action_value"])
    loss = SORLLoss(actor, q, num_qvalue_nets=3, **kwargs)
    loss.make_value_estimator(gamma=0.9)
    SoftUpdate(loss, tau=0.01)
    return loss


@pytest.mark.parametrize("method", ["qvalue_loss", "actor_loss"])
def test_deactivate_vmap_calls_the_members_in_a_loop_with_the_vmapped_values_and_gradients(method):
    """TorchRL's ``deactivate_vmap`` (IQL, CQL, TD3): the ensemble called member by member, as vmap computes it."""
    torch.manual_seed(0)
    critic = ConcatCritic(OBS_DIM + ACTION_DIM + 1, hidden_sizes=(8,))
    results = []
    for deactivate_vmap in (False, True):
        loss = _critic_loss(critic, deactivate_vmap=deactivate_vmap)
        assert loss.deactivate_vmap is deactivate_vmap
        torch.manual_seed(1)
        value, _ = getattr(loss, method)(make_batch(n=6), num_steps=4)
        value.backward()
        results.append((value.detach(), {n: p.grad for n, p in loss.named_parameters() if p.grad is not None}))
    (vmapped, vmapped_grads), (looped, looped_grads) = results
    torch.testing.assert_close(looped, vmapped, rtol=1e-6, atol=1e-6)
    assert looped_grads.keys() == vmapped_grads.keys() and looped_grads
    for name, grad in looped_grads.items():  # to 1e-6 of the gradient's scale (fp32 sums in another order)
        scale = max(1.0, float(vmapped_grads[name].abs().max()))
        assert float((grad - vmapped_grads[name]).abs().max()) <= 1e-6 * scale, name


def test_deactivate_vmap_runs_a_q_network_that_vmap_refuses():
    with pytest.raises(RuntimeError, match="data-dependent control flow"):
        _critic_loss(UnvmappableCritic()).qvalue_loss(make_batch(n=6), num_steps=2)
    loss = _critic_loss(UnvmappableCritic(), deactivate_vmap=True)
    out = loss(make_batch(n=6))
    assert all(torch.isfinite(out[key]) for key in TERMS)
    loss.set_vmap_randomness("same")
    with pytest.raises(ValueError, match="deactivate_vmap"):
        loss.qvalue_loss(make_batch(n=6), num_steps=2)


def test_best_of_n_from_a_loss_with_deactivate_vmap_scores_in_a_loop():
    from torchrl_sorl.modules import BestOfNActor

    states = TensorDict(observation=torch.randn(4, OBS_DIM, generator=torch.Generator().manual_seed(0)),
                        batch_size=[4])
    loss = _critic_loss(UnvmappableCritic(), deactivate_vmap=True)
    policy = BestOfNActor.from_loss(loss, num_samples=4, return_all_values=True)
    assert policy.deactivate_vmap
    torch.manual_seed(2)
    looped = policy(states.clone())["action_value"]
    torch.manual_seed(2)
    vmapped = BestOfNActor.from_loss(loss, num_samples=4, return_all_values=True, deactivate_vmap=False)
    with pytest.raises(RuntimeError, match="data-dependent control flow"):
        vmapped(states.clone())
    loss.qvalue_network.module.forward = lambda *inputs: loss.qvalue_network.module.mlp(torch.cat(inputs, -1))
    torch.manual_seed(2)
    torch.testing.assert_close(looped, vmapped(states.clone())["action_value"], rtol=1e-6, atol=1e-6)
