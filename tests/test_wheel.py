"""The built wheel works installed (issue 34): built from this checkout with no network, installed into a fresh
venv that sees this environment's dependencies but neither the checkout nor its editable install, and run from a
folder outside the checkout: ``task=<paper task>`` composes that environment's settings (the config tree ships in
the package), a tiny job runs through TorchRL's config groups (``loss=sorl trainer=sorl ...``, the copied
``examples/torchrl_native/train_sorl.py``), and an exported policy loads and acts as the eager actor."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

from torchrl_sorl import ShortcutActor, ShortcutNet
from torchrl_sorl.export import export_policy
from torchrl_sorl.trainer.config_schema import CONF_DIR

ROOT = Path(__file__).resolve().parents[1]
#: SORL's per-environment table (Espinosa-Dice et al., arXiv 2505.22866): discount, q_agg, q_loss_coef
PAPER = {"antmaze-large-navigate": (0.99, "min", 500.0), "antmaze-giant-navigate": (0.995, "min", 500.0),
         "humanoidmaze-medium-navigate": (0.995, "mean", 100.0), "humanoidmaze-large-navigate": (0.995, "mean", 500.0),
         "antsoccer-arena-navigate": (0.995, "mean", 500.0), "cube-single-play": (0.99, "mean", 10.0),
         "cube-double-play": (0.99, "mean", 50.0), "scene-play": (0.99, "mean", 100.0)}
#: torch's own exporter still builds pytree LeafSpecs
TORCH_PYTREE = "ignore:`isinstance\\(treespec, LeafSpec\\)` is deprecated:FutureWarning"

#: Run by the installed package: where it was imported from, and every paper environment's composed settings
#: through Hydra's compose API over the packaged ``conf/`` (``task=`` options are registered from it).
COMPOSE = """
import json, sys
import torchrl_sorl
from hydra import compose, initialize_config_dir
from torchrl_sorl.trainer.config_schema import CONF_DIR

settings = {}
with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
    for env in json.loads(sys.argv[1]):
        cfg = compose(config_name="config", overrides=[f"task={env}-singletask-task3", "output_dir=/x"])
        loss = cfg.loss
        settings[env] = [cfg.task.name, loss.discount, loss.q_agg, loss.q_loss_coef]
print(json.dumps({"file": torchrl_sorl.__file__, "conf": str(CONF_DIR), "settings": settings}))
"""

#: Run by the installed package: an artifact of ``export_policy`` loaded and acting on the given noise.
LOAD = """
import json, sys, torch
import torchrl_sorl
from torchrl_sorl.export import load_exported

policy = load_exported(sys.argv[1])
obs, noise = torch.tensor(json.loads(sys.argv[2])), torch.tensor(json.loads(sys.argv[3]))
print(json.dumps({"file": torchrl_sorl.__file__, "action": policy(obs, noise).tolist(),
                  "num_steps": policy.metadata["num_steps"]}))
"""


class Installed:
    """The fresh venv with the wheel installed, and a folder outside the checkout to run in."""

    def __init__(self, root: Path, wheel: Path, python: Path, site: Path) -> None:
        self.root, self.wheel, self.python, self.site = root, wheel, python, site
        self.work = root / "user"  # cwd of every run: not the checkout, nothing of it on sys.path
        self.work.mkdir()
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP")}
        self.env = {**env, "PYTHONNOUSERSITE": "1", "OMP_NUM_THREADS": "1",
                    "TORCHRL_SORL_CACHE": str(root / "cache"), "TORCHRL_SORL_DATA_DIR": str(root / "data")}

    def run(self, *args: str, timeout: int = 300) -> subprocess.CompletedProcess:
        done = subprocess.run([str(self.python), *args], cwd=self.work, env=self.env, capture_output=True,
                              text=True, timeout=timeout)
        what = "python -c <check>" if args[0] == "-c" else " ".join(args[:2])
        assert done.returncode == 0, f"{what} exited {done.returncode}:\n{done.stderr[-4000:]}"
        return done

    def assert_imported_from_the_wheel(self, file: str) -> None:
        assert Path(file).resolve().is_relative_to(self.site.resolve()), f"torchrl_sorl imported from {file}"


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Installed:
    root = tmp_path_factory.mktemp("wheel")
    src = root / "src"  # built out of the checkout's tree, so no build/ or egg-info is left in it
    src.mkdir()
    shutil.copy2(ROOT / "pyproject.toml", src)
    shutil.copy2(ROOT / "README.md", src)
    shutil.copytree(ROOT / "torchrl_sorl", src / "torchrl_sorl",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info"))
    quiet = ["--disable-pip-version-check", "--no-input", "-q"]
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--disable-pip-version-check", "--no-input", "-v",
                            "--no-deps", "--no-build-isolation", "--no-index", "-w", str(root / "dist"), str(src)],
                           capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stdout[-4000:] + build.stderr[-4000:]
    # setuptools' own warnings about this project's configuration (e.g. the old TOML license table)
    warned = [line for line in (build.stdout + build.stderr).splitlines()
              if "BuildBackendWarning" in line or "SetuptoolsDeprecationWarning" in line]
    assert not warned, "\n".join(warned)
    (wheel,) = (root / "dist").glob("torchrl_sorl-*.whl")

    venv = root / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    python = venv / ("Scripts/python.exe" if os.name == "nt" else "bin/python")
    site = Path(subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               check=True, capture_output=True, text=True).stdout.strip())
    # this environment's dependencies, as plain directories: the .pth files there (the editable install's
    # finder among them) are not run, and the venv's own site-packages, with the wheel, comes first
    deps = dict.fromkeys(sysconfig.get_paths()[key] for key in ("purelib", "platlib"))
    (site / "_dependencies.pth").write_text("".join(f"{path}\n" for path in deps))
    subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", *quiet, "--no-deps",
                    "--no-index", str(wheel)], check=True, capture_output=True, timeout=300)
    yield Installed(root, wheel, python, site)
    shutil.rmtree(root, ignore_errors=True)


def test_the_wheel_holds_the_whole_config_tree(installed):
    with zipfile.ZipFile(installed.wheel) as whl:
        names = set(whl.namelist())
        metadata = whl.read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    want = {f"torchrl_sorl/conf/{p.relative_to(CONF_DIR).as_posix()}" for p in CONF_DIR.rglob("*.yaml")}
    assert len(want) > 40 and want <= names, sorted(want - names)
    assert not [n for n in names if n.startswith("conf/")]  # one tree, in the package
    assert "License-Expression: MIT" in metadata


def test_task_composes_that_environment_s_settings_installed(installed):
    """The compose API and ``examples/sorl/train.py`` (copied out of the checkout) read the packaged conf/."""
    out = json.loads(installed.run("-c", COMPOSE, json.dumps(sorted(PAPER))).stdout.splitlines()[-1])
    installed.assert_imported_from_the_wheel(out["file"])
    installed.assert_imported_from_the_wheel(out["conf"])
    for env, (discount, q_agg, q_loss_coef) in PAPER.items():
        assert out["settings"][env] == [f"{env}-singletask-task3-v0", discount, q_agg, q_loss_coef], env

    shutil.copytree(ROOT / "examples/sorl", installed.work / "sorl", dirs_exist_ok=True)
    done = installed.run("sorl/train.py", "task=cube-double-play-singletask-task3", "--cfg", "all")
    cfg = OmegaConf.create(done.stdout)
    (main,) = [source for source in cfg.hydra.runtime.config_sources if source.provider == "main"]
    installed.assert_imported_from_the_wheel(main.path)
    assert cfg.task.name == "cube-double-play-singletask-task3-v0"
    assert (cfg.loss.discount, cfg.loss.q_agg, cfg.loss.q_loss_coef) == PAPER["cube-double-play"]


def test_a_tiny_job_runs_through_torchrl_s_config_groups_installed(installed):
    """``examples/torchrl_native/`` copied out of the checkout: 4 updates on 2 generated pointmaze episodes."""
    shutil.copytree(ROOT / "examples/torchrl_native", installed.work / "torchrl_native", dirs_exist_ok=True)
    run = installed.root / "run"
    installed.run(
        "torchrl_native/train_sorl.py", f"run_dir={run}", "dataset.generate.num_episodes=2",
        "dataset.generate.max_episode_steps=60", "dataset.generate.num_workers=1", "dataset.batch_size=32",
        "loss.actor_network.hidden_sizes=[16]", "loss.qvalue_network.hidden_sizes=[16]",
        "trainer.gradient_steps=4", "trainer.eval_interval=0", "trainer.eval_num_episodes=1",
        "trainer.eval_num_steps=[1,2]", "trainer.save_trainer_interval=4", "trainer.log_interval=2",
        "env.max_episode_steps=20", "trainer.validation_interval=2", "trainer.progress_bar=false",
    )
    assert (run / "checkpoints/checkpoint-000000000004").is_dir()
    assert (run / "logs/sorl/scalars/critic/loss.csv").is_file()
    assert (run / "logs/sorl/scalars/eval/M2/success_rate.csv").is_file()
    composed = OmegaConf.load(run / ".hydra/config.yaml")
    assert composed.trainer._target_ == "torchrl_sorl.trainer.torchrl_configs.make_sorl_trainer"
    assert composed.loss._target_ == "torchrl_sorl.trainer.torchrl_configs.make_sorl_loss"


@pytest.mark.filterwarnings(TORCH_PYTREE)
def test_an_exported_policy_loads_and_acts_installed(installed):
    """Exported here (``export_policy``), loaded by the installed package: the eager actor's action for the noise."""
    torch.manual_seed(0)
    actor = ShortcutActor(ShortcutNet(5, 2, hidden_sizes=(16, 16)))
    path = installed.root / "policy.pt2"
    export_policy(actor, path, num_steps=2, format="program")
    obs = torch.randn(3, 5)
    torch.manual_seed(3)
    with torch.no_grad(), actor.steps(2):
        want = actor(TensorDict(observation=obs, batch_size=[3]))["action"]
    torch.manual_seed(3)
    noise = torch.randn(3, 2)  # the noise the eager actor drew
    out = json.loads(installed.run("-c", LOAD, str(path), json.dumps(obs.tolist()), json.dumps(noise.tolist()))
                     .stdout.splitlines()[-1])
    installed.assert_imported_from_the_wheel(out["file"])
    assert out["num_steps"] == 2
    torch.testing.assert_close(torch.tensor(out["action"]), want, atol=1e-5, rtol=0)
