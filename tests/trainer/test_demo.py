"""``+demo=sequential_scaling``: issue 20's confirmed setting as one command (docs/results/sequential_scaling/)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "examples" / "sorl"))
import study  # noqa: E402  (examples/sorl/study.py: the search that found the setting)

from tests.trainer.configs import ROOT, SCRIPT_ENV, compose_cfg, tiny_overrides  # noqa: E402

SETTING = ("pointmaze_noise0.1_reference", "4x256")


def test_the_demo_is_the_setting_the_search_confirmed():
    demo = compose_cfg(["+demo=sequential_scaling", "output_dir=/x"])
    task, net = SETTING
    searched = compose_cfg(["output_dir=/x", *study.SEQUENTIAL_TASKS[task], *study.SEQUENTIAL_NETWORKS[net],
                            f"optim.gradient_steps={min(study.SEQUENTIAL_BUDGETS)}", "eval.interval=0",
                            "eval.final=false", f"eval.sweep.num_samples={study.SEQUENTIAL_NUM_SAMPLES}",
                            "eval.sweep.num_episodes=50"])
    assert demo.pop("demo_name") == "sequential_scaling" and searched.pop("demo_name") is None  # the run says it is the demo
    assert demo == searched  # the same data, networks, update and budget; the study's M x N grid on 50 episodes
    assert demo["eval"]["sweep"]["num_steps"] == [1, 2, 4, 8, 16] and demo["eval"]["sweep"]["num_episodes"] == 50


def test_a_changed_demo_setting_is_refused_by_name():
    """Another setting must not run under the demo's name and output folder."""
    import pytest

    from torchrl_sorl.trainer.config_schema import ConfigError, validate_train_config

    cfg = compose_cfg(["+demo=sequential_scaling", "output_dir=/tmp/demo-check", "network.actor_hidden=[64,64]",
                       "optim.gradient_steps=10"])
    with pytest.raises(ConfigError) as refused:
        validate_train_config(cfg)
    message = str(refused.value)
    assert "network.actor_hidden=[64, 64]: +demo=sequential_scaling fixes it at [256, 256, 256, 256]" in message
    assert "optim.gradient_steps=10: +demo=sequential_scaling fixes it at 15000" in message
    assert "network.critic_hidden" not in message  # only what changed


def test_the_demo_command_runs_at_tiny_scale(tmp_path):
    """The demo's settings at tiny scale: with demo_name=null (the demo's refusal otherwise), as the refusal advises."""
    out = tmp_path / "run"
    command = [sys.executable, str(ROOT / "examples/sorl/train.py"), "+demo=sequential_scaling",
               *tiny_overrides(tmp_path / "data", out, steps=4), f"hydra.run.dir={out}"]
    refused = subprocess.run(command, capture_output=True, text=True, timeout=600, cwd=ROOT, env=SCRIPT_ENV)
    assert refused.returncode == 2 and "+demo=sequential_scaling fixes it at" in refused.stderr, refused.stderr[-3000:]
    run = subprocess.run([*command, "demo_name=null"], capture_output=True, text=True, timeout=600, cwd=ROOT, env=SCRIPT_ENV)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "| M | num_samples=1 | num_samples=2 |" in run.stdout  # the printed table
    assert any("noise0.1" in p.name for p in (tmp_path / "data").iterdir())  # the less noisy oracle's data
    assert (out / "scaling" / "scaling.csv").is_file()
