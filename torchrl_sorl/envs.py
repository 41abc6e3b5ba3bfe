"""OGBench's single-task simulators as TorchRL envs: one copy, or a batch stepped in one TorchRL call.

SORL (Espinosa-Dice et al., 2025, arXiv 2505.22866) evaluates on OGBench's single-task envs: float32 observations,
actions in [-1, 1], ``info["success"]`` at an episode's end (the env terminates at success or truncates at its
step limit). :func:`make_ogbench_env` builds them; ``num_envs > 1`` gives an :class:`OGBenchVectorEnv`.
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl._utils import (
    seed_generator,  # EnvBase.set_seed's chain (TorchRL exports it nowhere public)
)
from torchrl.data import Categorical, Composite
from torchrl.envs import DoubleToFloat, EnvBase, GymWrapper, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.gym_like import BaseInfoDictReader
from torchrl.record import PixelRenderTransform

from torchrl_sorl.data.ogbench import ogbench_env_id
from torchrl_sorl.data.validation import in_unit_box

__all__ = ["OGBenchSuccessReader", "OGBenchVectorEnv", "acts_in_unit_box", "episode_limit", "make_gym_env", "make_minari_env",
           "make_ogbench_env"]

# OGBench's manipulation envs build a new float32 ``Box`` from float64 bounds on every ``action_space`` access
# (inside ``reset`` too, never inside ``step``); gymnasium warns about the cast each time. The warning is
# harmless and silenced locally.
_BOX_CAST_WARNING = r".*precision lowered by casting to float32"


def acts_in_unit_box(action_spec) -> bool:
    """Whether a bounded action spec lies within [-1, 1] (OGBench's range; data there is clipped to it, and FQL acts
    only there): :func:`~torchrl_sorl.data.validation.in_unit_box` of its space.

    >>> from torchrl.data import Bounded
    >>> acts_in_unit_box(Bounded(-1, 1, shape=(2,))), acts_in_unit_box(Bounded(-2, 2, shape=(1,)))
    (True, False)
    """
    return in_unit_box(action_spec.space)


def episode_limit(name: str) -> int:
    """The episode step limit OGBench registers for a task (dataset-style name or env id).

    >>> episode_limit("cube-single-play-singletask-task2-v0")
    200
    """
    import gymnasium

    return int(gymnasium.spec(ogbench_env_id(name)).max_episode_steps)


class OGBenchSuccessReader(BaseInfoDictReader):
    """Writes ``info["success"]`` as a boolean ``"success"`` entry of shape ``[1]`` (False when absent, e.g. at reset).

    >>> reader = OGBenchSuccessReader()
    >>> reader({"success": 1.0}, TensorDict())["success"]
    tensor([True])
    """

    def __init__(self) -> None:
        self._info_spec = Composite(success=Categorical(2, shape=(1,), dtype=torch.bool))

    def __call__(self, info_dict: dict[str, Any], tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set("success", torch.tensor([bool(info_dict.get("success", False))]))
        return tensordict

    @property
    def info_spec(self) -> Composite:
        return self._info_spec


def _quiet_box_cast(method: Callable[..., Any]) -> Callable[..., Any]:
    @functools.wraps(method)
    def quiet(*args: Any, **kwargs: Any) -> Any:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=_BOX_CAST_WARNING, category=UserWarning)
            return method(*args, **kwargs)

    return quiet


def _make_gym_env(env_id: str) -> Any:
    """``gymnasium.make(env_id)`` with a quiet, reproducible ``reset``.

    OGBench's reset takes a few ``action_space.sample()`` steps to settle the simulator, and gymnasium's
    ``reset(seed=)`` reseeds the env's ``np_random`` but not its action space, so ``reset(seed=s)`` seeds the action
    space too (without it the same seed gave another start state on every evaluation)."""
    import gymnasium
    import ogbench  # noqa: F401  (registers the environments)

    gym_env = _quiet_box_cast(gymnasium.make)(env_id)
    reset = gym_env.reset

    @_quiet_box_cast
    @functools.wraps(reset)
    def seeded_reset(*args: Any, seed: int | None = None, **kwargs: Any) -> Any:
        if seed is not None:
            gym_env.unwrapped.action_space.seed(seed)
        return reset(*args, seed=seed, **kwargs)

    gym_env.reset = seeded_reset
    return gym_env


def _make_single_env(env_id: str, device: torch.device | str | None, render: bool) -> EnvBase:
    env = _gym_env(_make_gym_env(env_id), env_id, device)
    if render:
        # OGBench envs render through ``env.render()`` and declare no ``render_modes``, so gym's pixel wrapper
        # does not apply; TorchRL's render transform calls ``render()`` after every reset and step.
        env.append_transform(PixelRenderTransform())
    return env


class OGBenchVectorEnv(EnvBase):
    """``num_envs`` copies of one OGBench env stepped in one TorchRL call (batch size ``[num_envs]``).

    The same episodes as a :class:`~torchrl.envs.SerialEnv` of :func:`make_ogbench_env`'s single envs, to the bit:
    the same specs, the same seeds per copy (``set_seed`` chains TorchRL's ``seed_generator`` as ``SerialEnv``
    does), resets and steps in copy order (OGBench's mazes draw start noise from numpy's global generator), and
    the same float32 casts. It skips the per-copy TorchRL wrapper and transform calls, which cost about four
    times the simulator itself on pointmaze (benchmarks/RESULTS.md, evaluation throughput).

    >>> env = OGBenchVectorEnv("pointmaze-medium-navigate-singletask-task1-v0", num_envs=3)
    >>> next_seed = env.set_seed(0)
    >>> env.rollout(2)["next", "observation"].shape
    torch.Size([3, 2, 2])
    """

    def __init__(self, name: str, num_envs: int, device: torch.device | str | None = None) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        super().__init__(device="cpu" if device is None else device, batch_size=torch.Size([num_envs]))
        env_id = ogbench_env_id(name)
        self._envs = [_make_gym_env(env_id) for _ in range(num_envs)]
        template = _make_single_env(env_id, device, render=False)  # a copy of its own: its specs, expanded
        batch = self.batch_size
        self.full_observation_spec = template.full_observation_spec.expand(*batch, *template.batch_size).clone()
        self.full_action_spec = template.full_action_spec.expand(*batch).clone()
        self.full_reward_spec = template.full_reward_spec.expand(*batch).clone()
        self.full_done_spec = template.full_done_spec.expand(*batch).clone()
        template.close()
        self._action_dtype = _quiet_box_cast(getattr)(self._envs[0], "action_space").dtype
        shape = self.full_observation_spec["observation"].shape
        self._observation = np.zeros(shape, dtype=self._envs[0].observation_space.dtype)  # the simulator's dtype

    def set_seed(self, seed: int | None = None, static_seed: bool = False) -> int | None:
        """Copy i resets with ``seed`` passed through ``seed_generator`` i times (``SerialEnv``'s chain); returns
        the next seed of the chain."""
        return self._set_seed(seed, static_seed)

    def _set_seed(self, seed: int | None, static_seed: bool = False) -> int | None:
        for gym_env in self._envs:
            if seed is not None:
                gym_env.reset(seed=seed)
                seed = seed if static_seed else seed_generator(seed)
        return seed

    def _result(self, extra: dict[str, np.ndarray]) -> TensorDictBase:
        """The batch's tensordict: the observations (float32, as ``DoubleToFloat`` casts them) and ``extra``."""
        entries = {"observation": torch.from_numpy(self._observation.astype(np.float32))}
        entries |= {key: torch.from_numpy(value).reshape(len(self._envs), 1) for key, value in extra.items()}
        return TensorDict(entries, batch_size=self.batch_size, device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        reset = [True] * len(self._envs) if mask is None else mask.reshape(len(self._envs)).tolist()
        success = np.zeros(len(self._envs), dtype=bool)
        for i, gym_env in enumerate(self._envs):
            if reset[i]:
                self._observation[i], info = gym_env.reset()
                success[i] = bool(info.get("success", False))
        false = np.zeros(len(self._envs), dtype=bool)
        return self._result({"success": success, "done": false, "terminated": false, "truncated": false})

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = tensordict.get("action").detach().cpu().numpy().astype(self._action_dtype, copy=False)
        reward = np.zeros(len(self._envs), dtype=np.float32)
        flags = np.zeros((3, len(self._envs)), dtype=bool)  # terminated, truncated, success
        for i, gym_env in enumerate(self._envs):
            self._observation[i], reward[i], flags[0, i], flags[1, i], info = gym_env.step(actions[i])
            flags[2, i] = bool(info.get("success", False))
        return self._result({"reward": reward, "terminated": flags[0], "truncated": flags[1],
                             "done": flags[0] | flags[1], "success": flags[2]})

    def close(self, *, raise_if_closed: bool = True) -> None:
        for gym_env in self._envs:
            gym_env.close()
        super().close(raise_if_closed=raise_if_closed)


def make_ogbench_env(
    name: str,
    *,
    num_envs: int = 1,
    seed: int | None = None,
    device: torch.device | str | None = None,
    render: bool = False,
    parallel: bool = False,
) -> EnvBase:
    """An OGBench single-task environment as a TorchRL env.

    Float32 ``"observation"``, ``"action"`` in [-1, 1], ``"success"`` read from ``info`` and OGBench's own episode
    limit (``truncated``); OGBench's single-task envs terminate at success. With ``num_envs > 1`` the copies run in
    an :class:`OGBenchVectorEnv` (batch size ``[num_envs]``; one policy call serves every copy), or in a
    :class:`~torchrl.envs.ParallelEnv` with ``parallel=True`` (worker processes; only worth it with spare cores;
    OGBench draws the mazes' start noise from numpy's global generator, which a seed does not reach in the workers,
    so seeded episodes do not repeat there: use the default for a seeded evaluation).
    ``render=True`` (one copy) adds ``"pixels"`` (needs ``MUJOCO_GL=egl`` on a headless machine).

    >>> env = make_ogbench_env("cube-single-play-singletask-task2-v0", seed=0)
    >>> env.reset()["observation"].dtype
    torch.float32
    """
    env_id = ogbench_env_id(name)
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    if render and num_envs > 1:
        raise ValueError(f"render=True records one env: num_envs must be 1, got {num_envs}")
    if num_envs == 1:
        env = _make_single_env(env_id, device, render)
    elif parallel:
        env = ParallelEnv(num_envs, functools.partial(_make_single_env, env_id, device, False), device=device)
    else:
        env = OGBenchVectorEnv(env_id, num_envs, device=device)
    if seed is not None:
        env.set_seed(seed)
    return env


def _gym_env(gym_env: Any, name: str, device: torch.device | str | None) -> EnvBase:
    """A gymnasium env with Box observations as a TorchRL env writing ``success`` (``info["success"]``, else False)."""
    import gymnasium  # noqa: PLC0415

    if not isinstance(gym_env.observation_space, gymnasium.spaces.Box):
        raise ValueError(f"{name}: its environment's observations are {type(gym_env.observation_space).__name__}; "
                         "the shortcut policy takes a Box (a flat vector)")
    env = _quiet_box_cast(GymWrapper)(gym_env, device=device)
    env.set_info_dict_reader(OGBenchSuccessReader())  # info["success"] where the env has it, else False
    return TransformedEnv(env, DoubleToFloat())


def _recovered_env(dataset: Any, device: torch.device | str | None) -> EnvBase:
    return _gym_env(dataset.recover_environment(eval_env=True), dataset.spec.dataset_id, device)


def _copies(single: Callable[[], EnvBase], num_envs: int, seed: int | None,
            device: torch.device | str | None) -> EnvBase:
    """``single()``, or ``num_envs`` of them in a ``SerialEnv``; seeded when ``seed`` is given."""
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    env = single() if num_envs == 1 else SerialEnv(num_envs, single, device=device)
    if seed is not None:
        env.set_seed(seed)
    return env


def make_gym_env(env_id: str, *, num_envs: int = 1, seed: int | None = None,
                 device: torch.device | str | None = None) -> EnvBase:
    """A registered gymnasium environment (``gymnasium.make(env_id)``) as :func:`make_minari_env` wraps a
    recovered one: float32 ``"observation"``, ``"success"`` from ``info``, ``num_envs`` copies in a ``SerialEnv``.

    >>> make_gym_env("MountainCarContinuous-v0", num_envs=2).batch_size
    torch.Size([2])
    """
    import gymnasium  # noqa: PLC0415

    return _copies(lambda: _gym_env(gymnasium.make(env_id), env_id, device), num_envs, seed, device)


def make_minari_env(
    dataset: str | Any, *, num_envs: int = 1, seed: int | None = None, device: torch.device | str | None = None,
    download: bool = False,
) -> EnvBase:
    """The environment a Minari dataset recovers (its recorded ``eval_env``, else its ``env``) as a TorchRL env:
    float32 ``"observation"``, ``"success"`` from ``info["success"]`` (False where the env reports none, so such
    tasks are judged by their returns), ``num_envs`` copies in a :class:`~torchrl.envs.SerialEnv`.

    ``dataset`` is a local Minari dataset directory, a dataset id (``MINARI_DATASETS_PATH``; ``download=True``
    fetches it) or an open ``MinariDataset``.

    >>> env = make_minari_env("/path/to/minari/dataset")  # doctest: +SKIP
    """
    from torchrl_sorl.data.minari import open_minari  # noqa: PLC0415  (minari is imported only where used)

    data = open_minari(dataset, download=download) if isinstance(dataset, (str, Path)) else dataset
    return _copies(functools.partial(_recovered_env, data, device), num_envs, seed, device)
