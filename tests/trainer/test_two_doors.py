"""One house, two doors (issue 34): every paper task and the embedded default, composed through ``examples/sorl/train.py``'s
``conf/`` and through TorchRL's config groups (``examples/torchrl_native/config``, the task's settings put first by
``native_command_line``), build the same loss, actor, updater and evaluation settings; a setting changed through
either door's name reaches the same object.

What needs a dataset file is not built (the paper tasks' files need the network): the native trainer gets a
one-transition TorchRL replay buffer of the task's widths; each task's real OGBench environment gives the specs.
"""

from __future__ import annotations

import functools
from pathlib import Path

import hydra.utils
import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

import torchrl_sorl.trainer.torchrl_configs  # noqa: F401  (registers loss=sorl, trainer=sorl, ...)
from torchrl_sorl.algorithms.hooks import SORLEvaluationHook
from torchrl_sorl.envs import make_ogbench_env
from torchrl_sorl.methods import SORL
from torchrl_sorl.trainer.native_config import NATIVE_KEYS, native_command_line, task_config

NATIVE_CONFIG = Path(__file__).resolve().parents[2] / "examples/torchrl_native/config"
PAPER_ENVIRONMENTS = ("antmaze-large-navigate", "antmaze-giant-navigate", "humanoidmaze-medium-navigate",
                      "humanoidmaze-large-navigate", "antsoccer-arena-navigate", "cube-single-play",
                      "cube-double-play", "scene-play")
TASKS = ["default", *(f"{env}-singletask-task{i}" for env in PAPER_ENVIRONMENTS for i in range(1, 6))]


def _specs(task_name: str) -> tuple[int, object]:
    """The task's observation width and action spec, from its real environment (the same for an environment's
    five tasks, so one environment is made per environment)."""
    return _environment_specs(task_name.split("-singletask")[0])


@functools.cache
def _environment_specs(environment: str) -> tuple[int, object]:
    env = make_ogbench_env(f"{environment}-singletask-v0")  # OGBench's default task of the environment
    try:
        return env.observation_spec_unbatched["observation"].shape[-1], env.action_spec_unbatched
    finally:
        env.close()


def _main_door(task: str, overrides: list[str]) -> dict:
    cfg = task_config(task, overrides)  # compose_train_config, composed once per task (the native door reads it too)
    obs_dim, spec = _specs(cfg["task"]["name"])
    loss = SORL.build_loss(obs_dim, spec, cfg["network"], cfg["loss"])
    updater = SORL.make_updater(loss, cfg["optim"], cfg["compile"])
    evaluation = {"num_steps": cfg["eval"]["num_steps"], "num_episodes": cfg["eval"]["num_episodes"],
                  "num_samples": cfg["eval"]["num_samples"], "interval": cfg["eval"]["interval"]}
    return _built(loss, updater, cfg["optim"]["batch_size"], evaluation)


def _native_door(task: str, overrides: list[str], monkeypatch: pytest.MonkeyPatch) -> dict:
    with initialize_config_dir(config_dir=str(NATIVE_CONFIG), version_base="1.3"):
        cfg = compose(config_name="config", overrides=native_command_line([f"task={task}", *overrides]))
    obs_dim, spec = _specs(cfg.task_name)
    action_dim = spec.shape[-1]
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(1), batch_size=cfg.dataset.batch_size)
    buffer.extend(TensorDict({"observation": torch.zeros(1, obs_dim), "action": torch.zeros(1, action_dim)}, [1]))

    class _Env:  # what make_sorl_trainer reads of its eval_env, with the task's real spec
        action_spec_unbatched = spec

    hooks: list[SORLEvaluationHook] = []
    register = SORLEvaluationHook.register
    monkeypatch.setattr(SORLEvaluationHook, "register", lambda self, trainer: (hooks.append(self), register(self, trainer)))
    trainer = hydra.utils.instantiate(
        cfg.trainer, replay_buffer=buffer, eval_env=_Env(), collector=None, validation_dataset=None, logger=None,
        checkpoint=None, checkpoint_rotation=None,
    )
    (hook,) = hooks
    evaluation = {"num_steps": [int(m) for m in hook.num_steps], "num_episodes": hook.num_episodes,
                  "num_samples": hook.num_samples, "interval": hook.interval}
    return _built(trainer.loss_module, trainer.updater, trainer.batch_size, evaluation)


def _built(loss, updater, batch_size: int, evaluation: dict) -> dict:
    """The settings as the built objects hold them."""
    actor = loss.actor_network
    return {
        "actor M": actor.num_steps, "max_k_backprop": int(loss.max_k_backprop), "action spec": actor.spec,
        "actor widths": [m.out_features for m in actor.modules() if isinstance(m, torch.nn.Linear)],
        "critic parameters": sum(p.numel() for p in loss.qvalue_network_params.values(True, True)),
        "lr": {name: opt.param_groups[0]["lr"] for name, opt in updater.optimizers.items()},
        "optimizer mode": updater.mode, "tau": updater.tau, "grad_clip_norm": updater.grad_clip_norm,
        "batch size": batch_size, "discount": float(loss.value_estimator.gamma), "q_agg": loss.q_agg,
        **{name: getattr(loss, name) for name in ("q_loss_coef", "bc_flow_coef", "consistency_coef",
                                                  "normalize_q_loss", "detach_next_action", "denoise_timesteps")},
        "evaluation": evaluation,
    }


@pytest.mark.parametrize("task", TASKS)
def test_both_doors_build_the_same_objects_for_each_paper_task(task, monkeypatch):
    assert _main_door(task, []) == _native_door(task, [], monkeypatch)


def _native_name(key: str) -> str:
    return next(native for native, main in NATIVE_KEYS.items() if main == key)


@pytest.mark.parametrize(("key", "value"), [
    ("loss.q_loss_coef", "7.0"), ("loss.discount", "0.9"), ("loss.q_agg", "min"), ("loss.max_k_backprop", "4"),
    ("optim.lr", "0.0003"), ("optim.tau", "0.01"), ("optim.optimizer_mode", "separate"), ("optim.batch_size", "64"),
    ("network.actor_hidden", "[64,32]"), ("eval.num_episodes", "3"), ("eval.num_steps", "[1,2]"),
])
def test_a_setting_changed_through_either_door_reaches_the_same_object(key, value, monkeypatch):
    task = "cube-single-play-singletask-task2"
    through_main = _main_door(task, [f"{key}={value}"])
    through_native = _native_door(task, [f"{_native_name(key)}={value}"], monkeypatch)
    assert through_main == through_native
    assert through_main != _main_door(task, [])  # the change is one the objects show


def test_the_native_command_line_keeps_hydra_s_flags_first():
    line = native_command_line(["--cfg", "job", "-m", "task=scene-play-singletask-task1", "trainer.seed=1,2",
                                "--info", "defaults"])
    assert line[:5] == ["--cfg", "job", "-m", "--info", "defaults"] and line[-1] == "trainer.seed=1,2"
    assert "task_name='scene-play-singletask-task1-v0'" in line
    assert native_command_line(["--config-name", "fql", "task_name=x"]) == ["--config-name", "fql", "task_name=x"]
    with pytest.raises(ValueError, match="one task per run"):
        native_command_line(["task=scene-play-singletask-task1,scene-play-singletask-task2"])
