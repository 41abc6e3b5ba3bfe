"""compile="auto" (issue 37): the first updates are timed eager, and the update is compiled only when the rest of
the run would save more than a cold compile costs; the decision and its reason are logged. precision="auto", and
torch.compile's caches kept with the run."""

from __future__ import annotations

import logging
import os

import pytest
import torch

from tests.helpers import make_batch
from tests.trainer.configs import compose_cfg
from torchrl_sorl.compiling import (
    COMPILE_SPEEDUP,
    COMPILE_WARMUP_S,
    compile_pays,
    resolve_precision,
    use_compile_cache,
)
from torchrl_sorl.envs import make_ogbench_env
from torchrl_sorl.methods import SORL
from torchrl_sorl.update import SORLUpdater


def test_compile_pays_by_hand():
    # 20k updates x 0.2 s x (1 - 1/1.11) = 396 s saved > 175 s; 15k x 25 ms x 0.099 = 37 s < 175 s
    pays, why = compile_pays(20_000, 0.2)
    assert pays and f"{20_000 * 0.2 * (1 - 1 / COMPILE_SPEEDUP):.0f} s saved" in why and f"{COMPILE_WARMUP_S:.0f} s" in why
    assert not compile_pays(15_000, 0.025)[0]
    assert compile_pays(1_000_000, 0.01)[0]  # a long run of small updates still pays


class _Clock:
    """The probe's clock, ``seconds`` on from each reading to the next (it reads it before and after an update): the eager speed of that
    config measured alone on this project's 2-core CPU, so that the decision does not depend on how busy the
    machine running the tests is (on a loaded CI machine the main job's first updates took 136 ms, not 25 ms)."""

    def __init__(self, seconds: float) -> None:
        self.now, self.seconds = 0.0, seconds

    def __call__(self) -> float:
        self.now += self.seconds
        return self.now


def _decision(overrides, seconds, monkeypatch, caplog) -> tuple[SORLUpdater, str]:
    """The main door's updater for a composed config, stepped through its probe on batches of the task's widths
    (torch.compile itself replaced by identity: the decision, not inductor, is under test), at ``seconds`` an
    update."""
    monkeypatch.setattr(torch, "compile", lambda fn, **kw: fn)
    monkeypatch.setattr("torchrl_sorl.update._clock", _Clock(seconds))
    cfg = compose_cfg(["output_dir=/unused", *overrides])
    env = make_ogbench_env(cfg["task"]["name"])
    obs_dim = env.observation_spec_unbatched["observation"].shape[-1]
    loss = SORL.build_loss(obs_dim, env.action_spec_unbatched, cfg["network"], cfg["loss"])
    updater = SORL.make_updater(loss, cfg["optim"], {**cfg["compile"], "cache_dir": None})
    batch = make_batch(cfg["optim"]["batch_size"], obs_dim, env.action_spec_unbatched.shape[-1])
    with caplog.at_level(logging.INFO, logger="torchrl_sorl.update"):
        for _ in range(SORLUpdater.AUTO_PROBE):
            updater.step(batch)
    return updater, "\n".join(r.getMessage() for r in caplog.records if "compile='auto'" in r.getMessage())


def test_the_main_job_stays_eager_and_a_reference_size_20k_run_compiles(monkeypatch, caplog):
    # the embedded default (3 x 128, 15k updates) ran at about 40 updates/s alone; reference sizes at 5.11 (issue 37)
    main, said = _decision([], 0.025, monkeypatch, caplog)
    assert not main.compiled and "does not pay" in said and "staying eager" in said and "25.0 ms eager" in said
    caplog.clear()
    long, said = _decision(["network=reference", "optim.gradient_steps=20000", "optim.batch_size=16"], 1 / 5.11,
                           monkeypatch, caplog)
    assert long.compiled and "compiling pays" in said and "compiling the update" in said


def test_a_run_resumed_near_its_end_weighs_the_updates_left(monkeypatch, caplog):
    """The same 20k-update reference-size run resumed at update 19,990: 10 updates left do not pay for a compile
    (it weighed the whole budget before)."""
    monkeypatch.setattr(SORLUpdater, "completed_updates", property(lambda self: 19_990))
    resumed, said = _decision(["network=reference", "optim.gradient_steps=20000", "optim.batch_size=16"], 1 / 5.11,
                              monkeypatch, caplog)
    assert not resumed.compiled and "does not pay" in said and "10 updates" in said


def test_auto_needs_the_run_s_length_and_true_false_still_force(monkeypatch):
    loss = SORL.build_loss(3, make_ogbench_env("pointmaze-medium-navigate-singletask-task1-v0").action_spec_unbatched,
                           {"actor_hidden": [8], "critic_hidden": [8], "actor_layer_norm": False,
                            "critic_layer_norm": True}, {"discount": 0.99, "max_k_backprop": 4, "num_qvalue_nets": 2})
    with pytest.raises(ValueError, match="planned_updates >= 1"):
        SORLUpdater(loss, compile="auto")
    with pytest.raises(ValueError, match="compile must be True, False or 'auto'"):
        SORLUpdater(loss, compile="yes")
    monkeypatch.setattr(torch, "compile", lambda fn, **kw: fn)
    assert SORLUpdater(loss, compile=True).compiled and not SORLUpdater(loss, compile=False).compiled


def test_precision_auto_is_fp32_without_bf16_units(monkeypatch, caplog):
    monkeypatch.setattr("torchrl_sorl.compiling._has_bf16_units", lambda: False)
    monkeypatch.setattr("torchrl_sorl.compiling._SAID", set())  # said once per process: say it again here
    with caplog.at_level(logging.WARNING, logger="torchrl_sorl.compiling"):
        assert resolve_precision("auto", "cpu", True) == "fp32"
    assert "no bf16 units" in caplog.text
    monkeypatch.setattr("torchrl_sorl.compiling._has_bf16_units", lambda: True)
    assert resolve_precision("auto", "cpu", True) == "bf16" and resolve_precision("auto", "cpu", False) == "fp32"


def test_the_compile_cache_follows_the_run(tmp_path, monkeypatch):
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir

    # importing tensordict writes torch's default cache folder into the environment: the run's folder still wins
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", default_cache_dir())
    monkeypatch.delenv("TRITON_CACHE_DIR", raising=False)
    path = use_compile_cache(tmp_path / "run" / "compile_cache")
    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(path) and not path.exists()  # made by a compile, if any
    from torch._inductor.runtime.cache_dir_utils import cache_dir

    assert cache_dir() == str(path) and path.is_dir()  # where inductor writes its FX-graph and AOTAutograd caches
    cfg = compose_cfg([f"output_dir={tmp_path / 'out'}"])
    assert cfg["compile"]["cache_dir"] == f"{tmp_path / 'out'}/compile_cache" and cfg["compile"]["enabled"] == "auto"
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "mine"))  # one the user set wins
    assert use_compile_cache(tmp_path / "run" / "compile_cache") == tmp_path / "mine"
