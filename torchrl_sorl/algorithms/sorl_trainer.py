"""``SORLTrainer``: SORL on TorchRL's :class:`~torchrl.trainers.algorithms.offline_to_online.OfflineToOnlineTrainer`.

Espinosa-Dice et al., arXiv 2505.22866: ``offline_steps`` updates on the dataset, then optional online
fine-tuning (``total_frames`` env steps acting with the current policy, one update per step, as the reference
``main.py``), with SORL's own update order and optimiser modes (:class:`SORLOptimizationStepper`).
"""

from __future__ import annotations

import contextlib
import inspect
import pathlib
import time
import warnings
from collections.abc import Callable, Mapping
from typing import Any, Literal

import torch
from tensordict import TensorDictBase
from torchrl.checkpoint import Checkpoint, CheckpointRotation
from torchrl.collectors import BaseCollector
from torchrl.data import LazyTensorStorage, RandomSampler, ReplayBuffer, TensorDictReplayBuffer
from torchrl.data.replay_buffers.offline_to_online import OfflineToOnlineReplayBuffer
from torchrl.record.loggers import Logger
from torchrl.trainers import Trainer
from torchrl.trainers.algorithms.offline_to_online import OfflineToOnlineTrainer
from torchrl.trainers.trainers import TargetNetUpdaterHook
from tqdm import tqdm

from torchrl_sorl.algorithms.stepper import SORLOptimizationStepper
from torchrl_sorl.checkpoint import (
    DIGEST_KEY,
    DatasetIdentity,
    DivergedError,
    checkpoint_write,
    content_digest,
    read_checkpoint,
    resolve_checkpoint,
    verify_network_shapes,
)
from torchrl_sorl.interrupts import interrupts_kept, signals_deferred
from torchrl_sorl.objectives import SORLLoss
from torchrl_sorl.update import SORLUpdater

__all__ = ["ADAM_SETTINGS", "SORLTrainer", "apply_adam_settings", "online_replay_buffer", "with_adam_settings"]

_ADAM_DEFAULTS = {"weight_decay": 0.0, "amsgrad": False, "maximize": False, "decoupled_weight_decay": False}
#: The Adam settings a run's config decides (TorchRL's ``optimizer=adam`` partial), on a fresh run and on resume.
ADAM_SETTINGS = ("lr", "betas", "eps")


def apply_adam_settings(updater: SORLUpdater, optimizer: Callable[..., torch.optim.Optimizer] | None) -> None:
    """Copy ``lr``, ``betas`` and ``eps`` of an Adam partial (TorchRL's ``optimizer=adam`` group) into the
    updater's Adam(s); ``None`` keeps the updater's own (the reference: lr 1e-4, betas (0.9, 0.999), eps 1e-8).

    Both optimiser modes are Adam by definition (the reference mode reproduces optax's), so another optimiser,
    or an Adam option that would change the update (weight decay, amsgrad, ...), is refused.

    Examples:
        >>> import functools, torch
        >>> from torchrl_sorl import ShortcutActor, ShortcutNet, SORLLoss, make_sorl_critic
        >>> loss = SORLLoss(ShortcutActor(ShortcutNet(3, 2, hidden_sizes=(8,))), make_sorl_critic(3, 2, hidden_sizes=(8,)))
        >>> updater = SORLUpdater(loss)
        >>> apply_adam_settings(updater, functools.partial(torch.optim.Adam, lr=3e-4, eps=1e-8))
        >>> updater.optimizers["actor_optimizer"].param_groups[0]["lr"]
        0.0003
    """
    if optimizer is None:
        return
    func = getattr(optimizer, "func", optimizer)
    if func is not torch.optim.Adam:
        raise ValueError(f"SORL's update steps Adam (both optimiser modes); got optimizer={func!r}.")
    keywords = dict(getattr(optimizer, "keywords", {}))
    for name, default in _ADAM_DEFAULTS.items():
        if keywords.get(name, default) != default:
            raise ValueError(f"optimizer.{name}={keywords[name]!r} is not supported by SORL's update (use {default!r}).")
    settings = {k: keywords[k] for k in ADAM_SETTINGS if keywords.get(k) is not None}
    if "betas" in settings:
        settings["betas"] = tuple(settings["betas"])
    for opt in updater.optimizers.values():
        for group in opt.param_groups:
            group.update(settings)


def _drop_dataset_only_keys(batch: TensorDictBase) -> TensorDictBase:
    return batch.exclude("episode", "index")


def online_replay_buffer(
    dataset: ReplayBuffer, *, online_frames: int, offline_fraction: float | None = 0.5, batch_size: int = 256
) -> ReplayBuffer | OfflineToOnlineReplayBuffer:
    """The replay an offline-to-online run samples from, as the reference ``main.py`` builds it.

    ``offline_fraction`` in (0, 1): TorchRL's :class:`~torchrl.data.OfflineToOnlineReplayBuffer`, each batch
    that fraction from ``dataset`` and the rest from the online transitions (the reference's
    ``balanced_sampling`` is 0.5). ``None``: one buffer holding a copy of the dataset plus room for
    ``online_frames`` transitions, sampled uniformly (the reference's default).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_sorl.data.arrays import buffer_from_tensordict
        >>> data = buffer_from_tensordict(TensorDict(observation=torch.zeros(8, 3), batch_size=[8]), batch_size=4)
        >>> len(online_replay_buffer(data, online_frames=10, offline_fraction=None))
        8
    """
    if offline_fraction is not None:
        # the same storage, without a batch size of its own (the mixed buffer asks for part-batches) and without
        # the entries collected transitions lack (the two halves are concatenated)
        offline = ReplayBuffer(storage=dataset.storage, sampler=RandomSampler(), transform=_drop_dataset_only_keys)
        return OfflineToOnlineReplayBuffer(
            offline, online_capacity=max(online_frames, 1), offline_fraction=offline_fraction, batch_size=batch_size
        )
    union = TensorDictReplayBuffer(
        storage=LazyTensorStorage(len(dataset) + max(online_frames, 1)), sampler=RandomSampler(), batch_size=batch_size
    )
    union.extend(dataset[:].exclude("index"))
    return union


def _parameter_norm(module: torch.nn.Module) -> float:
    """The L2 norm of all of ``module``'s parameters together (non-finite if any is)."""
    norms = [torch.linalg.vector_norm(p.detach().float()) for p in module.parameters()]
    return float(torch.linalg.vector_norm(torch.stack(norms))) if norms else 0.0


def with_adam_settings(state: Any, source: Any) -> Any:
    """A copy of the (nested) optimiser ``state_dict`` ``state`` whose param groups have the ``ADAM_SETTINGS``
    (learning rate, betas, eps) of ``source``'s (the same optimisers' ``state_dict``, for example before a restore).

    >>> opt = torch.optim.Adam([torch.zeros(1, requires_grad=True)], lr=1e-4, eps=1e-8)
    >>> built = {"actor": opt.state_dict()}
    >>> opt.param_groups[0].update(lr=0.5, eps=1e-3)
    >>> group = with_adam_settings({"actor": opt.state_dict()}, built)["actor"]["param_groups"][0]
    >>> group["lr"], group["eps"]
    (0.0001, 1e-08)
    """
    if not isinstance(state, Mapping) or not isinstance(source, Mapping):
        return state
    out = {key: with_adam_settings(value, source.get(key)) for key, value in state.items()}
    if "param_groups" in state:
        out["param_groups"] = [{**group, **{k: kept[k] for k in ADAM_SETTINGS if k in kept}}
                               for group, kept in zip(state["param_groups"], source["param_groups"], strict=True)]
    return out


#: The loss buffers that hold settings, not learned values (the value estimator's ``gamma``, the TD discount).
_SETTING_BUFFERS = "_value_estimator."


def _with_digest(metadata: Callable[[Trainer], Mapping[str, Any]] | None) -> Callable[[Trainer], dict[str, Any]]:
    """``metadata`` plus the digest of the components about to be saved (TorchRL computes the metadata first)."""
    def with_digest(trainer: Trainer) -> dict[str, Any]:
        return {**(metadata(trainer) if metadata is not None else {}),
                DIGEST_KEY: content_digest(trainer.checkpoint.components)}
    return with_digest


def _check_prebuilt_updater(updater: SORLUpdater, loss_module: SORLLoss, **arguments: Any) -> None:
    """Refuse a pre-built updater over another loss, or beside updater settings changed from their defaults."""
    if updater.loss is not loss_module:
        raise ValueError("updater must update loss_module (SORLUpdater(loss_module, ...)), not another loss.")
    defaults = inspect.signature(SORLTrainer.__init__).parameters
    changed = [name for name, value in arguments.items() if value != defaults[name].default]
    if changed:
        raise ValueError(f"{', '.join(changed)} set together with a pre-built updater, which has its own: "
                         "set them on the SORLUpdater instead.")


class SORLTrainer(OfflineToOnlineTrainer):
    """Train SORL offline, then optionally fine-tune online, with TorchRL's trainer lifecycle and hooks.

    Like :class:`~torchrl.trainers.algorithms.FQLTrainer` on
    :class:`~torchrl.trainers.algorithms.offline_to_online.OfflineToOnlineTrainer`, but the optimisation step
    is SORL's (:class:`SORLOptimizationStepper` over :class:`~torchrl_sorl.trainer.SORLUpdater`): critic step,
    actor step, then both target updates, with ``optimizer_mode`` ``"separate"`` (one Adam per network) or
    ``"reference"`` (the authors' joint Adam; exact with ``SORLLoss(detach_next_action=False)``). The updater
    owns the target updates, so the target updater TorchRL's base trainer steps after each update is a no-op.

    ``collector`` (a :class:`~torchrl.collectors.BaseCollector` or a factory, created after the offline phase)
    acts with ``loss_module.actor_network`` for ``total_frames`` online frames; ``replay_buffer`` then should
    have room for them (:func:`online_replay_buffer`). Checkpoints (``checkpoint`` + ``checkpoint_rotation``,
    :mod:`torchrl.checkpoint`, the one format of both entry scripts) hold the loss, the optimiser state, the
    counters, the online replay and the global RNG, the dataset's identity
    (:class:`~torchrl_sorl.checkpoint.DatasetIdentity`: a run does not resume on another dataset; an offline-only
    run does not copy the dataset into its checkpoints) and, in the manifest, a digest of their content
    (:func:`~torchrl_sorl.checkpoint.content_digest`), which :meth:`load_from_file` checks before restoring
    anything; :func:`~torchrl.trainers.algorithms.configs.instantiate_trainer` resumes from them.

    Args:
        loss_module (SORLLoss): actor, critic ensemble and their targets.
        replay_buffer (ReplayBuffer): the dataset, or a buffer mixing it with online data.
        offline_steps (int): gradient updates before online collection.

    Losses and diagnostics (``critic/*``, ``actor/*``, ``time/updates_per_s``) are logged every ``log_interval``
    updates at the update count, in both phases; ``progress_bar=True`` shows a tqdm bar over updates (its total
    assumes one collected frame per batch online, as the reference's one env step per update).

    Keyword Args:
        optimizer: an Adam partial (TorchRL's ``optimizer`` group) whose ``lr``/``betas``/``eps`` are used;
            ``None`` keeps ``lr``. optimizer_mode, grad_clip_norm, tau, compile, fused, precision, lr: see
            ``SORLUpdater`` (``fused=True, compile=True``: the fast path, ``docs/fast_path.md``).
        updater (SORLUpdater): an updater built beforehand (for example fused or bf16, or restored from a
            checkpoint) over ``loss_module``, used as is; then ``optimizer``, ``optimizer_mode``, ``lr``,
            ``grad_clip_norm``, ``tau``, ``compile``, ``fused`` and ``precision`` must keep their defaults (they
            would be ignored). Any
            updater with the same interface (``step(batch) -> metrics``, ``target_updater``, ``state_dict``) works:
            ``examples/sorl/train.py loss=fql`` passes TorchRL's ``FQLLoss`` with a
            :class:`~torchrl_sorl.baselines.FQLUpdater`.
        stop_on_nonfinite (bool): raise on a non-finite loss before anything is saved (default ``True``).
        max_norm_growth (float, optional): a checkpoint is written only while the parameters' norm is at most
            this many times the norm of the last checkpoint (or, before the first, of the initial parameters);
            otherwise :class:`~torchrl_sorl.checkpoint.DivergedError` names both norms and the last good
            checkpoint, and nothing is saved: a diverged (finite) state never becomes the resume point.
            ``100`` by default (two orders of magnitude; a healthy run's norm moves by a few percent between
            checkpoints); ``None`` turns the check off.
        enable_logging (bool): TorchRL's reward/action logging of collected batches (online phase). Off by
            default, as in ``FQLTrainer``: in torchrl 0.15 its ``UTDRHook`` fails on an
            ``OfflineToOnlineReplayBuffer`` (no ``write_count``); episode outcomes are logged by
            :class:`~torchrl_sorl.algorithms.OnlineEpisodeLogger` instead.
        others: as for TorchRL's ``OfflineToOnlineTrainer``.

    .. note:: Builds on TorchRL's prototype offline-to-online trainer; its API may change.

    Examples:
        >>> from torchrl_sorl import ShortcutActor, ShortcutNet, SORLLoss, make_sorl_critic
        >>> from torchrl_sorl.data.arrays import buffer_from_tensordict
        >>> from tensordict import TensorDict
        >>> import torch
        >>> td = TensorDict(observation=torch.randn(16, 3), action=torch.rand(16, 2) * 2 - 1,
        ...                 next=TensorDict(observation=torch.randn(16, 3), reward=torch.zeros(16, 1),
        ...                                 done=torch.zeros(16, 1, dtype=torch.bool),
        ...                                 terminated=torch.zeros(16, 1, dtype=torch.bool), batch_size=[16]),
        ...                 batch_size=[16])
        >>> loss = SORLLoss(ShortcutActor(ShortcutNet(3, 2, hidden_sizes=(8,))), make_sorl_critic(3, 2, hidden_sizes=(8,)))
        >>> trainer = SORLTrainer(loss_module=loss, replay_buffer=buffer_from_tensordict(td, batch_size=4),
        ...                       offline_steps=3, optimizer_mode="reference")
        >>> trainer.train(); trainer.completed_steps
        3
    """

    def __init__(
        self,
        *,
        loss_module: SORLLoss,
        replay_buffer: ReplayBuffer | OfflineToOnlineReplayBuffer,
        offline_steps: int,
        optimizer: Callable[..., torch.optim.Optimizer] | None = None,
        optimizer_mode: Literal["separate", "reference"] = "separate",
        lr: float = 1e-4,
        grad_clip_norm: float | None = 1.0,
        tau: float = 0.005,
        compile: bool = False,
        fused: bool | Literal["auto"] = "auto",
        precision: Literal["fp32", "bf16"] = "fp32",
        updater: SORLUpdater | None = None,
        stop_on_nonfinite: bool = True,
        max_norm_growth: float | None = 100.0,
        collector: BaseCollector | Callable[[], BaseCollector] | None = None,
        total_frames: int = 0,
        optim_steps_per_batch: int = 1,
        device: torch.device | str | None = None,
        batch_size: int | None = None,
        logger: Logger | None = None,
        progress_bar: bool = False,
        seed: int | None = None,
        save_trainer_interval: int = 10000,
        log_interval: int = 10000,
        save_trainer_file: str | pathlib.Path | None = None,
        checkpoint: Checkpoint | None = None,
        checkpoint_rotation: CheckpointRotation | None = None,
        checkpoint_metadata: Callable[[Trainer], Mapping[str, Any]] | None = None,
        enable_logging: bool = False,
        log_timings: bool = False,
    ) -> None:
        if not isinstance(loss_module, SORLLoss) and updater is None:  # FQLLoss comes with its FQLUpdater
            raise TypeError(f"loss_module must be a SORLLoss, got {type(loss_module).__name__} (another loss needs "
                            "its pre-built updater=, e.g. FQLLoss with torchrl_sorl.baselines.FQLUpdater).")
        if updater is None:
            updater = SORLUpdater(
                loss_module, lr=lr, grad_clip_norm=grad_clip_norm, tau=tau, optimizer=optimizer_mode, compile=compile,
                fused=fused, precision=precision,
            )
            apply_adam_settings(updater, optimizer)
        else:
            _check_prebuilt_updater(updater, loss_module, optimizer=optimizer, optimizer_mode=optimizer_mode, lr=lr,
                                    grad_clip_norm=grad_clip_norm, tau=tau, compile=compile, fused=fused,
                                    precision=precision)
        if checkpoint is not None:
            # pre-registered names win over the trainer's defaults: an offline-only run saves the dataset's
            # identity instead of a copy of it; an online run's replay (its online part) is saved as usual
            offline_only = total_frames == 0 and not isinstance(replay_buffer, OfflineToOnlineReplayBuffer)
            offline = getattr(replay_buffer, "offline_buffer", replay_buffer)
            checkpoint.register("replay_buffer" if offline_only else "dataset", DatasetIdentity(offline[:]))
        if checkpoint_rotation is not None:  # TorchRL takes manifest metadata from rotated checkpoints only
            checkpoint_metadata = _with_digest(checkpoint_metadata)
        with warnings.catch_warnings():
            # the base class is TorchRL's SACTrainer, whose prototype notice names SAC; this class's note says it
            warnings.filterwarnings("ignore", message="SACTrainer is an experimental", category=UserWarning)
            super().__init__(
                loss_module=loss_module,
                replay_buffer=replay_buffer,
                offline_steps=offline_steps,
                target_net_updater=updater.target_updater,
                collector=collector,
                total_frames=total_frames,
                optim_steps_per_batch=optim_steps_per_batch,
                device=device,
                batch_size=batch_size,
                anneal_frames=0,  # the reference keeps its dataset/online split fixed
                logger=logger,
                progress_bar=False,  # TorchRL's bar counts collected frames: still during the offline phase
                seed=seed,
                save_trainer_interval=save_trainer_interval,
                log_interval=log_interval,
                save_trainer_file=save_trainer_file,
                checkpoint=checkpoint,
                checkpoint_rotation=checkpoint_rotation,
                checkpoint_metadata=checkpoint_metadata,
                enable_logging=enable_logging,
                log_timings=log_timings,
                # TorchRL's per-update logging keeps every logged value in memory (about 50 KB per update here);
                # record_update below logs every log_interval updates instead
                auto_log_optim_steps=False,
                episode_reward_key="episode_reward",  # TorchRL's RewardSum default, as env=ogbench writes it
            )
        self.updater = updater
        if max_norm_growth is not None and not max_norm_growth > 1:
            raise ValueError(f"max_norm_growth must be > 1 (or None: no check), got {max_norm_growth}.")
        self.max_norm_growth = max_norm_growth
        self._saved_step: int | None = None  # the update count the newest checkpoint holds (ours, not TorchRL's)
        self._good_norm = _parameter_norm(loss_module)  # the parameters' norm at that checkpoint (or at the start)
        self._last_update_log: int | None = None  # the update count at the last log (set at the first update)
        self._log_clock = time.perf_counter()
        self._updates_bar = None
        if progress_bar:
            self.register_op("post_optim_complete_log", self._advance_bar)
            self.register_op("shutdown", self._close_bar)
        self.optimization_stepper = SORLOptimizationStepper(updater, stop_on_nonfinite=stop_on_nonfinite)
        self.optimization_stepper.register(self)

    def register_op(self, dest: str, op: Callable, **kwargs: Any) -> None:
        """TorchRL's ``register_op``, except its post-optim step of ``target_net_updater``: the updater's target
        update is part of its own step (inside the finite-update guard, and towards the pre-step parameters in
        the reference mode), so a second step after it would move the targets twice."""
        if isinstance(op, TargetNetUpdaterHook) and op.target_params_updater is self.target_net_updater:
            return
        super().register_op(dest, op, **kwargs)

    def train(self) -> Any:
        """TorchRL's ``train()``; a Ctrl-C or a pre-emption signal stops it with its own exception
        (:func:`interrupts_kept`)."""
        with interrupts_kept():
            return super().train()

    def load_from_file(self, file: str | pathlib.Path, *, check: Callable[[dict[str, Any]], None] | None = None,
                       **kwargs: Any) -> SORLTrainer:
        """TorchRL's restore (``file``: a checkpoint or a checkpoint directory, its newest), after checking the
        checkpoint's content against the digest in its manifest (:func:`~torchrl_sorl.checkpoint.read_checkpoint`):
        a truncated or edited checkpoint is refused before anything is restored, and so is one whose networks
        have other shapes (each differing tensor named). ``check`` sees the verified
        components (by name) first and refuses by raising: resume checks the run's identity there, so the
        checkpoint is read once for both checks and once by TorchRL's restore.

        The Adam settings (learning rate, betas, eps) and the TD discount stay those this trainer was built
        with: they are settings, not learned values, so a resumed run's config decides them (the checkpoint's optimiser and loss state hold
        them too, and TorchRL's restore alone would bring the old values back)."""
        path = resolve_checkpoint(file)
        state = read_checkpoint(path)
        if "loss_module" in state:  # each network tensor whose shape differs is named (not a load_state_dict error)
            verify_network_shapes(state["loss_module"], self.loss_module, source=path)
        if check is not None:
            check(state)
        built = self.updater.state_dict()
        settings = {k: v.clone() for k, v in self.loss_module.state_dict().items() if k.startswith(_SETTING_BUFFERS)}
        super().load_from_file(path, **kwargs)
        self.updater.load_state_dict(with_adam_settings(self.updater.state_dict(), built))
        self.loss_module.load_state_dict(settings, strict=False)
        self._saved_step, self._good_norm = self.completed_steps, _parameter_norm(self.loss_module)
        return self

    def save_trainer(self, force_save: bool = False) -> None:
        """TorchRL's save, whole even when a signal arrives during it (it is acted on after the write), and only
        of a state that has not diverged (``max_norm_growth``). A forced save of the update count the newest
        checkpoint already holds is skipped (a finished run resumed to evaluate does not rewrite it)."""
        if force_save and self.completed_steps == self._saved_step:
            return
        norm = _parameter_norm(self.loss_module)
        if self.max_norm_growth is not None and not norm <= self.max_norm_growth * self._good_norm:
            last = ("no checkpoint was written yet" if self._saved_step is None
                    else f"the checkpoint of update {self._saved_step} is the last good one")
            raise DivergedError(
                f"the parameters' norm grew from {self._good_norm:.4g} to {norm:.4g} at update {self.completed_steps} "
                f"(more than max_norm_growth={self.max_norm_growth:g} times): training diverged and this state is "
                f"not saved; {last} (lower the learning rate and resume from it)")
        rotation = self.checkpoint_rotation
        write = (checkpoint_write(rotation.directory, self.completed_steps, self._state_bytes())
                 if rotation is not None else contextlib.nullcontext())
        last_save = getattr(self, "_last_save", None)  # TorchRL moves it when the interval's save is due
        with signals_deferred(), write:
            super().save_trainer(force_save=force_save)
        if force_save or getattr(self, "_last_save", None) != last_save:  # a checkpoint was written: the new baseline
            self._saved_step, self._good_norm = self.completed_steps, norm

    def _state_bytes(self) -> int:
        """The tensors a checkpoint holds at least (networks, targets, optimiser states): the first one's size."""
        tensors = list(self.loss_module.state_dict().values())
        for optimizer in self.updater.optimizers.values():
            tensors += [v for state in optimizer.state.values() for v in state.values() if isinstance(v, torch.Tensor)]
        return sum(t.numel() * t.element_size() for t in tensors)

    def record_update(self, step: int, losses: TensorDictBase) -> None:
        """Log the update metrics and ``time/updates_per_s`` at every multiple of ``log_interval`` updates and at
        the last offline update, at the update count (``time/updates_per_s`` over the updates since the last log)."""
        self.metrics = losses.detach()
        if self._last_update_log is None:  # the first update of this process (a resumed run starts past 0)
            self._last_update_log = step - 1
        if step % max(self._log_interval, 1) != 0 and step != self.offline_steps:
            return
        now = time.perf_counter()
        rate = (step - self._last_update_log) / max(now - self._log_clock, 1e-9)
        self._last_update_log, self._log_clock = step, now
        if self.logger is not None:
            for key, value in self.metrics.items():
                self.logger.log_scalar(key, value.item(), step=step)
            self.logger.log_scalar("time/updates_per_s", rate, step=step)

    def _advance_bar(self, step: int, losses: TensorDictBase) -> None:
        if self._updates_bar is None:  # created at the first update, so that a resumed run starts where it was
            total = self.offline_steps + self.total_frames * self.optim_steps_per_batch
            self._updates_bar = tqdm(total=total, initial=step - 1, desc="SORL updates")
        self._updates_bar.update(step - self._updates_bar.n)

    def _close_bar(self) -> None:
        if self._updates_bar is not None:
            self._updates_bar.close()
