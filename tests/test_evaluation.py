from __future__ import annotations

import pytest
import torch
from PIL import Image
from torchrl.envs.utils import RandomPolicy

from tests.policies import CountingPolicy, CubeOraclePolicy, RecordingRandomPolicy
from torchrl_sorl.envs import episode_limit, make_ogbench_env
from torchrl_sorl.evaluation import evaluate_policy, record_video

CUBE = "cube-single-play-singletask-task2-v0"


def test_oracle_scores_high_random_near_zero():
    env = make_ogbench_env(CUBE, seed=0)
    oracle = evaluate_policy(CubeOraclePolicy(env), env, num_episodes=4, seed=1)
    assert oracle["num_episodes"] == 4
    assert oracle["success_rate"] >= 0.75
    # Successful episodes end early (termination at success) and their return counts the steps left to the goal.
    assert oracle["episode_length_mean"] < episode_limit(CUBE)
    assert oracle["return_mean"] > -episode_limit(CUBE)
    assert oracle["latency_ms_per_state"] > 0

    # The same seeded episode, rolled out independently: success is True exactly at its last (terminating) step.
    env.set_seed(5)
    episode = env.rollout(episode_limit(CUBE), CubeOraclePolicy(env))
    one = evaluate_policy(CubeOraclePolicy(env), env, num_episodes=1, seed=5)
    success = episode["next", "success"].flatten()
    assert success[-1] and not success[:-1].any() and episode["next", "terminated"][-1]
    assert one["success_rate"] == 1.0
    assert one["episode_length_mean"] == episode.shape[0]
    assert one["return_mean"] == pytest.approx(episode["next", "reward"].sum().item())

    rand = evaluate_policy(RandomPolicy(env.action_spec), env, num_episodes=2, seed=1)
    assert rand["success_rate"] == 0.0
    assert rand["episode_length_mean"] == episode_limit(CUBE)
    env.close()


def test_batched_env_quota_and_limits():
    env = make_ogbench_env("pointmaze-medium-navigate-singletask-task1-v0", num_envs=2, seed=0)
    assert env.batch_size == (2,)
    policy = CountingPolicy(env.action_spec.shape[-1])
    out = evaluate_policy(policy, env, num_episodes=3, seed=0)
    # Zero actions never reach the goal: every episode stops at the limit; env 0 runs 2 episodes, env 1 one.
    assert out["num_episodes"] == 3
    assert out["success_rate"] == 0.0
    assert out["episode_length_mean"] == 1000
    assert out["return_mean"] == pytest.approx(-1000.0)
    assert policy.states == 2 * 2 * 1000
    env.close()


@pytest.mark.parametrize("num_envs", [1, 2])
def test_seeded_evaluation_is_reproducible_and_keeps_caller_rng(num_envs):
    """The same seed gives the same episodes (start states included) whatever the env did before, and the
    caller's torch RNG is untouched. OGBench's mazes draw their start noise from numpy's global generator and
    settle the simulator with action-space samples, neither of which ``reset(seed=)`` reseeds: before both were
    seeded, the start states differed per call."""
    env = make_ogbench_env("pointmaze-medium-navigate-singletask-task1-v0", num_envs=num_envs)
    torch.manual_seed(123)
    expected_draw = torch.rand(3)
    torch.manual_seed(123)
    first = RecordingRandomPolicy(env.action_spec)
    evaluate_policy(first, env, num_episodes=num_envs, seed=7)
    assert torch.equal(torch.rand(3), expected_draw)
    env.rollout(37)  # the env moves on between evaluations, as between a run's periodic evaluations
    second = RecordingRandomPolicy(env.action_spec)
    evaluate_policy(second, env, num_episodes=num_envs, seed=7)
    assert len(first.seen) == len(second.seen) > 100
    assert all(torch.equal(a, b) for a, b in zip(first.seen, second.seen, strict=True))
    other = RecordingRandomPolicy(env.action_spec)
    evaluate_policy(other, env, num_episodes=num_envs, seed=8)
    assert not torch.equal(other.seen[0], first.seen[0])
    env.close()


def test_render_adds_pixels_and_records_a_gif(tmp_path):
    env = make_ogbench_env("pointmaze-medium-navigate-singletask-task1-v0", seed=0, render=True)
    rollout = env.rollout(2)
    pixels = rollout["next", "pixels"]
    assert pixels.dtype == torch.uint8 and pixels.shape[0] == 2 and pixels.shape[-1] == 3
    assert pixels.float().std() > 0
    path = record_video(
        RandomPolicy(env.action_spec), env, tmp_path / "videos" / "ep.gif", max_steps=3, seed=0
    )
    with Image.open(path) as gif:
        assert gif.n_frames == 4  # the reset frame and one per step
        assert gif.size == (pixels.shape[-2], pixels.shape[-3])
    env.close()
    plain = make_ogbench_env("pointmaze-medium-navigate-singletask-task1-v0", seed=0)
    with pytest.raises(ValueError, match=r"renders frames \('pixels'\): make it with render=True"):
        record_video(RandomPolicy(plain.action_spec), plain, tmp_path / "none.gif")  # before a 1000-step episode
    plain.close()


def test_torchrl_actor_on_batched_env():
    from torch import nn
    from torchrl.modules import Actor

    env = make_ogbench_env(CUBE, num_envs=2, seed=0, device="cpu")
    torch.manual_seed(0)
    obs_dim = env.observation_spec["observation"].shape[-1]
    actor = Actor(
        nn.Sequential(nn.Linear(obs_dim, env.action_spec.shape[-1]), nn.Tanh()),
        spec=env.action_spec,
        safe=True,
    )
    out = evaluate_policy(actor, env, num_episodes=2, seed=0)
    assert out["num_episodes"] == 2
    assert out["episode_length_mean"] == episode_limit(CUBE)
    assert out["success_rate"] == 0.0
    env.close()
