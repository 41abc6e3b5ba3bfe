"""SORL through TorchRL's trainer and config system: the stepper's update, Hydra composition, exact resume of the
ten-line script and online fine-tuning in the real pointmaze simulator (all at tiny scale)."""

from __future__ import annotations

import copy
import subprocess
import sys
from pathlib import Path

import hydra.utils
import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict
from torchrl.checkpoint import Checkpoint, CheckpointError
from torchrl.trainers.algorithms.configs import instantiate_trainer

import torchrl_sorl.trainer.torchrl_configs  # noqa: F401  (registers the configs)
from tests.trainer.configs import ROOT, SCRIPT_ENV
from torchrl_sorl import ShortcutActor, ShortcutNet, SORLLoss, make_sorl_critic
from torchrl_sorl.algorithms import SORLTrainer
from torchrl_sorl.checkpoint import CheckpointMismatchError
from torchrl_sorl.data.arrays import buffer_from_tensordict
from torchrl_sorl.update import SORLUpdater

SCRIPT = ROOT / "examples/torchrl_native/train_sorl.py"
CONFIG_DIR = ROOT / "examples/torchrl_native/config"


def _transitions(n: int = 64) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    nxt = TensorDict(
        observation=torch.randn(n, 3, generator=g), reward=-torch.rand(n, 1, generator=g),
        done=torch.zeros(n, 1, dtype=torch.bool), terminated=torch.zeros(n, 1, dtype=torch.bool), batch_size=[n],
    )
    return TensorDict(observation=torch.randn(n, 3, generator=g), action=torch.rand(n, 2, generator=g) * 2 - 1,
                      next=nxt, batch_size=[n])


def _loss() -> SORLLoss:
    torch.manual_seed(0)
    loss = SORLLoss(ShortcutActor(ShortcutNet(3, 2, hidden_sizes=(8,))), make_sorl_critic(3, 2, hidden_sizes=(8,)),
                    detach_next_action=False)
    loss.make_value_estimator(gamma=0.99)
    return loss


@pytest.mark.parametrize("mode", ["separate", "reference"])
def test_trainer_update_equals_sorl_updater_loop(mode):
    """Offline SORLTrainer steps == our own loop's ``buffer.sample(); updater.step(batch)`` (targets once)."""
    data, steps = _transitions(), 5
    by_hand, in_trainer = _loss(), _loss()
    torch.manual_seed(1)
    buffer, updater = buffer_from_tensordict(data, batch_size=16), SORLUpdater(by_hand, lr=1e-2, optimizer=mode)
    for _ in range(steps):
        updater.step(buffer.sample())
    torch.manual_seed(1)
    trainer = SORLTrainer(loss_module=in_trainer, replay_buffer=buffer_from_tensordict(data, batch_size=16),
                          offline_steps=steps, optimizer_mode=mode, lr=1e-2)
    trainer.train()
    expected, found = by_hand.state_dict(), in_trainer.state_dict()
    assert expected.keys() == found.keys()
    for key in expected:
        torch.testing.assert_close(found[key], expected[key], rtol=0, atol=0, msg=key)


def test_trainer_steps_a_prebuilt_updater_as_is_and_refuses_settings_beside_it():
    """``updater=`` (how examples/sorl/train.py passes its fused / bf16 / compiled updater): that updater steps."""
    data = _transitions()
    loss = _loss()
    updater = SORLUpdater(loss, lr=1e-2, optimizer="reference", fused=True)
    trainer = SORLTrainer(loss_module=loss, replay_buffer=buffer_from_tensordict(data, batch_size=16),
                          offline_steps=3, updater=updater)
    trainer.train()
    assert trainer.updater is updater and trainer.completed_steps == 3
    assert updater.optimizers["optimizer"].state_dict()["state"][0]["step"] == 6  # two steps per update
    buffer = buffer_from_tensordict(data, batch_size=16)
    with pytest.raises(ValueError, match="lr, tau set together with a pre-built updater"):
        SORLTrainer(loss_module=loss, replay_buffer=buffer, offline_steps=1, updater=updater, lr=1e-3, tau=0.1)
    with pytest.raises(ValueError, match="updater must update loss_module"):
        SORLTrainer(loss_module=_loss(), replay_buffer=buffer, offline_steps=1, updater=updater)


def test_trainer_builds_the_fused_update_from_its_settings():
    """``fused=True`` (``trainer.fused=true`` in TorchRL's configs) steps SORLUpdater's fused path: the same
    update as the plain one, here to 1e-5 after three updates; a setting beside a pre-built updater is refused."""
    data = _transitions()
    plain, fused = _loss(), _loss()
    for loss, options in ((plain, {"fused": False}), (fused, {})):  # the fused path is the default
        torch.manual_seed(1)
        trainer = SORLTrainer(loss_module=loss, replay_buffer=buffer_from_tensordict(data, batch_size=16),
                              offline_steps=3, lr=1e-2, **options)
        trainer.train()
        assert trainer.updater.fused == (not options)
    for key, value in plain.state_dict().items():
        torch.testing.assert_close(fused.state_dict()[key], value, rtol=1e-5, atol=1e-5, msg=key)
    with pytest.raises(ValueError, match="fused, precision set together with a pre-built updater"):
        SORLTrainer(loss_module=fused, replay_buffer=buffer_from_tensordict(data, batch_size=16), offline_steps=1,
                    updater=SORLUpdater(fused), fused=True, precision="bf16")


@pytest.mark.parametrize("interrupt", [KeyboardInterrupt, SystemExit])
def test_an_interrupt_inside_an_update_stops_training_with_itself(interrupt):
    """A Ctrl-C or submitit's pre-emption ``sys.exit`` arrives mid-update, here inside the critic loss's
    ``to_module`` block (where tensordict's context exit turned it into a RuntimeError): it surfaces as itself,
    so that submitit requeues a pre-empted job."""
    loss = _loss()
    calls = []

    def interrupt_on_the_third_call(module, args):
        calls.append(1)
        if len(calls) == 3:
            raise interrupt()

    loss.actor_network.network.register_forward_pre_hook(interrupt_on_the_third_call)
    trainer = SORLTrainer(loss_module=loss, replay_buffer=buffer_from_tensordict(_transitions(), batch_size=16),
                          offline_steps=5, fused=False)  # the module path: the plain-tensor one swaps nothing
    with pytest.raises(interrupt):
        trainer.train()
    assert trainer.completed_steps < 5


def test_trainer_refuses_other_optimisers_and_losses():
    import functools

    buffer = buffer_from_tensordict(_transitions(), batch_size=16)
    with pytest.raises(ValueError, match="optimizer=<class 'torch.optim.sgd.SGD'>"):
        SORLTrainer(loss_module=_loss(), replay_buffer=buffer, offline_steps=1,
                    optimizer=functools.partial(torch.optim.SGD, lr=0.1))
    with pytest.raises(ValueError, match="optimizer.weight_decay=0.1"):
        SORLTrainer(loss_module=_loss(), replay_buffer=buffer, offline_steps=1,
                    optimizer=functools.partial(torch.optim.Adam, weight_decay=0.1))
    with pytest.raises(TypeError, match="SORLLoss, got Linear"):
        SORLTrainer(loss_module=torch.nn.Linear(1, 1), replay_buffer=buffer, offline_steps=1)


def _tiny(data_dir: Path, run_dir: Path, gradient_steps: int) -> list[str]:
    return [
        f"run_dir={run_dir}", f"dataset.dataset_dir={data_dir}", "dataset.generate.num_episodes=2",
        "dataset.generate.max_episode_steps=60", "dataset.generate.num_workers=1", "dataset.batch_size=32",
        "loss.actor_network.hidden_sizes=[16]", "loss.qvalue_network.hidden_sizes=[16]",
        f"trainer.gradient_steps={gradient_steps}", "trainer.eval_interval=0", "trainer.eval_num_episodes=1",
        "trainer.eval_num_steps=[1,2]", "trainer.save_trainer_interval=4", "trainer.log_interval=2",
        "env.max_episode_steps=20", "trainer.validation_interval=2",
    ]


def _compose(overrides: list[str], config_name: str = "config"):
    """The native config as its script composes it: the task's settings from conf/ first (native_command_line)."""
    from torchrl_sorl.trainer.native_config import native_command_line

    line = overrides if config_name == "fql" else native_command_line(overrides)
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(config_name=config_name, overrides=line)


def test_sorl_configs_compose_with_torchrl_groups(tmp_path):
    cfg = _compose([*_tiny(tmp_path, tmp_path / "run", 3), "optimizer=adamw", "logger=tensorboard"])
    assert cfg.trainer._target_ == "torchrl_sorl.trainer.torchrl_configs.make_sorl_trainer"
    assert cfg.loss._target_ == "torchrl_sorl.trainer.torchrl_configs.make_sorl_loss"
    assert cfg.optimizer._target_ == "torch.optim.AdamW" and "TensorboardLogger" in cfg.logger._target_
    cfg = _compose(_tiny(tmp_path, tmp_path / "run", 3))
    assert cfg.checkpoint._target_ == "torchrl.checkpoint.Checkpoint" and cfg.collector._target_.endswith("Collector")


def test_sorl_settings_have_the_main_path_s_names_defaults_and_checks(tmp_path):
    """loss=sorl / trainer=sorl read the declarations examples/sorl/train.py reads: the same names and defaults,
    every bad value reported at once when instantiated, and the old names refused."""
    from hydra.errors import ConfigCompositionException, InstantiationException

    from tests.trainer.configs import compose_cfg
    from torchrl_sorl.trainer.config_schema import ConfigError

    cfg, main = _compose(_tiny(tmp_path, tmp_path / "run", 3)), compose_cfg(["output_dir=/x"])
    assert {k: v for k, v in cfg.loss.items() if k in main["loss"]} == {k: v for k, v in main["loss"].items()
                                                                       if k != "name"}
    assert (cfg.trainer.optimizer_mode, cfg.trainer.grad_clip_norm) == (main["optim"]["optimizer_mode"], 1.0)
    loss = hydra.utils.instantiate(_compose(["loss.num_qvalue_nets=3", "loss.discount=0.9"]).loss)(obs_dim=3, action_dim=2)
    assert loss.qvalue_network_params.shape[0] == 3 and loss.value_estimator.gamma == pytest.approx(0.9)
    with pytest.raises(ConfigError, match=r"\(2 problem\(s\)\)") as err:
        hydra.utils.instantiate(_compose(["loss.discount=1.5", "loss.max_k_backprop=3"]).loss)(obs_dim=3, action_dim=2)
    assert "loss.discount=1.5: allowed: a number in [0, 1]" in str(err.value)
    with pytest.raises(InstantiationException, match=r"trainer.tau=2.0: allowed: a number in \(0, 1\]"):
        instantiate_trainer(_compose([*_tiny(tmp_path, tmp_path / "run", 3), "trainer.tau=2"]))
    for old in ("loss.gamma=0.99", "trainer.offline_steps=3"):
        with pytest.raises(ConfigCompositionException, match=old.split("=")[0].split(".")[1]):
            _compose([old])


BAD_NATIVE = [
    (["loss.discount=1.5"], r"loss.discount=1.5: allowed: a number in \[0, 1\]"),
    (["loss.discount=-1"], r"loss.discount=-1.0: allowed: a number in \[0, 1\]"),
    (["loss.actor_network.hidden_sizes=[0]"], r"loss.actor_network.hidden_sizes=\[0\]: allowed: a list, each"),
    (["loss.qvalue_network.hidden_sizes=[16,-1]"], r"loss.qvalue_network.hidden_sizes=\[16, -1\]"),
    (["dataset.batch_size=0"], r"dataset.batch_size=0: allowed: an integer >= 1"),
    (["dataset.batch_size=-5"], r"dataset.batch_size=-5: allowed: an integer >= 1"),
    (["trainer.tau=2"], r"trainer.tau=2.0: allowed: a number in \(0, 1\]"),
    (["+trainer.learning_rate=1"], r"trainer.learning_rate: unknown key \(allowed here: .*, trainer\.lr, "),
    (["+loss.gamma=0.9"], r"loss.gamma: unknown key \(allowed here: .*discount"),
    (["optimizer.lr=1e39"], r"optimizer.lr=1e\+39: allowed: a number in \(0, 1\]"),
    (["trainer.eval_num_steps=[1,3]"], r"trainer.eval_num_steps=\[1, 3\]: allowed: a power of two"),
    (["env.num_envs=0"], r"env.num_envs=0: allowed: an integer >= 1"),
    (["dataset.generate.enabled=false"], r"dataset.dataset_dir=.*does not exist; .*dataset.generate.enabled=true"),
    (["dataset.generate.num_workers=0"], r"dataset.generate.num_workers=0: allowed: an integer >= 1"),
    (["dataset.name=pointmaze-medium-navigate-singletask-task9-v0"], r"dataset.name=.*task9.*OGBench does not register"),
    (["trainer.total_frames=-5"], r"trainer.total_frames=-5: allowed: an integer >= 0"),
    (["trainer.offline_fraction=1.5"], r"trainer.offline_fraction=1.5: allowed: .*number in \[0, 1\]"),
    (["trainer.save_trainer_interval=0"], r"trainer.save_trainer_interval=0: allowed: an integer >= 1"),
    (["trainer.max_norm_growth=0.5"], r"trainer.max_norm_growth=0.5: allowed: "),
    (["trainer.lr=0.5", "optimizer.lr=1e-3"], r"trainer.lr=0.5 and optimizer.lr=0.001: two learning rates"),
    *(([f"{group}.name=pointmaze-medium-navigate-singletask-task1-v0"], rf"{group}.name=.*task1.*another task than "
       r"task_name='pointmaze-medium-navigate-singletask-task3-v0'") for group in ("dataset", "validation_dataset", "env")),
]


@pytest.mark.parametrize(("overrides", "match"), BAD_NATIVE, ids=[" ".join(o) for o, _ in BAD_NATIVE])
def test_native_config_is_checked_with_the_declared_rules(overrides, match, tmp_path):
    """The TorchRL-native config against the settings' one declaration, each key by its own name."""
    from torchrl_sorl.trainer.config_schema import ConfigError
    from torchrl_sorl.trainer.native_config import validate_native_config

    cfg = _compose([*_tiny(tmp_path / "data", tmp_path / "run", 3), *overrides])
    with pytest.raises(ConfigError, match=match):
        validate_native_config(cfg)
    validate_native_config(_compose(_tiny(tmp_path / "data", tmp_path / "run", 3)))  # the tiny config passes
    validate_native_config(_compose(_tiny_fql(tmp_path / "data", tmp_path / "run", 3), config_name="fql"))


def test_native_script_lists_every_problem_before_any_data_and_exits_2(tmp_path):
    data = tmp_path / "data"
    bad = ["loss.discount=1.5", "loss.actor_network.hidden_sizes=[0]", "dataset.batch_size=-5", "trainer.tau=2",
           "+trainer.learning_rate=1"]
    done = subprocess.run([sys.executable, str(SCRIPT), *_tiny(data, tmp_path / "run", 4), *bad],
                          capture_output=True, text=True, timeout=300, cwd=ROOT, env=SCRIPT_ENV)
    assert done.returncode == 2, done.stderr[-3000:]
    assert "Traceback" not in done.stderr and done.stderr.startswith("error: invalid TorchRL-native training config")
    for key in ("loss.discount=1.5", "loss.actor_network.hidden_sizes=[0]", "dataset.batch_size=-5",
                "validation_dataset.batch_size=-5", "trainer.tau=2.0", "trainer.learning_rate: unknown key"):
        assert key in done.stderr, key
    assert "(6 problem(s))" in done.stderr and not data.exists()


def _loss_params(checkpoint: Path) -> dict:
    return Checkpoint.read_component(checkpoint, "loss_module")


def _assert_same_loss_params(a: Path, b: Path) -> None:
    expected, found = _loss_params(a), _loss_params(b)
    assert expected.keys() == found.keys()
    for key in expected:
        assert torch.equal(torch.as_tensor(expected[key]), torch.as_tensor(found[key])), key


def _evaluated(checkpoints: Path, out: Path, **sweep: list[int]) -> list[dict]:
    """``examples/sorl/evaluate.py``'s run on this script's newest checkpoint (the networks rebuilt from its saved
    config, shapes checked, weights loaded strictly)."""
    from tests.trainer.configs import compose_cfg
    from torchrl_sorl.trainer.evaluate import evaluate_checkpoint

    grid = [f"sweep.{key}=[{','.join(map(str, values))}]" for key, values in sweep.items()]
    cfg = compose_cfg([f"checkpoint={checkpoints}", f"output_dir={out}", "num_envs=1", "sweep.num_episodes=1", *grid],
                      config_name="evaluate")
    rows, report = evaluate_checkpoint(cfg)
    assert report["csv"].is_file()
    return rows


def test_script_trains_and_its_run_resumes_exactly(tmp_path):
    """The ten-line script runs 4 updates and owns its run_dir (a second run there without resume= is refused);
    ``train_sorl.py resume=<run>/checkpoints``, from another folder, to 8 == 8 updates straight (bit-identical).

    The resume applies the command line's own overrides only, in the resumed run's folder: the task's settings the
    script puts before the command line (the default task's intervals) used to override the checkpoint's saved
    config (TorchRL's resume_config applies the command line), so a resume logged and recorded them as the user's
    changes, and its lock, log and .hydra went to the default task's run_dir."""
    data, resumed, straight, elsewhere = tmp_path / "data", tmp_path / "resumed", tmp_path / "straight", tmp_path / "cwd"
    done = subprocess.run([sys.executable, str(SCRIPT), *_tiny(data, resumed, 4)],
                          capture_output=True, text=True, timeout=600, cwd=ROOT, env=SCRIPT_ENV)
    assert done.returncode == 0, done.stderr[-3000:]
    assert (resumed / "logs/sorl/scalars/critic/loss.csv").is_file()
    assert (resumed / "logs/sorl/scalars/eval/M2/success_rate.csv").is_file()
    validation = (resumed / "logs/sorl/scalars/validation/critic/loss.csv").read_text().splitlines()
    assert [line.split(",")[0] for line in validation] == ["2", "4"]  # every validation_interval updates
    again = subprocess.run([sys.executable, str(SCRIPT), *_tiny(data, resumed, 4)],  # no resume=: refused, exit 2
                           capture_output=True, text=True, timeout=600, cwd=ROOT, env=SCRIPT_ENV)
    assert again.returncode == 2 and "holds 1 checkpoint(s) of another run" in again.stderr, again.stderr[-3000:]
    other_net = _compose([*_tiny(data, resumed, 8), f"resume={resumed / 'checkpoints'}"])
    shape = r"parameter_shapes.loss.actor_network_params.network.mlp.0.weight is \[16, 6\] in the checkpoint but \[8, 6\]"
    with pytest.raises(CheckpointMismatchError, match=shape):
        instantiate_trainer(other_net, overrides=["loss.actor_network.hidden_sizes=[8]"])
    instantiate_trainer(_compose(_tiny(data, straight, 8))).train()
    elsewhere.mkdir()
    subprocess.run([sys.executable, str(SCRIPT), f"resume={resumed / 'checkpoints'}", "trainer.gradient_steps=8"],
                   cwd=elsewhere, env=SCRIPT_ENV, check=True, capture_output=True, timeout=600)
    _assert_same_loss_params(straight / "checkpoints/checkpoint-000000000008",
                             resumed / "checkpoints/checkpoint-000000000008")
    record = Checkpoint.read_component(resumed / "checkpoints/checkpoint-000000000008", "resumes")
    assert record[-1]["changes"] == {"trainer.gradient_steps": [4, 8]}  # not the default task's log / validation
    assert (resumed / ".hydra").is_dir() and not (elsewhere / "outputs").exists()
    rows = _evaluated(resumed / "checkpoints", tmp_path / "eval", num_steps=[1, 2], num_samples=[1, 2])
    assert sorted((r["num_steps"], r["num_samples"]) for r in rows) == [(1, 1), (1, 2), (2, 1), (2, 2)]


# TorchRL 0.15's own FQLTrainer warns at construction (its base class names SACTrainer as experimental, its
# optimizer hook stage is deprecated) and when its replay buffer is checkpointed; SORLTrainer avoids all three.
TORCHRL_FQL_WARNINGS = ("ignore:SACTrainer is an experimental/prototype feature:UserWarning",
                        "ignore:The 'optimizer' hook stage will be replaced:FutureWarning",
                        "ignore:last_cursor is None:UserWarning")


def _torchrl_fql_warnings_ignored(test):
    for rule in TORCHRL_FQL_WARNINGS:
        test = pytest.mark.filterwarnings(rule)(test)
    return test


def _tiny_fql(data_dir: Path, run_dir: Path, offline_steps: int) -> list[str]:
    return [
        f"run_dir={run_dir}", f"dataset.dataset_dir={data_dir}", "dataset.generate.num_episodes=2",
        "dataset.generate.max_episode_steps=60", "dataset.generate.num_workers=1", "dataset.batch_size=32",
        "hidden_sizes=[16]", f"trainer.offline_steps={offline_steps}", "trainer.save_trainer_interval=4",
        "trainer.log_interval=2", "trainer.hooks.0.interval=4", "trainer.hooks.0.num_episodes=1",
        "env.max_episode_steps=20",
    ]


@_torchrl_fql_warnings_ignored
def test_fql_configs_are_torchrl_s_own_loss_and_trainer(tmp_path):
    cfg = _compose(_tiny_fql(tmp_path, tmp_path / "run", 3), config_name="fql")
    assert cfg.loss._target_ == "torchrl.trainers.algorithms.configs.objectives.make_fql_loss"
    assert cfg.trainer._target_ == "torchrl.trainers.algorithms.configs.trainers.make_fql_trainer"
    assert (cfg.obs_dim, cfg.action_dim) == (2, 2)  # ${ogbench_dim:...} reads the task's env
    trainer = instantiate_trainer(cfg)
    assert type(trainer.loss_module).__name__ == "FQLLoss" and trainer.loss_module.alpha == 10.0


@_torchrl_fql_warnings_ignored
def test_fql_script_trains_evaluates_and_its_run_resumes_exactly(tmp_path):
    """The same ten-line script with ``--config-name fql``: 4 updates, resumed to 8 == 8 straight (bit-identical)."""
    data, resumed, straight = tmp_path / "data", tmp_path / "resumed", tmp_path / "straight"
    done = subprocess.run([sys.executable, str(SCRIPT), "--config-name", "fql", *_tiny_fql(data, resumed, 4)],
                          capture_output=True, text=True, timeout=600, cwd=ROOT, env=SCRIPT_ENV)
    assert done.returncode == 0, done.stderr[-3000:]
    assert (resumed / "logs/fql/scalars/eval/M1/success_rate.csv").is_file()
    instantiate_trainer(_compose(_tiny_fql(data, straight, 8), config_name="fql")).train()
    cfg = _compose([*_tiny_fql(data, resumed, 8), f"resume={resumed / 'checkpoints'}"], config_name="fql")
    trainer = instantiate_trainer(cfg, overrides=["trainer.offline_steps=8"])
    assert trainer.completed_steps == 4
    trainer.train()
    _assert_same_loss_params(straight / "checkpoints/checkpoint-000000000008",
                             resumed / "checkpoints/checkpoint-000000000008")
    rows = _evaluated(resumed / "checkpoints", tmp_path / "eval", num_steps=[1], num_samples=[1, 2])
    assert sorted((r["num_steps"], r["num_samples"], r["alpha"]) for r in rows) == [(1, 1, 10.0), (1, 2, 10.0)]


def _resumed(data: Path, run: Path, overrides: list[str]):
    from torchrl_sorl.trainer.resume import instantiate_sorl_trainer

    cfg = _compose([*_tiny(data, run, 8), f"resume={run / 'checkpoints'}", *overrides])
    return instantiate_sorl_trainer(cfg, overrides=overrides)


def test_native_resume_applies_records_and_refuses_changed_settings(tmp_path, caplog):
    """As examples/sorl/train.py's resume: a new lr and discount are the config's, not the checkpoint's (TorchRL's
    restore alone brings the old ones back), each change is logged and recorded in later checkpoints; a changed
    seed or ladder, or a budget already passed, is refused by name."""
    from torchrl_sorl.trainer.resume import ResumeError, instantiate_sorl_trainer

    data, run = tmp_path / "data", tmp_path / "run"
    instantiate_trainer(_compose([*_tiny(data, run, 4), "trainer.save_trainer_interval=2"])).train()
    with pytest.raises(ResumeError, match=r"checkpoint-000000000002 is not the newest .*checkpoint-000000000004 are "
                                          r"newer.*Move the newer checkpoints out"):  # rotation would drop this run's
        instantiate_sorl_trainer(_compose([*_tiny(data, run, 8), f"resume={run / 'checkpoints/checkpoint-000000000002'}"]))
    for changed, key in ((["trainer.seed=3"], "trainer.seed: 0 in the checkpoint, 3 now"),
                         (["loss.denoise_timesteps=4"], "loss.denoise_timesteps: 8 in the checkpoint, 4 now"),
                         (["trainer.gradient_steps=2"], "trainer.gradient_steps=2: .* already at step 4")):
        with pytest.raises(ResumeError, match=key):
            _resumed(data, run, changed)
    with caplog.at_level("WARNING", logger="torchrl_sorl.trainer.resume"):
        trainer = _resumed(data, run, ["trainer.gradient_steps=8", "optimizer.lr=0.5", "loss.discount=0.5",
                                       "optimizer.eps=0.001"])
    optimizers = trainer.updater.state_dict()
    assert trainer.completed_steps == 4 and {g["lr"] for o in optimizers.values() for g in o["param_groups"]} == {0.5}
    assert {g["eps"] for o in optimizers.values() for g in o["param_groups"]} == {0.001}  # applied, as recorded
    assert trainer.loss_module.value_estimator.gamma.item() == 0.5
    assert "optimizer.lr changed from 0.001 to 0.5: the optimisers' learning rate is set" in caplog.text
    trainer.train()
    record = Checkpoint.read_component(run / "checkpoints/checkpoint-000000000008", "resumes")
    assert record == [{"step": 4, "checkpoint": "checkpoint-000000000004", "changes": {
        "loss.discount": [0.99, 0.5], "optimizer.eps": [1e-08, 0.001], "optimizer.lr": [0.001, 0.5],
        "trainer.gradient_steps": [4, 8]}}]


def test_resume_on_another_dataset_is_refused(tmp_path):
    cfg = _compose(_tiny(tmp_path / "data", tmp_path / "run", 4))
    instantiate_trainer(cfg).train()
    other = _compose([*_tiny(tmp_path / "data", tmp_path / "run", 6), "dataset.generate.num_episodes=3",
                      f"resume={tmp_path / 'run' / 'checkpoints'}"])
    with pytest.raises(CheckpointError, match="another dataset"):
        instantiate_trainer(other, overrides=["dataset.generate.num_episodes=3"])


@pytest.mark.parametrize("offline_fraction", [0.5, None])
def test_online_finetuning_acts_in_pointmaze_and_logs_success(tmp_path, offline_fraction):
    """Offline updates, then 40 online frames from a real ``Collector`` in the real simulator, one update each."""
    fraction = "null" if offline_fraction is None else offline_fraction
    cfg = _compose([*_tiny(tmp_path / "data", tmp_path / "run", 6), "trainer.total_frames=40",
                    f"trainer.offline_fraction={fraction}"])
    trainer = instantiate_trainer(cfg)
    before = copy.deepcopy(trainer.loss_module.actor_network.state_dict())
    seen, save = [], trainer.save_trainer
    trainer.save_trainer = lambda force_save=False: (save(force_save=force_save),
                                                      seen.append((trainer.completed_steps, trainer._saved_step)))
    trainer.train()
    assert trainer.completed_steps == 6 + 40 and trainer.collected_frames == 40
    # an online phase's periodic save is the divergence check's new baseline (it stayed at the offline end)
    assert any(6 < step == saved for step, saved in seen[:-1])
    online = trainer._modules["online_episodes"]
    assert online.episodes == 2 and set(online.last) >= {"online/success_rate", "online/return_mean"}
    success_log = tmp_path / "run/logs/sorl/scalars/online/success_rate.csv"
    assert [line.split(",")[0] for line in success_log.read_text().splitlines()] == ["20", "40"]
    stored = trainer.replay_buffer.online_buffer if offline_fraction else trainer.replay_buffer
    assert len(stored) == 40 + (0 if offline_fraction else 118)
    after = trainer.loss_module.actor_network.state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in before)


def test_non_finite_loss_stops_before_a_checkpoint_is_written(tmp_path):
    from torchrl.checkpoint import CheckpointRotation

    from torchrl_sorl.algorithms import SORLEvaluationHook
    from torchrl_sorl.checkpoint import NonFiniteLossError
    from torchrl_sorl.envs import make_ogbench_env

    data = _transitions()
    data["next", "reward"][:] = float("nan")
    trainer = SORLTrainer(loss_module=_loss(), replay_buffer=buffer_from_tensordict(data, batch_size=64),
                          offline_steps=3, save_trainer_interval=1, checkpoint=Checkpoint(),
                          checkpoint_rotation=CheckpointRotation(tmp_path / "ckpt", keep_last=3))
    hook = SORLEvaluationHook(make_ogbench_env("pointmaze-medium-navigate-singletask-task3-v0"), num_episodes=1)
    hook.register(trainer)
    with pytest.raises(NonFiniteLossError, match=r"non-finite batch at step 1: key \('next', 'reward'\) row 0 holds nan"):
        trainer.train()
    assert not list((tmp_path / "ckpt").glob("checkpoint-*")) and hook.last == {}


def test_both_doors_build_the_embedded_default_s_loss_with_the_same_code(tmp_path):
    """examples/sorl/train.py's loss and loss=sorl's (the TorchRL-native config) for the embedded default: the same
    builder, so the same actor M (max_k_backprop, not a fixed 8), the environment's action bounds, the same settings
    and, for the same seed, the same initial weights."""
    from tests.trainer.configs import compose_cfg
    from torchrl_sorl.envs import make_ogbench_env
    from torchrl_sorl.methods import SORL

    main = compose_cfg(["output_dir=/x", "loss.max_k_backprop=4"])
    native = _compose(["loss.max_k_backprop=4"])
    env = make_ogbench_env(main["task"]["name"])
    obs_dim = env.observation_spec_unbatched["observation"].shape[-1]
    spec = env.action_spec_unbatched
    torch.manual_seed(0)
    ours = SORL.build_loss(obs_dim, spec, main["network"], main["loss"])
    torch.manual_seed(0)
    theirs = hydra.utils.instantiate(native.loss)(obs_dim=obs_dim, action_dim=spec.shape[-1], action_spec=spec)
    env.close()
    assert ours.actor_network.num_steps == theirs.actor_network.num_steps == 4
    assert theirs.shortcut_actor.spec == ours.shortcut_actor.spec
    assert (theirs.q_loss_coef, theirs.max_k_backprop, theirs.value_estimator.gamma) == (
        ours.q_loss_coef, ours.max_k_backprop, ours.value_estimator.gamma)
    mine, other = ours.state_dict(), theirs.state_dict()
    assert mine.keys() == other.keys() and all(torch.equal(mine[k], other[k]) for k in mine)


def test_the_native_script_names_a_missing_resume_folder_as_a_config_error(tmp_path):
    """A config error is the script's one ``error:`` line and exit 2 (it was a FileNotFoundError traceback)."""
    import importlib.util

    from torchrl_sorl.trainer.config_schema import ConfigError

    spec = importlib.util.spec_from_file_location("train_sorl", SCRIPT)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    with pytest.raises(ConfigError, match=r"resume=.*nowhere.*No checkpoint was found"):
        script._resumed_rotation(str(tmp_path / "nowhere" / "checkpoints"))


def test_the_run_folder_is_not_a_setting_change_on_resume():
    """TorchRL saves the native config unresolved (run_dir: outputs/.../${task_name}/...); the resumed run's
    literal run_dir is where it runs, not a change to record (it was logged and recorded as one)."""
    from torchrl_sorl.trainer.resume import config_changes

    saved = {"run_dir": "outputs/torchrl_native/${task_name}/seed${trainer.seed}", "trainer": {"tau": 0.005}}
    assert config_changes(saved, {"run_dir": "/runs/x", "trainer": {"tau": 0.01}}) == {"trainer.tau": (0.005, 0.01)}
