"""The Hydra job's dataset builder: generation settings reach OGBench's oracles and name the cached file."""

from __future__ import annotations

import numpy as np

from torchrl_sorl.trainer.builders import dataset_path, load_task_dataset

TASK = "pointmaze-medium-navigate-singletask-task3-v0"


def test_the_oracles_action_noise_is_a_generation_setting_and_part_of_the_file_name(tmp_path):
    def task(noise):
        return {"name": TASK, "dataset_dir": str(tmp_path), "generate": {
            "enabled": True, "num_episodes": 2, "max_episode_steps": 40, "seed": 0, "num_workers": 1, "noise": noise}}

    assert dataset_path(task(None)).parent.name == "pointmaze-medium-navigate-v0-2ep-40steps-seed0"
    assert dataset_path(task(0.0)).parent.name == "pointmaze-medium-navigate-v0-2ep-40steps-seed0-noise0"
    buffer = load_task_dataset(task(0.0), batch_size=8, storage="memory")  # the pointmaze oracle: a unit direction
    norms = np.linalg.norm(buffer.storage[:]["action"].numpy(), axis=-1)  # to its subgoal, plus N(0, noise) (0.5)
    np.testing.assert_allclose(norms, 1.0, atol=1e-5)
