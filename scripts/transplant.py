"""Move trained SORL weights between the authors' Flax agent and ours, to split training from acting (not part of
the package; the collapse study's cross-evaluation, docs/results/fidelity/collapse_plan.md).

Both codes build the same networks (tests/modules/test_reference_networks.py): Flax ``Dense_i`` (kernel
``[in, out]``) and ``LayerNorm_i`` (scale, bias) are our ``nn.Linear`` / ``nn.LayerNorm`` in order, the critic
ensemble stacked on the first axis in both. The authors' parameters are the flat ``.npz`` that
``scripts/authors_reference_run.py --save-params`` writes ('/'-joined Flax paths); ours are a checkpoint.

    # theirs -> ours: the authors' seed-5 agent acting through our BestOfNActor (our M x N grid, 50 episodes)
    python scripts/transplant.py theirs-in-ours --params runs/authors/seed5.npz \
        --like runs/collapse/reference/seed0/checkpoints --out runs/cross/authors5_in_ours
    # ours -> theirs: our checkpoint's weights as the authors' parameter file; then their own sample_actions
    python scripts/transplant.py ours-as-flax --checkpoint runs/collapse/reference/seed2/checkpoints \
        --out runs/cross/ours2.npz
    /work/jaxvenv/bin/python scripts/authors_reference_run.py --params runs/cross/ours2.npz ... --out ....csv

SORL: Espinosa-Dice et al., arXiv 2505.22866.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
from torch import nn

#: (our parameter prefix, the module path in the loss, the Flax prefix) of each network both agents hold
NETWORKS = (
    ("actor_network_params.network.mlp", "actor_network.network.mlp", "modules_actor/mlp"),
    ("target_actor_network_params.network.mlp", "actor_network.network.mlp", "modules_target_actor/mlp"),
    ("qvalue_network_params.module.mlp", "qvalue_network.module.mlp", "modules_critic/value_net"),
    ("target_qvalue_network_params.module.mlp", "qvalue_network.module.mlp", "modules_target_critic/value_net"),
)


def _flax_names(mlp: nn.Sequential, prefix: str) -> dict[str, str]:
    """Our ``"<i>.weight"`` / ``"<i>.bias"`` -> the Flax path (kernels need a transpose)."""
    names, dense, norm = {}, 0, 0
    for index, layer in enumerate(mlp):
        if isinstance(layer, nn.Linear):
            names |= {f"{index}.weight": f"{prefix}/Dense_{dense}/kernel", f"{index}.bias": f"{prefix}/Dense_{dense}/bias"}
            dense += 1
        elif isinstance(layer, nn.LayerNorm):
            names |= {f"{index}.weight": f"{prefix}/LayerNorm_{norm}/scale",
                      f"{index}.bias": f"{prefix}/LayerNorm_{norm}/bias"}
            norm += 1
    return names


def flax_mlp_state(flat: Mapping[str, np.ndarray], prefix: str, mlp: nn.Sequential) -> dict[str, torch.Tensor]:
    """``mlp``'s state dict names (``"<i>.weight"``, ...) -> the Flax MLP ``prefix``'s arrays (a leading ensemble
    axis, where Flax has one, is kept: kernels are transposed on their last two axes).

    Examples:
        >>> mlp = nn.Sequential(nn.Linear(3, 4), nn.GELU(), nn.LayerNorm(4), nn.Linear(4, 1))
        >>> flat = {"m/Dense_0/kernel": np.ones((3, 4)), "m/Dense_0/bias": np.zeros(4), "m/LayerNorm_0/scale":
        ...         np.ones(4), "m/LayerNorm_0/bias": np.zeros(4), "m/Dense_1/kernel": np.ones((4, 1)),
        ...         "m/Dense_1/bias": np.zeros(1)}
        >>> {k: tuple(v.shape) for k, v in flax_mlp_state(flat, "m", mlp).items()}["3.weight"]
        (1, 4)
    """
    state = {}
    for name, path in _flax_names(mlp, prefix).items():
        value = torch.from_numpy(np.asarray(flat[path]))
        state[name] = (value.transpose(-1, -2) if path.endswith("kernel") else value).float().contiguous()
    return state


def _module(loss: nn.Module, path: str) -> nn.Sequential:
    for name in path.split("."):
        loss = getattr(loss, name)
    return loss


def load_flax_into_loss(loss: nn.Module, flat: Mapping[str, np.ndarray]) -> None:
    """Overwrite a SORLLoss's actor, critic and both targets with the authors' trained parameters."""
    state = loss.state_dict()
    for ours, module, theirs in NETWORKS:
        for name, value in flax_mlp_state(flat, theirs, _module(loss, module)).items():
            if state[f"{ours}.{name}"].shape != value.shape:
                raise ValueError(f"{theirs} -> {ours}.{name}: shape {tuple(value.shape)}, ours "
                                 f"{tuple(state[f'{ours}.{name}'].shape)} (another network size?)")
            state[f"{ours}.{name}"] = value
    loss.load_state_dict(state)


def flax_from_loss(loss: nn.Module) -> dict[str, np.ndarray]:
    """A SORLLoss's four networks as the authors' flat parameter file (kernels ``[in, out]``)."""
    state, flat = loss.state_dict(), {}
    for ours, module, theirs in NETWORKS:
        for name, path in _flax_names(_module(loss, module), theirs).items():
            value = state[f"{ours}.{name}"].detach().cpu()
            flat[path] = (value.transpose(-1, -2) if path.endswith("kernel") else value).contiguous().numpy()
    return flat


def _trained_loss(checkpoint: Path):
    """A checkpoint's loss, its config and the evaluation environment (the task it trained on)."""
    from torchrl_sorl.checkpoint import read_checkpoint, resolve_checkpoint
    from torchrl_sorl.envs import make_ogbench_env
    from torchrl_sorl.trainer.evaluate import load_trained_loss, task_of

    path = resolve_checkpoint(checkpoint)
    state = read_checkpoint(path, ["config", "loss_module"])
    env = make_ogbench_env(task_of(state["config"]), num_envs=50, seed=0)
    return load_trained_loss(path, state, env), state["config"], env


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    tio = sub.add_parser("theirs-in-ours", help="the authors' weights acting through our BestOfNActor")
    tio.add_argument("--params", type=Path, required=True, help="authors_reference_run.py --save-params output")
    tio.add_argument("--like", type=Path, required=True, help="one of our checkpoints of the same config")
    tio.add_argument("--out", type=Path, required=True)
    tio.add_argument("--seed", type=int, default=0)
    tio.add_argument("--num-steps", type=int, nargs="+", default=[1, 2, 4, 8])
    tio.add_argument("--num-samples", type=int, nargs="+", default=[1, 4, 8, 16])
    tio.add_argument("--episodes", type=int, default=50)
    tio.add_argument("--verifier", default="argmax", help="best-of-N's rule (torchrl_sorl.modules.verifier)")
    oaf = sub.add_parser("ours-as-flax", help="our checkpoint's weights as the authors' parameter file")
    oaf.add_argument("--checkpoint", type=Path, required=True)
    oaf.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)

    loss, config, env = _trained_loss(args.checkpoint if args.command == "ours-as-flax" else args.like)
    if args.command == "ours-as-flax":
        np.savez(args.out, **flax_from_loss(loss))
        print(f"wrote {args.out}")
        return
    from torchrl_sorl.trainer.evaluate import task_of
    from torchrl_sorl.trainer.loop import scaling_sweep

    with np.load(args.params) as flat:
        load_flax_into_loss(loss, dict(flat))
    sweep = {"num_steps": args.num_steps, "num_samples": args.num_samples, "num_episodes": args.episodes,
             "verifier": args.verifier}
    rows, report = scaling_sweep(loss, env, sweep, args.seed, args.out, task_of(config))
    print(report["markdown"].read_text())


if __name__ == "__main__":
    main()
