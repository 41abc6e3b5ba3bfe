"""SORLUpdater(fused=True) computes what the plain path computes: same losses, metrics and parameters."""

from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential

from tests.helpers import ACTION_DIM, OBS_DIM, make_batch
from tests.test_learning import STEPS, bimodal_dataset, make_loss, mode_stats
from torchrl_sorl import ShortcutActor, ShortcutNet, SORLLoss, make_sorl_critic
from torchrl_sorl.compiling import cpu_has_bf16_units
from torchrl_sorl.trainer import SORLUpdater

LR, TAU = 1e-3, 0.1


def bf16_emulated_is_slow(test):
    """Mark ``test`` slow (opt-in) on a CPU without bf16 matrix units, where bf16 is emulated."""
    return test if cpu_has_bf16_units() else pytest.mark.slow(test)


def make_updater(optimizer: str, detach_next_action: bool = True, q_agg: str = "mean", fused: bool = False,
                 **kwargs) -> SORLUpdater:
    torch.manual_seed(0)
    actor = ShortcutActor(ShortcutNet(OBS_DIM, ACTION_DIM, hidden_sizes=(32, 32)))
    critic = make_sorl_critic(OBS_DIM, ACTION_DIM, hidden_sizes=(32, 32))
    loss = SORLLoss(actor, critic, detach_next_action=detach_next_action, q_agg=q_agg)
    loss.make_value_estimator(gamma=0.99)
    return SORLUpdater(loss, lr=LR, tau=TAU, optimizer=optimizer, fused=fused, **kwargs)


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


@pytest.mark.slow  # compiles the losses with the reduction inputs (a TensorDict) passed into the graphs
def test_compiled_fused_update_weights_and_masks_as_the_plain_update():
    def weighted(step):
        batch = make_batch(n=12, seed=step)
        batch.set("priority_weight", torch.rand(12, generator=torch.Generator().manual_seed(step)) + 0.5)
        batch.set("shifted_valid", (torch.arange(12) % 4 != 0).unsqueeze(-1))
        return batch

    plain, compiled = make_updater("separate"), make_updater("separate", fused=True, compile=True)
    for updater in (plain, compiled):
        for step in range(4):
            torch.manual_seed(100 + step)
            updater.step(weighted(step))
    assert_same_state(plain, compiled, atol=1e-4)


@pytest.mark.parametrize("optimizer", ["reference", "separate"])
def test_bf16_update_runs_and_stays_close_to_fp32(optimizer):
    fp32 = make_updater(optimizer, fused=True)
    bf16 = make_updater(optimizer, fused=True, precision="bf16")
    for m32, m16 in zip(run(fp32), run(bf16), strict=True):
        for key in ("critic/loss", "actor/loss_flow", "actor/loss_consistency", "actor/q_policy_mean"):
            torch.testing.assert_close(m16[key], m32[key], atol=0.05, rtol=0.05, msg=key)
    for key, value in fp32.loss.state_dict().items():  # fp32 master weights, moved alike
        assert bf16.loss.state_dict()[key].dtype == torch.float32
        torch.testing.assert_close(bf16.loss.state_dict()[key], value, atol=5e-3, rtol=0.05, msg=key)


@bf16_emulated_is_slow
def test_bf16_fused_update_learns():
    """test_learning's behaviour-cloning check, trained by the whole fused bf16 update (critic included). On a CPU
    without bf16 units bf16 is emulated (the same rounding, about 5x slower: 80 s of the suite), so there it runs
    with ``-m slow`` only; test_bf16_update_runs_and_stays_close_to_fp32 above still runs everywhere."""
    torch.manual_seed(0)
    loss = make_loss(q_loss_coef=0.0)
    loss.make_value_estimator(gamma=0.99)
    updater = SORLUpdater(loss, lr=3e-3, tau=0.05, grad_clip_norm=None, fused=True, precision="bf16")
    data, g = bimodal_dataset(), torch.Generator().manual_seed(1)
    for _ in range(STEPS):
        updater.step(data[torch.randint(data.shape[0], (256,), generator=g)])
    noise = torch.randn(2000, 2, generator=torch.Generator().manual_seed(5))
    for num_steps in (1, 2, 4, 8):
        stats = mode_stats(loss.actor_network, num_steps, noise)
        assert stats["near"] > 0.8, (num_steps, stats)
        assert stats["positive"] > 0.25 and stats["negative"] > 0.25, (num_steps, stats)


def test_fast_path_options_are_checked():
    with pytest.raises(ValueError, match="need the fused path"):
        make_updater("separate", precision="bf16")
    with pytest.raises(ValueError, match="need the fused path"):
        make_updater("separate", cudagraph=True)
    with pytest.raises(ValueError, match="precision must be one of"):
        make_updater("separate", fused=True, precision="fp16")
    with pytest.raises(ValueError, match="captures CUDA graphs"):
        make_updater("separate", fused=True, cudagraph=True)  # the parameters are on the CPU
    with pytest.raises(ValueError, match="fused must be True, False or 'auto'"):
        make_updater("separate", fused="yes")


def test_the_fast_path_is_the_default_and_takes_every_reduction_but_none():
    assert make_updater("separate", fused="auto").fused
    actor = ShortcutActor(ShortcutNet(OBS_DIM, ACTION_DIM, hidden_sizes=(8,)))
    loss = SORLLoss(actor, make_sorl_critic(OBS_DIM, ACTION_DIM, hidden_sizes=(8,)), reduction="sum")
    loss.make_value_estimator(gamma=0.99)
    assert SORLUpdater(loss).fused
    loss.reduction = "none"
    with pytest.raises(ValueError, match="reduction='none'"):
        SORLUpdater(loss)


def test_a_loss_without_plain_tensor_form_falls_back_and_says_so(caplog):
    actor = ShortcutActor(ShortcutNet(OBS_DIM, ACTION_DIM, hidden_sizes=(8,)))
    encoder = TensorDictModule(torch.nn.Linear(OBS_DIM, OBS_DIM), in_keys=["raw"], out_keys=["observation"])
    loss = SORLLoss(TensorDictSequential(encoder, actor), make_sorl_critic(OBS_DIM, ACTION_DIM, hidden_sizes=(8,)))
    loss.make_value_estimator(gamma=0.99)
    with caplog.at_level("WARNING", logger="torchrl_sorl.update"):
        assert not SORLUpdater(loss).fused
    assert "encoder" in caplog.text and "module path" in caplog.text
    with pytest.raises(ValueError, match="fused path cannot run this loss: the actor has an encoder"):
        SORLUpdater(loss, fused=True)
    with pytest.raises(ValueError, match="fused path cannot run this loss"):
        SORLUpdater(loss, precision="bf16")


@pytest.mark.parametrize("optimizer", ["reference", "separate"])
@pytest.mark.parametrize("key", ["priority_weight", "shifted_valid", "both"])
def test_fused_update_weights_and_masks_as_the_plain_update(optimizer, key):
    """Prioritized-replay weights and TorchRL's validity masks reduce the same way on both paths."""
    def batches():
        for step in range(3):
            batch = make_batch(n=12, seed=step)
            g = torch.Generator().manual_seed(step)
            if key in ("priority_weight", "both"):
                batch.set("priority_weight", torch.rand(12, generator=g) + 0.5)
            if key in ("shifted_valid", "both"):
                batch.set("shifted_valid", (torch.arange(12) % 4 != 0).unsqueeze(-1))
            yield step, batch

    plain, fused = make_updater(optimizer), make_updater(optimizer, fused=True)
    for updater in (plain, fused):
        for step, batch in batches():
            torch.manual_seed(100 + step)
            updater.step(batch)
    assert_same_state(plain, fused)
    unweighted = make_updater(optimizer, fused=True)
    for step, batch in batches():
        torch.manual_seed(100 + step)
        unweighted.step(batch.exclude("priority_weight", "shifted_valid"))
    assert not torch.allclose(unweighted.loss.actor_network_params["network", "mlp", "0", "weight"],
                              fused.loss.actor_network_params["network", "mlp", "0", "weight"])


@pytest.mark.parametrize("optimizer", ["reference", "separate"])
def test_optimiser_state_moves_between_the_plain_and_the_fused_path(optimizer):
    plain, fused = make_updater(optimizer), make_updater(optimizer, fused=True)
    run(plain, 2)
    fused.load_state_dict(plain.state_dict())
    assert all(group["fused"] for opt in fused.optimizers.values() for group in opt.param_groups)
    plain.load_state_dict(fused.state_dict())
    assert not any(group.get("fused") for opt in plain.optimizers.values() for group in opt.param_groups)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need a GPU")
@pytest.mark.parametrize("optimizer, detach_next_action", [("separate", True), ("reference", False)])
def test_cudagraph_update_equals_the_plain_update_on_cuda(optimizer, detach_next_action):
    plain = make_updater(optimizer, detach_next_action)
    graphed = make_updater(optimizer, detach_next_action, fused=True)
    plain.loss.cuda()
    graphed.loss.cuda()
    plain = SORLUpdater(plain.loss, lr=LR, tau=TAU, optimizer=optimizer)
    graphed = SORLUpdater(graphed.loss, lr=LR, tau=TAU, optimizer=optimizer, fused=True, cudagraph=True)
    for step in range(8):  # past CudaGraphModule's warm-up for the k pairs drawn
        batch = make_batch(n=12, seed=step).cuda()
        torch.manual_seed(100 + step)
        m_plain = plain.step(batch)
        torch.manual_seed(100 + step)
        m_graphed = graphed.step(batch)
        torch.testing.assert_close(m_graphed["critic/loss"].cpu(), m_plain["critic/loss"].cpu(), atol=1e-4, rtol=1e-4)
    assert_same_state(plain, graphed, atol=1e-4)


@pytest.mark.parametrize("fused", [True, False])
@pytest.mark.parametrize("key", ["observation", ("next", "observation"), ("next", "reward"), "action"])
def test_a_non_finite_masked_row_is_left_out_of_both_update_paths(fused, key):
    """The guard and both paths read a masked row (a collector's padding) as removed: NaN there is no error."""
    from tests.objectives.test_loss_weights import _loss_with_fixed_noise

    valid = torch.tensor([True, True, False, True, True])
    batch = make_batch(n=5)
    batch["collector", "mask"] = valid.unsqueeze(-1)
    batch[key][2] = float("nan")
    metrics = []
    for data in (batch, batch[valid].exclude("collector")):
        updater = SORLUpdater(_loss_with_fixed_noise(5, valid), lr=LR, tau=TAU, fused=fused)
        torch.manual_seed(3)
        metrics.append(updater.step(data))
        assert all(torch.isfinite(p).all() for p in updater.loss.parameters())
    for name in ("critic/loss", "actor/loss", "critic/grad_norm", "actor/grad_norm"):
        torch.testing.assert_close(metrics[0][name], metrics[1][name], rtol=1e-5, atol=1e-5, msg=name)
