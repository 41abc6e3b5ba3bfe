"""Validation losses on the ``-val`` split, logged every ``logger.validation_interval`` steps (as the reference)."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import pytest
import torch

from tests.trainer.configs import compose_cfg, tiny_overrides
from torchrl_sorl.checkpoint import read_checkpoint
from torchrl_sorl.trainer.loop import train

QUIET = ["eval.sweep.enabled=false", "eval.final=false"]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("data")


def _final_params(out_dir: Path) -> dict[str, torch.Tensor]:
    return read_checkpoint(out_dir / "checkpoints", ["loss_module"])["loss_module"]


def test_validation_losses_are_logged_and_leave_training_unchanged(data_dir, tmp_path):
    with_val, without_val = tmp_path / "with", tmp_path / "without"
    summary = train(compose_cfg(tiny_overrides(data_dir, with_val, steps=8) + QUIET + ["logger.validation_interval=4"]))
    validation = summary["validation"]
    for key in ("validation/critic/loss", "validation/critic/q_data_mean", "validation/actor/loss",
                "validation/actor/loss_flow", "validation/actor/loss_consistency", "validation/actor/loss_q"):
        assert math.isfinite(validation[key]), key
    (scalars,) = (with_val / "logs").glob("*/scalars")  # the CSV logger writes scalars/<name>.csv
    for name in ("critic/loss", "actor/loss_q"):
        rows = (scalars / "validation" / f"{name}.csv").read_text().split()
        assert [int(row.split(",")[0]) for row in rows] == [4, 8], name

    train(compose_cfg(tiny_overrides(data_dir, without_val, steps=8) + QUIET + ["logger.validation_interval=0"]))
    assert not list((without_val / "logs").glob("*/scalars/validation"))
    a, b = _final_params(with_val), _final_params(without_val)
    for key in a:  # validation draws from a forked, re-seeded generator: the training stream is untouched
        assert torch.equal(a[key], b[key]), key


def test_a_dataset_without_val_split_skips_validation_with_a_log_line(tmp_path, caplog):
    data_dir = tmp_path / "data"
    overrides = tiny_overrides(data_dir, tmp_path / "run", steps=4) + QUIET + ["logger.validation_interval=2"]
    cfg = compose_cfg(overrides)
    train(cfg)
    val_files = list(data_dir.rglob("*-val.npz"))
    assert len(val_files) == 1  # the generator writes the val split beside the train file
    val_files[0].unlink()
    with caplog.at_level(logging.INFO, logger="torchrl_sorl"):
        summary = train(compose_cfg(overrides + ["overwrite=true"]))
    assert summary["validation"] == {}
    assert f"no validation split {val_files[0]}: validation losses are not computed" in caplog.text
