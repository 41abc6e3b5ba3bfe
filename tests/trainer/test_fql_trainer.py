"""FQL (``loss=fql``) through the same Hydra trainer, data and evaluation as SORL, at tiny scale."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from tests.trainer.configs import CONF, compose_cfg, tiny_overrides
from torchrl_sorl.checkpoint import CheckpointMismatchError, read_checkpoint
from torchrl_sorl.trainer.config_schema import ConfigError, validate_train_config
from torchrl_sorl.trainer.evaluate import evaluate_checkpoint
from torchrl_sorl.trainer.loop import train

PAPER_ALPHA = {"antmaze-large-navigate": 10.0, "antmaze-giant-navigate": 10.0, "humanoidmaze-medium-navigate": 30.0,
               "humanoidmaze-large-navigate": 30.0, "antsoccer-arena-navigate": 10.0, "cube-single-play": 300.0,
               "cube-double-play": 300.0, "scene-play": 300.0}  # the FQL authors' README


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("data")


def test_loss_fql_composes_the_fql_defaults_and_each_environment_s_alpha():
    cfg = compose_cfg(["loss=fql", "output_dir=/x"])
    assert cfg["loss"] == {"name": "fql", "discount": 0.99, "q_agg": "mean", "alpha": 10.0, "flow_steps": 10,
                           "normalize_q_loss": False, "num_qvalue_nets": 2}
    # the embedded default's budget (lr 1e-3, tau 0.02, 15k updates), FQL's unclipped joint Adam, M = 1 only
    assert cfg["optim"] == {"optimizer_mode": "reference", "lr": 1e-3, "grad_clip_norm": None, "tau": 0.02,
                            "batch_size": 256, "gradient_steps": 15000}
    assert cfg["eval"]["num_steps"] == [1] and cfg["eval"]["sweep"]["num_steps"] == [1]
    environments = sorted(p.stem for p in (CONF / "ogbench").glob("*.yaml") if p.stem != "default")
    for env in environments:
        cfg = compose_cfg([f"ogbench={env}", "loss=fql", "output_dir=/x"])
        assert cfg["loss"]["alpha"] == PAPER_ALPHA.get(env, 10.0), env
        assert cfg["optim"]["lr"] == 3e-4 and cfg["optim"]["grad_clip_norm"] is None, env
        try:  # every key is known and valid: at most the dataset file is missing on this machine
            validate_train_config(cfg)
        except ConfigError as err:
            assert "(1 problem(s))" in str(err) and "task.dataset_dir" in str(err), str(err)
    assert compose_cfg(["task=antmaze-giant-navigate-singletask-task2", "loss=fql", "output_dir=/x"])["loss"][
        "discount"] == 0.995


def test_loss_fql_resolves_to_this_project_s_config_after_torchrl_s_configs_are_registered():
    import torchrl_sorl.trainer.torchrl_configs  # noqa: F401  (puts TorchRL's loss=fql dataclass in the ConfigStore)

    assert compose_cfg(["loss=fql", "output_dir=/x"])["loss"]["name"] == "fql"
    assert compose_cfg(["output_dir=/x"])["loss"]["name"] == "sorl"


def test_fql_run_evaluates_the_one_step_policy_and_its_best_of_n(data_dir, tmp_path):
    summary = train(compose_cfg(tiny_overrides(data_dir, tmp_path, loss="fql") + ["logger.validation_interval=4"]))
    assert 0.0 <= summary["eval"]["eval/M1/success_rate"] <= 1.0
    assert [(r["num_steps"], r["num_samples"], r["alpha"]) for r in summary["sweep"]] == [(1, 1, 10.0), (1, 2, 10.0)]
    assert {"validation/flow/loss", "validation/actor/distillation_loss", "validation/critic/loss"} <= set(
        summary["validation"])
    state = read_checkpoint(tmp_path / "checkpoints")
    assert state["trainer_state"]["_optim_count"] == 12
    assert set(state["trainer_module.optimization_stepper"]["optimizers"]) == {"optimizer"}
    assert any(key.startswith("flow_policy_params") for key in state["loss_module"])


@pytest.mark.parametrize("optimizer", ["reference", "separate"])
def test_fql_resume_reproduces_an_uninterrupted_run_exactly(data_dir, tmp_path, optimizer):
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    overrides = ["eval.interval=4", "eval.sweep.enabled=false", "eval.final=false", f"optim.optimizer_mode={optimizer}",
                 "logger.validation_interval=4"]
    train(compose_cfg(tiny_overrides(data_dir, straight, steps=16, loss="fql") + overrides))
    train(compose_cfg(tiny_overrides(data_dir, resumed, steps=8, loss="fql") + overrides))
    train(compose_cfg(tiny_overrides(data_dir, resumed, steps=16, loss="fql") + overrides + ["resume=true"]))
    a, b = read_checkpoint(straight / "checkpoints"), read_checkpoint(resumed / "checkpoints")
    assert a["trainer_state"]["_optim_count"] == b["trainer_state"]["_optim_count"] == 16
    assert a["loss_module"].keys() == b["loss_module"].keys()
    for key in a["loss_module"]:
        assert torch.equal(a["loss_module"][key], b["loss_module"][key]), key


def test_resume_refuses_to_switch_the_loss(data_dir, tmp_path):
    quiet = ["eval.sweep.enabled=false", "eval.final=false"]
    train(compose_cfg(tiny_overrides(data_dir, tmp_path, steps=4) + quiet))
    with pytest.raises(CheckpointMismatchError, match=r"written by a different run:\n  parameter_shapes.loss"):
        train(compose_cfg(tiny_overrides(data_dir, tmp_path, steps=8, loss="fql") + quiet + ["resume=true"]))


def test_fql_checkpoint_is_evaluated_and_m_other_than_1_is_refused(data_dir, tmp_path):
    """``evaluate.py``'s ``evaluate_checkpoint`` on an FQL run (the script itself runs from the command line in
    test_loop's evaluate-script test)."""
    summary = train(compose_cfg(tiny_overrides(data_dir, tmp_path / "run", steps=4, loss="fql")))
    assert "FQL on pointmaze-medium-navigate-singletask-task3-v0" in summary["report"]["markdown"].read_text()
    evaluate = [f"checkpoint={tmp_path / 'run' / 'checkpoints'}", f"output_dir={tmp_path / 'eval'}", "num_envs=1",
                "sweep.num_samples=[1,3]", "sweep.num_episodes=1"]
    with pytest.raises(ConfigError, match=r"sweep.num_steps=\[1, 2, 4, 8, 16\]: loss=fql acts with its one-step"):
        evaluate_checkpoint(compose_cfg(evaluate, config_name="evaluate"))
    rows, _ = evaluate_checkpoint(compose_cfg([*evaluate, "sweep.num_steps=[1]"], config_name="evaluate"))
    assert sorted((r["num_steps"], r["num_samples"]) for r in rows) == [(1, 1), (1, 3)]
