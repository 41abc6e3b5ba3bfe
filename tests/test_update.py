"""SORLUpdater: both optimiser modes, the reference's joint Adam checked against a hand-written one."""

from __future__ import annotations

import pytest
import torch
from torchrl.objectives import SoftUpdate

from tests.helpers import ACTION_DIM, OBS_DIM, make_batch
from torchrl_sorl import ShortcutActor, ShortcutNet, SORLLoss, make_sorl_critic
from torchrl_sorl.trainer import SORLUpdater
from torchrl_sorl.update import clip_global_norm_

LR, TAU, BETAS, ADAM_EPS = 1e-2, 0.1, (0.9, 0.999), 1e-8


def make_loss(**kwargs) -> SORLLoss:
    torch.manual_seed(0)
    actor = ShortcutActor(ShortcutNet(OBS_DIM, ACTION_DIM, hidden_sizes=(16,)))
    loss = SORLLoss(actor, make_sorl_critic(OBS_DIM, ACTION_DIM, hidden_sizes=(16,)), **kwargs)
    loss.make_value_estimator(gamma=0.99)
    return loss


def make_updater(optimizer: str = "reference", grad_clip_norm: float | None = 1.0, fused: bool | str = "auto",
                 **kwargs) -> SORLUpdater:
    return SORLUpdater(make_loss(**kwargs), lr=LR, tau=TAU, optimizer=optimizer, grad_clip_norm=grad_clip_norm,
                       fused=fused)


class HandWrittenReference:
    """The authors' update written out: one optax ``chain(clip_by_global_norm, adam)`` over all parameters."""

    def __init__(self, loss: SORLLoss, clip: float) -> None:
        self.loss, self.clip, self.count = loss, clip, 0
        SoftUpdate(loss, tau=TAU)  # only registers an updater (TorchRL warns otherwise); targets move by hand below
        self.params = [p for p in loss.parameters() if p.requires_grad]
        self.m = [torch.zeros_like(p) for p in self.params]
        self.v = [torch.zeros_like(p) for p in self.params]

    def apply(self, value: torch.Tensor) -> None:
        grads = torch.autograd.grad(value, self.params, allow_unused=True)
        grads = [torch.zeros_like(p) if g is None else g for p, g in zip(self.params, grads, strict=True)]
        norm = torch.sqrt(sum((g**2).sum() for g in grads))
        if norm >= self.clip:
            grads = [g / norm * self.clip for g in grads]
        self.count += 1
        b1, b2 = BETAS
        with torch.no_grad():
            for p, g, m, v in zip(self.params, grads, self.m, self.v, strict=True):
                m.mul_(b1).add_((1 - b1) * g)
                v.mul_(b2).add_((1 - b2) * g * g)
                m_hat, v_hat = m / (1 - b1**self.count), v / (1 - b2**self.count)
                p.sub_(LR * m_hat / (v_hat.sqrt() + ADAM_EPS))

    def step(self, batch) -> None:
        loss = self.loss
        critic_k, actor_k = loss.draw_num_steps(), loss.draw_num_steps()
        pre_actor = loss.actor_network_params.detach().clone()
        pre_critic = loss.qvalue_network_params.detach().clone()
        self.apply(loss.qvalue_loss(batch, num_steps=critic_k)[0])
        self.apply(loss.actor_loss(batch, num_steps=actor_k, qvalue_params=pre_critic)[0])
        with torch.no_grad():
            for target, pre in ((loss.target_actor_network_params, pre_actor),
                                (loss.target_qvalue_network_params, pre_critic)):
                for key in pre.keys(True, True):
                    target[key].mul_(1 - TAU).add_(TAU * pre[key])


def _all_state(loss: SORLLoss) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in loss.state_dict().items()}


@pytest.mark.parametrize("fused", [True, False])  # the plain-tensor path (the default) and the module path
@pytest.mark.parametrize("detach_next_action", [True, False])
@pytest.mark.parametrize("clip", [1e-3, 1e3])  # always clipping (joint norm matters) / never clipping
def test_reference_mode_equals_the_hand_written_joint_adam(detach_next_action, clip, fused):
    updater = make_updater(grad_clip_norm=clip, detach_next_action=detach_next_action, fused=fused)
    hand = HandWrittenReference(make_loss(detach_next_action=detach_next_action), clip)
    for step in range(3):
        batch = make_batch(seed=step)
        torch.manual_seed(100 + step)
        updater.step(batch)
        torch.manual_seed(100 + step)
        hand.step(batch)
    ours, theirs = _all_state(updater.loss), _all_state(hand.loss)
    assert ours.keys() == theirs.keys()
    for key in ours:
        torch.testing.assert_close(ours[key], theirs[key], atol=1e-6, rtol=1e-5, msg=key)


def test_critic_step_moves_the_actor_by_adams_moments_alone():
    updater = make_updater(detach_next_action=True, fused=False)  # the TD loss gives the actor no gradient
    loss = updater.loss
    updater.step(make_batch(seed=0))
    adam = updater.optimizers["optimizer"]
    actor_keys = [k for k, p in loss.actor_network_params.items(True, True) if p.requires_grad]
    before = {k: loss.actor_network_params[k].detach().clone() for k in actor_keys}
    moments = {k: (adam.state[loss.actor_network_params[k]]["exp_avg"].clone(),
                   adam.state[loss.actor_network_params[k]]["exp_avg_sq"].clone()) for k in actor_keys}
    count = 3  # two Adam steps per batch: this is the third
    seen = {}
    actor_forward = updater._actor_forward

    def record_actor_then_continue(*args, **kwargs):
        seen.update({k: loss.actor_network_params[k].detach().clone() for k in actor_keys})
        return actor_forward(*args, **kwargs)

    updater._actor_forward = record_actor_then_continue
    updater.step(make_batch(seed=1))
    b1, b2 = BETAS
    for k in actor_keys:
        m, v = b1 * moments[k][0], b2 * moments[k][1]  # zero gradient: the moments only decay
        expected = before[k] - LR * (m / (1 - b1**count)) / ((v / (1 - b2**count)).sqrt() + ADAM_EPS)
        torch.testing.assert_close(seen[k], expected, atol=1e-7, rtol=1e-6, msg=k)
        assert not torch.equal(seen[k], before[k]), k


def test_reference_mode_counts_two_adam_steps_per_batch_for_every_parameter():
    updater = make_updater()
    for step in range(3):
        updater.step(make_batch(seed=step))
    adam = updater.optimizers["optimizer"]
    steps = {float(adam.state[p]["step"]) for p in updater.actor_params + updater.critic_params}
    assert steps == {6.0}


def test_reference_actor_q_term_reads_the_critic_from_before_the_critic_step():
    updater = make_updater(fused=False)  # the plain-tensor path reads the same snapshot (test_fused)
    loss = updater.loss
    updater.step(make_batch(seed=0))
    pre_critic = loss.qvalue_network_params.detach().clone()
    received = {}
    actor_forward = updater._actor_forward

    def record(batch, num_steps, qvalue_params=None):
        received["params"], received["live"] = qvalue_params.clone(), loss.qvalue_network_params.detach().clone()
        return actor_forward(batch, num_steps, qvalue_params)

    updater._actor_forward = record
    updater.step(make_batch(seed=1))
    assert (received["params"] == pre_critic).all()
    assert not (received["live"] == pre_critic).all()


def test_joint_clipping_uses_the_norm_over_actor_and_critic():
    grads = [torch.tensor([3.0]), torch.tensor([0.0, 4.0])]
    norm = clip_global_norm_(grads, 2.5)
    assert norm == 5.0
    torch.testing.assert_close(grads[0], torch.tensor([1.5]))
    torch.testing.assert_close(grads[1], torch.tensor([0.0, 2.0]))
    below = [torch.tensor([0.3]), torch.tensor([0.4])]
    clip_global_norm_(below, 1.0)
    assert torch.equal(below[0], torch.tensor([0.3])) and torch.equal(below[1], torch.tensor([0.4]))


@pytest.mark.parametrize("optimizer", ["reference", "separate"])
def test_one_update_moves_every_network_and_target(optimizer):
    updater = make_updater(optimizer)
    loss = updater.loss
    before = {name: p.detach().clone() for name, p in loss.named_parameters()}
    targets = loss.target_actor_network_params.clone(), loss.target_qvalue_network_params.clone()
    metrics = updater.step(make_batch())
    for name, p in loss.named_parameters():
        if name.endswith("weight"):
            assert not torch.equal(before[name], p), name
    live_targets = (loss.target_actor_network_params, loss.target_qvalue_network_params)
    if optimizer == "reference":  # targets average towards the pre-step parameters, equal to them at first
        assert all((old == new).all() for old, new in zip(targets, live_targets, strict=True))
        updater.step(make_batch(seed=1))
    for old, new in zip(targets, live_targets, strict=True):
        assert any(not torch.equal(old[k], new[k]) for k in old.keys(True, True))
    assert {"critic/loss", "critic/q_data_mean", "actor/loss", "actor/loss_q", "actor/flow_mse"} <= set(metrics.keys())
    assert all(torch.isfinite(v) for v in metrics.values())


@pytest.mark.parametrize("optimizer", ["reference", "separate"])
def test_detached_next_action_keeps_critic_gradient_off_the_actor(optimizer):
    detached, leaking = make_updater(optimizer), make_updater(optimizer, detach_next_action=False)
    batch = make_batch()
    torch.manual_seed(1)
    detached.step(batch)
    torch.manual_seed(1)
    leaking.step(batch)
    a = detached.loss.actor_network_params
    b = leaking.loss.actor_network_params
    assert any(not torch.allclose(a[k], b[k]) for k in a.keys(True, True))


@pytest.mark.parametrize("optimizer", ["reference", "separate"])
def test_optimiser_state_round_trip(optimizer):
    updater = make_updater(optimizer)
    updater.step(make_batch())
    other = make_updater(optimizer)
    other.load_state_dict(updater.state_dict())
    for name, opt in updater.optimizers.items():
        restored = other.optimizers[name].state_dict()["state"]
        assert restored.keys() == opt.state_dict()["state"].keys()
        for index, state in opt.state_dict()["state"].items():
            torch.testing.assert_close(restored[index]["exp_avg"], state["exp_avg"])


def test_optimiser_state_of_the_other_mode_is_refused():
    reference, separate = make_updater("reference"), make_updater("separate")
    with pytest.raises(ValueError, match="other optimizer mode"):
        separate.load_state_dict(reference.state_dict())


def test_unknown_optimizer_mode_and_non_positive_clip_norm_are_refused():
    with pytest.raises(ValueError, match="optimizer must be one of"):
        SORLUpdater(make_loss(), optimizer="adamw")
    for optimizer in ("reference", "separate"):  # 0 would mean "no clipping" to optax, "zero the gradients" to torch
        with pytest.raises(ValueError, match="grad_clip_norm must be > 0"):
            SORLUpdater(make_loss(), optimizer=optimizer, grad_clip_norm=0.0)


def _updater_state(updater: SORLUpdater) -> dict:
    """Every tensor an update may write: parameters, buffers and targets (the loss's state) and optimiser states."""
    state = {f"loss.{k}": v.detach().clone() for k, v in updater.loss.state_dict().items()}
    for name, opt in updater.optimizers.items():
        for index, tensors in opt.state_dict()["state"].items():
            state.update({f"{name}.{index}.{k}": v.clone() for k, v in tensors.items()})
    return state


def _assert_same_state(before: dict, after: dict) -> None:
    assert before.keys() == after.keys()
    for key in before:
        assert torch.equal(before[key], after[key]), key


BAD_ENTRIES = [("observation", float("nan")), (("next", "observation"), float("inf")),
               (("next", "reward"), float("nan")), ("action", -float("inf"))]


@pytest.mark.parametrize("fused", [True, False])
@pytest.mark.parametrize("optimizer", ["separate", "reference"])
@pytest.mark.parametrize(("key", "value"), BAD_ENTRIES)
def test_a_non_finite_batch_row_is_refused_and_the_update_changes_nothing(fused, optimizer, key, value):
    """One NaN / inf row in the observation, next observation, reward or action: NonFiniteUpdateError naming the key
    and the row, and parameters, targets and Adam states bit-identical to before; the next update is the one an
    updater that never saw the batch makes."""
    from torchrl_sorl.update import NonFiniteUpdateError

    guarded, clean = make_updater(optimizer, fused=fused), make_updater(optimizer, fused=fused)
    for updater in (guarded, clean):
        torch.manual_seed(3)
        updater.step(make_batch(seed=1))
    before = _updater_state(guarded)
    bad = make_batch()
    bad[key][4, -1] = value
    with pytest.raises(NonFiniteUpdateError, match=rf"non-finite batch at step 2: key {key!r} row 4 holds {value:g}"
                       .replace("(", r"\(").replace(")", r"\)")):
        guarded.step(bad)
    _assert_same_state(before, _updater_state(guarded))
    for updater in (guarded, clean):
        torch.manual_seed(4)
        updater.step(make_batch(seed=2))
    _assert_same_state(_updater_state(clean), _updater_state(guarded))


@pytest.mark.parametrize("fused", [True, False])
@pytest.mark.parametrize("optimizer", ["separate", "reference"])
@pytest.mark.parametrize("detach_next_action", [True, False])
def test_a_non_finite_actor_loss_undoes_the_critic_step_already_taken(fused, optimizer, detach_next_action):
    """The actor's loss is computed after the critic's step: an inf there (a coefficient that overflows float32)
    still leaves the state as it was, also on the very first update (no Adam state is left behind)."""
    from torchrl_sorl.update import NonFiniteUpdateError

    updater = make_updater(optimizer, fused=fused, bc_flow_coef=1e39, detach_next_action=detach_next_action)
    before = _updater_state(updater)
    with pytest.raises(NonFiniteUpdateError, match=r"non-finite loss at step 1: actor/loss=inf"):
        updater.step(make_batch())
    _assert_same_state(before, _updater_state(updater))
    assert all(not opt.state for opt in updater.optimizers.values()) and updater.completed_updates == 0


def test_check_finite_false_skips_the_guard():
    updater = SORLUpdater(make_loss(), lr=LR, check_finite=False)
    bad = make_batch()
    bad["next", "reward"][0] = float("nan")
    metrics = updater.step(bad)
    assert metrics["critic/loss"].isnan() and updater.completed_updates == 1


@pytest.mark.parametrize("fused", [True, False])
def test_both_paths_refuse_a_batch_that_does_not_fit_with_the_same_words(fused):
    """One batch check for the plain-tensor and the module path: the key and both widths, float64 not cast."""
    updater = make_updater(fused=fused)
    wide = make_batch()
    wide.set("observation", torch.zeros(6, OBS_DIM + 2))
    with pytest.raises(ValueError, match=r"key 'observation' has last dimension 5 \(shape \(6, 5\)\), expected 3"):
        updater.step(wide)
    wide_next = make_batch()
    wide_next.set(("next", "observation"), torch.zeros(6, OBS_DIM - 1))
    with pytest.raises(ValueError, match=r"key \('next', 'observation'\) has last dimension 2"):
        updater.step(wide_next)
    double = make_batch().apply(lambda t: t.double() if t.is_floating_point() else t)
    with pytest.raises(ValueError, match="is torch.float64, the networks are torch.float32"):
        updater.step(double)
    rewards = make_batch()
    rewards.set(("next", "reward"), torch.zeros(6, 2))
    with pytest.raises(ValueError, match=r"key \('next', 'reward'\) has shape \(6, 2\): one value per transition"):
        updater.step(rewards)
    assert updater.completed_updates == 0
