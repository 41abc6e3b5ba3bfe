"""Our networks compute what the authors' Flax networks compute, given the same weights.

The Flax -> ours mapping is the one the collapse study's transplant uses (scripts/transplant.py). The fixture
``data/flax_reference_networks.npz`` was written by ``scripts/reference_network_fixture.py`` from
the reference's own ``utils/networks.py`` (``ShortcutModel``, 2-member ``Value``; 4 x 64, jax 0.10.2 /
flax 0.12.8), with every bias and LayerNorm scale moved off its initial value.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torch import nn

from torchrl_sorl import ShortcutNet, make_sorl_critic
from torchrl_sorl.modules.ensemble import ensemble_values
from torchrl_sorl.modules.networks import MLP

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "scripts"))
from transplant import flax_mlp_state  # noqa: E402  (the collapse study's weight transplant; scripts/ is no package)

FIXTURE = Path(__file__).parent / "data" / "flax_reference_networks.npz"
HIDDEN = (64, 64, 64, 64)
ATOL = 1e-5  # float32 through 5 layers; the max deviation seen is ~1e-6


@pytest.fixture(scope="module")
def reference() -> dict[str, torch.Tensor]:
    with np.load(FIXTURE) as data:
        return {k: torch.from_numpy(data[k]) for k in data.files}


def _load_flax_mlp(mlp: nn.Sequential, ref: dict[str, torch.Tensor], prefix: str, member: int | None) -> None:
    """Copy Flax ``Dense_i`` / ``LayerNorm_i`` into our Sequential with the study's transplant mapping."""
    flat = {k: v.numpy() if member is None else v[member].numpy() for k, v in ref.items() if k.startswith(prefix)}
    mlp.load_state_dict(flax_mlp_state(flat, prefix, mlp))


def _actor(reference, **kwargs) -> ShortcutNet:
    net = ShortcutNet(reference["obs"].shape[-1], reference["x"].shape[-1], hidden_sizes=HIDDEN)
    if kwargs:
        net.mlp = MLP(net.mlp[0].in_features, net.action_dim, hidden_sizes=HIDDEN, **kwargs)
    _load_flax_mlp(net.mlp, reference, "actor/mlp", None)
    return net


def _critic_values(reference) -> torch.Tensor:
    obs_dim, action_dim = reference["obs"].shape[-1], reference["action"].shape[-1]
    critics = make_sorl_critic(obs_dim, action_dim, hidden_sizes=HIDDEN)
    for member, critic in enumerate(critics):
        _load_flax_mlp(critic.module.mlp, reference, "critic/value_net", member)
    params = TensorDict.from_modules(*critics, as_module=True)
    td = TensorDict(observation=reference["obs"], action=reference["action"], num_steps=reference["num_steps"],
                    batch_size=[reference["obs"].shape[0]])
    return ensemble_values(critics[0], params, td, "state_action_value").squeeze(-1)


def test_shortcut_net_equals_the_reference_actor(reference):
    with torch.no_grad():
        ours = _actor(reference)(reference["obs"], reference["x"], reference["t"], reference["log2_steps"])
    torch.testing.assert_close(ours, reference["velocity"], atol=ATOL, rtol=1e-5)


def test_critic_ensemble_equals_the_reference_value_ensemble(reference):
    with torch.no_grad():
        ours = _critic_values(reference)
    assert ours.shape == reference["q"].shape == (2, reference["obs"].shape[0])
    torch.testing.assert_close(ours, reference["q"], atol=ATOL, rtol=1e-5)


def test_the_comparison_tells_exact_gelu_from_flax_gelu(reference):
    """The fixture discriminates: the exact erf GELU (our old default) misses the reference by far more."""
    with torch.no_grad():
        exact = _actor(reference, activation=nn.GELU)(
            reference["obs"], reference["x"], reference["t"], reference["log2_steps"]
        )
    assert (exact - reference["velocity"]).abs().max() > 10 * ATOL


def test_the_transplant_round_trips_a_sorl_loss_through_the_authors_layout():
    """scripts/transplant.py: our four networks -> the authors' flat Flax layout -> another loss, unchanged."""
    from torchrl.data import Bounded
    from transplant import flax_from_loss, load_flax_into_loss

    from torchrl_sorl.methods import SORL

    spec = Bounded(-torch.ones(2), torch.ones(2), shape=(2,))
    network = {"actor_hidden": [8, 8], "actor_layer_norm": False, "critic_hidden": [8, 8], "critic_layer_norm": True}
    torch.manual_seed(0)
    loss = {"name": "sorl", "discount": 0.99, "max_k_backprop": 4, "num_qvalue_nets": 2}
    source, dest = (SORL.build_loss(3, spec, network, loss) for _ in range(2))
    flat = flax_from_loss(source)
    assert flat["modules_critic/value_net/Dense_0/kernel"].shape == (2, 3 + 2 + 1, 8)  # [E, in, out]
    assert flat["modules_actor/mlp/Dense_2/kernel"].shape == (8, 2)
    load_flax_into_loss(dest, flat)
    for name, value in source.state_dict().items():
        torch.testing.assert_close(dest.state_dict()[name], value, rtol=0, atol=0)
