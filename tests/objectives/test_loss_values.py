"""Each SORL loss term against values computed by hand from SORL.md's formulas on tiny fixed networks."""

from __future__ import annotations

import pytest
import torch
from torchrl.objectives import SoftUpdate

from tests.helpers import AffineVelocity, linear_q, make_batch
from torchrl_sorl import ShortcutActor, SORLLoss

EPS = 1e-5


def _critics():
    return [
        linear_q([1.0, 0.0, 0.0], [1.0, 1.0], w_k=0.5, b=0.0),
        linear_q([0.0, 1.0, 0.0], [-1.0, 2.0], w_k=0.0, b=1.0),
    ]


def _q0(o, a, k):
    return o[:, 0] + a[:, 0] + a[:, 1] + 0.5 * k


def _q1(o, a, k):
    return o[:, 1] - a[:, 0] + 2 * a[:, 1] + 1.0


def _loss(actor, **kwargs):
    loss = SORLLoss(actor, _critics(), **kwargs)
    loss.make_value_estimator(gamma=0.9)
    SoftUpdate(loss, tau=0.005)
    return loss


@pytest.mark.parametrize("q_agg", ["mean", "min"])
def test_td_loss_matches_hand_computation(q_agg):
    # A constant velocity of 5 makes every sampled action clip to exactly 1, so the TD target is noise-free.
    actor = ShortcutActor(AffineVelocity(c=5.0))
    loss = _loss(actor, q_agg=q_agg)
    batch = make_batch(n=5)
    value, info = loss.qvalue_loss(batch, num_steps=2)

    o, a = batch["observation"], batch["action"]
    o2, r = batch["next", "observation"], batch["next", "reward"].squeeze(-1)
    not_term = 1.0 - batch["next", "terminated"].float().squeeze(-1)
    ones = torch.ones_like(a)
    next_q = torch.stack([_q0(o2, ones, 2.0), _q1(o2, ones, 2.0)])
    agg = next_q.mean(0) if q_agg == "mean" else next_q.min(0).values
    y = r + 0.9 * not_term * agg
    q = torch.stack([_q0(o, a, 2.0), _q1(o, a, 2.0)])
    expected = ((q - y) ** 2).mean()
    torch.testing.assert_close(value, expected)
    torch.testing.assert_close(info["target_value_mean"], y.mean())
    assert info["critic_num_steps"] == 2.0


def test_q_term_is_normalised_negative_q():
    actor = ShortcutActor(AffineVelocity(c=5.0))  # policy action = 1 exactly
    loss = _loss(actor)
    batch = make_batch(n=6, seed=3)
    batch["observation"][:3, :2] -= 4.0  # mixed signs of q
    torch.manual_seed(0)
    _, info = loss.actor_loss(batch, num_steps=4)
    o = batch["observation"]
    ones = torch.ones(6, 2)
    q = (_q0(o, ones, 4.0) + _q1(o, ones, 4.0)) / 2
    assert (q > 0).any() and (q < 0).any()
    torch.testing.assert_close(info["loss_q"], 100.0 * (-q.mean() / q.abs().mean()))
    loss.normalize_q_loss = False
    _, info = loss.actor_loss(batch, num_steps=4)
    torch.testing.assert_close(info["loss_q"], 100.0 * -q.mean())


def _f(params, x, t, log2_steps):
    alpha, beta, gamma, c = params
    return alpha * x + beta * t + gamma * log2_steps + c


def test_flow_consistency_and_q_terms_match_hand_computation():
    live, target = (0.8, 0.25, 0.1, 0.2), (0.5, 0.25, 0.1, 0.2)
    actor = ShortcutActor(AffineVelocity(*target))
    loss = _loss(actor)
    with torch.no_grad():  # move the live actor away from its target copy: the teacher must be the target
        loss.actor_network_params["network", "alpha"].fill_(live[0])
    n, k = 7, 2
    batch = make_batch(n=n, seed=1)
    a = batch["action"].clamp(-1 + EPS, 1 - EPS)
    o = batch["observation"]

    torch.manual_seed(123)
    _, info = loss.actor_loss(batch, num_steps=k)

    torch.manual_seed(123)  # replay the draws in the order the loss makes them
    t = torch.randint(8, (n, 1)).float() / 8
    x0 = torch.randn(n, 2)
    x_t = (1 - (1 - EPS) * t) * x0 + t * a
    flow = ((_f(live, x_t, t, 3.0) - (a - (1 - EPS) * x0)) ** 2).mean()

    log2 = torch.tensor([2, 2, 1, 1, 0, 0, 0], dtype=torch.float32).unsqueeze(-1)  # 7 // 3 = 2 each, pad d=1
    steps = 2.0**log2
    t = torch.floor(torch.rand(n, 1) * steps) / steps
    x0 = torch.randn(n, 2)
    x_t = (1 - (1 - EPS) * t) * x0 + t * a
    h = 1.0 / (2 * steps)
    v1 = _f(target, x_t, t, log2 + 1)
    v2 = _f(target, x_t + h * v1, t + h, log2 + 1)
    consistency = ((_f(live, x_t, t, log2) - (v1 + v2) / 2) ** 2).mean()

    x = torch.randn(n, 2)
    for i in range(k):
        x = x + _f(live, x, i / k, 1.0) / k
    x = x.clamp(-1, 1)
    q = (_q0(o, x, 2.0) + _q1(o, x, 2.0)) / 2

    torch.testing.assert_close(info["flow_mse"], flow)
    torch.testing.assert_close(info["loss_flow"], 10 * flow)
    torch.testing.assert_close(info["consistency_mse"], consistency)
    torch.testing.assert_close(info["loss_consistency"], 10 * consistency)
    torch.testing.assert_close(info["loss_q"], -100 * q.mean() / q.abs().mean())
    torch.testing.assert_close(info["policy_data_mse"], ((x - a) ** 2).mean())


def test_coefficients_scale_their_terms():
    actor = ShortcutActor(AffineVelocity(0.3, 0.1, 0.1, 0.0))
    batch = make_batch(n=9)
    infos = []
    for coefs in [(10.0, 10.0, 100.0), (1.0, 2.0, 3.0)]:
        loss = _loss(actor, bc_flow_coef=coefs[0], consistency_coef=coefs[1], q_loss_coef=coefs[2])
        torch.manual_seed(0)
        infos.append(loss.actor_loss(batch, num_steps=1)[1])
    for key, ratio in [("loss_flow", 10.0), ("loss_consistency", 5.0), ("loss_q", 100 / 3)]:
        torch.testing.assert_close(infos[0][key], ratio * infos[1][key])


def test_consistency_ladder_follows_the_reference():
    loss = _loss(ShortcutActor(AffineVelocity()))
    assert loss.consistency_log2_steps(256).tolist() == [2] * 85 + [1] * 85 + [0] * 86
    loss16 = _loss(ShortcutActor(AffineVelocity()), denoise_timesteps=16)
    assert loss16.consistency_log2_steps(8).tolist() == [3, 3, 2, 2, 1, 1, 0, 0]
    assert loss.k_values == [1, 2, 4, 8]


def test_action_bounds_are_mapped_to_model_space():
    from torchrl.data import Bounded

    spec = Bounded(low=torch.tensor([0.0, -2.0]), high=torch.tensor([2.0, 2.0]), shape=(2,))
    actor = ShortcutActor(AffineVelocity(c=5.0), spec=spec)  # model action 1 -> env action = high
    loss = _loss(actor)
    batch = make_batch(n=4)
    batch["action"] = torch.tensor([[0.0, -2.0], [2.0, 2.0], [1.0, 0.0], [0.5, 1.0]])
    model = loss._model_space_data_action(batch)
    torch.testing.assert_close(model, torch.tensor([[-1 + EPS, -1 + EPS], [1 - EPS, 1 - EPS], [0.0, 0.0], [-0.5, 0.5]]))
    torch.manual_seed(0)
    _, info = loss.actor_loss(batch, num_steps=1)
    high = torch.tensor([[2.0, 2.0]]).expand(4, 2)
    o = batch["observation"]
    q = (_q0(o, high, 1.0) + _q1(o, high, 1.0)) / 2  # the Q term sees env-space actions
    torch.testing.assert_close(info["loss_q"], -100 * q.mean() / q.abs().mean())
