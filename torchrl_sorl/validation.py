"""Validation losses: the loss terms (SORL's, or FQL's with ``loss=fql``) on a batch of the held-out ``-val``
split, without an update.

The authors' ``main.py`` samples one validation batch every ``validation_log_interval`` steps and logs
``agent.total_loss(val_batch)``'s info under ``validation/`` (Espinosa-Dice et al., arXiv 2505.22866).
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import ReplayBuffer
from torchrl.objectives.common import LossModule

from torchrl_sorl.methods import method_of

__all__ = ["loss_terms", "validation_losses"]


def loss_terms(loss: LossModule, batch: TensorDictBase) -> dict[str, torch.Tensor]:
    """Every loss term and diagnostic on ``batch`` without an update, named as the updater's metrics (the loss's
    method's ``Method.loss_terms``)."""
    return method_of(loss).loss_terms(loss, batch)


def validation_losses(loss: LossModule, buffer: ReplayBuffer, *, seed: int, step: int) -> dict[str, float]:
    """``validation/critic/*``, ``validation/actor/*`` (FQL: also ``validation/flow/*``): the loss terms and
    diagnostics on one sampled batch (:func:`loss_terms`).

    The batch, the step counts ``k`` and the flow noise are drawn from torch's generators re-seeded from
    ``(seed, step)`` inside :func:`torch.random.fork_rng`: a validation is reproducible and leaves the training
    run's random stream untouched (so training, and its exact resume, is the same with or without it).

    Examples:
        >>> from torchrl_sorl.data import replay_buffer_from_arrays
        >>> from torchrl_sorl import ShortcutActor, ShortcutNet, SORLLoss, make_sorl_critic
        >>> from torchrl.objectives import SoftUpdate
        >>> loss = SORLLoss(ShortcutActor(ShortcutNet(3, 2, hidden_sizes=(8,))), make_sorl_critic(3, 2, hidden_sizes=(8,)))
        >>> _ = SoftUpdate(loss, tau=0.005)
        >>> buffer = replay_buffer_from_arrays(np.zeros((8, 3)), np.zeros((8, 2)), np.zeros(8),
        ...                                    np.zeros((8, 3)), np.zeros(8), batch_size=4)
        >>> metrics = validation_losses(loss, buffer, seed=0, step=100)
        >>> metrics == validation_losses(loss, buffer, seed=0, step=100), "validation/critic/loss" in metrics
        (True, True)
    """
    device = next(loss.parameters()).device
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []), torch.no_grad():
        torch.manual_seed(int(np.random.SeedSequence([seed, step]).generate_state(1)[0]))
        terms = loss_terms(loss, buffer.sample().to(device))
    return {f"validation/{name}": float(value) for name, value in terms.items()}
