"""A table of bad inputs through the trainer and the command lines: each fails with a clear error before training.

"Before training" is checked by the file system: the dataset directory is never created (nothing was generated
or downloaded) and no checkpoint is written.
"""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.trainer.configs import ROOT, SCRIPT_ENV, compose_cfg, tiny_overrides
from torchrl_sorl.data.__main__ import main as data_cli
from torchrl_sorl.trainer.config_schema import ConfigError, validate_evaluate_config
from torchrl_sorl.trainer.loop import train

NO_CUDA = "cuda" if not torch.cuda.is_available() else "cuda:99"

BAD_TRAIN = [
    (["eval.sweep.num_steps=[1,1]"], r"eval.sweep.num_steps=\[1, 1\]: allowed: a non-empty list of distinct values"),
    (["eval.sweep.num_samples=[4,1,4]"], r"eval.sweep.num_samples=\[4, 1, 4\]: allowed: a non-empty list of distinct"),
    (["optim.tau=2"], r"optim.tau=2: allowed: a number in \(0, 1\]"),
    (["optim.batch_size=0"], r"optim.batch_size=0: allowed: an integer >= 1"),
    (["optim.batch_size=32.5"], r"optim.batch_size=32.5: allowed: an integer >= 1"),
    (["optim.gradient_steps=0"], r"optim.gradient_steps=0: allowed: an integer >= 1"),
    (["optim.gradient_steps=-5"], r"optim.gradient_steps=-5"),
    (["optim.lr=0"], r"optim.lr=0: allowed: a number in \(0, 1\]"),
    (["optim.lr=1e39"], r"optim.lr=1e\+39: allowed: a number in \(0, 1\]"),  # finite, then NaN in Adam
    (["optim.grad_clip_norm=-1"], r"optim.grad_clip_norm=-1: allowed: null or a number > 0"),
    (["optim.optimizer_mode=adam"], r"optim.optimizer_mode='adam': allowed: one of 'reference', 'separate'"),
    (["+optim.learning_rate=1e-3"], r"optim.learning_rate: unknown key \(allowed here: .*optim.lr"),
    (["+optim.optimizer=reference"], r"optim.optimizer: renamed optim.optimizer_mode"),
    (["loss.discount=1.5"], r"loss.discount=1.5: allowed: a number in \[0, 1\]"),
    (["loss.q_agg=max"], r"loss.q_agg='max': allowed: one of 'mean', 'min'"),
    (["loss.denoise_timesteps=6"], r"loss.denoise_timesteps=6: allowed: a power of two >= 2"),
    (["loss.max_k_backprop=3"], r"loss.max_k_backprop=3: allowed: a power of two"),
    (["loss.q_loss_coef=-1"], r"loss.q_loss_coef=-1"),
    (["loss.num_qvalue_nets=0"], r"loss.num_qvalue_nets=0"),
    (["eval.num_steps=[1,3]"], r"eval.num_steps=\[1, 3\]: allowed: a power of two"),
    (["eval.num_steps=6"], r"eval.num_steps=6"),
    (["eval.num_steps=[1,adaptive:q]"], r"eval.num_steps=\[1, 'adaptive:q'\]: allowed: .*\(entry 'adaptive:q': 'adaptive:q' is not"),
    (["eval.num_steps=adaptive:agree:0.1", "eval.num_samples=4"],
     r"eval.num_steps='adaptive:agree:0.1': adaptive entries act at N = 1 only, and eval.num_samples=4"),
    (["eval.sweep.num_steps=[1,2,5]"], r"eval.sweep.num_steps=\[1, 2, 5\]: allowed: a non-empty list"),
    (["eval.sweep.num_steps=[1,adaptive:agre:0.1]"],
     r"eval.sweep.num_steps=\[1, 'adaptive:agre:0.1'\]: allowed: .* \(entry 'adaptive:agre:0.1': .*rule must be one of"),
    (["eval.sweep.num_steps=[adaptive:agree:x]"], r"\(entry 'adaptive:agree:x': 'adaptive:agree:x': tol 'x' is not a"),
    (["eval.sweep.num_steps=[1,adaptive:q:0.01]", "eval.sweep.num_samples=[4]"],
     r"adaptive entries act at N = 1 only, and eval.sweep.num_samples=\[4\] lacks 1"),
    (["eval.sweep.num_samples=[0]"], r"eval.sweep.num_samples=\[0\]"),
    (["eval.sweep.verifier=lcb"], r"eval.sweep.verifier='lcb': allowed: 'argmax', 'lcb:<beta>', 'margin:<fraction>', 'consensus:<weight>' or 'improve:<beta>'"),
    (["eval.num_episodes=0"], r"eval.num_episodes=0: allowed: an integer >= 1"),
    (["eval.num_envs=0"], r"eval.num_envs=0"),
    (["eval.num_samples=0"], r"eval.num_samples=0"),
    (["eval.video_max_steps=0"], r"eval.video_max_steps=0"),
    (["checkpoint.keep_last=0"], r"checkpoint.keep_last=0: allowed: an integer >= 1"),
    (["checkpoint.interval=-1"], r"checkpoint.interval=-1: allowed: an integer >= 0"),
    (["checkpoint.fingerprint_rows=0"], r"checkpoint.fingerprint_rows=0"),
    (["logger.log_interval=0"], r"logger.log_interval=0"),
    (["logger.validation_interval=-1"], r"logger.validation_interval=-1: allowed: an integer >= 0"),
    (["logger.backend=csvv"], r"logger.backend='csvv': allowed: null or one of"),
    (["replay_buffer.storage=gpu"], r"replay_buffer.storage='gpu'"),
    (["network.actor_hidden=[0]"], r"network.actor_hidden=\[0\]"),
    ([f"device={NO_CUDA}"], r"device='cuda.*': allowed: 'cpu' or a CUDA device"),
    (["device=banana"], r"device='banana': not a torch device"),
    (["seed=-1"], r"seed=-1: allowed: an integer >= 0"),
    (["compile.precision=fp16"], r"compile.precision='fp16': allowed: one of"),
    (["compile.fused=false", "compile.precision=bf16"],
     r"compile.precision=bf16 and compile.cudagraph=true: allowed only with compile.fused"),
    (["compile.fused=true", "compile.cudagraph=true"], r"compile.cudagraph=true: allowed only on a CUDA device"),
    (["resume=true", "overwrite=true"], r"resume=True and overwrite=True: allowed: at most one"),
    (["task.generate.max_episode_steps=-1"], r"task.generate.max_episode_steps=-1: allowed: null or an integer >= 1"),
    (["task.generate.num_episodes=0"], r"task.generate.num_episodes=0"),
    (["task.generate.num_workers=0"], r"task.generate.num_workers=0"),
    (["task.name=pointmaze-medium-navigate-singletask-task9-v0"], r"task.name=.*task9.*OGBench does not register"),
    (["task.name=cube"], r"task.name='cube': allowed: an OGBench single-task name"),
    (["task.generate.enabled=false"], r"task.dataset_dir=.*does not exist; .*task.generate.enabled=true"),
    (["task.name=antmaze-large-navigate-singletask-task1-v0"], r"antmaze-large-navigate-v0 cannot be generated here"),
]


BAD_FQL = [  # with loss=fql (tiny_overrides(..., loss="fql"))
    (["loss.alpha=-1"], r"loss.alpha=-1: allowed: a number >= 0"),
    (["loss.flow_steps=0"], r"loss.flow_steps=0: allowed: an integer >= 1"),
    (["loss.q_agg=max"], r"loss.q_agg='max': allowed: one of 'mean', 'min'"),
    (["+loss.q_loss_coef=100"], r"loss.q_loss_coef: unknown key \(allowed here: .*loss.alpha"),
    (["eval.sweep.num_steps=[1,2]"], r"eval.sweep.num_steps=\[1, 2\]: loss=fql acts with its one-step policy"),
    (["eval.num_steps=4"], r"eval.num_steps=4: loss=fql acts with its one-step policy"),
    (["eval.num_steps=[adaptive:q:0.01]"], r"eval.num_steps=\['adaptive:q:0.01'\]: 'adaptive:q:0.01' choose M per state"),
    (["eval.sweep.num_steps=[1,adaptive:agree:0.05]"],
     r"'adaptive:agree:0.05' choose M per state on a shortcut model's step ladder, and loss=fql acts with its one-step"),
    (["eval.sweep.verifier=lcb:1"], r"eval.sweep.verifier='lcb:1': loss=fql's best-of-N ranks by its critic's argmax"),
    (["compile.enabled=true"], r"compile.enabled=True: not available with loss=fql"),
    (["compile.fused=true"], r"compile.fused=True: not available with loss=fql"),
    (["optim.optimizer_mode=joint"], r"optim.optimizer_mode='joint': allowed: one of 'reference', 'separate'"),
    (["loss.name=iql"], r"loss.name='iql': allowed: one of 'sorl', 'fql'"),
]

CASES = [("sorl", o, m) for o, m in BAD_TRAIN] + [("fql", o, m) for o, m in BAD_FQL]


@pytest.mark.parametrize(("loss", "overrides", "match"), CASES, ids=[f"{name} {' '.join(o)}" for name, o, _ in CASES])
def test_bad_config_fails_before_any_data_or_checkpoint(loss, overrides, match, tmp_path):
    data, out = tmp_path / "data", tmp_path / "run"
    with pytest.raises(ConfigError, match=match):
        train(compose_cfg(tiny_overrides(data, out, loss=loss) + overrides))
    assert not data.exists()
    assert not (out / "checkpoints").exists()


def test_every_problem_is_reported_at_once(tmp_path):
    with pytest.raises(ConfigError, match=r"\(3 problem\(s\)\)") as err:
        train(compose_cfg(tiny_overrides(tmp_path / "d", tmp_path / "o") + ["optim.tau=2", "seed=-1", "loss.discount=2"]))
    assert len(str(err.value).splitlines()) == 4


@pytest.mark.parametrize("where", ["output_dir", "dataset_dir", "dataset_file"])
def test_bad_paths_fail_before_any_data(where, tmp_path):
    data, out = tmp_path / "data", tmp_path / "run"
    if where == "output_dir":
        out.write_text("a file")
        match = r"output_dir=.*run exists and is not a directory"
    elif where == "dataset_dir":
        data.write_text("a file")
        match = r"task.dataset_dir=.*data is a file, so .* cannot be created"
    else:  # the dataset path a generated run would write is a directory: found only after generating, before
        (data / "pointmaze-medium-navigate-v0-2ep-60steps-seed0" / "pointmaze-medium-navigate-v0.npz").mkdir(parents=True)
        match = r"the dataset path .*pointmaze-medium-navigate-v0.npz is a directory"
    with pytest.raises(ConfigError, match=match):
        train(compose_cfg(tiny_overrides(data, out)))
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_a_dataset_of_another_action_width_is_named_before_training(tmp_path):
    data, out = tmp_path / "data", tmp_path / "run"
    data.mkdir()
    n = 20
    terminals = np.zeros(n, bool)
    terminals[[9, n - 1]] = True
    xy = np.random.default_rng(0).uniform(0, 5, (n, 2)).astype(np.float32)
    np.savez(data / "pointmaze-medium-navigate-v0.npz", observations=xy, actions=np.zeros((n, 3), np.float32),
             terminals=terminals, qpos=xy, qvel=np.zeros((n, 2), np.float32))
    with pytest.raises(ValueError, match=r"pointmaze-medium-navigate-v0.npz: key 'actions' has width 3, but the "
                                         r"environment 'pointmaze-medium-singletask-task\d-v0' has width 2"):
        train(compose_cfg(tiny_overrides(data, out) + ["task.generate.enabled=false"]))
    assert not list((out / "checkpoints").iterdir())


def test_evaluate_config_is_validated(tmp_path):
    cfg = compose_cfg([f"checkpoint={tmp_path / 'missing.pt'}", f"output_dir={tmp_path}", "sweep.num_steps=[3]"],
                      config_name="evaluate")
    with pytest.raises(ConfigError, match=r"sweep.num_steps=\[3\]") as err:
        validate_evaluate_config(cfg)
    cfg["sweep"]["num_steps"] = [1]
    with pytest.raises(ConfigError, match=r"checkpoint=.*missing.pt': allowed: an existing checkpoint \(a checkpoint-") as err:
        validate_evaluate_config(cfg)
    assert "sweep" not in str(err.value)
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "scaling.csv").write_text("num_steps,num_samples,success_rate\n1,1,0.9\n")  # an earlier report
    cfg["checkpoint"] = str(tmp_path / "checkpoints")
    with pytest.raises(ConfigError, match=r"holds a scaling report \(scaling.csv\) already.*or overwrite=true"):
        validate_evaluate_config(cfg)
    validate_evaluate_config({**cfg, "overwrite": True})


def _one_line_error(stderr: str, match: str) -> None:
    assert "Traceback" not in stderr
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert any(line.startswith("error: ") for line in lines), stderr
    assert any(re.search(match, line) for line in lines), stderr


def test_train_script_prints_the_problems_without_a_traceback(tmp_path):
    out = tmp_path / "run"
    result = subprocess.run(
        [sys.executable, str(ROOT / "examples/sorl/train.py"), *tiny_overrides(tmp_path / "data", out),
         "optim.tau=2", "eval.num_steps=[3]", f"hydra.run.dir={out}"],
        capture_output=True, text=True, timeout=300, cwd=ROOT, env=SCRIPT_ENV,
    )
    assert result.returncode == 2
    _one_line_error(result.stderr, r"optim.tau=2: allowed")
    assert "eval.num_steps=[3]" in result.stderr
    assert not (tmp_path / "data").exists()


def _terminals_2d(path: Path) -> Path:
    term = np.zeros((10, 2), bool)
    term[-1] = True
    np.savez(path, observations=np.zeros((10, 4), np.float32), actions=np.zeros((10, 2), np.float32), terminals=term)
    return path


BAD_DATA_CLI = [
    (["generate", "pointmaze-medium-navigate-v0", "{tmp}/x.npz", "--max-episode-steps", "-1"],
     r"max_episode_steps must be an integer >= 1"),
    (["generate", "pointmaze-medium-navigate-v0", "{tmp}/x.npz", "--max-episode-steps", "0"],
     r"max_episode_steps must be an integer >= 1"),
    (["generate", "pointmaze-medium-navigate-v0", "{tmp}/x.npz", "--num-episodes", "0"], r"at least one train"),
    (["generate", "pointmaze-medium-navigate-v0", "{tmp}/x.npz", "--workers", "0"], r"num_workers must be"),
    (["generate", "antmaze-large-navigate-v0", "{tmp}/x.npz"], r"cannot generate 'antmaze-large-navigate-v0'"),
    (["generate", "pointmaze-medium-navigate-v0", "{tmp}/x.txt"], r"out_path must end in .npz"),
    (["generate", "pointmaze-medium-navigate-v0", "{tmp}/adir.npz"], r"adir.npz is a directory"),
    (["generate", "pointmaze-medium-navigate-v0", "{tmp}/afile/x.npz"], r"afile"),
    (["convert", "cube", "--dataset-path", "{tmp}/x.npz"], r"not an OGBench dataset name"),
]


@pytest.mark.parametrize(("argv", "match"), BAD_DATA_CLI, ids=[" ".join(a[:2]) + " " + m[:20] for a, m in BAD_DATA_CLI])
def test_data_cli_user_errors_are_one_line(argv, match, tmp_path, capsys):
    (tmp_path / "adir.npz").mkdir()
    (tmp_path / "afile").write_text("not a directory")
    _terminals_2d(tmp_path / "terminals.npz")
    assert data_cli([a.format(tmp=tmp_path) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    _one_line_error(err, match)
    assert not list(tmp_path.glob("x*"))


def test_combine_reports_names_a_missing_csv_without_a_traceback(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("combine_reports", ROOT / "examples/sorl/combine_reports.py")
    combine = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(combine)
    with pytest.raises(SystemExit) as exit_info:
        combine.main([str(tmp_path / "missing.csv")])
    assert exit_info.value.code == 2
    _one_line_error(capsys.readouterr().err, r"No such file or directory: .*missing.csv")


def test_data_cli_as_a_program_exits_2_without_a_traceback(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "torchrl_sorl.data", "generate", "pointmaze-medium-navigate-v0",
         str(tmp_path / "x.npz"), "--max-episode-steps", "-1"],
        capture_output=True, text=True, timeout=120, cwd=ROOT, env=SCRIPT_ENV,
    )
    assert result.returncode == 2
    _one_line_error(result.stderr, r"max_episode_steps must be an integer >= 1 .*got -1")


def test_an_exported_file_refuses_a_grid_or_verifier_it_would_drop():
    """The file is fixed at one (M, N) and one ranking rule: a sweep asking for others is refused by name."""
    from torchrl_sorl.trainer.config_schema import SweepSettings
    from torchrl_sorl.trainer.evaluate import exported_sweep_problems

    defaults = {"num_steps": SweepSettings().num_steps, "num_samples": SweepSettings().num_samples,
                "verifier": SweepSettings().verifier}
    best_of_8 = {"num_steps": 8, "num_samples": 8, "verifier": "argmax"}
    assert exported_sweep_problems(defaults, best_of_8, "p.onnx") == []  # the defaults mean "the file's cell"
    assert exported_sweep_problems({**defaults, "num_steps": [8], "verifier": "argmax"}, best_of_8, "p.onnx") == []
    problems = exported_sweep_problems({**defaults, "num_steps": [1, 2], "verifier": "lcb:1"}, best_of_8, "p.onnx")
    assert problems == ["sweep.num_steps=[1, 2]: p.onnx is fixed at num_steps=8; omit it or give [8]",
                        "sweep.verifier='lcb:1': p.onnx ranks its best-of-8 by 'argmax', fixed at export "
                        "(export.py verifier=lcb:1 writes one that ranks by it)"]
    one = {"num_steps": 4, "num_samples": 1, "verifier": None}
    assert exported_sweep_problems({**defaults, "verifier": "lcb:1"}, one, "p.pt2") == [
        "sweep.verifier='lcb:1': p.pt2 samples one action (N = 1), no rule ranks it"]
