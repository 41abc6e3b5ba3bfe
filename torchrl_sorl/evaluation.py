"""Success-rate evaluation of any TorchRL policy on OGBench's envs (``torchrl_sorl.envs``), and videos.

SORL (Espinosa-Dice et al., 2025, arXiv 2505.22866) reports OGBench's own metric: the fraction of episodes whose
last step has ``info["success"]``, where an episode ends at success or at the environment's step limit.
"""

from __future__ import annotations

import contextlib
import logging
import math
import statistics
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_sorl.modules.adaptive import NUM_EVALUATIONS_KEY, NUM_STEPS_USED_KEY

__all__ = ["evaluate_policy", "record_video"]

logger = logging.getLogger(__name__)

Policy = Callable[[TensorDictBase], TensorDictBase]
"""A TorchRL policy: usually a ``TensorDictModuleBase`` reading ``"observation"`` and writing ``"action"``."""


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


#: What a policy may report per state (``AdaptiveActor``'s out-keys), averaged over the states it acted on.
_COMPUTE_KEYS = {NUM_STEPS_USED_KEY: "steps_per_state_mean", NUM_EVALUATIONS_KEY: "evaluations_per_state_mean"}


def _run_episodes(
    policy: Policy, env: EnvBase, num_episodes: int
) -> tuple[list[float], list[float], list[int], list[float], int, dict[str, float]]:
    num_envs = max(env.batch_size.numel(), 1)
    quota = _quotas(num_episodes, num_envs)
    completed = torch.zeros(num_envs, dtype=torch.long)
    running_return = torch.zeros(num_envs, dtype=torch.float64)
    running_length = torch.zeros(num_envs, dtype=torch.long)
    successes: list[float] = []
    returns: list[float] = []
    lengths: list[int] = []
    call_seconds: list[float] = []
    states = 0
    compute: dict[str, float] = {}
    tensordict = env.reset()
    if "success" not in tensordict.keys():
        raise KeyError("the env must write a 'success' entry, as make_ogbench_env's envs do")
    while bool((completed < quota).any()):
        _sync()
        start = time.perf_counter()
        tensordict = policy(tensordict)
        _sync()
        call_seconds.append(time.perf_counter() - start)
        states += num_envs
        for key in _COMPUTE_KEYS:
            if key in tensordict.keys():
                compute[key] = compute.get(key, 0.0) + float(tensordict.get(key).sum())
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
    reported = {name: compute[key] / states for key, name in _COMPUTE_KEYS.items() if key in compute}
    return successes, returns, lengths, call_seconds, states, reported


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
    the policy calls divided by the number of states they acted on; ``latency_ms_per_call`` the median wall time of
    one policy call (each on the env's whole batch: ``num_envs`` states; robust to a slow first call). A policy that
    writes ``num_steps_used`` / ``num_evaluations`` per state (:class:`~torchrl_sorl.modules.adaptive.AdaptiveActor`)
    adds their means over the states it acted on, ``steps_per_state_mean`` / ``evaluations_per_state_mean``. With
    ``seed`` the env is reseeded and the policy's torch RNG is forked, so the evaluation is reproducible and leaves
    the caller's torch RNG untouched.

    >>> from torchrl.envs.utils import RandomPolicy
    >>> from torchrl_sorl.envs import make_ogbench_env
    >>> env = make_ogbench_env("pointmaze-medium-navigate-singletask-task1-v0")
    >>> out = evaluate_policy(RandomPolicy(env.action_spec), env, num_episodes=1, seed=0)
    >>> out["num_episodes"]
    1
    """
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    with _acting(env, seed, exploration_type):
        results = _run_episodes(policy, env, num_episodes)
    successes, returns, lengths, call_seconds, states, reported = results
    n = len(returns)
    return_mean = sum(returns) / n
    return_var = sum((r - return_mean) ** 2 for r in returns) / n
    metrics = {
        "success_rate": sum(successes) / n,
        "return_mean": return_mean,
        "return_std": math.sqrt(return_var),
        "episode_length_mean": sum(lengths) / n,
        "num_episodes": n,
        "latency_ms_per_state": 1000.0 * sum(call_seconds) / max(states, 1),
        "latency_ms_per_call": 1000.0 * statistics.median(call_seconds),
        **reported,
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

    >>> from torchrl_sorl.envs import make_ogbench_env
    >>> env = make_ogbench_env("pointmaze-medium-navigate-singletask-task1-v0", render=True)
    >>> from torchrl.envs.utils import RandomPolicy
    >>> import tempfile
    >>> record_video(RandomPolicy(env.action_spec), env, f"{tempfile.mkdtemp()}/ep.gif", max_steps=2).suffix
    '.gif'
    """
    from PIL import Image

    if env.batch_size.numel() > 1:
        raise ValueError(f"record_video needs a single env, got batch size {tuple(env.batch_size)}")
    if "pixels" not in env.observation_spec.keys():  # checked before the episode, not after it
        raise ValueError("record_video needs an env that renders frames ('pixels'): make it with render=True "
                         f"(make_ogbench_env(..., render=True)); this one observes {list(env.observation_spec.keys())}")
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
