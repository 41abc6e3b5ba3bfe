"""TorchRL's FQLLoss and our FQLUpdater against the FQL reference's formulas (seohongpark/fql, agents/fql.py),
computed by hand on tiny linear networks with the same random draws."""

from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import FlowMatchingPolicy, OneStepPolicy
from torchrl.objectives import FQLLoss, SoftUpdate

from tests.helpers import make_batch
from torchrl_sorl.baselines import FQLUpdater, fql_loss_terms

OBS, ACT, ALPHA, GAMMA = 3, 2, 3.0, 0.9


def _linear(in_features: int, out_features: int, seed: int) -> nn.Linear:
    layer = nn.Linear(in_features, out_features)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        layer.weight.copy_(torch.randn(out_features, in_features, generator=g) * 0.5)
        layer.bias.copy_(torch.randn(out_features, generator=g) * 0.5)
    return layer


def _loss(q_aggregation: str = "mean", normalize_q_loss: bool = False) -> FQLLoss:
    critics = [TensorDictModule(_Q(_linear(OBS + ACT, 1, 10 + i)), in_keys=["observation", "action"],
                                out_keys=["state_action_value"]) for i in range(2)]
    loss = FQLLoss(FlowMatchingPolicy(_linear(OBS + ACT + 1, ACT, 1), ACT, num_steps=10),
                   OneStepPolicy(_linear(OBS + ACT, ACT, 2), ACT), critics, alpha=ALPHA,
                   q_aggregation=q_aggregation, normalize_q_loss=normalize_q_loss)
    SoftUpdate(loss, tau=0.005)  # target parameters without an updater warn
    return loss.make_value_estimator(gamma=GAMMA)


class _Q(nn.Module):
    def __init__(self, layer: nn.Linear) -> None:
        super().__init__()
        self.layer = layer

    def forward(self, observation, action):
        return self.layer(torch.cat([observation, action], -1))


def _nets(loss: FQLLoss):
    """Plain functions of the loss's current parameters: flow velocity, one-step policy, each critic."""
    flow, actor = loss.flow_policy_params.detach(), loss.actor_network_params.detach()
    critic = loss.qvalue_network_params.detach()

    def velocity(o, x, t):
        p = flow["module", "velocity_network"]
        return torch.cat([o, x, t], -1) @ p["weight"].T + p["bias"]

    def one_step(o, z):
        p = actor["module", "network"]
        return torch.cat([o, z], -1) @ p["weight"].T + p["bias"]

    def q(i, o, a, params=critic):
        p = params["module", "layer"]
        return (torch.cat([o, a], -1) @ p["weight"][i].T + p["bias"][i]).squeeze(-1)

    return velocity, one_step, q


def _term(name: str, seed: int, **loss_kwargs):
    """``loss.<name>(batch)``'s value on a fresh tiny loss, the torch RNG then reset so the test redraws the same."""
    loss, batch = _loss(**loss_kwargs), make_batch(n=7, seed=seed)
    torch.manual_seed(seed)
    value = getattr(loss, name)(batch)
    torch.manual_seed(seed)
    return value[0] if isinstance(value, tuple) else value, batch, _nets(loss), loss


def test_flow_loss_is_continuous_time_flow_matching():
    value, batch, (velocity, _, _), _ = _term("flow_loss", 0)
    a, o = batch["action"], batch["observation"]
    x0 = torch.randn_like(a)
    t = torch.rand(7, 1)
    expected = ((velocity(o, (1 - t) * x0 + t * a, t) - (a - x0)) ** 2).mean()
    torch.testing.assert_close(value, expected)


@pytest.mark.parametrize("normalize", [False, True])
def test_actor_loss_is_distillation_to_ten_euler_steps_minus_mean_q(normalize):
    value, batch, (velocity, one_step, q), _ = _term("actor_loss", 1, normalize_q_loss=normalize)
    o = batch["observation"]
    z = torch.randn(7, ACT)
    x = z
    for i in range(10):
        x = x + velocity(o, x, torch.full((7, 1), i / 10)) / 10
    target = x.clamp(-1, 1)  # the reference clips the flow's actions
    mu = one_step(o, z)  # distilled unclipped, scored clipped
    qs = (q(0, o, mu.clamp(-1, 1)) + q(1, o, mu.clamp(-1, 1))) / 2  # the mean over critics, whatever q_agg
    q_loss = -qs.mean() / (qs.abs().mean() if normalize else 1.0)
    torch.testing.assert_close(value, ALPHA * ((mu - target) ** 2).mean() + q_loss)


@pytest.mark.parametrize("q_agg", ["mean", "min"])
def test_critic_loss_bootstraps_from_the_target_critics_at_the_one_step_action(q_agg):
    value, batch, (_, one_step, q), loss = _term("qvalue_loss", 2, q_aggregation=q_agg)
    o, a, o2 = batch["observation"], batch["action"], batch["next", "observation"]
    a2 = one_step(o2, torch.randn(7, ACT)).clamp(-1, 1)
    target = loss.target_qvalue_network_params.detach()
    next_q = torch.stack([q(0, o2, a2, target), q(1, o2, a2, target)])
    mask = 1.0 - batch["next", "terminated"].float().squeeze(-1)  # OGBench's masks
    y = batch["next", "reward"].squeeze(-1) + GAMMA * mask * (next_q.mean(0) if q_agg == "mean" else next_q.min(0).values)
    expected = ((torch.stack([q(0, o, a), q(1, o, a)]) - y) ** 2).mean()
    torch.testing.assert_close(value, expected)


def test_each_term_reaches_only_its_own_network():
    owners = {"flow/loss": "flow_policy", "actor/loss": "actor_network", "critic/loss": "qvalue_network"}
    for term, owner in owners.items():
        loss = _loss()
        fql_loss_terms(loss, make_batch(n=7))[term].backward()
        for name in owners.values():
            grads = [p.grad for p in getattr(loss, f"{name}_params").values(True, True)]
            assert any(g is not None and g.abs().sum() > 0 for g in grads) == (name == owner), (term, name)


@pytest.mark.parametrize("mode", ["reference", "separate"])
def test_one_update_is_adam_on_the_summed_loss_and_a_polyak_target(mode):
    loss, twin, batch = _loss(), _loss(), make_batch(n=7, seed=3)  # _loss() is deterministic: twin == loss
    tau, lr = 0.1, 1e-2
    before = {name: getattr(loss, f"{name}_params").detach().clone()
              for name in ("flow_policy", "actor_network", "qvalue_network", "target_qvalue_network")}
    torch.manual_seed(4)
    FQLUpdater(loss, lr=lr, tau=tau, optimizer=mode).step(batch.clone())
    # by hand: the gradient of the three terms at the pre-step parameters; Adam's first step is -lr * g / |g|
    torch.manual_seed(4)
    terms = fql_loss_terms(twin, batch.clone())
    (terms["flow/loss"] + terms["actor/loss"] + terms["critic/loss"]).backward()
    for name in ("flow_policy", "actor_network", "qvalue_network"):
        for key, p in getattr(twin, f"{name}_params").items(True, True):
            step = 0.0 if p.grad is None else lr * p.grad / (p.grad.abs() + 1e-8)  # action bounds are buffers
            expected = before[name][key] - step
            torch.testing.assert_close(getattr(loss, f"{name}_params")[key], expected, msg=f"{name} {key}")
    # the reference averages the target towards the pre-step critic, TorchRL's SoftUpdate towards the updated one
    source = before["qvalue_network"] if mode == "reference" else loss.qvalue_network_params.detach()
    for key, value in loss.target_qvalue_network_params.items(True, True):
        torch.testing.assert_close(value, (1 - tau) * before["target_qvalue_network"][key] + tau * source[key])


def test_updater_refuses_the_other_mode_s_state():
    loss = _loss()
    with pytest.raises(ValueError, match="saved with the other optimizer mode"):
        FQLUpdater(loss, optimizer="separate").load_state_dict(FQLUpdater(_loss()).state_dict())


@pytest.mark.parametrize("mode", ["reference", "separate"])
@pytest.mark.parametrize("bad", ["batch", "reward_scale"])
def test_a_non_finite_update_is_refused_and_changes_nothing(mode, bad):
    """SORLUpdater's finite-update guard on FQL: a NaN row, or a finite batch whose losses overflow, is refused
    by name and leaves the networks, the target and Adam's state as they were (one good update first, so Adam
    has state to keep)."""
    from torchrl_sorl.update import NonFiniteUpdateError

    loss = _loss()
    updater = FQLUpdater(loss, lr=1e-2, optimizer=mode)
    updater.step(make_batch(n=7, seed=1))
    before = {k: v.detach().clone() for k, v in loss.state_dict().items()}
    adam = [{k: v.clone() if torch.is_tensor(v) else v for k, v in state.items()}
            for opt in updater.optimizers.values() for state in opt.state.values()]
    batch = make_batch(n=7, seed=2)
    if bad == "batch":
        batch["observation"][3, 1] = float("nan")
        match = r"non-finite batch at step 2: key 'observation' row 3 holds nan"
    else:
        batch["next", "reward"] *= 1e38  # finite, but the TD error squared overflows
        match = r"non-finite loss at step 2: critic/loss=inf"
    with pytest.raises(NonFiniteUpdateError, match=match):
        updater.step(batch)
    for key, value in loss.state_dict().items():
        assert torch.equal(value, before[key]), key
    after = [state for opt in updater.optimizers.values() for state in opt.state.values()]
    assert len(after) == len(adam)
    for saved, state in zip(adam, after, strict=True):
        assert all(torch.equal(saved[k], state[k]) for k in saved), "Adam state changed"
    assert updater.completed_updates == 1
    updater.step(make_batch(n=7, seed=3))  # and it goes on
    assert updater.completed_updates == 2


def test_fql_is_refused_for_an_env_acting_beyond_unit_bounds():
    """FQL's networks and one-step policy act in [-1, 1]; SORL's actor maps the spec's bounds, FQL's does not."""
    from torchrl.data import Bounded

    from torchrl_sorl.methods import FQL

    net = {"actor_hidden": [8], "critic_hidden": [8], "actor_layer_norm": False, "critic_layer_norm": True}
    assert FQL.build_loss(3, Bounded(-1, 1, shape=(2,)), net, {"name": "fql", "alpha": 10.0}).alpha == 10.0
    with pytest.raises(ValueError, match=r"loss=fql acts in \[-1, 1\].*bounds are \[-2.0\] .. \[2.0\].*loss=sorl"):
        FQL.build_loss(3, Bounded(-2, 2, shape=(1,)), net, {"name": "fql", "alpha": 10.0})
