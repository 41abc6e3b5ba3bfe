"""Hydra configs for SORL, registered at import in TorchRL's ``ConfigStore`` beside TorchRL's own groups.

``loss=sorl`` (:class:`SORLLossConfig`), ``trainer=sorl`` (:class:`SORLTrainerConfig`), ``model=sorl_actor`` /
``model=sorl_critic`` (the networks, sized from the dataset when their dims are unset),
``replay_buffer=ogbench`` (an OGBench dataset, generated locally once if allowed) and ``env=ogbench`` (the
task's simulator, for evaluation and online collection). They compose with TorchRL's ``optimizer``,
``logger``, ``collector``, ``checkpoint`` and ``checkpoint_rotation`` groups, and
:func:`~torchrl.trainers.algorithms.configs.instantiate_trainer` builds (or resumes) the trainer. For FQL,
TorchRL's own ``loss=fql`` and ``trainer=fql`` take ``model=fql_flow`` / ``model=fql_actor`` /
``model=fql_critic`` (:class:`FQLNetworkConfig`, sized with the ``${ogbench_dim:<task>,<key>}`` resolver) and
the same dataset and evaluation. Espinosa-Dice et al., arXiv 2505.22866.

Examples:
    >>> from hydra.core.config_store import ConfigStore
    >>> "sorl.yaml" in ConfigStore.instance().repo["trainer"]
    True
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import torch
from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, OmegaConf
from torch import nn
from torchrl.collectors import BaseCollector
from torchrl.data import Bounded, ReplayBuffer
from torchrl.envs import Compose, EnvBase, RewardSum, StepCounter, TransformedEnv
from torchrl.objectives.common import LossModule
from torchrl.trainers.algorithms.configs.common import ConfigBase
from torchrl.trainers.algorithms.configs.objectives import LossConfig
from torchrl.trainers.algorithms.configs.trainers import TrainerConfig, _register_trainer_hooks

from torchrl_sorl.algorithms.hooks import (
    OnlineEpisodeLogger,
    SORLEvaluationHook,
    SORLValidationHook,
)
from torchrl_sorl.algorithms.sorl_trainer import (
    SORLTrainer,
    apply_adam_settings,
    online_replay_buffer,
)
from torchrl_sorl.baselines import make_fql_actor, make_fql_critic, make_fql_flow
from torchrl_sorl.envs import make_ogbench_env
from torchrl_sorl.methods import SORL
from torchrl_sorl.modules import ShortcutActor, ShortcutNet, make_sorl_critic
from torchrl_sorl.objectives import SORLLoss
from torchrl_sorl.trainer.builders import load_task_dataset, load_validation_dataset
from torchrl_sorl.trainer.config_schema import (
    SORLLossSettings,
    TaskSettings,
    UpdateSettings,
    check_settings,
    default_of,
)
from torchrl_sorl.update import SORLUpdater

__all__ = [
    "FQLNetworkConfig",
    "OGBenchDatasetConfig",
    "OGBenchEnvConfig",
    "SORLCriticConfig",
    "SORLLossConfig",
    "SORLTrainerConfig",
    "ShortcutActorConfig",
    "make_fql_network",
    "make_ogbench_dataset",
    "make_ogbench_training_env",
    "make_shortcut_actor",
    "make_sorl_loss",
    "make_sorl_trainer",
    "ogbench_dim",
]

_EVAL_NUM_STEPS = tuple(default_of(SORLEvaluationHook, "num_steps"))  # the evaluation's M, the hook's default


@dataclass
class _Config(ConfigBase):
    """TorchRL's config base with nothing to check before instantiation (the builders check their arguments)."""

    def __post_init__(self) -> None:
        """Nothing to check before instantiation."""


@dataclass
class ShortcutActorConfig(_Config):
    """:class:`~torchrl_sorl.ShortcutActor` over a :class:`~torchrl_sorl.ShortcutNet` (reference: 4 x 512, no
    LayerNorm). A partial: ``obs_dim`` / ``action_dim`` left ``None`` are read from the dataset."""

    obs_dim: int | None = None
    action_dim: int | None = None
    hidden_sizes: list[int] = field(default_factory=lambda: default_of(ShortcutNet, "hidden_sizes"))
    layer_norm: bool = default_of(ShortcutNet, "layer_norm")
    num_steps: int | None = None  # the loss's max_k_backprop, as examples/sorl/train.py's actor
    deterministic: str = default_of(ShortcutActor, "deterministic")
    _target_: str = "torchrl_sorl.trainer.torchrl_configs.make_shortcut_actor"
    _partial_: bool = True


@dataclass
class SORLCriticConfig(_Config):
    """:func:`~torchrl_sorl.make_sorl_critic`: the step-conditioned Q ensemble (reference: 4 x 512, LayerNorm
    after GELU). A partial, sized like :class:`ShortcutActorConfig`; the loss's ``num_qvalue_nets`` sets the count."""

    obs_dim: int | None = None
    action_dim: int | None = None
    hidden_sizes: list[int] = field(default_factory=lambda: default_of(make_sorl_critic, "hidden_sizes"))
    layer_norm: bool = default_of(make_sorl_critic, "layer_norm")
    _target_: str = "torchrl_sorl.modules.make_sorl_critic"
    _partial_: bool = True
    _convert_: str = "all"


@dataclass
class SORLLossConfig(SORLLossSettings, LossConfig):
    """:class:`~torchrl_sorl.SORLLoss` with the settings of
    :class:`~torchrl_sorl.trainer.config_schema.SORLLossSettings` (the names, defaults and checks of
    ``examples/sorl/train.py``'s ``loss=sorl``: ``discount`` sets its TD(0) estimator, ``num_qvalue_nets`` the
    critics).

    A partial by default, so that :func:`make_sorl_trainer` can size the networks from the dataset."""

    actor_network: Any = field(default_factory=ShortcutActorConfig)
    qvalue_network: Any = field(default_factory=SORLCriticConfig)
    _partial_: bool = True
    _target_: str = "torchrl_sorl.trainer.torchrl_configs.make_sorl_loss"
    _convert_: str = "object"


@dataclass
class OGBenchDatasetConfig(TaskSettings, _Config):
    """An OGBench single-task dataset as a replay buffer (``torchrl_sorl.data.load_ogbench``).

    The task's keys are ``examples/sorl/train.py``'s ``task`` block, names, defaults and checks
    (:class:`~torchrl_sorl.trainer.config_schema.TaskSettings`): ``generate.enabled=true`` makes a missing
    pointmaze / cube / scene / puzzle file locally once with OGBench's own oracles, in the same place, so both
    trainers share one generated file. ``split="val"``: the held-out ``-val`` file written beside it (``None``
    when it does not exist), for the trainer's ``validation_dataset``."""

    split: str = "train"
    storage: str = "memory"
    device: str | None = None
    batch_size: int = 256
    _target_: str = "torchrl_sorl.trainer.torchrl_configs.make_ogbench_dataset"
    _convert_: str = "all"


@dataclass
class OGBenchEnvConfig(_Config):
    """The task's OGBench simulator (``make_ogbench_env``) with TorchRL's ``RewardSum`` (``episode_reward``);
    ``max_episode_steps`` truncates episodes earlier than OGBench's own limit (``StepCounter``)."""

    name: str = MISSING
    num_envs: int = 1
    seed: int | None = None
    max_episode_steps: int | None = None
    device: str | None = None
    _target_: str = "torchrl_sorl.trainer.torchrl_configs.make_ogbench_training_env"


@dataclass
class SORLTrainerConfig(UpdateSettings, TrainerConfig):
    """Hydra configuration for :class:`~torchrl_sorl.algorithms.SORLTrainer` (see :func:`make_sorl_trainer`).

    The update's settings are :class:`~torchrl_sorl.trainer.config_schema.UpdateSettings`, as
    ``examples/sorl/train.py``'s ``optim`` group: ``optimizer_mode``, ``lr``, ``grad_clip_norm``, ``tau``,
    ``gradient_steps`` (the offline updates, ``SORLTrainer``'s ``offline_steps``).
    ``optimizer`` takes TorchRL's ``optimizer=adam`` partial (its ``lr``/``betas``/``eps``; note TorchRL's
    ``AdamConfig`` defaults to ``eps=1e-4``, the reference uses 1e-8). ``total_frames > 0`` fine-tunes online
    after ``gradient_steps`` with ``collector`` (a partial of TorchRL's ``collector=sync``; the policy is the
    loss's actor), sampling ``offline_fraction`` of each batch from the dataset (``null``: uniformly from
    dataset and online data together). ``eval_env`` evaluates every ``eval_interval`` updates and at the end,
    at each ``eval_num_steps``. ``validation_dataset`` (``replay_buffer=ogbench`` with ``split: val``) logs the
    loss terms on one of its batches every ``validation_interval`` updates (:class:`SORLValidationHook`).
    ``lr`` applies only when ``optimizer`` is ``null``. ``fused`` / ``precision`` / ``compile`` pick the update's
    fast path (``SORLUpdater``'s; ``docs/fast_path.md``): ``trainer.fused=true trainer.compile=true`` is the
    fastest on a CPU."""

    loss_module: Any = MISSING
    replay_buffer: Any = MISSING
    optimizer: Any = None
    compile: Any = default_of(SORLUpdater, "compile")  # True, False or "auto" (SORLUpdater's)
    compile_cache_dir: str | None = None  # torch.compile's caches (use_compile_cache); null: torch's default
    fused: Any = default_of(SORLUpdater, "fused")  # True, False or "auto" (SORLUpdater's)
    precision: str = default_of(SORLUpdater, "precision")
    stop_on_nonfinite: bool = default_of(SORLTrainer, "stop_on_nonfinite")
    max_norm_growth: float | None = default_of(SORLTrainer, "max_norm_growth")
    collector: Any = None
    total_frames: int = 0
    offline_fraction: float | None = default_of(online_replay_buffer, "offline_fraction")
    optim_steps_per_batch: int = default_of(SORLTrainer, "optim_steps_per_batch")
    eval_env: Any = None
    eval_interval: int = default_of(SORLEvaluationHook, "interval")
    eval_num_steps: list[int] = field(default_factory=lambda: list(_EVAL_NUM_STEPS))
    eval_num_episodes: int = default_of(SORLEvaluationHook, "num_episodes")
    eval_num_samples: int = default_of(SORLEvaluationHook, "num_samples")
    eval_final: bool = default_of(SORLEvaluationHook, "final")
    validation_dataset: Any = None
    validation_interval: int = 0
    device: str | None = None
    batch_size: int | None = None
    logger: Any = None
    progress_bar: bool = False
    seed: int | None = None
    save_trainer_interval: int = 10000
    log_interval: int = 10000
    save_trainer_file: Any = None
    checkpoint: Any = None
    checkpoint_rotation: Any = None
    checkpoint_metadata: Any = None
    enable_logging: bool = False
    log_timings: bool = False
    hooks: list[Any] | None = None
    _target_: str = "torchrl_sorl.trainer.torchrl_configs.make_sorl_trainer"


def make_shortcut_actor(
    *, obs_dim: int | None, action_dim: int | None, hidden_sizes: list[int],
    layer_norm: bool = ShortcutActorConfig.layer_norm, num_steps: int | None = ShortcutActorConfig.num_steps,
    deterministic: str = ShortcutActorConfig.deterministic, action_spec: Any = None,
) -> ShortcutActor:
    """A shortcut actor alone (``model=sorl_actor`` used outside ``loss=sorl``), actions in ``action_spec`` (default
    OGBench's [-1, 1]) at ``num_steps`` (default 8). Inside ``loss=sorl`` the loss builds its actor from the same
    settings (:func:`make_sorl_loss`).

    >>> make_shortcut_actor(obs_dim=3, action_dim=2, hidden_sizes=[8]).num_steps
    8
    """
    if obs_dim is None or action_dim is None:
        raise ValueError(
            f"the SORL actor needs obs_dim and action_dim, got obs_dim={obs_dim}, action_dim={action_dim}: set "
            "them in the model config or let make_sorl_trainer read them from the replay buffer."
        )
    spec = Bounded(-1.0, 1.0, shape=(action_dim,)) if action_spec is None else action_spec
    return ShortcutActor(ShortcutNet(obs_dim, action_dim, hidden_sizes=tuple(hidden_sizes), layer_norm=layer_norm),
                         spec=spec, num_steps=8 if num_steps is None else num_steps, deterministic=deterministic)


def _sized(network: Any, obs_dim: int | None, action_dim: int | None, **extra: Any) -> Any:
    """``network`` as is when built; a partial called with the dims its config left unset (and ``extra``)."""
    if isinstance(network, (nn.Module, list, tuple)):
        return network
    keywords = getattr(network, "keywords", {})
    dims = {"obs_dim": obs_dim, "action_dim": action_dim}
    return network(**{k: v for k, v in dims.items() if keywords.get(k) is None}, **extra)


def _ours(network: Any, factory: Any) -> dict[str, Any] | None:
    """The keywords of a partial of ``factory`` (one of this module's model configs), else ``None``."""
    return dict(network.keywords) if isinstance(network, functools.partial) and network.func is factory else None


def make_sorl_loss(
    *, actor_network: Any, qvalue_network: Any, obs_dim: int | None = None, action_dim: int | None = None,
    action_spec: Any = None, **settings: Any,
) -> SORLLoss:
    """Build :class:`~torchrl_sorl.SORLLoss` from :class:`~torchrl_sorl.trainer.config_schema.SORLLossSettings`
    (checked, every problem at once; unset: their defaults), with a TD(0) value estimator at ``discount``.

    With this module's ``model=sorl_actor`` / ``model=sorl_critic`` (the default) the loss is built by the same
    code as ``examples/sorl/train.py``'s (``torchrl_sorl.methods.SORL.build_loss``): the actor acts at
    ``max_k_backprop`` steps unless its ``num_steps`` is set, in ``action_spec`` (the environment's, which
    :func:`make_sorl_trainer` passes; OGBench's [-1, 1] without one), the networks sized by ``obs_dim`` /
    ``action_dim`` where unset. Other (built, or foreign) networks are used as given.

    >>> loss = make_sorl_loss(actor_network=functools.partial(make_shortcut_actor, hidden_sizes=[8]),
    ...                       qvalue_network=functools.partial(make_sorl_critic, hidden_sizes=[8]), obs_dim=3, action_dim=2)
    >>> loss.k_values, loss.num_qvalue_nets, loss.actor_network.num_steps
    ([1, 2, 4, 8], 2, 8)
    """
    settings = {**asdict(SORLLossSettings()), **settings}
    check_settings(SORLLossSettings, settings, "loss.")
    actor, critic = _ours(actor_network, make_shortcut_actor), _ours(qvalue_network, make_sorl_critic)
    if actor is not None and critic is not None:
        obs_dim, action_dim = actor.get("obs_dim") or obs_dim, actor.get("action_dim") or action_dim
        if obs_dim is None or action_dim is None:
            raise ValueError(f"the SORL loss needs obs_dim and action_dim, got obs_dim={obs_dim}, "
                             f"action_dim={action_dim}: set them or let make_sorl_trainer read them from the data.")
        network = {"actor_hidden": actor["hidden_sizes"], "actor_layer_norm": actor.get("layer_norm", False),
                   "critic_hidden": critic["hidden_sizes"], "critic_layer_norm": critic.get("layer_norm", True)}
        spec = Bounded(-1.0, 1.0, shape=(action_dim,)) if action_spec is None else action_spec
        loss = SORL.build_loss(obs_dim, spec, network, settings)
        if actor.get("num_steps") is not None:
            loss.actor_network.num_steps = int(actor["num_steps"])
        loss.actor_network.deterministic = actor.get("deterministic", ShortcutActorConfig.deterministic)
        return loss
    critic_net = _sized(qvalue_network, obs_dim, action_dim, num_qvalue_nets=settings["num_qvalue_nets"])
    discount = settings.pop("discount")
    return SORLLoss(_sized(actor_network, obs_dim, action_dim), critic_net, **settings).make_value_estimator(gamma=discount)


def make_ogbench_dataset(
    *, name: str, dataset_dir: str, split: str = "train", download: bool = False, storage: str = "memory",
    device: str | None = None, batch_size: int = 256, generate: dict[str, Any] | None = None, source: str = "ogbench",
    env: str | None = None,
) -> ReplayBuffer | None:
    """The task's dataset as a replay buffer, generated once into ``dataset_dir`` when ``generate["enabled"]`` and
    missing; ``split="val"``: its ``-val`` split, ``None`` when that file does not exist.

    >>> make_ogbench_dataset(name="pointmaze-medium-navigate-singletask-task3-v0", dataset_dir="data_cache/generated",
    ...                      generate={"enabled": True, "num_episodes": 300})  # doctest: +SKIP
    """
    task = {"name": name, "dataset_dir": dataset_dir, "download": download, "generate": generate or {}}
    if source != "ogbench" or env is not None:
        raise ValueError(f"replay_buffer=ogbench: source={source!r}, env={env!r}; this group loads OGBench tasks (a "
                         "Minari dataset or a transitions file: examples/sorl/train.py dataset=minari / dataset=arrays, "
                         "or torchrl_sorl.data.load_minari / load_arrays)")
    if split not in ("train", "val"):
        raise ValueError(f"replay_buffer.split must be 'train' or 'val', got {split!r}.")
    options = {"batch_size": batch_size, "storage": storage, "device": device if storage == "device" else None}
    if split == "val":  # written with the training file, which the trainer's replay_buffer loads first
        return load_validation_dataset(task, **options)
    return load_task_dataset(task, **options)


def make_ogbench_training_env(
    *, name: str, num_envs: int = 1, seed: int | None = None, max_episode_steps: int | None = None,
    device: str | None = None,
) -> EnvBase:
    """``make_ogbench_env`` plus ``RewardSum`` (and ``StepCounter`` when ``max_episode_steps`` is set).

    >>> env = make_ogbench_training_env(name="pointmaze-medium-navigate-singletask-task3-v0", max_episode_steps=5)
    >>> env.rollout(10)["next", "truncated"].sum().item()
    1
    """
    transforms = [RewardSum(in_keys=["reward"], out_keys=["episode_reward"])]
    if max_episode_steps is not None:
        transforms.append(StepCounter(max_steps=max_episode_steps))
    env = make_ogbench_env(name, num_envs=num_envs, seed=seed, device=device)
    if not isinstance(env, TransformedEnv):  # an OGBenchVectorEnv (or ParallelEnv) of copies
        return TransformedEnv(env, Compose(*transforms))
    for transform in transforms:
        env.append_transform(transform)
    return env


def _collector_factory(collector: Any, policy: nn.Module, total_frames: int) -> Any:
    """A collector partial completed with the trainer's policy and frame budget (created after the offline phase)."""
    if collector is None or isinstance(collector, BaseCollector):
        return collector
    keywords = getattr(collector, "keywords", {})
    extra: dict[str, Any] = {}
    if keywords.get("policy") is None and keywords.get("policy_factory") is None:
        extra["policy"] = policy
    if keywords.get("total_frames", -1) in (-1, None):
        extra["total_frames"] = total_frames
    if keywords.get("auto_register_policy_transforms") is None:
        extra["auto_register_policy_transforms"] = False
    return functools.partial(collector, **extra)


def make_sorl_trainer(
    *, loss_module: Any, replay_buffer: ReplayBuffer, collector: Any = None, total_frames: int = 0,
    offline_fraction: float | None = SORLTrainerConfig.offline_fraction, eval_env: EnvBase | None = None,
    eval_interval: int = SORLTrainerConfig.eval_interval,
    eval_num_steps: Sequence[int] = _EVAL_NUM_STEPS,
    eval_num_episodes: int = SORLTrainerConfig.eval_num_episodes,
    eval_num_samples: int = SORLTrainerConfig.eval_num_samples, eval_final: bool = SORLTrainerConfig.eval_final,
    validation_dataset: ReplayBuffer | None = None, validation_interval: int = 0, seed: int | None = None,
    batch_size: int | None = None, hooks: list[Any] | None = None,
    gradient_steps: int = UpdateSettings.gradient_steps, **kwargs: Any,
) -> SORLTrainer:
    """Connect the SORL loss partial, dataset, collector and evaluation env into a :class:`SORLTrainer`.

    The torch RNG is seeded with ``seed`` before the networks are built; a loss partial gets its networks' dims
    from the dataset; with ``total_frames > 0`` the replay becomes :func:`online_replay_buffer` and episode
    outcomes are logged (:class:`OnlineEpisodeLogger`); ``eval_env`` adds :class:`SORLEvaluationHook`;
    ``validation_dataset`` with ``validation_interval > 0`` adds :class:`SORLValidationHook`. The update's
    settings (:class:`~torchrl_sorl.trainer.config_schema.UpdateSettings`) are checked first, all at once.

    >>> # trainer = make_sorl_trainer(loss_module=cfg_loss_partial, replay_buffer=dataset, gradient_steps=1000)
    """
    update = {f.name: kwargs.pop(f.name, f.default) for f in fields(UpdateSettings) if f.name != "gradient_steps"}
    check_settings(UpdateSettings, {**update, "gradient_steps": gradient_steps}, "trainer.")
    fast = {"enabled": kwargs.pop("compile", SORLTrainerConfig.compile), "fused": kwargs.pop("fused", SORLTrainerConfig.fused),
            "precision": kwargs.pop("precision", SORLTrainerConfig.precision),
            "cache_dir": kwargs.pop("compile_cache_dir", None)}
    if seed is not None:
        torch.manual_seed(seed)
    if not isinstance(loss_module, LossModule):
        probe = replay_buffer[0]
        sized = {"obs_dim": probe["observation"].shape[-1], "action_dim": probe["action"].shape[-1]}
        if eval_env is not None and getattr(loss_module, "func", None) is make_sorl_loss:  # the env's action bounds
            sized["action_spec"] = eval_env.action_spec_unbatched
        loss_module = loss_module(**sized)
    batch_size = batch_size or getattr(replay_buffer, "batch_size", None) or 256
    if total_frames > 0:
        replay_buffer = online_replay_buffer(
            replay_buffer, online_frames=total_frames, offline_fraction=offline_fraction, batch_size=batch_size
        )
    updater = SORL.make_updater(loss_module, {**update, "gradient_steps": gradient_steps}, fast)  # examples/sorl/train.py's updater, from the same settings
    apply_adam_settings(updater, kwargs.pop("optimizer", None))
    trainer = SORLTrainer(
        loss_module=loss_module, replay_buffer=replay_buffer, offline_steps=gradient_steps, total_frames=total_frames,
        updater=updater,
        seed=seed, batch_size=batch_size, collector=_collector_factory(collector, loss_module.actor_network, total_frames),
        **kwargs,
    )
    if eval_env is not None:
        SORLEvaluationHook(
            eval_env, interval=eval_interval, num_episodes=eval_num_episodes,
            num_steps=eval_num_steps,
            num_samples=eval_num_samples, final=eval_final, seed=0 if seed is None else seed,
        ).register(trainer)
    if validation_dataset is not None and validation_interval > 0:
        SORLValidationHook(validation_dataset, interval=validation_interval, seed=0 if seed is None else seed).register(trainer)
    if total_frames > 0:
        OnlineEpisodeLogger().register(trainer)
    _register_trainer_hooks(trainer, hooks)
    return trainer


@dataclass
class FQLNetworkConfig(_Config):
    """One of FQL's networks for TorchRL's ``loss=fql`` (``FQLLossConfig``): ``model=fql_flow`` (the BC flow),
    ``model=fql_actor`` (the one-step policy) or ``model=fql_critic`` (the critic ensemble), as
    :func:`make_fql_network` builds them. ``seed`` makes the initialisation repeatable (each part its own stream);
    ``obs_dim``/``action_dim`` can come from the task with ``${ogbench_dim:<task>,observation|action}``."""

    part: str = MISSING
    obs_dim: int = MISSING
    action_dim: int = MISSING
    hidden_sizes: list[int] = field(default_factory=lambda: default_of(make_fql_flow, "hidden_sizes"))
    layer_norm: bool = False
    num_steps: int | None = None
    num_qvalue_nets: int | None = None
    seed: int | None = None
    _target_: str = "torchrl_sorl.trainer.torchrl_configs.make_fql_network"


#: The builder of each FQL network part and the offset of its seed.
_FQL_PARTS = {"flow": (make_fql_flow, 0), "actor": (make_fql_actor, 1), "critic": (make_fql_critic, 2)}


def make_fql_network(*, part: str, seed: int | None = None, num_steps: int | None = None,
                     num_qvalue_nets: int | None = None, **kwargs: Any) -> nn.Module | list[nn.Module]:
    """``make_fql_flow`` / ``make_fql_actor`` / ``make_fql_critic`` by ``part``, initialised from ``seed`` (+0/1/2)
    without moving the global torch RNG.

    >>> make_fql_network(part="flow", obs_dim=3, action_dim=2, hidden_sizes=[8], num_steps=4, seed=0).module.num_steps
    4
    """
    if part not in _FQL_PARTS:
        raise ValueError(f"part must be one of {sorted(_FQL_PARTS)}, got {part!r}.")
    builder, offset = _FQL_PARTS[part]
    options = {"flow": {"num_steps": num_steps}, "critic": {"num_qvalue_nets": num_qvalue_nets}}.get(part, {})
    extra = {key: value for key, value in options.items() if value is not None}  # else the builder's default
    if seed is None:
        return builder(**kwargs, **extra)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed + offset)
        return builder(**kwargs, **extra)


@functools.cache
def ogbench_dim(task: str, key: str) -> int:
    """The width of an OGBench task's ``observation`` or ``action`` (the ``${ogbench_dim:<task>,<key>}`` resolver).

    >>> ogbench_dim("pointmaze-medium-navigate-singletask-task3-v0", "observation")
    2
    """
    env = make_ogbench_env(task)
    try:
        spec = env.action_spec_unbatched if key == "action" else env.observation_spec_unbatched[key]
        return int(spec.shape[-1])
    finally:
        env.close()


def _register_configs() -> None:
    cs = ConfigStore.instance()
    cs.store(group="model", name="sorl_actor", node=ShortcutActorConfig)
    cs.store(group="model", name="sorl_critic", node=SORLCriticConfig)
    cs.store(group="loss", name="sorl", node=SORLLossConfig)
    cs.store(group="replay_buffer", name="ogbench", node=OGBenchDatasetConfig)
    cs.store(group="env", name="ogbench", node=OGBenchEnvConfig)
    cs.store(group="trainer", name="sorl", node=SORLTrainerConfig)
    for part in _FQL_PARTS:
        cs.store(group="model", name=f"fql_{part}", node=FQLNetworkConfig(part=part, layer_norm=part == "critic"))
    if not OmegaConf.has_resolver("ogbench_dim"):
        OmegaConf.register_new_resolver("ogbench_dim", ogbench_dim)


_register_configs()
