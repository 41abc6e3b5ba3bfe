"""The Hydra trainer end to end on a tiny locally generated OGBench pointmaze dataset (real env, real data)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torchrl.checkpoint import Checkpoint

from tests.trainer.configs import CONF, ROOT, SCRIPT_ENV, compose_cfg, tiny_overrides
from torchrl_sorl.checkpoint import (
    CheckpointMismatchError,
    NonFiniteLossError,
    read_checkpoint,
    saved_steps,
)
from torchrl_sorl.scaling import read_scaling_rows
from torchrl_sorl.trainer.loop import train

ENVIRONMENTS = sorted(p.stem for p in (CONF / "ogbench").glob("*.yaml") if p.stem != "default")
TASKS = ["default"] + [f"{env}-singletask-task{i}" for env in ENVIRONMENTS for i in range(1, 6)]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("data")


def test_every_task_config_composes_and_its_environment_is_created():
    import gymnasium

    from torchrl_sorl.data import OGBenchName
    from torchrl_sorl.envs import make_ogbench_env, ogbench_env_id

    assert len(TASKS) == 8 * 5 + 4 * 5 + 1
    configs = {task: compose_cfg([f"task={task}", "output_dir=/x"]) for task in TASKS}  # each composed once
    assert configs["antmaze-giant-navigate-singletask-task3"]["loss"]["discount"] == 0.995
    assert configs["cube-double-play-singletask-task1"]["loss"]["q_loss_coef"] == 50.0
    assert configs["antmaze-large-navigate-singletask-task1"]["loss"]["q_agg"] == "min"
    made = set()
    for task, cfg in configs.items():
        name = cfg["task"]["name"]
        OGBenchName.parse(name)
        if task != "default":
            assert cfg["network"]["actor_hidden"] == [512] * 4  # the named tasks use the reference networks
        paper = not task.startswith(("pointmaze", "default"))
        # the paper's 40 tasks train with the authors' update exactly; the rest with the default
        assert (cfg["optim"]["optimizer_mode"], cfg["loss"]["detach_next_action"]) == (
            ("reference", False) if paper else ("separate", True)
        ), task
        gymnasium.spec(ogbench_env_id(name))  # every task's id is registered
        environment = OGBenchName.parse(name).dataset
        if environment not in made:  # one simulator per environment is built and reset
            made.add(environment)
            env = make_ogbench_env(name)
            assert env.reset()["observation"].dtype == torch.float32
            env.close()
    assert len(made) == len(ENVIRONMENTS)


def test_smoke_run_writes_checkpoints_logs_and_the_scaling_report(data_dir, tmp_path):
    summary = train(compose_cfg(tiny_overrides(data_dir, tmp_path) + ["eval.video=true", "eval.video_max_steps=5"]))
    assert summary["video"].is_file() and summary["video"].suffix == ".gif"
    assert summary["step"] == 12
    checkpoints = saved_steps(tmp_path / "checkpoints")
    assert list(checkpoints) == [8, 12]  # keep_last=2
    state = read_checkpoint(checkpoints[12], ["run", "trainer_state", "config"])
    assert state["trainer_state"]["_optim_count"] == 12
    assert state["run"]["task"] == state["config"]["task"]["name"] == "pointmaze-medium-navigate-singletask-task3-v0"
    for m in (1, 2, 4, 8):
        assert 0.0 <= summary["eval"][f"eval/M{m}/success_rate"] <= 1.0
    assert len(summary["sweep"]) == 4
    for key in ("csv", "markdown", "steps_plot", "latency_plot"):
        assert summary["report"][key].is_file()
    scalars = list((tmp_path / "logs").rglob("*.csv"))
    names = {p.stem for p in scalars}
    assert {"critic_loss", "actor_loss_q", "time_updates_per_s"} <= names or any("critic" in n for n in names)


def test_adaptive_rules_are_evaluated_during_training_and_in_the_sweep(data_dir, tmp_path):
    """``eval.num_steps`` and ``eval.sweep.num_steps`` with adaptive entries (``adaptive:<rule>:<tol>``): the hook logs
    them by their text form, the sweep writes their rows (at N = 1 only) with the compute per state."""
    overrides = ["eval.num_steps=[1,adaptive:agree:0.05]", "eval.num_samples=1",
                 "eval.sweep.num_steps=[1,adaptive:q:0.01:fine]", "eval.sweep.num_samples=[1,2]"]
    summary = train(compose_cfg(tiny_overrides(data_dir, tmp_path, steps=4) + overrides))
    ev = summary["eval"]
    assert 0.0 <= ev["eval/Madaptive:agree:0.05/success_rate"] <= 1.0
    assert 1.0 <= ev["eval/Madaptive:agree:0.05/steps_per_state_mean"] <= 8.0  # the default ladder: up to 8
    assert [(r["num_steps"], r["num_samples"]) for r in summary["sweep"]] == [
        (1, 1), ("adaptive:q:0.01:fine", 1), (1, 2)]
    rule = summary["sweep"][1]
    assert 2.0 <= rule["steps_per_state_mean"] <= 8.0 and rule["evaluations_per_state_mean"] >= 3 + 2 * 2
    logged = {p.parent.name for p in (tmp_path / "logs").rglob("success_rate.csv")}
    assert "Madaptive:agree:0.05" in logged, logged


def _params(directory: Path) -> dict[str, torch.Tensor]:
    return read_checkpoint(directory, ["loss_module"])["loss_module"]


def test_resume_reproduces_an_uninterrupted_run_exactly(data_dir, tmp_path, monkeypatch):
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    # evaluations every 4 updates (at M = 2: one episode per M costs as much as the updates) must not move the RNG
    overrides = ["eval.interval=4", "eval.num_steps=[2]", "eval.sweep.enabled=false", "eval.final=false"]
    train(compose_cfg(tiny_overrides(data_dir, straight, steps=16) + overrides))
    train(compose_cfg(tiny_overrides(data_dir, resumed, steps=8) + overrides))
    reads = []  # our digest and identity checks read each component once (then TorchRL's restore reads it)
    read_component = Checkpoint.read_component
    monkeypatch.setattr(Checkpoint, "read_component", staticmethod(
        lambda path, name, *args, **kwargs: reads.append(name) or read_component(path, name, *args, **kwargs)))
    train(compose_cfg(tiny_overrides(data_dir, resumed, steps=16) + overrides + ["resume=true"]))
    monkeypatch.undo()
    assert reads and len(reads) == len(set(reads)), reads
    a, b = _params(straight / "checkpoints"), _params(resumed / "checkpoints")
    assert max(saved_steps(straight / "checkpoints")) == max(saved_steps(resumed / "checkpoints")) == 16
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_identical_fresh_runs_save_identical_states_every_generator_included(data_dir, tmp_path):
    """A fresh run seeds python's, numpy's and torch's global generators from ``seed``: two identical runs save
    the same RNG states (before, python's and numpy's came from the process)."""
    quiet = ["eval.sweep.enabled=false", "eval.final=false"]
    states = []
    for run in ("a", "b"):
        train(compose_cfg(tiny_overrides(data_dir, tmp_path / run, steps=4) + quiet))
        states.append(read_checkpoint(tmp_path / run / "checkpoints", ["rng", "loss_module"]))
    assert states[0]["rng"]["python"] == states[1]["rng"]["python"]
    assert torch.equal(states[0]["rng"]["numpy"][1], states[1]["rng"]["numpy"][1])
    assert torch.equal(states[0]["rng"]["torch_cpu"], states[1]["rng"]["torch_cpu"])
    assert all(torch.equal(v, states[1]["loss_module"][k]) for k, v in states[0]["loss_module"].items())


def test_resume_refuses_a_checkpoint_of_other_networks(data_dir, tmp_path):
    train(compose_cfg(tiny_overrides(data_dir, tmp_path, steps=4) + ["eval.sweep.enabled=false", "eval.final=false"]))
    bigger = tiny_overrides(data_dir, tmp_path, steps=8) + ["network.actor_hidden=[32]", "resume=true"]
    with pytest.raises(CheckpointMismatchError, match="parameter_shapes"):
        train(compose_cfg(bigger))


def test_non_finite_loss_stops_training_and_keeps_the_last_good_checkpoint(data_dir, tmp_path):
    quiet = ["eval.sweep.enabled=false", "eval.final=false"]
    train(compose_cfg(tiny_overrides(data_dir, tmp_path, steps=8) + quiet))  # good checkpoints at 4 and 8
    exploding = tiny_overrides(data_dir, tmp_path, steps=400) + quiet + [
        "resume=true", "loss.bc_flow_coef=1e39",  # overflows float32: the flow term is inf from step 9 on
    ]
    with pytest.raises(NonFiniteLossError, match=r"non-finite loss at step 9: .*actor/loss"):
        train(compose_cfg(exploding))
    assert max(saved_steps(tmp_path / "checkpoints")) == 8
    params = _params(tmp_path / "checkpoints")
    assert all(torch.isfinite(v).all() for v in params.values() if v.is_floating_point())


def test_the_evaluate_script_sweeps_a_checkpoint_from_the_command_line(data_dir, tmp_path):
    """``examples/sorl/evaluate.py`` as a process (train.py's command line, ``task=`` included, is the demo's,
    the config checks' and the installed wheel's tests'): the checkpoint is trained in-process."""
    train(compose_cfg(tiny_overrides(data_dir, tmp_path / "run", steps=4) + ["eval.sweep.enabled=false"]))
    evaluate_run = subprocess.run(
        [
            sys.executable, str(ROOT / "examples/sorl/evaluate.py"), f"checkpoint={tmp_path / 'run' / 'checkpoints'}",
            f"output_dir={tmp_path / 'eval'}", f"hydra.run.dir={tmp_path / 'eval'}", "num_envs=1",
            "sweep.num_steps=[1,4]", "sweep.num_samples=[1,3]", "sweep.num_episodes=1",
        ],
        capture_output=True, text=True, timeout=600, cwd=ROOT, env=SCRIPT_ENV,
    )
    assert evaluate_run.returncode == 0, evaluate_run.stderr[-3000:]
    rows = read_scaling_rows(tmp_path / "eval" / "scaling.csv")
    assert sorted((r["num_steps"], r["num_samples"]) for r in rows) == [(1, 1), (1, 3), (4, 1), (4, 3)]


def test_extrapolation_report_combines_runs(tmp_path):
    import importlib.util

    spec = importlib.util.spec_from_file_location("combine_reports", ROOT / "examples/sorl/combine_reports.py")
    combine = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(combine)
    from torchrl_sorl.scaling import write_scaling_report

    paths = []
    for k_backprop in (1, 8):
        rows = [
            {"max_k_backprop": k_backprop, "num_steps": m, "num_samples": n, "success_rate": 0.1 * m * n / k_backprop,
             "latency_ms_per_state": 0.1 * m * n}
            for m in (1, 2, 4) for n in (1, 4)
        ]
        paths.append(write_scaling_report(rows, tmp_path / f"k{k_backprop}")["csv"])
    report = combine.main([*map(str, paths), "--out", str(tmp_path / "combined")])
    text = report["markdown"].read_text()
    assert report["steps_plot"].is_file() and "max_k_backprop" in text
    assert len(combine.read_rows(paths)[0]) == 12
    # a report of another configuration in the same series is refused, not averaged in as a seed
    other = [{"max_k_backprop": 8, "verifier": "lcb:1", "num_steps": 1, "num_samples": 1, "success_rate": 0.0,
              "latency_ms_per_state": 0.1}]
    argmax = [{**row, "verifier": "argmax"} for row in other]
    paths = [write_scaling_report(r, tmp_path / name)["csv"] for r, name in ((other, "lcb"), (argmax, "argmax"))]
    with pytest.raises(SystemExit) as exit_info:
        combine.main([*map(str, paths), "--out", str(tmp_path / "mixed")])
    assert exit_info.value.code == 2
    assert combine.main([*map(str, paths), "--out", str(tmp_path / "split"), "--series", "max_k_backprop",
                         "num_samples", "verifier"])["csv"].is_file()
