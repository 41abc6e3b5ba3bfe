"""SORLUpdater(fused=True) computes what the plain path computes: same losses, metrics and parameters."""

from __future__ import annotations

import pytest
import torch

from tests.core.helpers import ACTION_DIM, OBS_DIM, make_batch
from torchrl_sorl import ShortcutActor, ShortcutNet, SORLLoss, make_sorl_critic
from torchrl_sorl.trainer import SORLUpdater

LR, TAU = 1e-3, 0.1


def make_updater(optimizer: str, detach_next_action: bool = True, q_agg: str = "mean", **kwargs) -> SORLUpdater:
    torch.manual_seed(0)
    actor = ShortcutActor(ShortcutNet(OBS_DIM, ACTION_DIM, hidden_sizes=(32, 32)))
    critic = make_sorl_critic(OBS_DIM, ACTION_DIM, hidden_sizes=(32, 32))
    loss = SORLLoss(actor, critic, detach_next_action=detach_next_action, q_agg=q_agg)
    loss.make_value_estimator(gamma=0.99)
    return SORLUpdater(loss, lr=LR, tau=TAU, optimizer=optimizer, **kwargs)


def run(updater: SORLUpdater, steps: int = 4) -> list:
    metrics = []
    for step in range(steps):
        torch.manual_seed(100 + step)
        metrics.append(updater.step(make_batch(n=12, seed=step)))
    return metrics


def assert_same_state(a: SORLUpdater, b: SORLUpdater, atol: float = 1e-5) -> None:
    ours, theirs = a.loss.state_dict(), b.loss.state_dict()
    assert ours.keys() == theirs.keys()
    for key in ours:
        torch.testing.assert_close(ours[key], theirs[key], atol=atol, rtol=atol, msg=key)


@pytest.mark.parametrize("optimizer", ["reference", "separate"])
@pytest.mark.parametrize("detach_next_action", [True, False])
def test_fused_update_equals_the_plain_update(optimizer, detach_next_action):
    plain = make_updater(optimizer, detach_next_action)
    fused = make_updater(optimizer, detach_next_action, fused=True)
    for m_plain, m_fused in zip(run(plain), run(fused), strict=True):
        assert m_plain.keys() == m_fused.keys()
        for key in m_plain.keys():
            torch.testing.assert_close(m_fused[key], m_plain[key], atol=1e-5, rtol=1e-5, msg=key)
    assert_same_state(plain, fused)
    for name, opt in plain.optimizers.items():
        for p, q in zip(plain.joint_params, fused.joint_params, strict=True):
            if p in opt.state:
                torch.testing.assert_close(fused.optimizers[name].state[q]["exp_avg"], opt.state[p]["exp_avg"],
                                           atol=1e-5, rtol=1e-5)


@pytest.mark.slow  # compiles 8 graphs (minutes on a CPU)
@pytest.mark.parametrize("optimizer, detach_next_action", [("separate", True), ("reference", False)])
def test_compiled_fused_update_equals_the_plain_update(optimizer, detach_next_action):
    plain = make_updater(optimizer, detach_next_action)
    fused = make_updater(optimizer, detach_next_action, fused=True, compile=True)
    for m_plain, m_fused in zip(run(plain, 6), run(fused, 6), strict=True):
        for key in m_plain.keys():
            torch.testing.assert_close(m_fused[key], m_plain[key], atol=1e-4, rtol=1e-5, msg=key)
    assert_same_state(plain, fused)
