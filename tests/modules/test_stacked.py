"""The plain-tensor networks' GELU: the tanh form eager, its sigmoid rewrite under torch.compile, same values."""

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from torchrl_sorl.modules import MLP
from torchrl_sorl.modules.stacked import FunctionalMLP, gelu_tanh


@pytest.mark.parametrize("compiled", [False, True])
def test_gelu_tanh_equals_torch_tanh_gelu_in_value_and_gradient(compiled):
    x = (torch.randn(64, 33, dtype=torch.float64) * 4).float().requires_grad_()
    x.data[0, :3] = torch.tensor([0.0, -12.0, 12.0])  # the origin and both saturated tails
    fn = torch.compile(gelu_tanh, dynamic=False) if compiled else gelu_tanh
    value = fn(x)
    (grad,) = torch.autograd.grad(value, x, torch.ones_like(value))
    expected = F.gelu(x, approximate="tanh")
    (expected_grad,) = torch.autograd.grad(expected, x, torch.ones_like(expected))
    torch.testing.assert_close(value, expected, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(grad, expected_grad, atol=1e-5, rtol=1e-5)


def test_functional_mlp_calls_gelu_tanh_for_the_tanh_form_only():
    tanh_mlp = FunctionalMLP(MLP(3, 2, hidden_sizes=(4,)))
    erf_mlp = FunctionalMLP(MLP(3, 2, hidden_sizes=(4,), activation=nn.GELU))
    assert [payload for kind, payload in tanh_mlp.layers if kind == "call"] == [gelu_tanh]
    assert [type(payload) for kind, payload in erf_mlp.layers if kind == "call"] == [nn.GELU]
