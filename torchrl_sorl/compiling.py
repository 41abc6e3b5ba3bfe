"""What our ``torch.compile`` users share: room for one graph per step count, candidate count and shape.

A compiled function keeps at most ``torch._dynamo.config.recompile_limit`` graphs (8 by default); past that,
torch runs it eagerly with one warning. Our compiled samplers and updates legitimately need one graph per
``(M, N, batch shape)`` or per step count ``k``, shared by every instance (dynamo counts per code object), so
they raise the limit when they compile.
"""

from __future__ import annotations

import torch

__all__ = ["allow_compiled_graphs"]


def allow_compiled_graphs(count: int) -> None:
    """Let every compiled function keep at least ``count`` graphs before torch falls back to eager.

    Examples:
        >>> allow_compiled_graphs(64)
        >>> torch._dynamo.config.recompile_limit >= 64
        True
    """
    config = torch._dynamo.config
    config.recompile_limit = max(config.recompile_limit, count)
