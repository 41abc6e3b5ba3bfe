"""ShortcutActor and BestOfNActor: sampling math, bounds, exploration semantics, TorchRL envs and collectors."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import Bounded
from torchrl.envs import GymEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import SoftUpdate

from tests.helpers import ACTION_DIM, OBS_DIM, AffineVelocity, linear_q
from torchrl_sorl import BestOfNActor, ShortcutActor, ShortcutNet, SORLLoss, make_sorl_critic


def obs_td(*shape: int) -> TensorDict:
    return TensorDict(observation=torch.randn(*shape, OBS_DIM), batch_size=list(shape))


@pytest.mark.parametrize("num_steps", [1, 2, 4, 8])
def test_euler_sampling_matches_closed_form(num_steps):
    actor = ShortcutActor(AffineVelocity(alpha=-1.0))  # x <- x (1 - 1/M) at every step
    noise = torch.randn(5, ACTION_DIM)
    expected = (noise * (1 - 1 / num_steps) ** num_steps).clamp(-1, 1)
    torch.testing.assert_close(actor.sample(torch.zeros(5, OBS_DIM), num_steps=num_steps, noise=noise), expected)
    shift = ShortcutActor(AffineVelocity(c=0.25))  # x_M = x_0 + 0.25 for any M
    torch.testing.assert_close(shift.sample(torch.zeros(5, OBS_DIM), num_steps, noise), (noise + 0.25).clamp(-1, 1))


def test_time_and_step_size_inputs():
    actor = ShortcutActor(AffineVelocity(beta=1.0, gamma=1.0))  # v = t + log2 M
    noise = torch.zeros(1, ACTION_DIM)
    # M = 2: x = 0 + (0 + 1)/2 + (0.5 + 1)/2 = 1.25 -> clipped to 1; M = 1: x = 0 + 0 = 0
    torch.testing.assert_close(actor.sample(torch.zeros(1, OBS_DIM), 1, noise), torch.zeros(1, 2))
    torch.testing.assert_close(actor.sample(torch.zeros(1, OBS_DIM), 2, noise), torch.ones(1, 2))
    half = ShortcutActor(AffineVelocity(beta=0.5, gamma=0.1))  # M = 2: 0.5 * (0 + .1) + 0.5 * (.25 + .1) = 0.225
    torch.testing.assert_close(half.sample(torch.zeros(1, OBS_DIM), 2, noise), torch.full((1, 2), 0.225))


def test_actions_are_mapped_onto_the_spec_bounds():
    spec = Bounded(low=torch.tensor([0.0, -3.0]), high=torch.tensor([2.0, 3.0]), shape=(2,))
    high = ShortcutActor(AffineVelocity(c=5.0), spec=spec)
    low = ShortcutActor(AffineVelocity(c=-5.0), spec=spec)
    mid = ShortcutActor(AffineVelocity(), spec=spec)
    obs = torch.zeros(4, OBS_DIM)
    torch.testing.assert_close(high.sample(obs), spec.space.high.expand(4, 2))
    torch.testing.assert_close(low.sample(obs), spec.space.low.expand(4, 2))
    torch.testing.assert_close(mid.sample(obs, noise=torch.zeros(4, 2)), torch.tensor([[1.0, 0.0]]).expand(4, 2))
    a = spec.rand((10,))
    torch.testing.assert_close(mid.from_model_space(mid.to_model_space(a)), a)
    assert high.spec["action"] is spec


def test_num_steps_validation_and_context_manager():
    actor = ShortcutActor(AffineVelocity(), num_steps=2)
    for bad in (3, 0, -2, 6):
        with pytest.raises(ValueError, match="power of two"):
            actor.num_steps = bad
    for bad in (2.0, True, "4"):
        with pytest.raises(TypeError):
            actor.num_steps = bad
    with pytest.raises(RuntimeError), actor.steps(8):
        assert actor.num_steps == 8
        raise RuntimeError
    assert actor.num_steps == 2
    with pytest.raises(ValueError, match="power of two"):
        actor.sample(torch.zeros(OBS_DIM), num_steps=5)
    with pytest.raises(ValueError, match="noise has shape"):
        actor.sample(torch.zeros(3, OBS_DIM), noise=torch.zeros(2, ACTION_DIM))


def test_bad_construction():
    net = ShortcutNet(OBS_DIM, ACTION_DIM, hidden_sizes=(8,))
    with pytest.raises(ValueError, match="action size 3"):
        ShortcutActor(net, spec=Bounded(-1, 1, shape=(3,)), action_dim=2)
    with pytest.raises(ValueError, match="one observation key"):
        ShortcutActor(net, in_keys=["a", "b"])
    with pytest.raises(ValueError, match="deterministic"):
        ShortcutActor(net, deterministic="mean")
    with pytest.raises(ValueError, match="observation has last dimension 5"):
        ShortcutActor(net)(TensorDict(observation=torch.zeros(2, 5), batch_size=[2]))


@pytest.mark.parametrize("shape", [(), (4,), (2, 3)])
def test_any_batch_shape(shape):
    actor = ShortcutActor(ShortcutNet(OBS_DIM, ACTION_DIM, hidden_sizes=(8,)), num_steps=4)
    out = actor(obs_td(*shape))
    assert out["action"].shape == (*shape, ACTION_DIM)
    assert set(out.keys()) == {"observation", "action"}
    best = BestOfNActor(actor, make_sorl_critic(OBS_DIM, ACTION_DIM, hidden_sizes=(8,)), num_samples=3)
    out = best(obs_td(*shape))
    assert out["action"].shape == (*shape, ACTION_DIM)
    assert out["chosen_action_value"].shape == (*shape, 1)


def test_exploration_semantics():
    actor = ShortcutActor(ShortcutNet(OBS_DIM, ACTION_DIM, hidden_sizes=(8,)))
    td = obs_td(6)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a, b = actor(td.clone())["action"], actor(td.clone())["action"]
    torch.testing.assert_close(a, b)
    torch.testing.assert_close(a, actor.sample(td["observation"], noise=torch.zeros(6, ACTION_DIM)))
    with set_exploration_type(ExplorationType.RANDOM):
        c, d = actor(td.clone())["action"], actor(td.clone())["action"]
    assert not torch.allclose(c, d)
    e, f = actor(td.clone())["action"], actor(td.clone())["action"]  # no exploration type set: sampling
    assert not torch.allclose(e, f)
    sampling = ShortcutActor(actor.network, deterministic="sample")
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        g, h = sampling(td.clone())["action"], sampling(td.clone())["action"]
    assert not torch.allclose(g, h)


def test_compiles_without_graph_breaks():
    actor = ShortcutActor(ShortcutNet(OBS_DIM, ACTION_DIM, hidden_sizes=(8,)), num_steps=4)
    compiled = torch.compile(actor, fullgraph=True)
    td = obs_td(5)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        torch.testing.assert_close(compiled(td.clone())["action"], actor(td.clone())["action"])


def _pendulum_actor():
    env = GymEnv("InvertedPendulum-v5")
    obs_dim = env.observation_spec["observation"].shape[-1]
    spec = env.action_spec
    actor = ShortcutActor(ShortcutNet(obs_dim, spec.shape[-1], hidden_sizes=(16,)), spec=spec, num_steps=2)
    return env, actor.to(torch.float64), obs_dim


def test_rollout_in_a_real_mujoco_env():
    env, actor, obs_dim = _pendulum_actor()
    env.set_seed(0)
    rollout = env.rollout(20, policy=actor)
    low, high = env.action_spec.space.low, env.action_spec.space.high
    assert rollout["action"].shape[-1] == 1 and (rollout["action"] >= low).all() and (rollout["action"] <= high).all()
    assert (rollout["action"].abs() > 1).any() or actor.action_high.item() == 3.0
    critics = [c.to(torch.float64) for c in make_sorl_critic(obs_dim, 1, hidden_sizes=(16,))]
    best = BestOfNActor(actor, critics, num_samples=4)
    rollout = env.rollout(10, policy=best)
    assert rollout["chosen_action_value"].shape == (rollout.shape[0], 1)
    env.close()


def test_collector_with_both_actors():
    env, actor, obs_dim = _pendulum_actor()
    critics = [c.to(torch.float64) for c in make_sorl_critic(obs_dim, 1, hidden_sizes=(16,))]
    for policy in (actor, BestOfNActor(actor, critics, num_samples=4)):
        collector = Collector(
            lambda: GymEnv("InvertedPendulum-v5"), policy, frames_per_batch=16, total_frames=32,
            auto_register_policy_transforms=False,
        )
        batches = list(collector)
        collector.shutdown()
        assert len(batches) == 2 and batches[0].numel() == 16
        assert torch.isfinite(batches[0]["action"]).all()
    env.close()


class TargetQ(nn.Module):
    """Q = -||a - obs[:2]||^2: the best action is the first two observation entries."""

    def forward(self, observation, action):
        return -(action - observation[..., :ACTION_DIM]).pow(2).sum(-1, keepdim=True)


def _target_q():
    return TensorDictModule(TargetQ(), in_keys=["observation", "action"], out_keys=["state_action_value"])


def test_best_of_n_picks_the_argmax_and_pairs_states_correctly():
    actor = ShortcutActor(AffineVelocity())  # candidates are the noise itself (clipped)
    best = BestOfNActor(actor, _target_q(), num_samples=64, return_all_values=True)
    td = TensorDict(observation=torch.rand(3, 4, OBS_DIM) * 1.6 - 0.8, batch_size=[3, 4])
    out = best(td)
    values = out["action_value"]
    assert values.shape == (3, 4, 64)
    torch.testing.assert_close(out["chosen_action_value"].squeeze(-1), values.max(-1).values)
    independent = TargetQ()(td["observation"], out["action"])  # each state's own Q of its chosen action
    torch.testing.assert_close(out["chosen_action_value"], independent)
    plain = -(torch.randn(10_000, 3, 4, ACTION_DIM).clamp(-1, 1) - td["observation"][..., :2]).pow(2).sum(-1).mean()
    assert out["chosen_action_value"].mean() > plain + 0.5


def test_best_of_one_equals_the_plain_actor():
    actor = ShortcutActor(ShortcutNet(OBS_DIM, ACTION_DIM, hidden_sizes=(8,)), num_steps=4)
    best = BestOfNActor(actor, make_sorl_critic(OBS_DIM, ACTION_DIM, hidden_sizes=(8,)), num_samples=1)
    td = obs_td(5)
    torch.manual_seed(3)
    a = best(td.clone())["action"]
    torch.manual_seed(3)
    torch.testing.assert_close(a, actor(td.clone())["action"])


def test_runtime_knobs_change_behaviour_without_rebuilding():
    actor = ShortcutActor(AffineVelocity(alpha=-0.5), num_steps=1)  # candidates = noise / 2
    best = BestOfNActor(actor, _target_q(), num_samples=1, return_all_values=True)
    td = TensorDict(observation=torch.zeros(200, OBS_DIM), batch_size=[200])
    one = best(td.clone())["chosen_action_value"].mean()
    best.num_samples = 32
    many = best(td.clone())
    assert many["action_value"].shape == (200, 32) and many["chosen_action_value"].mean() > one
    assert best.num_steps == 1
    actor.num_steps = 2  # follows the actor ...
    assert best.num_steps == 2
    best.num_steps = 8  # ... unless set
    assert best.num_steps == 8 and actor.num_steps == 2
    torch.manual_seed(0)
    a8 = best(td.clone())["action"]
    torch.testing.assert_close(a8.abs().max(), a8.abs().max().clamp(max=1.0))
    with pytest.raises(ValueError, match="num_samples"):
        best.num_samples = 0
    with pytest.raises(ValueError, match="power of two"):
        best.num_steps = 3


def test_step_count_reaches_the_q_network_and_min_aggregation():
    actor = ShortcutActor(AffineVelocity(c=5.0))  # every candidate = 1
    members = [linear_q([0.0, 0, 0], [0.0, 0], w_k=1.0), linear_q([0.0, 0, 0], [0.0, 0], w_k=-0.5)]
    td = obs_td(2)
    for q_agg, expected in [("mean", 0.25 * 4), ("min", -0.5 * 4)]:
        best = BestOfNActor(actor, members, num_samples=2, q_agg=q_agg, num_steps=4)
        torch.testing.assert_close(best(td.clone())["chosen_action_value"], torch.full((2, 1), expected))
    with pytest.raises(ValueError, match="q_agg"):
        BestOfNActor(actor, members, q_agg="max")


def test_bad_q_networks_are_named():
    actor = ShortcutActor(AffineVelocity())
    no_action = TensorDictModule(nn.Identity(), in_keys=["observation"], out_keys=["state_action_value"])
    with pytest.raises(KeyError, match="lack the action key"):
        BestOfNActor(actor, no_action)
    no_value = TensorDictModule(TargetQ(), in_keys=["observation", "action"], out_keys=["q"])
    with pytest.raises(KeyError, match="state_action_value"):
        BestOfNActor(actor, no_value)
    with pytest.raises(TypeError, match="ShortcutActor"):
        BestOfNActor(no_value, no_value)


def test_from_loss_uses_the_live_trained_ensemble():
    actor = ShortcutActor(ShortcutNet(OBS_DIM, ACTION_DIM, hidden_sizes=(8,)))
    loss = SORLLoss(actor, make_sorl_critic(OBS_DIM, ACTION_DIM, hidden_sizes=(8,)), q_agg="min")
    SoftUpdate(loss, tau=0.01)
    best = BestOfNActor.from_loss(loss, num_samples=4)
    assert best.q_agg == "min" and best.qvalue_params is loss.qvalue_network_params
    td = obs_td(3)
    torch.manual_seed(0)
    before = best(td.clone())["chosen_action_value"]
    with torch.no_grad():
        loss.qvalue_network_params["module", "mlp", "3", "bias"].add_(10.0)
    torch.manual_seed(0)
    torch.testing.assert_close(best(td.clone())["chosen_action_value"], before + 10.0)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_observations_are_refused_and_the_check_can_be_turned_off(bad):
    actor = ShortcutActor(ShortcutNet(OBS_DIM, ACTION_DIM, hidden_sizes=(8,)))
    td = obs_td(4)
    td["observation"][2, 1] = bad
    best = BestOfNActor(actor, make_sorl_critic(OBS_DIM, ACTION_DIM, hidden_sizes=(8,)), num_samples=2)
    for policy in (actor, best):
        with pytest.raises(ValueError, match=r"observation 'observation' holds 1 NaN/inf value\(s\) of 12"):
            policy(td.clone())
    unchecked = ShortcutActor(actor.network, check_observations=False)
    assert unchecked(td.clone())["action"][2].isnan().all()  # what the check protects from


def test_non_finite_spec_bounds_and_missing_keys_are_refused():
    net = ShortcutNet(OBS_DIM, ACTION_DIM, hidden_sizes=(8,))
    for low, high in [(-float("inf"), float("inf")), (-1.0, float("nan")), (1.0, 1.0)]:
        with pytest.raises(ValueError, match="bounds must be finite with low < high"):
            ShortcutActor(net, spec=Bounded(low, high, shape=(ACTION_DIM,)))
    with pytest.raises(KeyError, match=r"ShortcutActor reads \['observation'\]"):
        ShortcutActor(net)(TensorDict(obs=torch.zeros(2, OBS_DIM), batch_size=[2]))


def test_policies_refuse_the_critic_modules_a_loss_copied_and_from_loss_ranks_with_the_trained_ones():
    """SORLLoss trains a stacked copy of the critics it is given; their modules keep the initial weights, so a
    best-of-N (or the adaptive q rule) built from them would rank with untrained critics: refused, naming from_loss."""
    from torchrl_sorl.modules import AdaptiveActor
    from torchrl_sorl.trainer import SORLUpdater

    torch.manual_seed(0)
    actor = ShortcutActor(ShortcutNet(OBS_DIM, ACTION_DIM, hidden_sizes=(8,)))
    critics = make_sorl_critic(OBS_DIM, ACTION_DIM, hidden_sizes=(8,))
    loss = SORLLoss(actor, critics)
    loss.make_value_estimator(gamma=0.99)
    batch = TensorDict({"observation": torch.randn(32, OBS_DIM), "action": torch.rand(32, ACTION_DIM) * 2 - 1,
                        ("next", "observation"): torch.randn(32, OBS_DIM), ("next", "reward"): torch.ones(32, 1),
                        ("next", "done"): torch.zeros(32, 1, dtype=torch.bool),
                        ("next", "terminated"): torch.zeros(32, 1, dtype=torch.bool)}, batch_size=[32])
    updater = SORLUpdater(loss, lr=1e-2)
    for _ in range(5):
        updater.step(batch)
    initial = TensorDict.from_modules(*critics)  # the modules' own weights: never trained
    assert not all(torch.equal(a, b) for a, b in zip(loss.qvalue_network_params.values(True, True),
                                                     initial.values(True, True), strict=True))
    for build in (lambda: BestOfNActor(actor, critics, num_samples=4),
                  lambda: BestOfNActor(actor, critics[0], num_samples=4),
                  lambda: AdaptiveActor(actor, "adaptive:q:0.01", max_steps=8, qvalue_network=critics)):
        with pytest.raises(ValueError, match=r"copied into a loss .*from_loss\(loss"):
            build()
    policy = BestOfNActor.from_loss(loss, num_samples=4)  # the trained ensemble
    assert policy.qvalue_params is loss.qvalue_network_params
    out = policy(TensorDict(observation=torch.zeros(3, OBS_DIM), batch_size=[3]))
    assert out["action"].shape == (3, ACTION_DIM)


def test_best_of_n_under_zero_noise_says_its_candidates_are_one_action(caplog):
    """Under a deterministic exploration type with deterministic='zero_noise', the N candidates all start from zero
    noise: the same action, N times the compute. Said once in the log (it was silent)."""
    from torchrl_sorl import compiling

    compiling._SAID.discard("best-of-N under zero noise")
    actor = ShortcutActor(ShortcutNet(OBS_DIM, ACTION_DIM, hidden_sizes=(8,)))
    best = BestOfNActor(actor, make_sorl_critic(OBS_DIM, ACTION_DIM, hidden_sizes=(8,)), num_samples=4,
                        return_all_values=True)
    td = TensorDict(observation=torch.randn(3, OBS_DIM), batch_size=[3])
    with caplog.at_level("WARNING"), set_exploration_type(ExplorationType.DETERMINISTIC):
        values = best(td.clone())["action_value"]
        best(td.clone())
    torch.testing.assert_close(values, values[..., :1].expand_as(values))  # the 4 candidates are one action
    assert caplog.text.count("all 4 candidates start from zero noise") == 1
    with set_exploration_type(ExplorationType.RANDOM):
        values = best(td.clone())["action_value"]
    assert (values - values[..., :1]).abs().max() > 1e-3
