"""FastPolicy gives the plain actors' actions for the same noise, eager and compiled."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from tests.helpers import ACTION_DIM, OBS_DIM
from torchrl_sorl import BestOfNActor, ShortcutActor, ShortcutNet, make_sorl_critic
from torchrl_sorl.modules.fast import FastPolicy
from torchrl_sorl.modules.stacked import FunctionalShortcut


def make_actor(num_steps: int = 4) -> ShortcutActor:
    torch.manual_seed(0)
    return ShortcutActor(ShortcutNet(OBS_DIM, ACTION_DIM, hidden_sizes=(16, 16)), num_steps=num_steps)


def outputs(policy, batch_shape, seed: int = 3) -> TensorDict:
    td = TensorDict(observation=torch.randn(*batch_shape, OBS_DIM, generator=torch.Generator().manual_seed(1)),
                    batch_size=batch_shape)
    torch.manual_seed(seed)
    with torch.no_grad():
        return policy(td)


def assert_same(plain: TensorDict, fast: TensorDict) -> None:
    assert plain.keys() == fast.keys()
    for key in plain.keys():
        torch.testing.assert_close(fast[key], plain[key], atol=1e-5, rtol=1e-5, msg=key)


@pytest.mark.parametrize("num_steps", [1, 4])
@pytest.mark.parametrize("batch_shape", [(), (5,), (2, 3)])
def test_fast_shortcut_actor_matches_the_plain_one(num_steps, batch_shape):
    actor = make_actor(num_steps)
    assert_same(outputs(actor, batch_shape), outputs(FastPolicy(actor, compile=False), batch_shape))


@pytest.mark.parametrize(("q_agg", "verifier"),
                         [("mean", "argmax"), ("min", "argmax"), ("mean", "lcb:0.5"), ("min", "margin:0.05"),
                          ("mean", "consensus:0.05"), ("mean", "improve:1")])
@pytest.mark.parametrize("batch_shape", [(), (3,), (2, 2)])
def test_fast_best_of_n_matches_the_plain_one(q_agg, verifier, batch_shape):
    actor = make_actor(2)
    policy = BestOfNActor(actor, make_sorl_critic(OBS_DIM, ACTION_DIM, hidden_sizes=(16,)), num_samples=6,
                          q_agg=q_agg, verifier=verifier, return_all_values=True)
    assert_same(outputs(policy, batch_shape), outputs(FastPolicy(policy, compile=False), batch_shape))


@pytest.mark.slow  # torch.compile: a minute or more on a CPU
def test_compiled_best_of_n_matches_and_follows_training_and_settings():
    actor = make_actor(2)
    policy = BestOfNActor(actor, make_sorl_critic(OBS_DIM, ACTION_DIM, hidden_sizes=(16,)), num_samples=4)
    fast = FastPolicy(policy)
    assert_same(outputs(policy, (3,)), outputs(fast, (3,)))
    with torch.no_grad():  # weights changed in place (as an optimiser does) are seen
        next(actor.parameters()).add_(0.5)
    policy.num_steps = 4
    assert_same(outputs(policy, (3,)), outputs(fast, (3,)))


def test_compiled_policy_has_room_for_a_graph_per_sweep_cell():
    """torch.compile runs a function eagerly past its recompile limit (8 graphs by default, shared by every
    FastPolicy): the trainer's M x N sweep alone needs 20, so a compiled FastPolicy raises it."""
    # torch's default whatever ran before; config.patch restores it after (pytest's monkeypatch deletes the
    # entry on undo, which hides it from torch.compile for the rest of the session)
    with torch._dynamo.config.patch(recompile_limit=8):
        FastPolicy(make_actor(), compile=True)  # compiles lazily: construction only sets the limit
        assert torch._dynamo.config.recompile_limit >= 5 * 4 * 2


def test_deterministic_exploration_starts_from_zero_noise_as_the_actor():
    actor = make_actor()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert_same(outputs(actor, (4,), seed=1), outputs(FastPolicy(actor, compile=False), (4,), seed=2))


def test_unsupported_policies_and_networks_are_refused():
    with pytest.raises(TypeError, match="ShortcutActor or a BestOfNActor"):
        FastPolicy(torch.nn.Linear(2, 2))
    with pytest.raises(TypeError, match="ShortcutNet"):
        FunctionalShortcut(torch.nn.Linear(2, 2))


def test_bf16_fast_actor_stays_close_and_follows_training():
    actor = make_actor(4)
    fast = FastPolicy(actor, compile=False, precision="bf16")
    torch.testing.assert_close(outputs(fast, (8,))["action"], outputs(actor, (8,))["action"], atol=0.05, rtol=0)
    with torch.no_grad():
        for p in actor.parameters():
            p.mul_(1.5)
    torch.testing.assert_close(outputs(fast, (8,))["action"], outputs(actor, (8,))["action"], atol=0.05, rtol=0)
    policy = BestOfNActor(actor, make_sorl_critic(OBS_DIM, ACTION_DIM, hidden_sizes=(16,)), num_samples=4)
    out = outputs(FastPolicy(policy, compile=False, precision="bf16"), (3,))
    assert out["action"].dtype == torch.float32 and out["chosen_action_value"].shape == (3, 1)
    with pytest.raises(ValueError, match="precision must be one of"):
        FastPolicy(actor, precision="fp16")


def test_an_observation_of_another_width_is_named_with_both_widths():
    """A matmul shape error before; the same check as the updater's batch check (modules/inputs.check_last_dim)."""
    policy = BestOfNActor(make_actor(), make_sorl_critic(OBS_DIM, ACTION_DIM, hidden_sizes=(16,)), num_samples=2)
    for fast in (FastPolicy(make_actor(), compile=False), FastPolicy(policy, compile=False)):
        td = TensorDict(observation=torch.zeros(4, OBS_DIM + 2), batch_size=[4])
        with pytest.raises(ValueError, match=r"key 'observation' has last dimension 5 \(shape \(4, 5\)\), expected 3"):
            fast(td)


def test_bf16_on_a_cpu_without_bf16_units_says_once_that_it_is_slower(caplog, monkeypatch):
    from torchrl_sorl import SORLLoss, compiling
    from torchrl_sorl.trainer import SORLUpdater

    if compiling.cpu_has_bf16_units():
        pytest.skip("this CPU has bf16 units: nothing to say")
    monkeypatch.setattr(compiling, "_SAID", set())  # other tests may have said it already
    for _ in range(2):
        FastPolicy(make_actor(), compile=False, precision="bf16")
        actor = ShortcutActor(ShortcutNet(OBS_DIM, ACTION_DIM, hidden_sizes=(8,)))
        SORLUpdater(SORLLoss(actor, make_sorl_critic(OBS_DIM, ACTION_DIM, hidden_sizes=(8,))), precision="bf16")
    said = [r for r in caplog.records if r.levelname == "WARNING" and "precision='bf16' on a CPU" in r.message]
    assert [r.message.split(":")[0] for r in said] == ["FastPolicy", "SORLUpdater"]
    assert "slower than fp32" in said[0].message
    caplog.clear()
    FastPolicy(make_actor(), compile=False)  # fp32: no word
    assert not caplog.records
