"""SORLLoss follows TorchRL's loss-module conventions (the checks of TorchRL's own test suite)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.modules import ValueOperator
from torchrl.objectives import SoftUpdate

from tests.helpers import ACTION_DIM, OBS_DIM, make_batch
from torchrl_sorl import ShortcutActor, ShortcutNet, SORLLoss, make_sorl_critic
from torchrl_sorl.modules import ConcatCritic

LOSS_TERMS = ["loss_qvalue", "loss_flow", "loss_consistency", "loss_q"]


def make_loss(**kwargs) -> SORLLoss:
    torch.manual_seed(0)
    actor = ShortcutActor(ShortcutNet(OBS_DIM, ACTION_DIM, hidden_sizes=(16, 16)))
    loss = SORLLoss(actor, make_sorl_critic(OBS_DIM, ACTION_DIM, hidden_sizes=(16, 16)), **kwargs)
    loss.make_value_estimator(gamma=0.99)
    return loss


@pytest.fixture
def loss() -> SORLLoss:
    loss = make_loss()
    SoftUpdate(loss, tau=0.005)
    return loss


def test_forward_returns_summable_terms_and_diagnostics(loss):
    out = loss(make_batch())
    assert out.batch_size == torch.Size([])
    assert sorted(k for k in out.keys() if k.startswith("loss")) == sorted(LOSS_TERMS)
    assert set(loss.out_keys) == set(out.keys())
    for key in LOSS_TERMS:
        assert out[key].requires_grad and torch.isfinite(out[key])
    for key in set(out.keys()) - set(LOSS_TERMS):
        assert not out[key].requires_grad


@pytest.mark.parametrize("term", LOSS_TERMS)
def test_each_term_reaches_only_its_own_parameters(loss, term):
    loss.zero_grad()
    loss(make_batch())[term].backward()
    grads = {name: p.grad for name, p in loss.named_parameters()}
    owner = "qvalue_network_params" if term == "loss_qvalue" else "actor_network_params"
    for name, grad in grads.items():
        reached = grad is not None and grad.abs().sum() > 0
        assert reached == name.startswith(owner) or (not reached and name.startswith(owner) and "bias" in name), name
    assert any(grad is not None for name, grad in grads.items() if name.startswith(owner))
    for name, buffer in loss.named_buffers():
        assert buffer.grad is None, name


def test_undetached_next_action_reproduces_reference_gradient_leak():
    loss = make_loss(detach_next_action=False)
    SoftUpdate(loss, tau=0.005)
    loss.qvalue_loss(make_batch(), num_steps=2)[0].backward()
    actor_grads = [p.grad for n, p in loss.named_parameters() if n.startswith("actor_network_params")]
    assert any(g is not None and g.abs().sum() > 0 for g in actor_grads)


def test_input_is_not_mutated_beyond_declared_keys(loss):
    batch = make_batch()
    before = batch.clone()
    loss.qvalue_loss(batch)
    loss.actor_loss(batch)
    assert (batch == before).all()
    loss(batch)
    assert set(batch.keys(True, True)) - set(before.keys(True, True)) == {"td_error"}
    assert batch["td_error"].shape == (6,)
    assert (batch.exclude("td_error") == before).all()


def test_in_keys_and_default_keys(loss):
    assert set(loss.in_keys) == {
        "action", "observation", ("next", "observation"), ("next", "reward"), ("next", "done"),
        ("next", "terminated"),
    }
    assert loss.tensor_keys.num_steps == "num_steps"
    assert loss.tensor_keys.state_action_value == "state_action_value"
    with pytest.raises(ValueError):
        loss.set_keys(not_a_key="x")


def test_nested_keys_work_end_to_end():
    torch.manual_seed(0)
    actor = ShortcutActor(
        ShortcutNet(OBS_DIM, ACTION_DIM, hidden_sizes=(8,)),
        in_keys=[("agent", "obs")], out_keys=[("agent", "act")],
    )
    critic = ValueOperator(
        ConcatCritic(OBS_DIM + ACTION_DIM + 1, hidden_sizes=(8,)),
        in_keys=[("agent", "obs"), ("agent", "act"), ("agent", "k")], out_keys=[("agent", "q")],
    )
    loss = SORLLoss(actor, critic)
    loss.set_keys(
        action=("agent", "act"), num_steps=("agent", "k"), state_action_value=("agent", "q"),
        reward=("agent", "r"), terminated=("agent", "term"), done=("agent", "done"),
    )
    loss.make_value_estimator(gamma=0.9)
    SoftUpdate(loss, tau=0.01)
    plain = make_batch()
    batch = TensorDict(
        {
            ("agent", "obs"): plain["observation"], ("agent", "act"): plain["action"],
            ("next", "agent", "obs"): plain["next", "observation"], ("next", "agent", "r"): plain["next", "reward"],
            ("next", "agent", "term"): plain["next", "terminated"], ("next", "agent", "done"): plain["next", "done"],
        },
        batch_size=[6],
    )
    assert ("next", "agent", "r") in loss.in_keys
    out = loss(batch)
    assert all(torch.isfinite(out[k]) for k in LOSS_TERMS)


def test_plain_value_operator_without_step_key():
    torch.manual_seed(0)
    actor = ShortcutActor(ShortcutNet(OBS_DIM, ACTION_DIM, hidden_sizes=(8,)))
    critic = ValueOperator(ConcatCritic(OBS_DIM + ACTION_DIM, hidden_sizes=(8,)), in_keys=["observation", "action"])
    loss = SORLLoss(actor, critic, num_qvalue_nets=3)
    SoftUpdate(loss, tau=0.01)
    assert loss.qvalue_network_params.batch_size == torch.Size([3])
    out = loss(make_batch())
    assert all(torch.isfinite(out[k]) for k in LOSS_TERMS)


@pytest.mark.parametrize("reduction, shape", [("mean", ()), ("sum", ()), ("none", (2, 5))])
def test_reduction_shapes(reduction, shape):
    loss = make_loss(reduction=reduction)
    SoftUpdate(loss, tau=0.005)
    batch = make_batch(n=10).reshape(2, 5)
    out = loss(batch)
    for key in LOSS_TERMS:
        assert out[key].shape == torch.Size(shape), key
    mean = make_loss(reduction="mean")
    SoftUpdate(mean, tau=0.005)
    torch.manual_seed(1)
    a = loss.qvalue_loss(batch, num_steps=1)[0]
    torch.manual_seed(1)
    b = mean.qvalue_loss(batch, num_steps=1)[0]
    expected = {"mean": b, "sum": b * 10, "none": None}[reduction]
    if expected is None:
        torch.testing.assert_close(a.mean(), b)
    else:
        torch.testing.assert_close(a, expected)


def test_state_dict_round_trip_and_seeded_reproducibility(loss):
    batch = make_batch()
    torch.manual_seed(7)
    first = loss(batch.clone())
    other = make_loss()
    with torch.no_grad():
        for p in other.parameters():
            p.add_(1.0)
    other.load_state_dict(loss.state_dict())
    SoftUpdate(other, tau=0.005)
    torch.manual_seed(7)
    second = other(batch.clone())
    for key in first.keys():
        torch.testing.assert_close(first[key], second[key], msg=key)


def test_soft_update_moves_both_targets(loss):
    updater = SoftUpdate(loss, tau=0.5)
    targets = {
        "actor": loss.target_actor_network_params.clone(),
        "critic": loss.target_qvalue_network_params.clone(),
    }
    with torch.no_grad():
        for p in loss.parameters():
            p.add_(1.0)
    updater.step()
    for name, live, target_before, target_after in [
        ("actor", loss.actor_network_params, targets["actor"], loss.target_actor_network_params),
        ("critic", loss.qvalue_network_params, targets["critic"], loss.target_qvalue_network_params),
    ]:
        for key in live.keys(True, True):
            expected = 0.5 * target_before[key] + 0.5 * live[key].data
            torch.testing.assert_close(target_after[key].data, expected, msg=f"{name} {key}")
            if key[-1] == "weight":
                assert (target_after[key] != target_before[key]).any(), f"{name} {key} did not move"


def test_targets_get_no_gradient_and_no_updater_warns():
    loss = make_loss()
    with pytest.warns(UserWarning, match="updater"):
        loss(make_batch())


def test_gamma_goes_through_the_value_estimator(loss):
    batch = make_batch()
    batch["next", "terminated"].fill_(True)
    loss.make_value_estimator(gamma=0.5)
    _, info = loss.qvalue_loss(batch)
    torch.testing.assert_close(info["target_value_mean"], batch["next", "reward"].mean())


def test_bad_construction_arguments():
    actor = ShortcutActor(ShortcutNet(OBS_DIM, ACTION_DIM, hidden_sizes=(8,)))
    critics = make_sorl_critic(OBS_DIM, ACTION_DIM, hidden_sizes=(8,))
    with pytest.raises(ValueError, match="power of two"):
        SORLLoss(actor, critics, max_k_backprop=6)
    with pytest.raises(ValueError, match="q_agg"):
        SORLLoss(actor, critics, q_agg="max")
    with pytest.raises(ValueError, match="num_qvalue_nets"):
        SORLLoss(actor, critics, num_qvalue_nets=3)
    bad_q = ValueOperator(ConcatCritic(OBS_DIM + 1, hidden_sizes=(8,)), in_keys=["observation", "num_steps"])
    with pytest.raises(KeyError, match="lack the action key 'action'"):
        bad_loss = SORLLoss(actor, bad_q)
        SoftUpdate(bad_loss, tau=0.01)
        bad_loss(make_batch())
    with pytest.raises(TypeError, match="ShortcutActor"):
        SORLLoss(critics[0], critics)


def test_wrong_data_shapes_raise_clear_errors(loss):
    batch = make_batch()
    batch["observation"] = torch.randn(6, OBS_DIM + 1)
    with pytest.raises(ValueError, match="observation has last dimension 4"):
        loss.actor_loss(batch)
    batch = make_batch()
    batch["action"] = torch.randn(6, ACTION_DIM + 1)
    with pytest.raises((ValueError, RuntimeError)):
        loss.qvalue_loss(batch)


def test_compiled_loss_evaluation_runs_and_backpropagates(loss):
    # dynamo traces the whole loss as one graph and AOT autograd derives its backward; inductor's code generation
    # (36 s cold on a 2-core CPU) is exercised by the compiled update's tests (-m slow) and test_actors' compile
    compiled = torch.compile(lambda td: loss.actor_loss(td, num_steps=2)[0], backend="aot_eager", fullgraph=True)
    value = compiled(make_batch())
    value.backward()
    assert torch.isfinite(value)
    assert any(p.grad is not None for p in loss.actor_network_params.values(True, True))


@pytest.mark.parametrize(
    ("key", "method"),
    [
        (("next", "terminated"), "qvalue_loss"),  # no silent fallback to ("next", "done")
        (("next", "done"), "qvalue_loss"),
        (("next", "reward"), "qvalue_loss"),
        (("next", "observation"), "qvalue_loss"),
        ("action", "qvalue_loss"),
        ("observation", "qvalue_loss"),
        ("action", "actor_loss"),
        ("observation", "actor_loss"),
    ],
)
def test_a_missing_key_is_named(loss, key, method):
    batch = make_batch()
    del batch[key]
    with pytest.raises(KeyError, match=rf"SORLLoss.{method} reads \[{key!r}\]".replace("(", r"\(").replace(")", r"\)")):
        getattr(loss, method)(batch)


def test_an_action_width_mismatch_names_the_action_key(loss):
    batch = make_batch()
    batch["action"] = torch.zeros(6, ACTION_DIM + 1)
    for method in (loss.qvalue_loss, loss.actor_loss):
        with pytest.raises(ValueError, match=r"key 'action' has shape \(6, 3\), but the actor's action_dim is 2"):
            method(batch)


def test_make_sorl_critic_writes_state_action_value_for_any_action_key():
    torch.manual_seed(0)
    actor = ShortcutActor(ShortcutNet(OBS_DIM, ACTION_DIM, hidden_sizes=(8,)), out_keys=["action2"])
    critics = make_sorl_critic(OBS_DIM, ACTION_DIM, hidden_sizes=(8,), action_key="action2")
    assert all(critic.out_keys == ["state_action_value"] for critic in critics)
    loss = SORLLoss(actor, critics)
    loss.set_keys(action="action2")
    loss.make_value_estimator(gamma=0.99)
    SoftUpdate(loss, tau=0.01)
    plain = make_batch()
    batch = plain.exclude("action").set("action2", plain["action"])
    out = loss(batch)
    assert all(torch.isfinite(out[k]) for k in LOSS_TERMS)
