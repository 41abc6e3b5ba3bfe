"""The site's tutorials run (at tiny scale, in-process, warnings as errors) and the output it shows is current."""

from __future__ import annotations

import importlib.util
import runpy
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
TUTORIALS = ROOT / "examples/tutorials"

spec = importlib.util.spec_from_file_location("record_outputs", TUTORIALS / "record_outputs.py")
record_outputs = importlib.util.module_from_spec(spec)
spec.loader.exec_module(record_outputs)

TINY = {  # arguments, and lines the output must contain
    "loss_in_your_loop": (
        ["--episodes", "2", "--updates", "20", "--hidden", "16", "--eval-episodes", "1"],
        ["dataset: 400 transitions", "20 updates in", "loss(batch) terms: ['loss_consistency', 'loss_flow', "
         "'loss_q', 'loss_qvalue']", "(M=8, N=1)", "(M=4, N=8)"],
    ),
    "actors_in_torchrl": (
        ["--steps", "20", "--frames", "40", "--hidden", "16"],
        ["ShortcutActor:    rollout torch.Size([20])", "DETERMINISTIC repeats the action: True; RANDOM draws a new "
         "one: True", "SerialEnv(2) + BestOfNActor: rollout torch.Size([2, 5])", "replay buffer holds 40"],
    ),
    "train_and_scale": (
        ["--episodes", "2", "--episode-steps", "60", "--updates", "50", "--hidden", "16", "--batch-size", "32",
         "--eval-episodes", "1", "--sweep-steps", "1", "--sweep-samples", "1,2"],
        ["optim.gradient_steps=50", "checkpoints/checkpoint-000000000050/ (manifest.json + ", "| M | num_samples=1 | num_samples=2 |",
         "best cell: M=1", "scaling_success_vs_latency.png"],
    ),
}


@pytest.mark.parametrize("name", record_outputs.TUTORIALS)
def test_tutorial_runs_at_tiny_scale(name, monkeypatch, capsys, tmp_path):
    args, expected = TINY[name]
    if name == "train_and_scale":
        args = [*args, "--out", str(tmp_path)]
    monkeypatch.setattr(sys, "argv", [str(TUTORIALS / f"{name}.py"), *args])
    runpy.run_path(str(TUTORIALS / f"{name}.py"), run_name="__main__")
    out = capsys.readouterr().out
    for line in expected:
        assert line in out


@pytest.mark.parametrize("name", record_outputs.TUTORIALS)
def test_the_site_shows_the_output_of_the_current_script(name):
    recorded = (ROOT / "docs/tutorials/output" / f"{name}.txt").read_text()
    assert recorded.startswith(record_outputs.header(name)), (
        f"examples/tutorials/{name}.py changed since its output was recorded: "
        f"python examples/tutorials/record_outputs.py {name}"
    )
    page = (ROOT / "docs/tutorials" / f"{name}.md").read_text()
    assert f'--8<-- "examples/tutorials/{name}.py"' in page and f'--8<-- "docs/tutorials/output/{name}.txt"' in page
