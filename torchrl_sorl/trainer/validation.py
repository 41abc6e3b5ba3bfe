"""Validation losses: SORL's loss terms on a batch of the held-out ``-val`` split, without an update.

The authors' ``main.py`` samples one validation batch every ``validation_log_interval`` steps and logs
``agent.total_loss(val_batch)``'s info under ``validation/`` (Espinosa-Dice et al., arXiv 2505.22866).
"""

from __future__ import annotations

import numpy as np
import torch
from torchrl.data import ReplayBuffer

from torchrl_sorl.objectives import SORLLoss

__all__ = ["validation_losses"]


def validation_losses(loss: SORLLoss, buffer: ReplayBuffer, *, seed: int, step: int) -> dict[str, float]:
    """``validation/critic/*`` and ``validation/actor/*``: the loss terms and diagnostics on one sampled batch.

    The batch, the step counts ``k`` and the flow noise are drawn from torch's generators re-seeded from
    ``(seed, step)`` inside :func:`torch.random.fork_rng`: a validation is reproducible and leaves the training
    run's random stream untouched (so training, and its exact resume, is the same with or without it).

    Examples:
        >>> from torchrl_sorl.data import replay_buffer_from_arrays
        >>> from torchrl_sorl.modules import ShortcutActor, ShortcutNet, make_sorl_critic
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
        batch = buffer.sample().to(device)
        critic_loss, critic_info = loss.qvalue_loss(batch)
        actor_loss, actor_info = loss.actor_loss(batch)
    critic_info.pop("td_error")
    metrics = {"validation/critic/loss": critic_loss, "validation/actor/loss": actor_loss}
    metrics.update({f"validation/critic/{k}": v for k, v in critic_info.items()})
    metrics.update({f"validation/actor/{k}": v for k, v in actor_info.items()})
    return {name: float(value) for name, value in metrics.items()}
