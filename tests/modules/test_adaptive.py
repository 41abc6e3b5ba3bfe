"""AdaptiveActor: per-state step counts on the shortcut ladder (agreement and Q rules), their compute count, any
batch shape, TorchRL rollouts and evaluation."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from tests.helpers import ACTION_DIM, OBS_DIM, linear_q
from torchrl_sorl import ShortcutActor, ShortcutNet, make_sorl_critic
from torchrl_sorl.modules.adaptive import (
    AdaptiveActor,
    AdaptiveSteps,
    fixed_cell_compute,
    network_evaluations,
    step_entry,
)


class ObservationTimesTime(nn.Module):
    """``v = observation[0] * t`` in every action dimension: ``x_M = x_0 + o (M - 1) / (2 M)``, so the gap between
    levels M and 2M is ``o / (4 M)`` per dimension: zero for ``o = 0``, and halving with every level."""

    action_dim = ACTION_DIM

    def forward(self, observation, x, t, log2_steps):
        return observation[..., :1] * t + 0.0 * x


def _seeded(policy, td: TensorDict, seed: int = 3) -> TensorDict:
    torch.manual_seed(seed)
    with torch.no_grad():
        return policy(td.clone())


def _noise(shape: tuple[int, ...], seed: int = 3) -> torch.Tensor:
    torch.manual_seed(seed)
    return torch.randn(*shape, ACTION_DIM)


@pytest.mark.parametrize("shape", [(), (4,), (2, 3)])
@pytest.mark.parametrize(("spec", "steps"), [("adaptive:agree:inf", 1), ("adaptive:agree:0", 8),
                                             ("adaptive:agree:-1", 8), ("adaptive:agree:inf:fine", 2),
                                             ("adaptive:q:inf", 1), ("adaptive:q:-inf", 8)])
def test_a_forced_stop_gives_that_fixed_m_action_for_the_same_noise(shape, spec, steps):
    torch.manual_seed(0)
    actor = ShortcutActor(ShortcutNet(OBS_DIM, ACTION_DIM, hidden_sizes=(16,)))
    policy = AdaptiveActor(actor, spec, max_steps=8, qvalue_network=make_sorl_critic(OBS_DIM, ACTION_DIM,
                                                                                     hidden_sizes=(8,)))
    td = TensorDict(observation=torch.randn(*shape, OBS_DIM), batch_size=list(shape))
    out = _seeded(policy, td)
    fixed = actor.sample(td["observation"], num_steps=steps, noise=_noise(shape))
    torch.testing.assert_close(out["action"], fixed, atol=1e-6, rtol=0)
    assert out["num_steps_used"].shape == (*shape, 1) and (out["num_steps_used"] == steps).all()
    critic = 2 if spec.startswith("adaptive:q") else 0
    levels = {1: 2, 2: 2, 8: 4}[steps]  # the levels the decision evaluated (to accept M it needs 2M too)
    expected = network_evaluations(2**levels - 1, levels if critic else 0, critic)
    assert (out["num_evaluations"] == expected).all(), (out["num_evaluations"], expected)


def test_agreement_stops_each_state_at_its_own_level():
    actor = ShortcutActor(ObservationTimesTime())
    policy = AdaptiveActor(actor, "adaptive:agree:0.1", max_steps=8)  # L2 gaps: o sqrt(2) / (4 M)
    obs = torch.zeros(3, OBS_DIM)
    obs[:, 0] = torch.tensor([0.0, 0.4, 1.0])
    with set_exploration_type(ExplorationType.DETERMINISTIC):  # x_0 = 0: no clipping
        out = policy(TensorDict(observation=obs, batch_size=[3]))
    assert out["num_steps_used"].squeeze(-1).tolist() == [1.0, 2.0, 4.0]
    assert out["num_evaluations"].squeeze(-1).tolist() == [3.0, 7.0, 15.0]  # 1+2, 1+2+4, 1+2+4+8
    for i, m in enumerate((1, 2, 4)):
        torch.testing.assert_close(out["action"][i], actor.sample(obs[i], m, noise=torch.zeros(ACTION_DIM)))
    fine = AdaptiveActor(actor, "adaptive:agree:0.1:fine", max_steps=8)
    max_abs = AdaptiveActor(actor, "adaptive:agree:0.12", max_steps=8, distance="max")  # gaps o / (4 M)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert fine(TensorDict(observation=obs, batch_size=[3]))["num_steps_used"].squeeze(-1).tolist() == [2, 4, 8]
        assert max_abs(TensorDict(observation=obs, batch_size=[3]))["num_steps_used"].squeeze(-1).tolist() == [1, 1, 4]


def test_the_q_rule_stops_where_the_step_conditioned_critic_stops_improving():
    actor = ShortcutActor(ObservationTimesTime())
    # Q = a_0 + a_1 - 10: the gain from M to 2M is o / (2 M), against 1% of |Q| (about 0.1)
    critic = linear_q(torch.zeros(OBS_DIM), torch.ones(ACTION_DIM), w_k=0.0, b=-10.0)
    policy = AdaptiveActor(actor, "adaptive:q:0.01", max_steps=8, qvalue_network=critic)
    obs = torch.zeros(3, OBS_DIM)
    obs[:, 0] = torch.tensor([0.0, 0.3, 1.0])  # gains 0 | 0.15, 0.075 | 0.5, 0.25, 0.125 against about 0.1
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = policy(TensorDict(observation=obs, batch_size=[3]))
    assert out["num_steps_used"].squeeze(-1).tolist() == [1.0, 2.0, 8.0]
    assert out["num_evaluations"].squeeze(-1).tolist() == [3.0 + 2, 7.0 + 3, 15.0 + 4]  # + one critic call a level
    tagged = linear_q(torch.zeros(OBS_DIM), torch.zeros(ACTION_DIM), w_k=1.0, b=-10.0)  # Q rises with k alone
    always = AdaptiveActor(actor, "adaptive:q:0.01", max_steps=8, qvalue_network=tagged)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert (always(TensorDict(observation=obs, batch_size=[3]))["num_steps_used"] == 8).all()


def test_rules_parse_and_malformed_entries_are_named():
    assert step_entry("adaptive:q:0.01") == AdaptiveSteps("q", 0.01)
    assert step_entry(4) == 4 and AdaptiveSteps.parse("adaptive:agree:0.05:fine").name == "adaptive:agree:0.05:fine"
    for bad, words in [("adaptive:agre:0.1", "rule must be one of"), ("adaptive:agree:x", "tol 'x' is not a number"),
                       ("adaptive:agree", "is not"), ("adaptive:agree:0.1:late", "act_with"),
                       ("adaptive:q:nan", "not NaN"), ("fast", "allowed: a power of two or"), (3, "power of two")]:
        with pytest.raises(ValueError, match=words):
            step_entry(bad)
    with pytest.raises(ValueError, match="pass qvalue_network"):
        AdaptiveActor(ShortcutActor(ObservationTimesTime()), "adaptive:q:0.1")
    assert fixed_cell_compute(8, 1, 2) == (8, 8) and fixed_cell_compute(2, 4, 2) == (2, 16)


def test_from_loss_uses_the_trained_ladder_and_the_live_ensemble():
    from torchrl_sorl import SORLLoss

    loss = SORLLoss(ShortcutActor(ShortcutNet(OBS_DIM, ACTION_DIM, hidden_sizes=(8,))),
                    make_sorl_critic(OBS_DIM, ACTION_DIM, hidden_sizes=(8,)), max_k_backprop=4)
    policy = AdaptiveActor.from_loss(loss, "adaptive:q:-inf")
    assert policy.ladder == [1, 2, 4] and policy.num_critics == 2
    out = _seeded(policy, TensorDict(observation=torch.randn(5, OBS_DIM), batch_size=[5]))
    assert (out["num_steps_used"] == 4).all() and (out["num_evaluations"] == 7 + 3 * 2).all()


def test_rollout_and_evaluation_in_a_real_env():
    from torchrl_sorl.envs import make_ogbench_env
    from torchrl_sorl.evaluation import evaluate_policy

    env = make_ogbench_env("pointmaze-medium-navigate-singletask-task1-v0", num_envs=2, seed=0)
    torch.manual_seed(0)
    obs_dim = env.observation_spec_unbatched["observation"].shape[-1]
    actor = ShortcutActor(ShortcutNet(obs_dim, 2, hidden_sizes=(16,)), spec=env.action_spec_unbatched)
    policy = AdaptiveActor(actor, "adaptive:agree:0.05", max_steps=8)
    with torch.no_grad():
        rollout = env.rollout(10, policy)
    space = env.action_spec_unbatched.space
    assert rollout["action"].shape == (2, 10, 2)
    assert ((rollout["action"] >= space.low) & (rollout["action"] <= space.high)).all()
    assert rollout["num_steps_used"].shape == (2, 10, 1)
    assert set(rollout["num_steps_used"].unique().tolist()) <= {1.0, 2.0, 4.0, 8.0}
    metrics = evaluate_policy(policy, env, num_episodes=2, seed=0)
    assert 1.0 <= metrics["steps_per_state_mean"] <= 8.0 and 3.0 <= metrics["evaluations_per_state_mean"] <= 15.0
    assert metrics["latency_ms_per_call"] > 0
    env.close()
