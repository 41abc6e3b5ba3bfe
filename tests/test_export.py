"""Exported policies (torchrl_sorl.export): each format gives the eager actor's actions for the same noise, bad
inputs and foreign artifacts are refused, and a trained checkpoint exports and evaluates like the checkpoint."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from torchrl_sorl import BestOfNActor, ShortcutActor, ShortcutNet, make_sorl_critic
from torchrl_sorl.checkpoint import CheckpointError, CheckpointMismatchError
from torchrl_sorl.export import ExportablePolicy, export_policy, load_exported

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
OBS, ACT = 5, 2
#: torch's own exporters (torch.onnx's decompositions, inductor's packaging) still build pytree LeafSpecs
TORCH_PYTREE = "ignore:`isinstance\\(treespec, LeafSpec\\)` is deprecated:FutureWarning"
CASES = {"M1": (1, 1), "M4": (4, 1), "M2xN4": (2, 4)}


@pytest.fixture(scope="module")
def policies() -> dict[str, ShortcutActor | BestOfNActor]:
    torch.manual_seed(0)
    spec = Bounded(torch.tensor([-2.0, 0.0]), torch.tensor([1.0, 3.0]), shape=(ACT,))  # not [-1, 1]: the mapping counts
    actor = ShortcutActor(ShortcutNet(OBS, ACT, hidden_sizes=(16, 16)), spec=spec)
    best = BestOfNActor(actor, make_sorl_critic(OBS, ACT, hidden_sizes=(16, 16)), num_samples=4, num_steps=2)
    return {"M1": actor, "M4": actor, "M2xN4": best}


def eager_and_noise(policy, num_steps: int, num_samples: int, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The eager TorchRL actor's action for ``obs`` under seed 3, and the noise it drew (the same seed, its layout)."""
    torch.manual_seed(3)
    with torch.no_grad(), policy.actor.steps(num_steps) if num_samples > 1 else policy.steps(num_steps):
        action = policy(TensorDict(observation=obs, batch_size=[obs.shape[0]]))["action"]
    torch.manual_seed(3)
    noise = torch.randn((num_samples, obs.shape[0], ACT) if num_samples > 1 else (obs.shape[0], ACT))
    return action, noise


def suffix(fmt: str) -> str:
    return ".onnx" if fmt == "onnx" else ".pt2"


@pytest.fixture(scope="module")
def exported(policies, tmp_path_factory) -> dict[tuple[str, str], Path]:
    out = tmp_path_factory.mktemp("exported")
    with warnings_ignored():
        return {(fmt, case): _export(policies[case], out / f"{case}{suffix(fmt)}", case, fmt)
                for fmt in ("program", "onnx") for case in CASES}


def _export(policy, path: Path, case: str, fmt: str, **kwargs) -> Path:
    num_steps, num_samples = CASES[case]
    export_policy(policy, path, num_steps=num_steps, num_samples=num_samples, format=fmt, **kwargs)
    return path


@contextlib.contextmanager
def warnings_ignored():
    """Module-scoped fixtures run outside the tests' filterwarnings marks: the same one third-party warning."""
    import warnings

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"`isinstance\(treespec, LeafSpec\)` is deprecated",
                                category=FutureWarning)
        yield


@pytest.mark.parametrize("fmt", ["program", "onnx"])
@pytest.mark.parametrize("case", list(CASES))
def test_each_format_gives_the_eager_actors_actions(policies, exported, fmt, case):
    num_steps, num_samples = CASES[case]
    policy = load_exported(exported[(fmt, case)])
    meta = policy.metadata
    assert (meta["num_steps"], meta["num_samples"], meta["format"]) == (num_steps, num_samples, fmt)
    assert (meta["observation_dim"], meta["action_dim"], meta["observation_key"]) == (OBS, ACT, "observation")
    assert (meta["action_low"], meta["action_high"]) == ([-2.0, 0.0], [1.0, 3.0])
    assert meta["torch_version"] == torch.__version__ and meta["q_agg"] == ("mean" if num_samples > 1 else None)
    assert meta["verifier"] == ("argmax" if num_samples > 1 else None)
    if fmt == "onnx":  # the dynamic batch dimension is named as such in the file, for onnxruntime's users
        import onnx

        graph = onnx.load(str(exported[(fmt, case)])).graph
        dims = {v.name: [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]
                for v in (*graph.input, *graph.output)}
        assert dims["observation"] == ["batch", OBS] and dims["action"] == ["batch", ACT]
    for batch in (1, 7):  # the batch is dynamic: traced at 2
        obs = torch.randn(batch, OBS)
        want, noise = eager_and_noise(policies[case], num_steps, num_samples, obs)
        torch.testing.assert_close(policy(obs, noise), want, atol=1e-5, rtol=0)
        np.testing.assert_allclose(policy(obs.numpy(), noise.numpy()), want.numpy(), atol=1e-5, rtol=0)
    td = TensorDict(observation=torch.randn(3, OBS), batch_size=[3])  # as a TorchRL policy: the actor's own draws
    want, _ = eager_and_noise(policies[case], num_steps, num_samples, td["observation"])
    torch.manual_seed(3)
    torch.testing.assert_close(policy.as_actor()(td)["action"], want, atol=1e-5, rtol=0)


@pytest.mark.filterwarnings(TORCH_PYTREE)
@pytest.mark.parametrize("verifier", ["lcb:0.5", "margin:0.05", "consensus:0.05", "improve:1"])
def test_every_ranking_rule_exports_and_ranks_as_the_eager_actor(policies, tmp_path, verifier):
    best = policies["M2xN4"]
    ranked = BestOfNActor(best.actor, best.qvalue_network, num_samples=4, num_steps=2, verifier=verifier)
    obs = torch.randn(7, OBS)
    want, noise = eager_and_noise(ranked, 2, 4, obs)
    for fmt in ("program", "onnx"):
        policy = load_exported(_export(ranked, tmp_path / f"ranked{suffix(fmt)}", "M2xN4", fmt))
        assert policy.metadata["verifier"] == verifier
        torch.testing.assert_close(policy(obs, noise), want, atol=1e-5, rtol=0)


@pytest.mark.filterwarnings(TORCH_PYTREE)
def test_an_aotinductor_package_gives_the_eager_best_of_n_action(policies, tmp_path):
    """One AOTInductor compile (about 15 s on the 2-core CPU): best-of-N, whose graph holds the M-step sampler too;
    the package also reloads in a fresh process without the trainer."""
    path = _export(policies["M2xN4"], tmp_path / "best.pt2", "M2xN4", "pt2", threads=1)
    package = torch._inductor.aoti_load_package(str(path))  # loads without this package's loader too
    assert json.loads(package.get_metadata()["torchrl_sorl"])["num_samples"] == 4
    policy = load_exported(path)
    for batch in (1, 7):
        obs = torch.randn(batch, OBS)
        want, noise = eager_and_noise(policies["M2xN4"], 2, 4, obs)
        torch.testing.assert_close(policy(obs, noise), want, atol=1e-5, rtol=0)
        torch.testing.assert_close(package(obs, noise), want, atol=1e-5, rtol=0)
    (fresh,) = _fresh_process_actions([path], obs, noise)  # the package reloads without the trainer too
    torch.testing.assert_close(fresh, want, atol=1e-5, rtol=0)
    wide = torch.randn(7, OBS + 3)  # views: a column slice, an expanded row, a transposed noise tensor
    transposed = noise.transpose(0, 1).contiguous().transpose(0, 1)  # the same values in another memory layout
    for view, noise_view in ((wide[:, :OBS], noise), (obs[:1].expand(7, OBS), noise), (obs, transposed)):
        torch.testing.assert_close(policy(view, noise_view), policy(view.contiguous(), noise_view.contiguous()),
                                   atol=0, rtol=0)  # the package read a view's memory as contiguous: wrong actions
    want, drawn = eager_and_noise(policies["M2xN4"], 2, 4, wide[:, :OBS].contiguous())
    torch.testing.assert_close(policy(wide[:, :OBS], drawn), want, atol=1e-5, rtol=0)
    data = path.read_bytes()
    for fraction in (0.1, 0.5, 0.9):  # a truncated package (a copy cut short) is refused, naming the file
        truncated = tmp_path / f"truncated-{fraction}.pt2"
        truncated.write_bytes(data[: int(len(data) * fraction)])
        _assert_refused_as_damaged(truncated)


@pytest.mark.filterwarnings(TORCH_PYTREE)
@pytest.mark.parametrize("fmt", ["program", "onnx"])
def test_without_a_noise_input_the_artifact_draws_its_own(policies, tmp_path, fmt):
    path = _export(policies["M2xN4"], tmp_path / f"drawn{suffix(fmt)}", "M2xN4", fmt, noise_input=False)
    policy = load_exported(path)
    obs = torch.randn(4, OBS)
    first, second = policy(obs), policy(obs)
    assert first.shape == (4, ACT) and not torch.equal(first, second)
    assert (first >= torch.tensor([-2.0, 0.0])).all() and (first <= torch.tensor([1.0, 3.0])).all()
    with pytest.raises(ValueError, match="draws its noise inside"):
        policy(obs, torch.zeros(4, 4, ACT))


@pytest.mark.parametrize("fmt", ["program", "onnx"])
def test_bad_inputs_are_refused_with_the_problem_named(exported, fmt):
    policy = load_exported(exported[(fmt, "M2xN4")])
    obs = torch.zeros(3, OBS)
    bad = {
        r"observation 'observation' has last dimension 6 \(shape \(3, 6\)\), expected 5": torch.zeros(3, OBS + 1),
        r"dtype torch.float64; the policy was exported for torch.float32": torch.zeros(3, OBS, dtype=torch.float64),
        r"shape \(5,\) \(rank 1\); the exported policy takes \[batch, 5\]": torch.zeros(OBS),
        r"shape \(2, 3, 5\) \(rank 3\)": torch.zeros(2, 3, OBS),
        r"holds 1 NaN/inf value\(s\)": torch.tensor([[0.0, 1.0, float("nan"), 0.0, 0.0]]),
        r"must be a torch.Tensor or a NumPy array, got list": [[0.0] * OBS],
        r"an empty batch": torch.zeros(0, OBS),
    }
    for message, observation in bad.items():
        with pytest.raises((TypeError, ValueError), match=message):
            policy(observation)
    with pytest.raises(ValueError, match=r"noise has shape \(3, 2\), expected \(4, 3, 2\) \(\[N, batch, A\]"):
        policy(obs, torch.zeros(3, ACT))
    assert policy(obs).shape == (3, ACT)  # noise drawn by the loader when not given
    assert load_exported(exported[(fmt, "M2xN4")], check_observations=False)(torch.full((1, OBS), float("nan"))).isnan().any()


@pytest.mark.parametrize("fmt", ["program", "onnx"])
def test_non_finite_noise_is_refused_like_a_non_finite_observation(exported, fmt):
    """NaN or inf noise would make the action NaN (or the bound) without a word: refused as an observation is."""
    policy = load_exported(exported[(fmt, "M2xN4")])
    obs = torch.zeros(3, OBS)
    for bad in (float("nan"), float("inf"), -float("inf")):
        noise = torch.zeros(4, 3, ACT)
        noise[1, 2, 0] = bad
        for given in (noise, noise.numpy()):
            with pytest.raises(ValueError, match=r"noise holds 1 NaN/inf value\(s\) of 24: the policy would return"):
                policy(obs, given)
    assert load_exported(exported[(fmt, "M2xN4")], check_observations=False)(obs, noise).shape == (3, ACT)


def test_artifacts_for_another_task_or_width_and_foreign_files_are_refused(policies, exported, tmp_path):
    path = exported[("program", "M1")]
    with pytest.raises(CheckpointMismatchError, match=r"records no task \(exported without one\), expected 'cube"):
        load_exported(path, task="cube-single-play-singletask-task2-v0")
    with pytest.raises(CheckpointMismatchError, match="takes observations of width 5, expected 28"):
        load_exported(path, observation_dim=28)
    with warnings_ignored():
        tagged = export_policy(policies["M1"], tmp_path / "tagged.pt2", num_steps=1, format="program",
                               source={"task": "pointmaze-medium-navigate-singletask-task1-v0"})
    assert tagged["task"] == load_exported(tmp_path / "tagged.pt2", task=tagged["task"]).metadata["task"]
    with pytest.raises(CheckpointMismatchError, match=r"exported for task 'pointmaze-medium.*', expected 'cube-single"):
        load_exported(tmp_path / "tagged.pt2", task="cube-single-play-singletask-task2-v0")
    (tmp_path / "noise.bin").write_bytes(b"\x00not a model")
    with zipfile.ZipFile(tmp_path / "other.pt2", "w") as archive:
        archive.writestr("other/data.txt", "hello")
    for name, message in (("noise.bin", "is damaged or not an exported policy"),
                          ("other.pt2", "neither an AOTInductor package"),
                          ("missing.pt2", "not a file")):
        with pytest.raises(CheckpointError, match=message):
            load_exported(tmp_path / name)
    with pytest.raises(ValueError, match="best-of-N needs a BestOfNActor"):
        ExportablePolicy(policies["M1"], num_steps=1, num_samples=4)
    with pytest.raises(ValueError, match="must end in .pt2"):
        export_policy(policies["M1"], tmp_path / "policy.so", num_steps=1, format="pt2")
    with pytest.raises(ValueError, match="power of two"):
        export_policy(policies["M1"], tmp_path / "policy.pt2", num_steps=3, format="program")
    with pytest.raises(ValueError, match="threads=1: allowed only with format='pt2'"):
        export_policy(policies["M1"], tmp_path / "policy.pt2", num_steps=1, format="program", threads=1)


def _assert_refused_as_damaged(path: Path) -> None:
    with pytest.raises(CheckpointError, match="damaged or not an exported policy") as refused:
        load_exported(path)
    assert str(path) in str(refused.value)


def test_damaged_or_foreign_files_are_refused_naming_the_file(exported, tmp_path):
    """Truncated artifacts of each format, random bytes under each suffix, and zip archives that only look like
    one: one error type and one wording, never a loader's own exception."""
    random = np.random.default_rng(0).bytes(4096)
    files = {"random.onnx": random, "random.pt2": random, "protobuf-like.onnx": b"\x08" + random,
             "zip-like.pt2": b"PK\x03\x04" + random}
    for fmt in ("program", "onnx"):
        data = exported[(fmt, "M1")].read_bytes()
        for fraction in (0.1, 0.5, 0.9):
            files[f"truncated-{fraction}-{fmt}{suffix(fmt)}"] = data[: int(len(data) * fraction)]
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    for name, member in (("no-library.pt2", "model/data/aotinductor/model/model.so"),
                         ("no-program.pt2", "model/extra/torchrl_sorl.json")):
        with zipfile.ZipFile(tmp_path / name, "w") as archive:
            archive.writestr(member, random)
        files[name] = b""
    for name in files:
        _assert_refused_as_damaged(tmp_path / name)


@pytest.mark.filterwarnings(TORCH_PYTREE)
def test_an_m_past_the_trained_ladder_is_said_once_at_export_and_at_load(policies, tmp_path, caplog, monkeypatch):
    """SORL trains M in {1, 2, ..., max_k_backprop}; a file at a larger M acts by extrapolation: said, not refused."""
    import torchrl_sorl.compiling

    def said() -> list[str]:
        return [r.getMessage() for r in caplog.records if "past the trained ladder" in r.getMessage()]

    monkeypatch.setattr(torchrl_sorl.compiling, "_SAID", set())
    trained = {"loss_settings": {"max_k_backprop": 2, "q_loss_coef": 100.0}}
    with caplog.at_level("WARNING", logger="torchrl_sorl.export"):
        export_policy(policies["M4"], tmp_path / "within.pt2", num_steps=2, format="program", source=trained)
        export_policy(policies["M4"], tmp_path / "untagged.pt2", num_steps=4, format="program")
        load_exported(tmp_path / "within.pt2")
        assert said() == []
        export_policy(policies["M4"], tmp_path / "past.pt2", num_steps=4, format="program", source=trained)
        (message,) = said()  # once: not again when export_policy reads the written file back
        assert "M=4" in message and "max_k_backprop=2" in message and "past.pt2" in message
        load_exported(tmp_path / "past.pt2")
        assert len(said()) == 1
        monkeypatch.setattr(torchrl_sorl.compiling, "_SAID", set())  # a fresh process that evaluates the file
        policy = load_exported(tmp_path / "past.pt2")
        assert len(said()) == 2 and "max_k_backprop=2" in said()[1]
        policy(torch.zeros(2, OBS))
        assert len(said()) == 2


def _fresh_process_actions(paths: list[Path], obs: torch.Tensor, noise: torch.Tensor) -> list[torch.Tensor]:
    """Each artifact's actions, loaded and run in a new interpreter that must not import the trainer or Hydra."""
    script = (
        "import json, sys, torch\n"
        "from torchrl_sorl.export import load_exported\n"
        "obs, noise = torch.tensor(json.loads(sys.argv[1])), torch.tensor(json.loads(sys.argv[2]))\n"
        "print(json.dumps([load_exported(p)(obs, noise).tolist() for p in sys.argv[3:]]))\n"
        "assert not [m for m in sys.modules if m.startswith(('torchrl_sorl.trainer', 'hydra'))], 'trainer imported'\n"
    )
    run = subprocess.run([sys.executable, "-c", script, json.dumps(obs.tolist()), json.dumps(noise.tolist()),
                          *map(str, paths)], capture_output=True, text=True, timeout=300, env=ENV)
    assert run.returncode == 0, run.stderr[-3000:]
    return [torch.tensor(got) for got in json.loads(run.stdout.splitlines()[-1])]


def test_a_fresh_process_runs_the_artifacts_without_the_trainer(policies, exported):
    obs = torch.randn(2, OBS)
    want, noise = eager_and_noise(policies["M2xN4"], 2, 4, obs)
    for got in _fresh_process_actions([exported[(fmt, "M2xN4")] for fmt in ("program", "onnx")], obs, noise):
        torch.testing.assert_close(got, want, atol=1e-5, rtol=0)


def _tiny_train_overrides(data_dir: Path, out_dir: Path) -> list[str]:
    """8 updates on 2 generated pointmaze episodes with 16-unit networks; no evaluation (the test evaluates)."""
    return [f"output_dir={out_dir}", f"task.dataset_dir={data_dir}", "task.generate.num_episodes=2",
            "task.generate.max_episode_steps=60", "task.generate.num_workers=1", "network.actor_hidden=[16]",
            "network.critic_hidden=[16]", "optim.gradient_steps=8", "optim.batch_size=32", "eval.interval=0",
            "eval.final=false", "eval.sweep.enabled=false", "eval.num_envs=1", "checkpoint.interval=0",
            "logger.log_interval=4", "logger.progress=false"]


def _compose(overrides: list[str], config_name: str = "config") -> dict:
    """``conf/<config_name>.yaml`` composed as the scripts compose it. TorchRL's ConfigStore groups, which another
    test may have registered in this process, are hidden: ``conf/`` names its own groups alike, and a plain key
    such as ``checkpoint=`` would be read as the choice of TorchRL's ``checkpoint`` group."""
    from hydra import compose, initialize_config_dir
    from hydra.core.config_store import ConfigStore
    from omegaconf import OmegaConf

    from torchrl_sorl.trainer.config_schema import CONF_DIR  # (stores the defaults conf/ lists)

    repo = ConfigStore.instance().repo
    names = {p.name for p in CONF_DIR.iterdir() if p.is_dir() and p.name != "hydra"}
    names |= {o.split("=", 1)[0] for o in overrides if "=" in o and "." not in o.split("=", 1)[0]}  # checkpoint=
    hidden = {name: repo.pop(name) for name in names if name in repo}
    try:
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            return OmegaConf.to_container(compose(config_name=config_name, overrides=overrides), resolve=True)
    finally:
        repo.update(hidden)


@pytest.mark.filterwarnings(TORCH_PYTREE)
def test_a_trained_checkpoint_exports_and_evaluates_as_the_checkpoint(tmp_path):
    from torchrl_sorl.trainer.evaluate import evaluate_checkpoint
    from torchrl_sorl.trainer.export import export_checkpoint
    from torchrl_sorl.trainer.loop import train

    run = tmp_path / "run"
    train(_compose(_tiny_train_overrides(tmp_path / "data", run)))
    out = tmp_path / "policy.pt2"
    export_checkpoint(_compose([f"checkpoint={run / 'checkpoints'}", "num_steps=2", "num_samples=2", "format=program",
                                f"output={out}"], "export"))  # what examples/sorl/export.py runs
    meta = load_exported(out, task="pointmaze-medium-navigate-singletask-task3-v0").metadata
    assert meta["checkpoint"].endswith("checkpoint-000000000008") and len(meta["checkpoint_digest"]) == 64
    assert (meta["num_steps"], meta["num_samples"], meta["method"]) == (2, 2, "sorl")

    def evaluate(checkpoint: Path, name: str) -> list[dict]:
        cfg = {"checkpoint": str(checkpoint), "seed": 0, "device": "cpu", "output_dir": str(tmp_path / name),
               "num_envs": 1, "sweep": {"enabled": True, "num_steps": [2], "num_samples": [2], "num_episodes": 1,
                                        "verifier": "argmax"}}
        rows, report = evaluate_checkpoint(cfg)
        assert report["markdown"].is_file()
        return rows

    (from_artifact,), (from_checkpoint,) = evaluate(out, "artifact"), evaluate(run / "checkpoints", "checkpoint")
    for key in ("num_steps", "num_samples", "success_rate", "episode_length_mean", "max_k_backprop", "q_loss_coef"):
        assert from_artifact[key] == from_checkpoint[key], key
    assert from_artifact["return_mean"] == pytest.approx(from_checkpoint["return_mean"], rel=1e-6)

    # the tiny policy fails every episode, so the rows above agree trivially: the actions of one
    # seeded 50-step rollout, checkpoint's acting policy against the file's, say more
    from torchrl_sorl.acting import acting_policy
    from torchrl_sorl.checkpoint import read_checkpoint, resolve_checkpoint
    from torchrl_sorl.envs import make_ogbench_env
    from torchrl_sorl.trainer.evaluate import load_trained_loss

    path = resolve_checkpoint(run / "checkpoints")
    env = make_ogbench_env(meta["task"], seed=0)
    loss = load_trained_loss(path, read_checkpoint(path, ["config", "loss_module"]), env)
    rollouts, numpy_state = [], np.random.get_state()  # noqa: NPY002
    with acting_policy(loss, 2, 2) as checkpoint_policy, torch.random.fork_rng():
        for policy in (checkpoint_policy, load_exported(out).as_actor()):
            env.set_seed(0)
            torch.manual_seed(0)
            np.random.seed(0)  # noqa: NPY002  (OGBench's maze start noise reads numpy's global generator)
            with torch.no_grad():
                rollouts.append(env.rollout(50, policy)["action"])
    np.random.set_state(numpy_state)  # noqa: NPY002
    env.close()
    torch.testing.assert_close(rollouts[1], rollouts[0], atol=1e-5, rtol=0)

    from torchrl_sorl.trainer.config_schema import ConfigError, validate_export_config

    cfg = {"checkpoint": str(run / "checkpoints"), "num_steps": 3, "num_samples": 1, "format": "pt2",
           "output": str(tmp_path / "x.onnx"), "noise_input": True, "threads": None}
    with pytest.raises(ConfigError, match="num_steps=3: allowed: a power of two"):
        validate_export_config(cfg)
    with pytest.raises(ConfigError, match=r"format=pt2 \(an AOTInductor package\) needs a name ending in .pt2"):
        validate_export_config({**cfg, "num_steps": 1})

    _budget_path_exports_the_best_cell_within_the_budget(run, tmp_path, meta["loss_settings"])

    fql = tmp_path / "fql"  # FQL's checkpoints are refused (export covers SORL's shortcut policies)
    train(_compose(["loss=fql", *_tiny_train_overrides(tmp_path / "data", fql), "eval.num_steps=[1]",
                    "eval.sweep.num_steps=[1]"]))
    with pytest.raises(ConfigError, match="an FQL checkpoint; export covers SORL's shortcut-model policies only"):
        export_checkpoint({**cfg, "checkpoint": str(fql / "checkpoints"), "num_steps": 1, "format": "program"})


def test_the_deploy_page_s_example_runs(tmp_path, monkeypatch, capsys):
    """docs/export.md's runnable example, as written (in a scratch directory)."""
    page = (ROOT / "docs/export.md").read_text()
    block = page.split("A runnable example", 1)[1].split("```python\n", 1)[1].split("```", 1)[0]
    monkeypatch.chdir(tmp_path)
    exec(compile(block, "docs/export.md", "exec"), {})
    assert capsys.readouterr().out.split()[:2] == ["4", "8"] and (tmp_path / "policy.pt2").is_file()


def _budget_path_exports_the_best_cell_within_the_budget(run: Path, tmp_path: Path, settings: dict) -> None:
    """``examples/sorl/export.py budget_ms=<ms> report=<scaling.csv>``: the report's best fixed cell within the
    budget is exported (an adaptive rule is never chosen: a file is fixed at one M); an impossible budget is refused
    with the fastest cell's latency, and so is a report of other loss settings or an adaptive num_steps."""
    from torchrl_sorl.scaling import write_scaling_report
    from torchrl_sorl.trainer.config_schema import ConfigError
    from torchrl_sorl.trainer.export import export_checkpoint

    rows = [{**settings, "num_steps": m, "num_samples": n, "success_rate": s, "latency_ms_per_state": t,
             "latency_ms_per_call": t}
            for m, n, s, t in [(1, 1, 0.1, 0.2), (2, 1, 0.5, 0.4), (2, 2, 0.7, 0.9), (4, 1, 0.8, 1.5),
                               ("adaptive:agree:0.05", 1, 0.9, 0.5)]]
    report = write_scaling_report(rows, tmp_path / "report")["csv"]
    out = tmp_path / "budget.pt2"

    def export(*overrides: str) -> dict:
        return export_checkpoint(_compose([f"checkpoint={run / 'checkpoints'}", "format=program", f"output={out}",
                                           f"report={report}", *overrides], "export"))[1]

    meta = export("budget_ms=1.0")
    assert (meta["num_steps"], meta["num_samples"]) == (2, 2)
    assert meta["chosen_cell"] == {"budget_ms": 1.0, "report": str(report), "latency_key": "latency_ms_per_call",
                                   "num_steps": 2, "num_samples": 2, "success_rate": 0.7, "latency_ms": 0.9}
    assert load_exported(out).num_steps == 2
    with pytest.raises(ConfigError, match=r"budget_ms=0.1 is below every cell's latency_ms_per_call: the fastest is "
                                          r"M=1, N=1 at 0.2 ms"):
        export("budget_ms=0.1")
    with pytest.raises(ConfigError, match=r"budget_ms=None, report=.*allowed: both"):
        export()
    other = write_scaling_report([{**r, "max_k_backprop": 64} for r in rows], tmp_path / "other")["csv"]
    with pytest.raises(ConfigError, match=r"its rows record max_k_backprop=\[64\]"):
        export("budget_ms=1.0", f"report={other}")
    ranked = write_scaling_report([{**r, "verifier": "lcb:1"} for r in rows], tmp_path / "ranked")["csv"]
    with pytest.raises(ConfigError, match=r"its rows record verifier=\['lcb:1'\] \(the exported policy's: 'argmax'\)"):
        export("budget_ms=1.0", f"report={ranked}")  # best-of-2 measured with another ranking rule
    assert export("budget_ms=0.5", f"report={ranked}")["num_samples"] == 1  # at N = 1 no rule ranks
    elsewhere = write_scaling_report([{"task": "cube-single-play-singletask-task2-v0", **r} for r in rows],
                                     tmp_path / "elsewhere")["csv"]
    with pytest.raises(ConfigError, match=r"its rows record task=\['cube-single-play-singletask-task2-v0'\]"):
        export("budget_ms=1.0", f"report={elsewhere}")  # measured on another task
    with pytest.raises(ConfigError, match=r"num_steps='adaptive:agree:0.05': an adaptive-steps policy .* Export a "
                                          r"fixed M \(num_steps=M\) or best-of-N"):
        export_checkpoint(_compose([f"checkpoint={run / 'checkpoints'}", "num_steps=adaptive:agree:0.05",
                                    f"output={out}"], "export"))


def test_an_adaptive_policy_is_refused_with_the_alternative_named(policies, tmp_path):
    from torchrl_sorl.export import ADAPTIVE_NOT_EXPORTED
    from torchrl_sorl.modules.adaptive import AdaptiveActor

    adaptive = AdaptiveActor(policies["M1"], "adaptive:agree:0.05", max_steps=4)
    with pytest.raises(TypeError, match="Export a fixed M") as error:
        export_policy(adaptive, tmp_path / "a.pt2", num_steps=4)
    assert str(error.value) == ADAPTIVE_NOT_EXPORTED
    assert not (tmp_path / "a.pt2").exists()


def test_an_exported_best_of_n_under_zero_noise_says_its_candidates_are_one_action(exported, caplog):
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_sorl import compiling

    compiling._SAID.discard("best-of-N under zero noise")
    actor = load_exported(exported[("program", "M2xN4")]).as_actor()
    with caplog.at_level("WARNING"), set_exploration_type(ExplorationType.DETERMINISTIC):
        actor(TensorDict(observation=torch.randn(3, OBS), batch_size=[3]))
    assert "all 4 candidates start from zero noise" in caplog.text
