from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule

from torchrl_sorl.data import load_minari, make_minari_dataset
from torchrl_sorl.data.validation import ACTION_CLIP

minari = pytest.importorskip("minari")

META = {"algorithm_name": "random", "author": "tests", "author_email": "tests@example.org",
        "code_permalink": "https://example.org/tests", "description": "test data"}  # fmt: skip


@pytest.fixture
def minari_root(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    return tmp_path / "minari"


def _random_policy(env_id, seed=0):
    rng = np.random.default_rng(seed)
    low, high = (-1.0, 1.0) if env_id.startswith("MountainCar") else (-2.0, 2.0)
    return lambda obs: rng.uniform(low, high, size=1).astype(np.float32)


def test_round_trip_values_equal_minari(minari_root, tmp_path):
    make_minari_dataset("MountainCarContinuous-v0", _random_policy("MountainCar"), 3,
                        "mcc/random-v0", seed=0, max_episode_steps=25, progress=False, **META)  # fmt: skip
    td = load_minari("mcc/random-v0", cache_dir=tmp_path / "cache").storage[:]
    episodes = list(minari.load_dataset("mcc/random-v0").iterate_episodes())
    obs = np.concatenate([e.observations[:-1] for e in episodes])
    nxt = np.concatenate([e.observations[1:] for e in episodes])
    assert td.shape[0] == sum(len(e.actions) for e in episodes) == 75
    np.testing.assert_array_equal(td["observation"].numpy(), obs.astype(np.float32))
    np.testing.assert_array_equal(td["next", "observation"].numpy(), nxt.astype(np.float32))
    actions = np.concatenate([e.actions for e in episodes]).astype(np.float32)
    np.testing.assert_array_equal(td["action"].numpy(), np.clip(actions, -ACTION_CLIP, ACTION_CLIP))
    np.testing.assert_array_equal(
        td["next", "reward"].numpy()[:, 0],
        np.concatenate([e.rewards for e in episodes]).astype(np.float32),
    )
    term = np.concatenate([e.terminations for e in episodes])
    trunc = np.concatenate([e.truncations for e in episodes])
    np.testing.assert_array_equal(td["next", "terminated"].numpy()[:, 0], term)
    np.testing.assert_array_equal(td["next", "truncated"].numpy()[:, 0], trunc)
    np.testing.assert_array_equal(td["next", "done"].numpy()[:, 0], term | trunc)
    assert td["episode"].tolist() == sum(([i] * len(e.actions) for i, e in enumerate(episodes)), [])
    assert not td["observation"].eq(0).all()  # not the all-zero copy torchrl was seen to write
    # By path gives the same, and the second (cached) load too.
    by_path = load_minari(minari_root / "mcc" / "random-v0", cache_dir=tmp_path / "cache")
    assert (by_path.storage[:] == td).all()
    assert len(list((tmp_path / "cache").iterdir())) == 1


def test_torchrl_actor_policy_and_unclipped_wide_actions(minari_root, caplog):
    actor = TensorDictModule(torch.nn.Linear(3, 1), in_keys=["observation"], out_keys=["action"])
    torch.nn.init.constant_(actor.module.weight, 3.0)
    make_minari_dataset("Pendulum-v1", actor, 2, "pendulum/actor-v0", seed=1,
                        max_episode_steps=10, progress=False, **META)  # fmt: skip
    td = load_minari("pendulum/actor-v0", use_cache=False).storage[:]
    episodes = list(minari.load_dataset("pendulum/actor-v0").iterate_episodes())
    actions = np.concatenate([e.actions for e in episodes]).astype(np.float32)
    assert np.abs(actions).max() > 1.0  # Pendulum acts in [-2, 2]: left as is, with a warning
    np.testing.assert_array_equal(td["action"].numpy(), actions)
    assert "not within [-1, 1]" in caplog.text
    with torch.no_grad():
        expected = actor.module(torch.as_tensor(episodes[0].observations[0], dtype=torch.float32))
    assert actions[0] == pytest.approx(expected.numpy())


def test_errors(minari_root, tmp_path):
    with pytest.raises(FileNotFoundError):
        load_minari("nothing/here-v0", use_cache=False)
    (tmp_path / "empty_dir").mkdir()
    with pytest.raises(ValueError, match="not a Minari dataset"):
        load_minari(tmp_path / "empty_dir")
    with pytest.raises(ValueError, match="no time limit"):
        import gymnasium as gym

        make_minari_dataset(gym.make("Pendulum-v1", max_episode_steps=None).unwrapped, _random_policy("P"),
                            1, "x/y-v0", progress=False)  # fmt: skip


def test_an_episode_limit_above_the_env_s_own_is_recorded_as_run_and_discrete_actions_are_refused(minari_root):
    """max_episode_steps above Pendulum's registered 200: the episodes run to it and the recorded limit is it (an
    inner TimeLimit cut them at 200 while the metadata said 300); an env instance with a lower limit is refused; a
    Discrete-action dataset is refused by name (it loaded class indices as continuous actions)."""
    import gymnasium as gym

    dataset = make_minari_dataset("Pendulum-v1", _random_policy("P"), 1, "pendulum/long-v0", seed=0,
                                  max_episode_steps=300, progress=False, **META)
    assert [len(e.actions) for e in dataset.iterate_episodes()] == [300]
    assert dataset.spec.env_spec.max_episode_steps == 300
    with pytest.raises(ValueError, match=r"max_episode_steps=300 is above the env's own time limit \(200\)"):
        make_minari_dataset(gym.make("Pendulum-v1"), _random_policy("P"), 1, "pendulum/cut-v0", max_episode_steps=300,
                            progress=False)
    make_minari_dataset("CartPole-v1", lambda obs: 0, 1, "cartpole/zero-v0", seed=0, progress=False, **META)
    with pytest.raises(ValueError, match=r"action space is Discrete\(2\); only Box"):
        load_minari("cartpole/zero-v0", use_cache=False)
