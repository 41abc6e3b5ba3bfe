"""SORLUpdater: the reference update order moves networks and targets; metrics are namespaced."""

from __future__ import annotations

import torch

from tests.core.helpers import ACTION_DIM, OBS_DIM, make_batch
from torchrl_sorl import ShortcutActor, ShortcutNet, SORLLoss, make_sorl_critic
from torchrl_sorl.trainer import SORLUpdater


def make_updater(**kwargs) -> SORLUpdater:
    torch.manual_seed(0)
    actor = ShortcutActor(ShortcutNet(OBS_DIM, ACTION_DIM, hidden_sizes=(16,)))
    loss = SORLLoss(actor, make_sorl_critic(OBS_DIM, ACTION_DIM, hidden_sizes=(16,)), **kwargs)
    loss.make_value_estimator(gamma=0.99)
    return SORLUpdater(loss, lr=1e-3, tau=0.1)


def test_one_update_moves_every_network_and_target():
    updater = make_updater()
    loss = updater.loss
    before = {name: p.detach().clone() for name, p in loss.named_parameters()}
    targets = loss.target_actor_network_params.clone(), loss.target_qvalue_network_params.clone()
    metrics = updater.step(make_batch())
    for name, p in loss.named_parameters():
        if name.endswith("weight"):
            assert not torch.equal(before[name], p), name
    for old, new in zip(targets, (loss.target_actor_network_params, loss.target_qvalue_network_params), strict=True):
        assert any(not torch.equal(old[k], new[k]) for k in old.keys(True, True))
    assert {"critic/loss", "critic/q_data_mean", "actor/loss", "actor/loss_q", "actor/flow_mse"} <= set(metrics.keys())
    assert all(torch.isfinite(v) for v in metrics.values())


def test_detached_next_action_keeps_critic_gradient_off_the_actor():
    detached, leaking = make_updater(), make_updater(detach_next_action=False)
    batch = make_batch()
    torch.manual_seed(1)
    detached.step(batch)
    torch.manual_seed(1)
    leaking.step(batch)
    a = detached.loss.actor_network_params
    b = leaking.loss.actor_network_params
    assert any(not torch.allclose(a[k], b[k]) for k in a.keys(True, True))


def test_optimiser_state_round_trip():
    updater = make_updater()
    updater.step(make_batch())
    other = make_updater()
    other.load_state_dict(updater.state_dict())
    assert other.actor_optimizer.state_dict()["state"].keys() == updater.actor_optimizer.state_dict()["state"].keys()
