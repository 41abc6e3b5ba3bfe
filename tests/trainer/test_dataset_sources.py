"""A Minari dataset and a transitions file through the Hydra harness (``dataset=minari``, ``dataset=arrays``): a real Minari file, made here with Minari's own
writer, trains a tiny run through ``examples/sorl/train.py``'s ``train`` and is evaluated in the environment the
dataset recovers, during training, in the sweep and by ``evaluate.py`` from the checkpoint."""

from __future__ import annotations

import numpy as np
import pytest

from tests.trainer.configs import compose_cfg, tiny_overrides
from torchrl_sorl.data import load_minari, make_minari_dataset
from torchrl_sorl.envs import make_minari_env
from torchrl_sorl.trainer.config_schema import ConfigError, validate_train_config
from torchrl_sorl.trainer.evaluate import evaluate_checkpoint
from torchrl_sorl.trainer.loop import train

pytest.importorskip("minari")

META = {"algorithm_name": "random", "author": "tests", "author_email": "tests@example.org",
        "code_permalink": "https://example.org/tests", "description": "test data"}
LIMIT = 30  # the recorded env's time limit: the recovered env's episodes end there


@pytest.fixture
def minari_dataset(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    rng = np.random.default_rng(0)
    make_minari_dataset("MountainCarContinuous-v0", lambda obs: rng.uniform(-1, 1, size=1).astype(np.float32), 4,
                        "mcc/random-v0", seed=0, max_episode_steps=LIMIT, progress=False, **META)
    return tmp_path / "minari" / "mcc" / "random-v0"


def _overrides(tmp_path, dataset) -> list[str]:
    return [*tiny_overrides(tmp_path / "unused", tmp_path / "run"), "dataset=minari", f"task.name={dataset}",
            "eval.interval=4", "eval.num_steps=[1,2]"]


def test_the_recovered_env_keeps_the_dataset_s_time_limit(minari_dataset):
    env = make_minari_env(minari_dataset, num_envs=2, seed=0)
    rollout = env.rollout(100, break_when_any_done=False)
    assert rollout["next", "truncated"][:, LIMIT - 1].all()
    assert env.observation_spec_unbatched["observation"].shape == (2,) and not rollout["next", "success"].any()


def test_a_tiny_job_trains_on_a_minari_file_and_is_evaluated_in_its_env(minari_dataset, tmp_path):
    cfg = compose_cfg(_overrides(tmp_path, minari_dataset))
    summary = train(cfg)
    assert summary["step"] == 12 and summary["eval"]["eval/M2/episode_length_mean"] == LIMIT
    rows = summary["sweep"]
    assert {(r["num_steps"], r["num_samples"]) for r in rows} == {(1, 1), (2, 1), (1, 2), (2, 2)}
    assert all(r["episode_length_mean"] == LIMIT for r in rows)  # the recovered env's limit
    evaluated, report = evaluate_checkpoint(compose_cfg(
        [f"checkpoint={tmp_path / 'run' / 'checkpoints'}", f"output_dir={tmp_path / 'eval'}", "num_envs=1",
         "sweep.num_episodes=1", "sweep.num_steps=[2]", "sweep.num_samples=[1]"], config_name="evaluate"))
    assert report["csv"].is_file() and evaluated[0]["return_mean"] == next(
        r["return_mean"] for r in rows if (r["num_steps"], r["num_samples"]) == (2, 1))  # the same seeds


def test_a_missing_minari_dataset_or_generation_is_refused_by_key(tmp_path, minari_dataset):
    cfg = compose_cfg([*_overrides(tmp_path, tmp_path / "nowhere"), "task.generate.enabled=true"])
    with pytest.raises(ConfigError) as err:
        validate_train_config(cfg)
    assert "task.name='" in str(err.value) and "no Minari dataset there" in str(err.value)
    assert "task.generate.enabled=True: generation makes OGBench data" in str(err.value)


def test_a_tiny_job_trains_on_a_transitions_file_and_is_evaluated_in_its_gym_env(minari_dataset, tmp_path):
    """dataset=arrays: the same Minari episodes written as plain arrays (.npz), evaluated in gymnasium's env."""
    data = load_minari(minari_dataset, use_cache=False).storage[:]
    path = tmp_path / "transitions.npz"
    np.savez(path, observations=data["observation"].numpy(), actions=data["action"].numpy(),
             rewards=data["next", "reward"].numpy()[:, 0], next_observations=data["next", "observation"].numpy(),
             terminated=data["next", "terminated"].numpy()[:, 0], truncated=data["next", "truncated"].numpy()[:, 0])
    overrides = [*tiny_overrides(tmp_path / "unused", tmp_path / "run"), "dataset=arrays", f"task.name={path}",
                 "task.env=MountainCarContinuous-v0", "eval.interval=0", "eval.num_steps=[1]"]
    summary = train(compose_cfg(overrides))
    assert summary["step"] == 12 and summary["eval"]["eval/M1/episode_length_mean"] == 999  # gymnasium's limit
    evaluated, _ = evaluate_checkpoint(compose_cfg(  # the checkpoint names its gym env (it raised KeyError 'env')
        [f"checkpoint={tmp_path / 'run' / 'checkpoints'}", f"output_dir={tmp_path / 'eval'}", "num_envs=1",
         "sweep.num_episodes=1", "sweep.num_steps=[1]", "sweep.num_samples=[1]"], config_name="evaluate"))
    assert evaluated[0]["episode_length_mean"] == 999
    from torchrl_sorl.trainer.export import export_checkpoint

    exported = tmp_path / "policy.pt2prog"  # a file exported from it records the env too, and evaluates in it
    export_checkpoint(compose_cfg([f"checkpoint={tmp_path / 'run' / 'checkpoints'}", "num_steps=1", "num_samples=1",
                                   "format=program", f"output={exported}"], config_name="export"))
    evaluated, _ = evaluate_checkpoint(compose_cfg(
        [f"checkpoint={exported}", f"output_dir={tmp_path / 'eval_file'}", "num_envs=1", "sweep.num_episodes=1"],
        config_name="evaluate"))
    assert evaluated[0]["episode_length_mean"] == 999
    with pytest.raises(ConfigError) as err:
        validate_train_config(compose_cfg([*overrides[:-3], "dataset=arrays", "task.name=/no/file.npz",
                                           "task.env=NoSuchEnv-v9"]))
    assert "task.name='/no/file.npz': no such file" in str(err.value) and "task.env='NoSuchEnv-v9'" in str(err.value)


def test_a_transitions_file_keeps_actions_beyond_unit_bounds_where_its_env_acts_there(tmp_path):
    """Pendulum acts in [-2, 2]: its file's actions stay in those units (the actor maps the spec's bounds onto its
    [-1, 1]); clipping them to [-1, 1] destroyed half the data. A unit-box env's file is clipped as before."""
    from torchrl_sorl.trainer.builders import load_task_dataset

    rng = np.random.default_rng(0)
    path = tmp_path / "pendulum.npz"
    actions = rng.uniform(-2, 2, (64, 1)).astype(np.float32)
    np.savez(path, observations=rng.standard_normal((64, 3)), actions=actions, rewards=np.zeros(64),
             next_observations=rng.standard_normal((64, 3)), terminated=np.zeros(64))
    for env, expected in (("Pendulum-v1", actions), ("MountainCarContinuous-v0", np.clip(actions, -1 + 1e-5, 1 - 1e-5))):
        buffer = load_task_dataset({"name": str(path), "source": "arrays", "env": env}, batch_size=8, storage="memory")
        np.testing.assert_allclose(buffer.storage[:]["action"].numpy(), expected, rtol=0, atol=1e-6)
