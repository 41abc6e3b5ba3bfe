"""Plain-tensor forms of SORL's networks for the fast paths: one weight list per network, stacked ensembles.

The fused update (:class:`~torchrl_sorl.trainer.SORLUpdater` with ``fused=True``) and the compiled actors call
the shortcut net and the Q ensemble through these forms instead of TensorDict functional calls: the weights are
the very tensors held by a ``SORLLoss`` (its ``*_params`` leaves, so optimiser and target updates act on them in
place), read once, and a Q ensemble stored as ``[E, ...]`` stacked weights runs as one batched matmul per layer.
Espinosa-Dice et al., arXiv 2505.22866 (the networks: ``utils/networks.py`` of the reference).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from torchrl_sorl.modules.networks import ConcatCritic, ShortcutNet

__all__ = ["FunctionalMLP", "FunctionalCritic", "FunctionalShortcut", "gelu_tanh"]

_GELU_SCALE = 2.0 * math.sqrt(2.0 / math.pi)  # 2 sqrt(2 / pi): 0.5 (1 + tanh(u)) = sigmoid(2 u)
_GELU_CUBIC = 0.044715


def gelu_tanh(x: torch.Tensor) -> torch.Tensor:
    """GELU's tanh form (``F.gelu(x, approximate="tanh")``, Flax's ``nn.gelu``), fast under ``torch.compile``.

    Eager it is ``F.gelu``; inside a compiled graph it is written ``x * sigmoid(2 u)`` with
    ``u = sqrt(2 / pi) (x + 0.044715 x^3)``, the same function (``0.5 (1 + tanh u) = sigmoid(2 u)``) that
    inductor's CPU code computes about twice as fast as its lowering of the tanh form (``benchmarks/RESULTS.md``);
    the two agree to fp32 rounding (tested to 1e-6, gradients to 1e-5).

    Examples:
        >>> x = torch.linspace(-4, 4, 9)
        >>> torch.allclose(gelu_tanh(x), F.gelu(x, approximate="tanh"))
        True
    """
    if torch.compiler.is_compiling():
        return x * torch.sigmoid(x * (_GELU_SCALE + (_GELU_SCALE * _GELU_CUBIC) * x * x))
    return F.gelu(x, approximate="tanh")


class FunctionalMLP:
    """An ``nn.Sequential`` of ``Linear``, ``LayerNorm`` and parameter-free layers as a function of its weights.

    ``weights(params)`` reads the layer tensors (in call order) from ``params`` under ``prefix``;
    ``__call__(weights, x)`` runs the layers. With stacked weights (a leading ensemble dim ``E``, as
    ``convert_to_functional(..., expand_dim=E)`` stores them) ``x`` of shape ``[N, in]`` or ``[E, N, in]``
    gives ``[E, N, out]`` through one ``baddbmm`` per layer. The layers run in the weights' dtype (or the
    autocast dtype) and the output has ``x``'s dtype.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_sorl.modules import MLP
        >>> mlp = MLP(4, 2, hidden_sizes=(8,), layer_norm=True)
        >>> f = FunctionalMLP(mlp)
        >>> w = f.weights(TensorDict.from_module(mlp))
        >>> x = torch.randn(3, 4)
        >>> torch.allclose(f(w, x), mlp(x), atol=1e-6)
        True
    """

    def __init__(self, mlp: nn.Sequential, prefix: Sequence[str] = ()) -> None:
        self.prefix = tuple(prefix)
        self.layers: list[tuple[str, object]] = []
        self.keys: list[tuple[str, ...]] = []
        for index, layer in enumerate(mlp):
            path = (*self.prefix, str(index))
            if isinstance(layer, nn.Linear):
                self.layers.append(("linear", None))
                self.keys += [(*path, "weight"), (*path, "bias")]
            elif isinstance(layer, nn.LayerNorm):
                if not layer.elementwise_affine or layer.bias is None:
                    raise ValueError(f"layer {index} ({layer}) must have an elementwise affine weight and bias.")
                self.layers.append(("layer_norm", (tuple(layer.normalized_shape), layer.eps)))
                self.keys += [(*path, "weight"), (*path, "bias")]
            elif type(layer) is nn.GELU and layer.approximate == "tanh":
                self.layers.append(("call", gelu_tanh))
            elif next(layer.parameters(), None) is None and next(layer.buffers(), None) is None:
                self.layers.append(("call", layer))
            else:
                raise ValueError(
                    f"layer {index} ({type(layer).__name__}) holds parameters and is not Linear or LayerNorm: "
                    "the plain-tensor path does not know how to call it."
                )

    def weights(self, params: TensorDictBase) -> list[torch.Tensor]:
        """The layer tensors in call order (the same objects as in ``params``, not copies)."""
        return [params.get(key) for key in self.keys]

    def __call__(self, weights: Sequence[torch.Tensor], x: torch.Tensor) -> torch.Tensor:
        dtype = x.dtype
        x = x.to(weights[0].dtype)
        stacked = weights[0].dim() == 3
        if stacked and x.dim() == 2:
            x = x.expand(weights[0].shape[0], *x.shape)
        position = 0
        for kind, payload in self.layers:
            if kind == "call":
                x = payload(x)
                continue
            weight, bias = weights[position], weights[position + 1]
            position += 2
            if kind == "linear":
                x = torch.baddbmm(bias.unsqueeze(1), x, weight.transpose(1, 2)) if stacked else F.linear(x, weight, bias)
            elif stacked:
                shape, eps = payload
                x = torch.addcmul(bias.unsqueeze(1), F.layer_norm(x, shape, eps=eps), weight.unsqueeze(1))
            else:
                shape, eps = payload
                x = F.layer_norm(x, shape, weight, bias, eps)
        return x.to(dtype)


def _same_forward(module: nn.Module, cls: type) -> bool:
    return isinstance(module, cls) and type(module).forward is cls.forward


class FunctionalShortcut:
    """A :class:`~torchrl_sorl.modules.ShortcutNet` as ``velocity(weights, observation, x, t, log2_steps)``.

    ``prefix`` is where the net sits in the params (``("network",)`` inside a ``ShortcutActor``).

    Examples:
        >>> from tensordict import TensorDict
        >>> net = ShortcutNet(3, 2, hidden_sizes=(8,))
        >>> f = FunctionalShortcut(net)
        >>> args = torch.zeros(4, 3), torch.zeros(4, 2), torch.zeros(4, 1), torch.ones(4, 1)
        >>> torch.allclose(f(f.weights(TensorDict.from_module(net)), *args), net(*args))
        True
    """

    def __init__(self, network: nn.Module, prefix: Sequence[str] = ()) -> None:
        if not _same_forward(network, ShortcutNet):
            raise TypeError(
                f"the fast path needs the actor's network to be a ShortcutNet, got {type(network).__name__}; "
                "use the plain path (fused=False / compile_actor not applied) for other networks."
            )
        self.mlp = FunctionalMLP(network.mlp, (*prefix, "mlp"))

    def weights(self, params: TensorDictBase) -> list[torch.Tensor]:
        """The net's tensors in call order."""
        return self.mlp.weights(params)

    def __call__(
        self, weights: Sequence[torch.Tensor], observation: torch.Tensor, x: torch.Tensor, t: torch.Tensor,
        log2_steps: torch.Tensor,
    ) -> torch.Tensor:
        return self.mlp(weights, torch.cat([observation, x, t, log2_steps], dim=-1))


class FunctionalCritic:
    """A Q ``TensorDictModule`` over :class:`~torchrl_sorl.modules.ConcatCritic` as a function of its weights.

    ``__call__(weights, inputs)`` takes a ``{in_key: tensor}`` mapping (every tensor ``[N, features]``) and
    returns ``[E, N]``: one row per member for stacked weights, ``E = 1`` for a single network. The inputs are
    concatenated in the module's ``in_keys`` order, as :class:`ConcatCritic` does.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_sorl.modules import make_sorl_critic
        >>> critics = make_sorl_critic(3, 2, hidden_sizes=(8,))
        >>> f = FunctionalCritic(critics[0])
        >>> w = f.weights(TensorDict.from_modules(*critics, as_module=True))
        >>> x = {"observation": torch.zeros(4, 3), "action": torch.zeros(4, 2), "num_steps": torch.ones(4, 1)}
        >>> f(w, x).shape
        torch.Size([2, 4])
    """

    def __init__(self, qvalue_network: TensorDictModuleBase) -> None:
        module = getattr(qvalue_network, "module", None)
        if not _same_forward(module, ConcatCritic) or len(qvalue_network.out_keys) != 1:
            raise TypeError(
                "the fast path needs Q networks made by make_sorl_critic (a TensorDictModule over ConcatCritic "
                f"with one out_key), got {type(qvalue_network).__name__} over {type(module).__name__}."
            )
        self.in_keys: list[NestedKey] = list(qvalue_network.in_keys)
        self.mlp = FunctionalMLP(module.mlp, ("module", "mlp"))

    def weights(self, params: TensorDictBase) -> list[torch.Tensor]:
        """The members' tensors in call order (stacked ``[E, ...]`` for an ensemble)."""
        return self.mlp.weights(params)

    def __call__(self, weights: Sequence[torch.Tensor], inputs: dict) -> torch.Tensor:
        values = self.mlp(weights, torch.cat([inputs[key] for key in self.in_keys], dim=-1)).squeeze(-1)
        return values if values.dim() > 1 else values.unsqueeze(0)
