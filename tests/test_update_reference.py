"""Our reference-mode update computes what the authors' ``SORLAgent.update`` computes, update for update.

The fixture ``fixtures/flax_reference_update.npz`` was written by ``scripts/reference_update_fixture.py`` from
the reference's own ``agents/sorl.py`` (jax 0.10.2 / flax 0.12.8, checkout cc060ac): its parameters before and
after 4 jitted updates on random batches (4 x 32 networks, lr 1e-3, tau 0.02, batch 50), each update's losses,
and each update's random draws, re-derived from the agent's key. Here the draws replace our loss's own
(``draw_num_steps`` / ``draw_critic_noise`` / ``draw_actor_noise``) and our ``SORLUpdater`` in
``optimizer="reference"`` with ``detach_next_action=False`` runs the same 4 updates from the same weights.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_sorl import ShortcutActor, ShortcutNet, SORLLoss, make_sorl_critic
from torchrl_sorl.trainer import SORLUpdater

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))
from transplant import NETWORKS, flax_from_loss, load_flax_into_loss  # noqa: E402  (scripts/ is no package)

FIXTURE = Path(__file__).parent / "fixtures" / "flax_reference_update.npz"
HIDDEN, LR, TAU = (32, 32, 32, 32), 1e-3, 0.02
#: Adam's first steps move each weight by about lr whatever the gradient's size, so float32 rounding in a
#: near-zero gradient can flip a step; the bound is far below lr (1e-3), and every loss must agree to 1e-5.
PARAM_ATOL, LOSS_RTOL = 2e-5, 1e-5  # measured: 2.4e-7 on the weights after 4 updates


@pytest.fixture(scope="module")
def reference() -> dict[str, np.ndarray]:
    with np.load(FIXTURE) as data:
        return {k: data[k] for k in data.files}


def _updates(reference: dict[str, np.ndarray]) -> int:
    return len({k.split("/")[0] for k in reference if k.startswith("update")})


def _under(reference: dict[str, np.ndarray], prefix: str) -> dict[str, np.ndarray]:
    """The fixture's entries under ``prefix``, keyed by the rest of their path."""
    return {k.removeprefix(prefix): v for k, v in reference.items() if k.startswith(prefix)}


def _batch(reference, u: int) -> TensorDict:
    b = {k: torch.from_numpy(v) for k, v in _under(reference, f"update{u}/batch/").items()}
    n = b["observations"].shape[0]
    return TensorDict({
        "observation": b["observations"], "action": b["actions"],
        ("next", "observation"): b["next_observations"], ("next", "reward"): b["rewards"].unsqueeze(-1),
        ("next", "terminated"): (b["masks"] == 0).unsqueeze(-1), ("next", "done"): (b["masks"] == 0).unsqueeze(-1),
    }, batch_size=[n])


def _replay_draws(loss: SORLLoss, reference, u: int) -> None:
    """Make ``loss`` draw update ``u``'s recorded numbers instead of its own."""
    d = _under(reference, f"update{u}/draw/")
    steps = iter([int(d["critic_k"]), int(d["actor_k"])])  # the updater draws the critic's k first
    sections = 2.0 ** d["consistency_log2_d"]
    assert np.array_equal(d["consistency_log2_d"], loss.consistency_log2_steps(len(sections)).numpy())
    u_mid = (d["consistency_t"] + 0.5) / sections  # floor(u * sections) is the reference's integer time
    loss.draw_num_steps = lambda: next(steps)
    loss.draw_critic_noise = lambda action: {"next_x0": torch.from_numpy(d["next_x0"])}
    loss.draw_actor_noise = lambda action: {
        "flow_t": torch.from_numpy(d["flow_t"]).long().unsqueeze(-1), "flow_x0": torch.from_numpy(d["flow_x0"]),
        "consistency_u": torch.from_numpy(u_mid).float().unsqueeze(-1),
        "consistency_x0": torch.from_numpy(d["consistency_x0"]), "policy_x0": torch.from_numpy(d["policy_x0"]),
    }


def _our_update(reference, fused: bool, detach_next_action: bool = False) -> tuple[SORLLoss, list[dict]]:
    obs_dim, action_dim = reference["update0/batch/observations"].shape[-1], reference["update0/batch/actions"].shape[-1]
    loss = SORLLoss(ShortcutActor(ShortcutNet(obs_dim, action_dim, hidden_sizes=HIDDEN)),
                    make_sorl_critic(obs_dim, action_dim, hidden_sizes=HIDDEN), detach_next_action=detach_next_action)
    loss.make_value_estimator(gamma=0.99)
    load_flax_into_loss(loss, _under(reference, "before/"))
    updater = SORLUpdater(loss, lr=LR, tau=TAU, grad_clip_norm=1.0, optimizer="reference", fused=fused)
    metrics = []
    for u in range(_updates(reference)):
        _replay_draws(loss, reference, u)
        metrics.append(updater.step(_batch(reference, u)))
    return loss, metrics


@pytest.fixture(scope="module", params=[True, False], ids=["plain-tensors", "modules"])
def ours(request, reference):
    return _our_update(reference, request.param)


def test_every_update_computes_the_reference_losses(reference, ours):
    _, metrics = ours
    for u, m in enumerate(metrics):
        info = {k: float(v) for k, v in _under(reference, f"update{u}/info/").items()}
        got = {"critic_loss": m["critic/loss"], "bc_flow_loss": m["actor/flow_mse"],
               "consistency_loss": m["actor/consistency_mse"], "q_loss": m["actor/loss_q"] / 100.0,
               "actor_loss": m["actor/loss"]}
        for name, value in got.items():
            assert math.isclose(float(value), info[name], rel_tol=LOSS_RTOL, abs_tol=1e-6), (u, name, float(value),
                                                                                              info[name])


def _worst(reference, loss: SORLLoss) -> dict[str, float]:
    """The largest deviation from the reference's final parameters, per Flax parameter path."""
    after = flax_from_loss(loss)
    assert {path.split("/")[0] for path in after} == {theirs.split("/")[0] for *_, theirs in NETWORKS}
    worst = {}
    for path, value in after.items():
        expected = reference[f"after/{path}"]
        assert value.shape == expected.shape, path
        worst[path] = float(np.abs(value - expected).max())
    return worst


def test_after_the_updates_every_network_and_target_equals_the_reference(reference, ours):
    loss, _ = ours
    worst = _worst(reference, loss)
    moved = max(float(np.abs(reference[f"after/{p}"] - reference[f"before/{p}"]).max()) for p in worst)
    assert moved > 100 * PARAM_ATOL  # the updates moved the weights by far more than the tolerance
    assert max(worst.values()) < PARAM_ATOL, sorted(worst.items(), key=lambda kv: -kv[1])[:5]


def test_the_comparison_tells_a_detached_next_action_from_the_reference(reference):
    """The fixture discriminates: keeping the TD loss's gradient off the actor (our separate mode's default)
    misses the reference's weights by over 100 times the tolerance (measured: 7e-3 against 2.4e-7)."""
    loss, _ = _our_update(reference, fused=True, detach_next_action=True)
    assert max(_worst(reference, loss).values()) > 100 * PARAM_ATOL

