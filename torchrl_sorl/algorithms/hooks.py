"""TorchRL trainer hooks for SORL: evaluation at every step count M, validation losses, and the online phase's
episode outcomes.

Espinosa-Dice et al., arXiv 2505.22866 evaluate every k in {1, 2, 4, 8} (OGBench success at an episode's last
step); the reference script logs validation losses and, when fine-tuning online, the episodes it collects.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import ReplayBuffer
from torchrl.envs import EnvBase
from torchrl.record.loggers import Logger
from torchrl.trainers.trainers import Trainer, TrainerHookBase

from torchrl_sorl.acting import evaluate_steps
from torchrl_sorl.modules.adaptive import step_entry
from torchrl_sorl.validation import validation_losses

__all__ = ["OnlineEpisodeLogger", "SORLEvaluationHook", "SORLValidationHook"]

log = logging.getLogger(__name__)


def _log_scalars(logger: Logger | None, metrics: Mapping[str, float], step: int) -> None:
    if logger is not None:
        for name, value in metrics.items():
            logger.log_scalar(name, float(value), step=step)


class SORLEvaluationHook(TrainerHookBase):
    """Evaluate the trainer's SORL policy in ``env`` every ``interval`` updates and once when training ends.

    The trainer's ``loss_module`` may also be TorchRL's ``FQLLoss`` (TorchRL's ``FQLTrainer``): FQL acts with its
    one-step policy, so ``num_steps`` must then be ``[1]`` (:mod:`torchrl_sorl.methods`).

    At every step count in ``num_steps`` (best-of-``num_samples`` when N > 1), ``num_episodes`` episodes with
    :func:`~torchrl_sorl.evaluation.evaluate_policy`; metrics ``eval/M<m>/success_rate``, ``return_mean``, ...
    are logged at the update count and kept in ``last``. ``interval=0`` evaluates only when the budget is
    reached (``final=True``; skipped when the last periodic evaluation was at the final update, when training
    raised, and when it stopped early, e.g. on a signal). Registered at ``post_optim_complete_log`` (both
    phases of an offline-to-online trainer) and ``shutdown``.

    Examples:
        >>> from torchrl_sorl.envs import make_ogbench_env
        >>> hook = SORLEvaluationHook(make_ogbench_env("pointmaze-medium-navigate-singletask-task1-v0"),
        ...                           interval=1000, num_steps=(1, 8), num_episodes=5)
        >>> hook.num_steps
        [1, 8]
    """

    def __init__(
        self,
        env: EnvBase,
        *,
        interval: int = 0,
        num_steps: Sequence[int | str] = (1, 2, 4, 8),
        num_episodes: int = 50,
        num_samples: int = 1,
        final: bool = True,
        seed: int = 0,
    ) -> None:
        if interval < 0:
            raise ValueError(f"interval must be >= 0 (0: only at the end), got {interval}.")
        self.env = env
        self.interval = interval
        self.num_steps = [step_entry(m) for m in num_steps]  # an M, or an adaptive rule (acting at N = 1)
        self.num_episodes = num_episodes
        self.num_samples = num_samples
        self.final = final
        self.seed = seed
        self.last: dict[str, float] = {}
        self._last_step: int | None = None
        self._trainer: Trainer | None = None

    def evaluate(self, step: int) -> dict[str, float]:
        """Evaluate now and log at ``step``; returns the metrics."""
        cfg = {"num_steps": self.num_steps, "num_samples": self.num_samples, "num_episodes": self.num_episodes}
        self.last = evaluate_steps(self._trainer.loss_module, self.env, cfg, self.seed)
        _log_scalars(self._trainer.logger, self.last, step)
        log.info("update %d: %s", step, self.last)
        self._last_step = step
        return self.last

    def __call__(self, step: int, losses: TensorDictBase | None = None) -> None:
        trainer = self._trainer
        # with ``final``, the last update of an offline-only run is evaluated by at_end, once that update's other
        # hooks (a final checkpoint) have run
        at_budget = self.final and trainer.total_frames == 0 and step == trainer.offline_steps
        if self.interval and step % self.interval == 0 and not at_budget:
            self.evaluate(step)

    def at_end(self) -> None:
        # only when the budget is reached: not after a failure (the shutdown stage runs in the trainer's
        # ``finally`` and the error must surface as is) nor after a stop requested by a signal
        trainer = self._trainer
        finished = trainer.completed_steps >= trainer.offline_steps and trainer.collected_frames >= trainer.total_frames
        if sys.exc_info()[0] is not None or not finished:
            return
        if self.final and self._last_step != trainer.completed_steps:
            self.evaluate(self._trainer.completed_steps)

    def register(self, trainer: Trainer, name: str = "sorl_evaluation") -> None:
        self._trainer = trainer
        trainer.register_op("post_optim_complete_log", self)
        trainer.register_op("shutdown", self.at_end)


class SORLValidationHook(TrainerHookBase):
    """Log SORL's loss terms on a batch of the held-out ``-val`` split every ``interval`` updates, as the reference.

    :func:`~torchrl_sorl.validation.validation_losses` (``validation/critic/*``, ``validation/actor/*``,
    no update, the training run's random stream untouched) at the update count; the latest values are in
    ``last``. Registered at ``post_optim_complete_log``.

    Examples:
        >>> import numpy as np
        >>> from torchrl_sorl.data import replay_buffer_from_arrays
        >>> val = replay_buffer_from_arrays(np.zeros((8, 3)), np.zeros((8, 2)), np.zeros(8), np.zeros((8, 3)),
        ...                                 np.zeros(8), batch_size=4)
        >>> SORLValidationHook(val, interval=5000).interval
        5000
    """

    def __init__(self, buffer: ReplayBuffer, *, interval: int, seed: int = 0) -> None:
        if interval <= 0:
            raise ValueError(f"interval must be > 0 updates, got {interval}.")
        self.buffer = buffer
        self.interval = interval
        self.seed = seed
        self.last: dict[str, float] = {}
        self._trainer: Trainer | None = None

    def __call__(self, step: int, losses: TensorDictBase | None = None) -> None:
        if step % self.interval:
            return
        self.last = validation_losses(self._trainer.loss_module, self.buffer, seed=self.seed, step=step)
        _log_scalars(self._trainer.logger, self.last, step)

    def register(self, trainer: Trainer, name: str = "sorl_validation") -> None:
        self._trainer = trainer
        trainer.register_op("post_optim_complete_log", self)


class OnlineEpisodeLogger(TrainerHookBase):
    """Log the outcome of the episodes that end in each collected batch (the online phase).

    For every batch with finished episodes (``("next", "done")``): ``online/success_rate`` (``("next",
    "success")`` at the last step, OGBench's metric), ``online/return_mean`` (``("next", return_key)``, as
    TorchRL's ``RewardSum`` writes it; skipped when absent) and the running ``online/episodes``, at the
    trainer's collected frames (logged here, not returned, so the trainer's frame-interval gating does not drop
    them). The latest values are in ``last``; totals over the phase in ``episodes`` and
    ``successes``, saved in checkpoints.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> hook = OnlineEpisodeLogger()
        >>> nxt = TensorDict(done=torch.tensor([[False], [True]]), success=torch.tensor([[False], [True]]),
        ...                  episode_reward=torch.tensor([[-1.0], [-5.0]]), batch_size=[2])
        >>> hook(TensorDict(next=nxt, batch_size=[2]))
        >>> hook.last, hook.episodes
        ({'online/success_rate': 1.0, 'online/return_mean': -5.0, 'online/episodes': 1.0}, 1)
    """

    def __init__(self, *, return_key: str = "episode_reward") -> None:
        self.return_key = return_key
        self.episodes = 0
        self.successes = 0.0
        self.last: dict[str, float] = {}
        self._trainer: Trainer | None = None

    def __call__(self, batch: TensorDictBase | None) -> None:
        if batch is None:
            return
        step = batch.get("next")
        done = step.get("done").reshape(-1)
        if not bool(done.any()):
            return
        success = step.get("success").reshape(-1)[done].float()
        self.episodes += int(done.sum())
        self.successes += float(success.sum())
        metrics = {"online/success_rate": float(success.mean())}
        if self.return_key in step.keys():
            metrics["online/return_mean"] = float(step.get(self.return_key).reshape(-1)[done].mean())
        metrics["online/episodes"] = float(self.episodes)
        if self._trainer is not None:
            _log_scalars(self._trainer.logger, metrics, self._trainer.collected_frames)
        self.last = metrics

    def state_dict(self) -> dict[str, Any]:
        return {"episodes": torch.tensor(self.episodes), "successes": torch.tensor(self.successes)}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.episodes = int(state_dict["episodes"])
        self.successes = float(state_dict["successes"])

    def register(self, trainer: Trainer, name: str = "online_episodes") -> None:
        self._trainer = trainer
        trainer.register_op("pre_steps_log", self)
        trainer.register_module(name, self)
