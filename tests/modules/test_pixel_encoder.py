"""SORL from pixels: the actor is a ``TensorDictSequential`` (conv encoder -> ShortcutActor), on real renders.

OGBench's pointmaze renders 64 x 64 frames with ``ob_type="pixels"`` (the size its visual envs use); a random
rollout gives a tiny batch, a few updates train both encoders, and the trained policy acts in the env.
"""

from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.envs import GymWrapper, ToTensorImage, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ValueOperator
from torchrl.objectives import SoftUpdate

from torchrl_sorl import ShortcutActor, ShortcutNet, SORLLoss
from torchrl_sorl.modules import ConcatCritic

EMBEDDING = 8


class ConvEncoder(nn.Module):
    """``[*B, 3, 64, 64]`` pixels -> ``[*B, 8]``: two strided convolutions and a linear layer."""

    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(3, 4, 4, stride=4), nn.ReLU(), nn.Conv2d(4, 4, 4, stride=4), nn.ReLU(), nn.Flatten(-3),
            nn.Linear(4 * 4 * 4, EMBEDDING),
        )

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        return self.net(pixels)


@pytest.fixture(scope="module")
def env():
    import gymnasium
    import ogbench  # noqa: F401  (registers the environments)

    gym_env = gymnasium.make("pointmaze-medium-singletask-task1-v0", ob_type="pixels", width=64, height=64)
    env = TransformedEnv(GymWrapper(gym_env), ToTensorImage(in_keys=["pixels"]))
    env.set_seed(0)
    return env


def _encoder(out_key: str) -> TensorDictModule:
    return TensorDictModule(ConvEncoder(), in_keys=["pixels"], out_keys=[out_key])


def _pixel_loss(env) -> SORLLoss:
    torch.manual_seed(0)
    actor = TensorDictSequential(
        _encoder("embedding"),
        ShortcutActor(ShortcutNet(EMBEDDING, 2, hidden_sizes=(16,)), in_keys=["embedding"], spec=env.action_spec),
    )
    critic = TensorDictSequential(
        _encoder("q_embedding"),
        ValueOperator(ConcatCritic(EMBEDDING + 2 + 1, hidden_sizes=(16,)), in_keys=["q_embedding", "action", "num_steps"]),
    )
    return SORLLoss(actor, critic, num_qvalue_nets=2).make_value_estimator(gamma=0.99)


def test_sorl_trains_conv_encoders_on_rendered_pointmaze_and_acts(env):
    data = env.rollout(16)  # random actions
    assert data["pixels"].shape == (16, 3, 64, 64) and data["pixels"].std() > 0
    loss = _pixel_loss(env)
    updater = SoftUpdate(loss, tau=0.5)
    assert {"pixels", ("next", "pixels")} <= set(loss.in_keys) and "embedding" not in loss.in_keys
    # the target actor holds the encoder too: the consistency teacher encodes with it, as in the reference
    assert set(loss.target_actor_network_params.keys(True, True)) == set(loss.actor_network_params.keys(True, True))

    out = loss(data.clone())
    for term in ("loss_qvalue", "loss_flow", "loss_consistency", "loss_q"):
        loss.zero_grad()
        out[term].backward(retain_graph=True)
        owner = loss.qvalue_network_params if term == "loss_qvalue" else loss.actor_network_params
        encoder_grads = [p.grad for p in owner["module", "0"].values(True, True)]
        assert all(g is not None and g.abs().sum() > 0 for g in encoder_grads), f"{term} does not reach its encoder"

    before = loss.actor_network_params["module", "0"].clone()
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-2)
    for _ in range(3):
        optimizer.zero_grad()
        loss_qvalue, _ = loss.qvalue_loss(data)
        loss_actor, info = loss.actor_loss(data)
        (loss_qvalue + loss_actor).backward()
        optimizer.step()
        updater.step()
    assert all(torch.isfinite(v) for v in info.values())
    assert (loss.actor_network_params["module", "0"] != before).any()

    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        rollout = env.rollout(4, loss.actor_network)
    assert rollout["action"].shape == (4, 2) and rollout["embedding"].shape == (4, EMBEDDING)
    assert env.action_spec.is_in(rollout["action"])


def test_an_actor_sequential_must_end_in_a_shortcut_actor():
    encoder = _encoder("embedding")
    with pytest.raises(TypeError, match="TensorDictSequential whose last module is one, got TensorDictSequential"):
        SORLLoss(TensorDictSequential(encoder, encoder), ValueOperator(nn.Linear(3, 1), in_keys=["x", "action"]))


def test_make_policy_sets_m_on_the_shortcut_actor_behind_an_encoder(env):
    """acting.make_policy(loss, M, 1) with an encoder actor acts at M: it set num_steps on the TensorDictSequential
    before, which ignored it, so the policy silently acted at the actor's own M."""
    from torchrl_sorl.acting import acting_policy

    loss = _pixel_loss(env)
    trained_m = loss.shortcut_actor.num_steps
    calls = []
    hook = loss.shortcut_actor.network.register_forward_hook(lambda *args: calls.append(1))
    obs = env.reset()
    for m in (1, 4):
        calls.clear()
        with acting_policy(loss, m, 1) as policy, torch.no_grad():
            policy(obs.clone())
        assert len(calls) == m, f"M={m}: {len(calls)} network calls"
    hook.remove()
    assert loss.shortcut_actor.num_steps == trained_m  # restored afterwards
