"""OGBench environments for TorchRL and success-rate evaluation of any TorchRL policy.

SORL (Espinosa-Dice et al., 2025, arXiv 2505.22866) reports OGBench's own metric: the fraction of episodes whose
last step has ``info["success"]``, where an episode ends at success or at the environment's step limit.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite
from torchrl.envs import DoubleToFloat, EnvBase, GymWrapper, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.gym_like import BaseInfoDictReader
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.record import PixelRenderTransform

from torchrl_sorl.data.ogbench import ogbench_env_id

__all__ = [
    "OGBenchSuccessReader",
    "episode_limit",
    "evaluate_policy",
    "make_ogbench_env",
    "ogbench_env_id",
    "record_video",
]

logger = logging.getLogger(__name__)

Policy = Callable[[TensorDictBase], TensorDictBase]
"""A TorchRL policy: usually a ``TensorDictModuleBase`` reading ``"observation"`` and writing ``"action"``."""

# OGBench's manipulation envs build a new float32 ``Box`` from float64 bounds on every ``action_space`` access
# (also inside ``reset``); gymnasium warns about the cast each time. The warning is harmless and silenced locally.
_BOX_CAST_WARNING = r".*precision lowered by casting to float32"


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
    >>> from tensordict import TensorDict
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


def _seed_action_space_on_reset(gym_env: Any) -> Any:
    """Make ``reset(seed=s)`` reproducible: OGBench's reset takes a few ``action_space.sample()`` steps to settle
    the simulator, and gymnasium's ``reset(seed=)`` reseeds the env's ``np_random`` but not its action space, so
    without this the same seed gave another start state on every evaluation."""
    reset = gym_env.reset

    @functools.wraps(reset)
    def seeded_reset(*args: Any, seed: int | None = None, **kwargs: Any) -> Any:
        if seed is not None:
            gym_env.unwrapped.action_space.seed(seed)
        return reset(*args, seed=seed, **kwargs)

    gym_env.reset = seeded_reset
    return gym_env


def _make_single_env(env_id: str, device: torch.device | str | None, render: bool) -> EnvBase:
    import gymnasium
    import ogbench  # noqa: F401  (registers the environments)

    make = _quiet_box_cast(gymnasium.make)
    gym_env = _seed_action_space_on_reset(make(env_id))
    gym_env.reset = _quiet_box_cast(gym_env.reset)
    gym_env.step = _quiet_box_cast(gym_env.step)
    env = _quiet_box_cast(GymWrapper)(gym_env, device=device)
    env.set_info_dict_reader(OGBenchSuccessReader())
    env = TransformedEnv(env, DoubleToFloat())
    if render:
        # OGBench envs render through ``env.render()`` and declare no ``render_modes``, so gym's pixel wrapper
        # does not apply; TorchRL's render transform calls ``render()`` after every reset and step.
        env.append_transform(PixelRenderTransform())
    return env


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
    a :class:`~torchrl.envs.SerialEnv` (batch size ``[num_envs]``; one policy call serves every copy), or in a
    :class:`~torchrl.envs.ParallelEnv` with ``parallel=True`` (worker processes; only worth it with spare cores).
    ``render=True`` adds ``"pixels"`` (needs ``MUJOCO_GL=egl`` on a headless machine).

    >>> env = make_ogbench_env("cube-single-play-singletask-task2-v0", seed=0)
    >>> env.reset()["observation"].dtype
    torch.float32
    """
    env_id = ogbench_env_id(name)
    factory = functools.partial(_make_single_env, env_id, device, render)
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    if num_envs == 1:
        env = factory()
    else:
        batched_cls = ParallelEnv if parallel else SerialEnv
        env = batched_cls(num_envs, factory, device=device)
    if seed is not None:
        env.set_seed(seed)
    return env


def _sync() -> None:
    """Wait for queued CUDA work so that wall time measures the policy, not the launch."""
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.synchronize()


@contextlib.contextmanager
def _acting(env: EnvBase, seed: int | None, exploration_type: ExplorationType) -> Iterator[None]:
    """No grad, the given exploration type, and with ``seed``: a reseeded env and forked, seeded torch and
    numpy global RNGs (OGBench's mazes draw their start-state noise from numpy's global generator), both restored
    afterwards, so a seeded evaluation gives the same episodes however the env and the run got there."""
    with torch.no_grad(), set_exploration_type(exploration_type):
        if seed is None:
            yield
            return
        cuda_devices = [torch.cuda.current_device()] if torch.cuda.is_available() else []
        numpy_state = np.random.get_state()  # noqa: NPY002  (OGBench reads the global generator)
        try:
            with torch.random.fork_rng(devices=cuda_devices):
                torch.manual_seed(seed)
                np.random.seed(seed)  # noqa: NPY002
                env.set_seed(seed)
                yield
        finally:
            np.random.set_state(numpy_state)  # noqa: NPY002


def _quotas(num_episodes: int, num_envs: int) -> torch.Tensor:
    """Episodes each env copy contributes: its first ``quota[i]`` episodes, fixed before any outcome is seen."""
    base, extra = divmod(num_episodes, num_envs)
    return torch.tensor([base + (i < extra) for i in range(num_envs)])


def _run_episodes(
    policy: Policy, env: EnvBase, num_episodes: int
) -> tuple[list[float], list[float], list[int], float, int]:
    num_envs = max(env.batch_size.numel(), 1)
    quota = _quotas(num_episodes, num_envs)
    completed = torch.zeros(num_envs, dtype=torch.long)
    running_return = torch.zeros(num_envs, dtype=torch.float64)
    running_length = torch.zeros(num_envs, dtype=torch.long)
    successes: list[float] = []
    returns: list[float] = []
    lengths: list[int] = []
    policy_seconds = 0.0
    states = 0
    tensordict = env.reset()
    if "success" not in tensordict.keys():
        raise KeyError("the env must write a 'success' entry, as make_ogbench_env's envs do")
    while bool((completed < quota).any()):
        _sync()
        start = time.perf_counter()
        tensordict = policy(tensordict)
        _sync()
        policy_seconds += time.perf_counter() - start
        states += num_envs
        tensordict, next_root = env.step_and_maybe_reset(tensordict)
        step = tensordict.get("next")
        running_return += step.get("reward").reshape(num_envs).to("cpu", torch.float64)
        running_length += 1
        success = step.get("success").reshape(num_envs).cpu()
        done = step.get("done").reshape(num_envs).cpu()
        for i in done.nonzero().flatten().tolist():
            if completed[i] < quota[i]:
                successes.append(float(success[i]))
                returns.append(float(running_return[i]))
                lengths.append(int(running_length[i]))
                completed[i] += 1
            running_return[i] = 0.0
            running_length[i] = 0
        tensordict = next_root
    return successes, returns, lengths, policy_seconds, states


def evaluate_policy(
    policy: Policy,
    env: EnvBase,
    *,
    num_episodes: int,
    exploration_type: ExplorationType = ExplorationType.RANDOM,
    seed: int | None = None,
) -> dict[str, float]:
    """Run ``num_episodes`` full episodes and report OGBench's metrics.

    ``policy`` is any TorchRL policy reading the env's observation keys and writing ``"action"``. With a batched
    env each copy contributes a fixed share of the episodes (its first ones, so short successful episodes are not
    over-counted). Success is ``"success"`` at an episode's last step. ``latency_ms_per_state`` is the wall time of
    the policy calls divided by the number of states they acted on. With ``seed`` the env is reseeded and the
    policy's torch RNG is forked, so the evaluation is reproducible and leaves the caller's torch RNG untouched.

    >>> from torchrl.envs.utils import RandomPolicy
    >>> env = make_ogbench_env("pointmaze-medium-navigate-singletask-task1-v0")
    >>> out = evaluate_policy(RandomPolicy(env.action_spec), env, num_episodes=1, seed=0)
    >>> out["num_episodes"]
    1
    """
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    with _acting(env, seed, exploration_type):
        results = _run_episodes(policy, env, num_episodes)
    successes, returns, lengths, policy_seconds, states = results
    n = len(returns)
    return_mean = sum(returns) / n
    return_var = sum((r - return_mean) ** 2 for r in returns) / n
    metrics = {
        "success_rate": sum(successes) / n,
        "return_mean": return_mean,
        "return_std": math.sqrt(return_var),
        "episode_length_mean": sum(lengths) / n,
        "num_episodes": n,
        "latency_ms_per_state": 1000.0 * policy_seconds / max(states, 1),
    }
    logger.info("evaluation over %d episodes: %s", n, metrics)
    return metrics


def record_video(
    policy: Policy,
    env: EnvBase,
    path: str | Path,
    *,
    max_steps: int | None = None,
    seed: int | None = None,
    exploration_type: ExplorationType = ExplorationType.RANDOM,
    fps: int = 30,
) -> Path:
    """Roll out one episode (or ``max_steps``) in an env made with ``render=True`` and write an animated GIF.

    GIF through Pillow (a matplotlib dependency), so no video codec is needed. MuJoCo's CPU EGL rendering of the
    manipulation scenes is slow (about 0.5 s per frame on the 2-core test machine; mazes are much faster).

    >>> env = make_ogbench_env("pointmaze-medium-navigate-singletask-task1-v0", render=True)
    >>> from torchrl.envs.utils import RandomPolicy
    >>> import tempfile
    >>> record_video(RandomPolicy(env.action_spec), env, f"{tempfile.mkdtemp()}/ep.gif", max_steps=2).suffix
    '.gif'
    """
    from PIL import Image

    if env.batch_size.numel() > 1:
        raise ValueError(f"record_video needs a single env, got batch size {tuple(env.batch_size)}")
    # Without max_steps the episode runs to its end: OGBench's time limit always comes first.
    steps = max_steps if max_steps is not None else 10**7
    with _acting(env, seed, exploration_type):
        rollout = env.rollout(steps, policy, break_when_any_done=True)
    rollout = rollout.reshape(-1)
    frames = torch.cat([rollout["pixels"], rollout["next", "pixels"][-1:]]).cpu().numpy()
    images = [Image.fromarray(frame) for frame in frames]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(
        path, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0
    )
    logger.info("wrote %d frames to %s", len(images), path)
    return path
