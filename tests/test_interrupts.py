"""An interrupt inside the best-of-N critic ensemble's parameter swap (the final M x N sweep of a job, outside
``trainer.train()``) surfaces as itself under ``interrupts_kept``, as a RuntimeError without it."""

import pytest
import torch
from tensordict import TensorDict

from torchrl_sorl import BestOfNActor, ShortcutActor, ShortcutNet, make_sorl_critic
from torchrl_sorl.interrupts import interrupts_kept


def _interrupting_best_of_n(interrupt: type[BaseException]) -> BestOfNActor:
    critic = make_sorl_critic(3, 2, hidden_sizes=(8,))

    def raise_interrupt(module, args):
        raise interrupt()

    critic[0].module.register_forward_pre_hook(raise_interrupt)
    return BestOfNActor(ShortcutActor(ShortcutNet(3, 2, hidden_sizes=(8,))), critic, num_samples=4)


@pytest.mark.parametrize("interrupt", [KeyboardInterrupt, SystemExit])
def test_an_interrupt_during_best_of_n_scoring_surfaces_as_itself(interrupt):
    policy, td = _interrupting_best_of_n(interrupt), TensorDict(observation=torch.zeros(2, 3), batch_size=[2])
    with pytest.raises(RuntimeError, match="Converting a tensordict to boolean"), torch.no_grad():
        policy(td.clone())  # what tensordict does on its own
    with pytest.raises(interrupt), interrupts_kept(), torch.no_grad():
        policy(td.clone())


def test_other_errors_pass_unchanged():
    with pytest.raises(RuntimeError, match="another error"), interrupts_kept():
        raise RuntimeError("another error")


def test_an_error_raised_while_an_interrupt_passes_gives_way_to_it():
    """``torch.save`` interrupted inside its zip writer raises this RuntimeError while the interrupt unwinds."""
    with pytest.raises(KeyboardInterrupt), interrupts_kept():
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 128 vs 0") from None
