"""Deployable SORL policies: a trained actor at a fixed M (or best-of-N at a fixed (M, N)) as one file.

:func:`export_policy` writes the policy as an AOTInductor package (``format="pt2"``: compiled, loads with
``torch._inductor.aoti_load_package`` or from C++), a ``torch.export`` program (``"program"``,
``torch.export.save``) or ONNX (``"onnx"``, ``torch.onnx.export(..., dynamo=True)``, runs in onnxruntime). Each
maps ``observation`` ``[B, obs_dim]`` (B dynamic, float32) and, by default, the sampler's starting noise to the
action within the action spec's bounds, clipped as the actor clips it; best-of-N carries its Q ensemble inside.
The traced code is :class:`~torchrl_sorl.modules.FastPolicy`'s plain-tensor sampler (``euler_sample``,
``select_best``): no second copy. :func:`load_exported` reads any of the three back, with the artifact's metadata,
and checks every input; :class:`ExportedActor` makes it a TorchRL policy again (for ``evaluate_policy``).
Espinosa-Dice et al., arXiv 2505.22866.
"""

from __future__ import annotations

import json
import logging
import os
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.data import Bounded, Composite

from torchrl_sorl.checkpoint import CheckpointError, CheckpointMismatchError
from torchrl_sorl.compiling import say_once
from torchrl_sorl.modules import BestOfNActor, FastPolicy, ShortcutActor, validate_num_steps
from torchrl_sorl.modules.actors import draw_initial_noise
from torchrl_sorl.modules.adaptive import AdaptiveActor
from torchrl_sorl.modules.inputs import (
    check_finite_input,
    check_finite_observation,
    check_last_dim,
    require_keys,
)
from torchrl_sorl.modules.verifier import Verifier

__all__ = ["ADAPTIVE_NOT_EXPORTED", "FORMATS", "METADATA_KEY", "ExportablePolicy", "ExportedActor", "ExportedPolicy", "export_policy",
           "load_exported"]

_log = logging.getLogger(__name__)

#: ``"pt2"``: AOTInductor package; ``"program"``: ``torch.export`` ExportedProgram; ``"onnx"``: ONNX model.
FORMATS = ("pt2", "program", "onnx")
#: The metadata's name in every format (a JSON string): ExportedProgram extra file ``torchrl_sorl.json``, AOTI
#: package metadata entry, ONNX ``metadata_props`` entry.
METADATA_KEY = "torchrl_sorl"
_PROGRAM_FILE = f"{METADATA_KEY}.json"
_SCHEMA = 1
_INPUTS, _OUTPUT = ("observation", "noise"), "action"
#: What :func:`export_policy` writes itself; ``source`` may add anything else (task, checkpoint, ...).
#: Why an adaptive-steps policy is refused, and what to export instead.
ADAPTIVE_NOT_EXPORTED = ("an adaptive-steps policy (AdaptiveActor, num_steps=adaptive:...) is not exported: it picks M "
                         "per state at run time, and a file is fixed at one (M, N). Export a fixed M (num_steps=M) "
                         "or best-of-N (num_samples=N), e.g. the best cell within a latency budget (examples/sorl/"
                         "export.py budget_ms=<ms> report=<scaling.csv>).")
_OWN_KEYS = {"schema", "format", "policy", "num_steps", "num_samples", "q_agg", "verifier", "observation_key", "observation_dim",
             "action_key", "action_dim", "action_low", "action_high", "dtype", "noise_input", "noise_shape",
             "deterministic", "threads", "torch_version", "torchrl_sorl_version"}


class ExportablePolicy(nn.Module):
    """A ``ShortcutActor`` at a fixed ``num_steps`` M, or a ``BestOfNActor`` at a fixed (M, N), as a plain module.

    ``forward(observation, noise=None) -> action``: ``observation`` ``[B, obs_dim]``; ``noise`` the sampler's
    ``x_0``, ``[B, A]`` (M steps) or ``[N, B, A]`` (best-of-N: the layout :class:`BestOfNActor` draws), drawn from
    ``N(0, I)`` when absent. The weights are copied (a snapshot: later training does not change it); the sampling is
    :meth:`FastPolicy.plain_sample <torchrl_sorl.modules.FastPolicy.plain_sample>`, so for the same noise the action
    is the actor's own. The networks must have a plain-tensor form (``ShortcutNet``, ``make_sorl_critic``).

    Args:
        policy: a ``ShortcutActor``, a ``BestOfNActor`` (its critic and verifier), or a ``FastPolicy`` over either
            (what :func:`torchrl_sorl.acting.make_policy` returns).

    Keyword Args:
        num_steps: M, a power of two. num_samples: N >= 1 (N > 1 needs a ``BestOfNActor``; N = 1 drops the critic).

    Examples:
        >>> from torchrl_sorl import ShortcutActor, ShortcutNet
        >>> actor = ShortcutActor(ShortcutNet(3, 2, hidden_sizes=(8,)))
        >>> policy = ExportablePolicy(actor, num_steps=4)
        >>> obs, noise = torch.zeros(5, 3), torch.randn(5, 2)
        >>> torch.allclose(policy(obs, noise), actor.sample(obs, num_steps=4, noise=noise))
        True
    """

    def __init__(self, policy: ShortcutActor | BestOfNActor | FastPolicy, *, num_steps: int,
                 num_samples: int = 1) -> None:
        super().__init__()
        base = policy.policy if isinstance(policy, FastPolicy) else policy
        if isinstance(base, AdaptiveActor):
            raise TypeError(ADAPTIVE_NOT_EXPORTED)
        if not isinstance(base, (ShortcutActor, BestOfNActor)):
            raise TypeError(f"export takes a ShortcutActor, a BestOfNActor or a FastPolicy, got {type(policy).__name__}.")
        if isinstance(num_samples, bool) or not isinstance(num_samples, int) or num_samples < 1:
            raise ValueError(f"num_samples must be an int >= 1, got {num_samples!r}.")
        if num_samples > 1 and not isinstance(base, BestOfNActor):
            raise ValueError(f"num_samples={num_samples}: best-of-N needs a BestOfNActor (its critic scores the "
                             "candidates); got a ShortcutActor.")
        if num_samples == 1 and isinstance(base, BestOfNActor):
            base = base.actor  # best-of-1 is the actor's own action for the same noise: no critic needed
        try:
            fast = FastPolicy(base, compile=False)
        except (TypeError, ValueError) as error:
            raise TypeError(f"cannot export this policy: it has no plain-tensor form ({error})") from None
        self.num_steps, self.num_samples = validate_num_steps(num_steps), num_samples
        self.verifier = base.verifier if isinstance(base, BestOfNActor) else None
        actor = fast.actor
        self.observation_key, self.action_key = actor.in_keys[0], fast.out_keys[0]
        self.observation_dim, self.action_dim = int(actor.network.obs_dim), actor.action_dim
        self.deterministic = actor.deterministic
        self.register_buffer("action_low", actor.action_low.detach().clone())
        self.register_buffer("action_high", actor.action_high.detach().clone())
        self._fast = (fast,)  # a tuple: not a submodule, its live weights are not part of this module
        actor_w, critic_w = fast.weights()
        self._names = {"actor": [], "critic": []}
        for group, weights in (("actor", actor_w), ("critic", critic_w or [])):
            for i, weight in enumerate(weights):
                self.register_buffer(f"{group}_{i}", weight.detach().clone().contiguous())
                self._names[group].append(f"{group}_{i}")

    def noise_shape(self, batch: int) -> tuple[int, ...]:
        """The noise input's shape for ``batch`` observations: ``(B, A)`` or ``(N, B, A)``."""
        return (batch, self.action_dim) if self.num_samples == 1 else (self.num_samples, batch, self.action_dim)

    def forward(self, observation: torch.Tensor, noise: torch.Tensor | None = None) -> torch.Tensor:
        if noise is None:
            noise = torch.randn(self.noise_shape(observation.shape[0]), dtype=observation.dtype,
                                device=observation.device)
        fast = self._fast[0]
        actor_w = [getattr(self, name) for name in self._names["actor"]]
        critic_w = [getattr(self, name) for name in self._names["critic"]] or None
        return fast.plain_sample(actor_w, critic_w, observation, noise, self.num_steps, self.verifier or Verifier())[0]

    def metadata(self) -> dict[str, Any]:
        """What the artifact records about the policy (no format or source yet)."""
        import torchrl_sorl  # noqa: PLC0415  (its __version__; the package is imported already)

        noise = [self.num_samples] if self.num_samples > 1 else []
        return {
            "schema": _SCHEMA, "policy": "BestOfNActor" if self.num_samples > 1 else "ShortcutActor",
            "num_steps": self.num_steps, "num_samples": self.num_samples,
            "q_agg": self.verifier and self.verifier.q_agg, "verifier": self.verifier and self.verifier.name,
            "observation_key": _key_text(self.observation_key), "observation_dim": self.observation_dim,
            "action_key": _key_text(self.action_key), "action_dim": self.action_dim,
            "action_low": self.action_low.tolist(), "action_high": self.action_high.tolist(), "dtype": "float32",
            "noise_shape": [*noise, "batch", self.action_dim], "deterministic": self.deterministic,
            "torch_version": torch.__version__, "torchrl_sorl_version": torchrl_sorl.__version__,
        }


def _say_if_past_the_ladder(metadata: Mapping[str, Any], path: Path) -> None:
    """Warn once per process and (M, ladder) when the artifact acts at an M above the step counts its loss trained
    (``loss_settings.max_k_backprop``, recorded when exported from a checkpoint): its actions there are
    extrapolation (which a scaling study may want), not what the loss fitted."""
    settings = metadata.get("loss_settings")
    top = settings.get("max_k_backprop") if isinstance(settings, Mapping) else None
    num_steps = int(metadata["num_steps"])
    if not isinstance(top, int) or isinstance(top, bool) or top < 1 or num_steps <= top:
        return
    ladder = ", ".join(str(2**i) for i in range(top.bit_length()))
    say_once(_log, ("exported M past the trained ladder", num_steps, top),
             "%s acts at M=%d, past the trained ladder: its loss trained M in {%s} (max_k_backprop=%d), so its "
             "actions at M > %d are extrapolation", path, num_steps, ladder, top, top)


def _key_text(key: Any) -> str:
    if not isinstance(key, str):
        raise TypeError(f"export supports plain string keys, got the nested key {key!r}.")
    return key


def export_policy(
    policy: ShortcutActor | BestOfNActor | FastPolicy | ExportablePolicy,
    path: str | os.PathLike,
    *,
    num_steps: int | None = None,
    num_samples: int = 1,
    format: Literal["pt2", "program", "onnx"] = "pt2",  # noqa: A002  (the CLI's word)
    example_batch: int = 2,
    noise_input: bool = True,
    threads: int | None = None,
    source: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Write ``policy`` at ``num_steps`` M (and best-of-``num_samples``) to ``path`` as one artifact; return its metadata.

    ``format``: ``"pt2"`` an AOTInductor package (``path`` must end in ``.pt2``; compiling takes tens of seconds on a
    CPU), ``"program"`` a ``torch.export`` ExportedProgram (``torch.export.save``), ``"onnx"`` an ONNX model
    (needs the ``export`` extra). The graph's inputs are ``observation`` ``[batch, obs_dim]`` and, with
    ``noise_input`` (default), ``noise`` (``[batch, A]``, or ``[N, batch, A]`` for best-of-N); without it the noise is
    drawn inside the graph (torch's generator in a program, inductor's in a package, onnxruntime's in ONNX). The
    batch is dynamic; ``example_batch`` (>= 2: torch.export specialises a size-1 dimension) only traces it.
    ``threads`` (``"pt2"`` only) fixes how many threads the compiled kernels use (inductor's ``cpp.threads``;
    default: torch's thread count at export); 1 was 1.5-2x faster at batch 1 on the busy 2-core CPU
    (``benchmarks/RESULTS.md``). The metadata (M, N, bounds, keys, widths, torch version, and ``source``: e.g. the
    task, checkpoint and its digest) is stored inside the file (``METADATA_KEY``, ``"torchrl_sorl"``); with
    ``source["loss_settings"]["max_k_backprop"]`` below M, exporting (and later loading) warns once that M is past
    the trained ladder. The
    written file is loaded back and checked against the eager policy on the example batch before it replaces
    ``path``; CPU only.

    Examples:
        >>> # export_policy(loss.actor_network, "policy.pt2", num_steps=8)
        >>> # export_policy(BestOfNActor.from_loss(loss), "policy.onnx", num_steps=8, num_samples=32, format="onnx")
    """
    if format not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {format!r}.")
    path = Path(path)
    if format == "pt2" and path.suffix != ".pt2":
        raise ValueError(f"an AOTInductor package's name must end in .pt2, got {path}.")
    if path.is_dir():
        raise ValueError(f"{path} is a directory; give the artifact's file name.")
    if threads is not None and (format != "pt2" or isinstance(threads, bool) or not isinstance(threads, int)
                                or threads < 1):
        raise ValueError(f"threads={threads!r}: allowed only with format='pt2', an int >= 1 (ONNX: "
                         "load_exported(threads=); a program runs with torch's threads).")
    if isinstance(example_batch, bool) or not isinstance(example_batch, int) or example_batch < 2:
        raise ValueError(f"example_batch must be an int >= 2 (torch.export specialises a batch of 1), got {example_batch!r}.")
    if isinstance(policy, ExportablePolicy):
        if num_steps not in (None, policy.num_steps) or num_samples not in (1, policy.num_samples):
            raise ValueError(f"this ExportablePolicy is fixed at M={policy.num_steps}, N={policy.num_samples}.")
        module = policy
    else:
        if num_steps is None:
            raise TypeError("export_policy needs num_steps= (the fixed M) for a ShortcutActor or BestOfNActor.")
        module = ExportablePolicy(policy, num_steps=num_steps, num_samples=num_samples)
    if any(p.device.type != "cpu" for p in module.buffers()):
        raise ValueError("export runs on CPU: move the policy there first (policy.cpu()).")
    clash = sorted(_OWN_KEYS & set(source or {}))
    if clash:
        raise ValueError(f"source= may not set {clash}: export_policy writes them.")
    module.eval()
    metadata = {**module.metadata(), "format": format, "noise_input": bool(noise_input), "threads": threads,
                **dict(source or {})}
    text = json.dumps(metadata, sort_keys=True)
    _say_if_past_the_ladder(metadata, path)

    observation = torch.randn(example_batch, module.observation_dim)
    noise = torch.randn(module.noise_shape(example_batch))
    args = (observation, noise) if noise_input else (observation,)
    batch = torch.export.Dim("batch", min=1)
    shapes = ({0: batch}, {0 if module.num_samples == 1 else 1: batch})[: len(args)]
    with torch.no_grad():
        program = torch.export.export(module, args, dynamic_shapes=shapes)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f".{path.stem}.partial{path.suffix}")
    try:
        _write(format, program, args, partial, text, threads)
        if noise_input:  # the written file, read back, against the eager policy (a broken exporter is refused here)
            got = load_exported(partial)(observation, noise)
            with torch.no_grad():
                want = module(observation, noise)
            if not torch.allclose(got, want, atol=1e-4, rtol=0):
                raise RuntimeError(f"the exported {format} artifact's actions differ from the policy's by "
                                   f"{(got - want).abs().max().item():.3g}; nothing written to {path}.")
        os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)
    _log.info("exported %s at M=%d, N=%d as %s: %s", metadata["policy"], module.num_steps, module.num_samples,
              format, path)
    return metadata


def _write(format: str, program: torch.export.ExportedProgram, args: tuple, path: Path, text: str,  # noqa: A002
           threads: int | None) -> None:
    if format == "program":
        torch.export.save(program, path, extra_files={_PROGRAM_FILE: text})
    elif format == "pt2":
        configs = {"aot_inductor.metadata": {METADATA_KEY: text}, **({"cpp.threads": threads} if threads else {})}
        torch._inductor.aoti_compile_and_package(program, package_path=str(path), inductor_configs=configs)
    else:
        _require_onnx()
        onnx_program = torch.onnx.export(program, args, dynamo=True, input_names=list(_INPUTS[: len(args)]),
                                         output_names=[_OUTPUT], verbose=False)
        onnx_program.model.metadata_props[METADATA_KEY] = text
        graph = onnx_program.model.graph
        for value in (*graph.inputs, *graph.outputs):  # the traced symbol (s11, ...) named as what it is
            value.shape = type(value.shape)([dim if isinstance(dim, int) else "batch" for dim in value.shape])
        onnx_program.save(str(path))


def _require_onnx() -> None:
    import importlib.util  # noqa: PLC0415

    missing = [name for name in ("onnx", "onnxscript", "onnxruntime") if importlib.util.find_spec(name) is None]
    if missing:
        raise ImportError(f"ONNX export needs {', '.join(missing)}: pip install 'torchrl-sorl[export]'.")


def _damaged(path: Path, why: str) -> CheckpointError:
    """The one refusal of a file that cannot be read as an artifact of :func:`export_policy`, naming it."""
    return CheckpointError(f"{path} is damaged or not an exported policy: {why}.")


def _detect_format(path: Path) -> str:
    if zipfile.is_zipfile(path):
        try:
            names = zipfile.ZipFile(path).namelist()
        except (zipfile.BadZipFile, OSError) as error:
            raise _damaged(path, f"its zip archive cannot be read ({error})") from error
        if any("/data/aotinductor/" in name for name in names):
            return "pt2"
        if any(name.endswith(f"/extra/{_PROGRAM_FILE}") for name in names):
            return "program"
        raise _damaged(path, "a zip archive but neither an AOTInductor package nor a torch.export program written "
                             f"by export_policy (no {_PROGRAM_FILE})")
    with open(path, "rb") as f:
        head = f.read(2)
    if head[:1] == b"\x08":  # an ONNX ModelProto starts with its ir_version field (tag 1, varint)
        return "onnx"
    raise _damaged(path, "neither an AOTInductor .pt2, a torch.export program nor ONNX (a zip archive cut short, "
                         "e.g. by an interrupted copy, is no longer a zip archive)")


def _read(path: Path, format: str, threads: int | None = None) -> tuple[Any, str]:  # noqa: A002
    """The runnable artifact and its metadata text; a file its loader cannot read is refused as damaged."""
    if format == "onnx":
        _require_onnx()  # a missing package is not a damaged file
    try:
        return _load_runner(path, format, threads)
    except Exception as error:  # noqa: BLE001  (each loader raises its own types: protobuf, zip, unpickling, C++)
        first = str(error).strip().splitlines()[0] if str(error).strip() else ""
        raise _damaged(path, f"the {format} loader failed ({type(error).__name__}: {first[:300]})") from error


def _load_runner(path: Path, format: str, threads: int | None) -> tuple[Any, str]:  # noqa: A002
    if format == "program":
        extra = {_PROGRAM_FILE: ""}
        program = torch.export.load(path, extra_files=extra)
        return program.module(), extra[_PROGRAM_FILE]
    if format == "pt2":
        package = torch._inductor.aoti_load_package(str(path))
        return package, package.get_metadata().get(METADATA_KEY, "")
    import onnxruntime  # noqa: PLC0415

    options = onnxruntime.SessionOptions()
    if threads:
        options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
    session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    return session, session.get_modelmeta().custom_metadata_map.get(METADATA_KEY, "")


class ExportedPolicy:
    """A loaded artifact: ``policy(observation, noise=None) -> action``, every input checked first.

    ``observation``: a float32 ``torch.Tensor`` or NumPy array ``[B, obs_dim]`` on the CPU, finite; ``noise`` (when
    the artifact takes it) of :attr:`noise_shape`, finite; drawn from torch's generator when absent. The action comes
    back as the observation's type. A wrong type, dtype, rank, width or device, a NaN/inf observation or noise, or a
    noise of the wrong shape raise ``TypeError`` / ``ValueError`` naming the problem (``check_observations=False``
    skips the NaN/inf checks). :attr:`metadata` is what
    :func:`export_policy` recorded. Made by :func:`load_exported`.
    """

    def __init__(self, runner: Any, metadata: dict[str, Any], path: Path, *, check_observations: bool = True) -> None:
        self.runner, self.metadata, self.path = runner, metadata, path
        self.format = metadata["format"]
        self.check_observations = check_observations
        self.observation_dim, self.action_dim = int(metadata["observation_dim"]), int(metadata["action_dim"])
        self.num_steps, self.num_samples = int(metadata["num_steps"]), int(metadata["num_samples"])

    def noise_shape(self, batch: int) -> tuple[int, ...]:
        """The noise input's shape for ``batch`` observations: ``(B, A)`` or ``(N, B, A)``."""
        return (batch, self.action_dim) if self.num_samples == 1 else (self.num_samples, batch, self.action_dim)

    def _tensor(self, name: str, value: Any) -> torch.Tensor:
        if isinstance(value, np.ndarray):
            value = torch.from_numpy(value)
        if not isinstance(value, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor or a NumPy array, got {type(value).__name__}.")
        if value.dtype != torch.float32:
            raise TypeError(f"{name} has dtype {value.dtype}; the policy was exported for torch.float32: cast it "
                            "(tensor.float() / array.astype(np.float32)).")
        if value.device.type != "cpu":
            raise ValueError(f"{name} is on {value.device}; the exported policy runs on the CPU.")
        return value

    def __call__(self, observation: torch.Tensor | np.ndarray, noise: torch.Tensor | np.ndarray | None = None):
        as_numpy = isinstance(observation, np.ndarray)
        observation = self._tensor("observation", observation)
        key = self.metadata["observation_key"]
        if observation.dim() != 2:
            raise ValueError(f"observation {key!r} has shape {tuple(observation.shape)} (rank {observation.dim()}); "
                             f"the exported policy takes [batch, {self.observation_dim}] (rank 2): add or flatten the "
                             "batch dimension (observation[None] for one state).")
        check_last_dim(f"observation {key!r}", observation, self.observation_dim)
        if observation.shape[0] == 0:
            raise ValueError(f"observation {key!r} has an empty batch (shape {tuple(observation.shape)}).")
        if self.check_observations:
            check_finite_observation(observation, key)
        expected = self.noise_shape(observation.shape[0])
        if noise is None:
            if self.metadata["noise_input"]:
                noise = torch.randn(expected)
        elif not self.metadata["noise_input"]:
            raise ValueError("this artifact draws its noise inside (exported with noise_input=False): pass no noise.")
        else:
            noise = self._tensor("noise", noise)
            if tuple(noise.shape) != expected:
                raise ValueError(f"noise has shape {tuple(noise.shape)}, expected {expected} "
                                 f"({'[N, batch, A]' if self.num_samples > 1 else '[batch, A]'} for this policy).")
            if self.check_observations:
                check_finite_input(noise, "noise", "Pass finite noise (standard normal draws) or none (the policy "
                                   "draws it), or pass check_observations=False to skip this check.")
        inputs = (observation,) if noise is None else (observation, noise)
        action = self._run(inputs)
        return action.numpy() if as_numpy else action

    def _run(self, inputs: tuple[torch.Tensor, ...]) -> torch.Tensor:
        # contiguous: an AOTInductor package reads its inputs' memory as contiguous, so a view (a slice, an
        # expand, a transpose) gave wrong actions silently; free when the input is contiguous already
        inputs = tuple(t.contiguous() for t in inputs)
        if self.format == "onnx":
            feed = {name: t.numpy() for name, t in zip(_INPUTS, inputs, strict=False)}
            return torch.from_numpy(self.runner.run([_OUTPUT], feed)[0])
        with torch.no_grad():
            return self.runner(*inputs)

    def as_actor(self) -> ExportedActor:
        """This policy as a TorchRL policy module (:class:`ExportedActor`)."""
        return ExportedActor(self)


def load_exported(path: str | os.PathLike, *, task: str | None = None, observation_dim: int | None = None,
                  check_observations: bool = True, threads: int | None = None) -> ExportedPolicy:
    """Load an artifact of :func:`export_policy` (any format, detected from the file) as an :class:`ExportedPolicy`.

    With ``task`` (or ``observation_dim``) the artifact must have been exported for that task (that width): one
    exported from a checkpoint records its task; one without a recorded task is refused when ``task`` is given.
    A mismatch raises :class:`~torchrl_sorl.checkpoint.CheckpointMismatchError`; a file that is not an exported
    policy, or one its format's loader cannot read (truncated, random bytes),
    :class:`~torchrl_sorl.checkpoint.CheckpointError` ("<path> is damaged or not an exported policy: ...").
    A file at an M above its recorded ``loss_settings.max_k_backprop`` loads with one warning (once per process)
    that M is past the trained ladder. Needs torch (and onnxruntime for ONNX), not the trainer.
    ``check_observations=False`` skips the NaN/inf checks (one pass over the observation and one over the given
    noise per call).
    ``threads``: onnxruntime's intra-op threads for an ONNX file (default: onnxruntime's choice); a ``pt2``
    package's are fixed at export (``export_policy(threads=)``), a program runs with torch's.

    Examples:
        >>> # policy = load_exported("policy.pt2", task="cube-single-play-singletask-task2-v0")
        >>> # action = policy(torch.zeros(1, policy.observation_dim))
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no exported policy at {path}: not a file.")
    format = _detect_format(path)  # noqa: A001
    runner, text = _read(path, format, threads)
    try:
        metadata = json.loads(text)
    except json.JSONDecodeError:
        metadata = None
    if not isinstance(metadata, dict) or metadata.get("schema") != _SCHEMA or metadata.get("format") != format:
        raise _damaged(path, f"a {format} artifact without torchrl_sorl's metadata (schema {_SCHEMA}), not written "
                             "by export_policy")
    problems = []
    if task is not None and metadata.get("task") != task:
        found = metadata.get("task")
        problems.append(f"it was exported for task {found!r}, expected {task!r}" if found else
                        f"it records no task (exported without one), expected {task!r}")
    if observation_dim is not None and metadata["observation_dim"] != observation_dim:
        problems.append(f"it takes observations of width {metadata['observation_dim']}, expected {observation_dim}")
    if problems:
        raise CheckpointMismatchError(f"refusing {path}: " + "; ".join(problems) + ".")
    _say_if_past_the_ladder(metadata, path)
    return ExportedPolicy(runner, metadata, path, check_observations=check_observations)


class ExportedActor(TensorDictModuleBase):
    """An :class:`ExportedPolicy` as a TorchRL policy: reads its observation key, writes its action key.

    Any leading batch shape (flattened into the artifact's one batch dimension). The noise is drawn as the eager
    actor draws it (:func:`~torchrl_sorl.modules.actors.draw_initial_noise`: the same shape and generator, zeros
    under a deterministic exploration type with ``deterministic="zero_noise"``), so with the same seed the
    actions are the eager actor's; an artifact without a noise input draws its own.

    Examples:
        >>> # env.rollout(100, load_exported("policy.pt2").as_actor())
    """

    def __init__(self, policy: ExportedPolicy) -> None:
        super().__init__()
        meta = policy.metadata
        self.policy = policy
        self.in_keys, self.out_keys = [meta["observation_key"]], [meta["action_key"]]
        low, high = torch.tensor(meta["action_low"]), torch.tensor(meta["action_high"])
        self.spec = Composite({meta["action_key"]: Bounded(low, high, shape=low.shape)})

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        require_keys(tensordict, self.in_keys, caller="ExportedActor")
        observation = tensordict.get(self.in_keys[0])
        policy = self.policy
        check_last_dim(f"key {self.in_keys[0]!r}", observation, policy.observation_dim)
        batch = observation.shape[:-1]
        noise = None
        if policy.metadata["noise_input"]:
            leading = (policy.num_samples,) if policy.num_samples > 1 else ()
            noise = draw_initial_noise((*leading, *batch, policy.action_dim), num_samples=policy.num_samples,
                                       deterministic=policy.metadata["deterministic"], dtype=observation.dtype)
            noise = noise.reshape(*leading, -1, policy.action_dim)
        action = policy(observation.reshape(-1, policy.observation_dim), noise)
        tensordict.set(self.out_keys[0], action.reshape(*batch, policy.action_dim))
        return tensordict
