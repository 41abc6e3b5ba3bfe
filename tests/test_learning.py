"""Learning behaviour on a 2-D bimodal action dataset (one fixed observation, two well separated modes).

(a) flow matching + consistency reproduce both modes at 1, 2, 4 and 8 steps, where MSE regression lands
between them; (b) the Q term moves samples to the mode a known Q prefers; (c) consistency makes 1-step samples
approach the 8-step distribution as training goes on (and without it 1-step sampling fails).
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.objectives import SoftUpdate

from torchrl_sorl import ShortcutActor, ShortcutNet, SORLLoss, make_sorl_critic

MODES = torch.tensor([[0.6, 0.6], [-0.6, -0.6]])
NEAR = 0.3  # modes are 1.7 apart, their spread is 0.05
STEPS = 600


def bimodal_dataset(n: int = 4096) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    action = MODES[torch.randint(2, (n,), generator=g)] + 0.05 * torch.randn(n, 2, generator=g)
    obs = torch.zeros(n, 1)
    return TensorDict(
        {
            "observation": obs, "action": action, ("next", "observation"): obs,
            ("next", "reward"): torch.zeros(n, 1), ("next", "done"): torch.zeros(n, 1, dtype=torch.bool),
            ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
        },
        batch_size=[n],
    )


class PreferPositiveMode(nn.Module):
    """A known Q peaked at the positive mode: ``Q = -||a - (0.6, 0.6)||^2``."""

    def forward(self, observation, action):
        return -(action - MODES[0]).pow(2).sum(-1, keepdim=True)


def mode_stats(actor: ShortcutActor, num_steps: int, noise: torch.Tensor) -> dict[str, float]:
    with torch.no_grad():
        actions = actor.sample(torch.zeros(noise.shape[0], 1), num_steps, noise)
    distance, which = torch.cdist(actions, MODES).min(-1)
    near = distance < NEAR
    return {
        "near": near.float().mean().item(),
        "positive": (near & (which == 0)).float().mean().item(),
        "negative": (near & (which == 1)).float().mean().item(),
    }


def one_step_gap(actor: ShortcutActor, noise: torch.Tensor) -> float:
    """Mean |a_1 - a_8| for the same starting noise: a shortcut's 1 jump should land where 8 steps do."""
    obs = torch.zeros(noise.shape[0], 1)
    with torch.no_grad():
        return (actor.sample(obs, 1, noise) - actor.sample(obs, 8, noise)).abs().mean().item()


def train(loss: SORLLoss, data: TensorDict, steps: int, on_step=None) -> None:
    updater = SoftUpdate(loss, tau=0.05)
    optimiser = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=3e-3)
    g = torch.Generator().manual_seed(1)
    for step in range(steps):
        batch = data[torch.randint(data.shape[0], (256,), generator=g)]
        value, _ = loss.actor_loss(batch)
        optimiser.zero_grad()
        value.backward()
        optimiser.step()
        updater.step()
        if on_step is not None:
            on_step(step + 1)


def make_loss(qvalue_network=None, **kwargs) -> SORLLoss:
    actor = ShortcutActor(ShortcutNet(1, 2, hidden_sizes=(64, 64, 64)))
    critic = qvalue_network if qvalue_network is not None else make_sorl_critic(1, 2, hidden_sizes=(8,))
    return SORLLoss(actor, critic, **kwargs)


@pytest.fixture(scope="module")
def behaviour_cloning_run():
    torch.manual_seed(0)
    loss = make_loss(q_loss_coef=0.0)
    noise = torch.randn(2000, 2, generator=torch.Generator().manual_seed(5))
    history = {}

    def record(step):
        if step in (50, STEPS):
            history[step] = {"stats1": mode_stats(loss.actor_network, 1, noise), "gap": one_step_gap(loss.actor_network, noise)}

    train(loss, bimodal_dataset(), STEPS, record)
    return loss.actor_network, noise, history


@pytest.mark.parametrize("num_steps", [1, 2, 4, 8])
def test_both_modes_are_reproduced(behaviour_cloning_run, num_steps):
    actor, noise, _ = behaviour_cloning_run
    stats = mode_stats(actor, num_steps, noise)
    assert stats["near"] > 0.8, stats
    assert stats["positive"] > 0.25 and stats["negative"] > 0.25, stats


def test_mse_regression_lands_between_the_modes():
    data = bimodal_dataset()
    torch.manual_seed(0)
    regressor = nn.Sequential(nn.Linear(1, 64), nn.GELU(), nn.Linear(64, 2))
    optimiser = torch.optim.Adam(regressor.parameters(), lr=3e-3)
    for _ in range(300):
        value = (regressor(data["observation"]) - data["action"]).pow(2).mean()
        optimiser.zero_grad()
        value.backward()
        optimiser.step()
    prediction = regressor(torch.zeros(1, 1)).detach()
    assert torch.cdist(prediction, MODES).min() > 0.6  # the mean of two modes is near neither


def test_consistency_makes_one_step_approach_eight_steps(behaviour_cloning_run):
    _, _, history = behaviour_cloning_run
    early, late = history[50], history[STEPS]
    assert late["gap"] < 0.6 * early["gap"], history
    assert late["stats1"]["near"] > early["stats1"]["near"] + 0.3, history


def test_without_consistency_one_step_sampling_fails(behaviour_cloning_run):
    _, noise, history = behaviour_cloning_run
    torch.manual_seed(0)
    ablation = make_loss(q_loss_coef=0.0, consistency_coef=0.0)
    train(ablation, bimodal_dataset(), STEPS // 2)
    assert mode_stats(ablation.actor_network, 1, noise)["near"] < 0.3
    assert one_step_gap(ablation.actor_network, noise) > 2 * history[STEPS]["gap"]


def test_q_term_moves_samples_to_the_preferred_mode():
    torch.manual_seed(0)
    q = TensorDictModule(PreferPositiveMode(), in_keys=["observation", "action"], out_keys=["state_action_value"])
    loss = make_loss(q, num_qvalue_nets=1, q_loss_coef=5.0)
    # twice the BC runs' budget: at STEPS, M = 8 still held 0.48-0.65 of the samples at the preferred mode on an
    # AMD EPYC CPU (2 seeds), where it had passed on Intel ones; at 2 x STEPS 0.92-0.98 there
    train(loss, bimodal_dataset(), 2 * STEPS)
    noise = torch.randn(2000, 2, generator=torch.Generator().manual_seed(5))
    for num_steps in (1, 2, 4, 8):
        stats = mode_stats(loss.actor_network, num_steps, noise)
        # without the Q term each mode holds about half (test_both_modes_are_reproduced)
        assert stats["positive"] > 0.7 and stats["negative"] < 0.05, (num_steps, stats)
