from __future__ import annotations

import functools

import gymnasium
import pytest
import torch
from torchrl.envs import SerialEnv

from tests.policies import RecordingRandomPolicy
from torchrl_sorl.data.ogbench import ogbench_env_id
from torchrl_sorl.envs import OGBenchVectorEnv, _make_single_env, episode_limit, make_ogbench_env
from torchrl_sorl.evaluation import evaluate_policy

CUBE = "cube-single-play-singletask-task2-v0"


def test_env_ids_and_episode_limits():
    assert ogbench_env_id(CUBE) == "cube-single-singletask-task2-v0"
    assert ogbench_env_id("cube-single-singletask-task2-v0") == "cube-single-singletask-task2-v0"
    assert ogbench_env_id("scene-play-singletask-v0") == "scene-singletask-v0"
    with pytest.raises(ValueError, match="single-task"):
        ogbench_env_id("cube-single-play-v1")
    limits = {
        "antmaze-large-navigate-singletask-task1-v0": 1000,
        "antmaze-giant-navigate-singletask-task1-v0": 1000,
        "humanoidmaze-medium-navigate-singletask-task1-v0": 2000,
        "humanoidmaze-large-navigate-singletask-task1-v0": 2000,
        "antsoccer-arena-navigate-singletask-task4-v0": 1000,
        "cube-single-play-singletask-task2-v0": 200,
        "cube-double-play-singletask-task2-v0": 500,
        "scene-play-singletask-task2-v0": 750,
        "puzzle-3x3-play-singletask-task4-v0": 500,
        "pointmaze-medium-navigate-singletask-task1-v0": 1000,
    }
    for name, limit in limits.items():
        assert episode_limit(name) == limit, name
        assert gymnasium.spec(ogbench_env_id(name)).max_episode_steps == limit


def test_env_specs_and_success_key():
    env = make_ogbench_env(CUBE, seed=0)
    td = env.reset()
    assert td["observation"].dtype == torch.float32
    assert td["success"].dtype == torch.bool and not td["success"].any()
    rollout = env.rollout(3)
    assert rollout["next", "observation"].dtype == torch.float32
    assert rollout["next", "success"].shape == (3, 1)
    env.close()


@pytest.mark.parametrize(
    "name, obs_dim, action_dim",
    [
        ("antmaze-large-navigate-singletask-task1-v0", 29, 8),
        ("antmaze-giant-navigate-singletask-task1-v0", 29, 8),
        ("humanoidmaze-medium-navigate-singletask-task1-v0", 69, 21),
        ("humanoidmaze-large-navigate-singletask-task1-v0", 69, 21),
        ("antsoccer-arena-navigate-singletask-task4-v0", 42, 8),
        ("cube-double-play-singletask-task2-v0", 37, 5),
        ("scene-play-singletask-task2-v0", 40, 5),
        ("pointmaze-medium-navigate-singletask-task1-v0", 2, 2),
    ],
)
def test_every_paper_environment_builds(name, obs_dim, action_dim):
    env = make_ogbench_env(name, seed=0)
    rollout = env.rollout(2)
    assert rollout["next", "observation"].shape == (2, obs_dim)
    assert rollout["next", "observation"].dtype == torch.float32
    assert rollout["action"].shape == (2, action_dim)
    assert rollout["next", "success"].dtype == torch.bool
    env.close()


@pytest.mark.parametrize("name", ["pointmaze-medium-navigate-singletask-task1-v0", CUBE])
def test_vector_env_gives_serial_envs_episodes_to_the_bit(name):
    """``OGBenchVectorEnv`` (the batched default) against a ``SerialEnv`` of the single envs: the same specs, the
    same seed chain, and over a seeded evaluation with resets part-way the same observations at every step."""
    serial = SerialEnv(2, functools.partial(_make_single_env, ogbench_env_id(name), None, False))
    vector = make_ogbench_env(name, num_envs=2)
    assert isinstance(vector, OGBenchVectorEnv)
    for spec in ("full_observation_spec", "full_action_spec", "full_reward_spec", "full_done_spec"):
        assert getattr(vector, spec) == getattr(serial, spec), spec
    assert vector.set_seed(5) == serial.set_seed(5)
    seen = []
    for env in (serial, vector):
        policy = RecordingRandomPolicy(env.action_spec)
        torch.manual_seed(0)
        limit = episode_limit(name)
        metrics = evaluate_policy(policy, env, num_episodes=3, seed=3)  # copy 0 runs two episodes: one reset
        seen.append(((metrics.pop("latency_ms_per_state"), metrics.pop("latency_ms_per_call")), metrics, policy.seen))
    (_, serial_metrics, serial_seen), (_, vector_metrics, vector_seen) = seen
    assert vector_metrics == serial_metrics
    assert len(vector_seen) == len(serial_seen) >= 2 * min(limit, 200)
    assert all(torch.equal(a, b) for a, b in zip(serial_seen, vector_seen, strict=True))
    with pytest.raises(ValueError, match="render=True records one env"):
        make_ogbench_env(name, num_envs=2, render=True)
    serial.close()
    vector.close()
