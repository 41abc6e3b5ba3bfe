"""The trained actor as an acting policy: M Euler steps, best-of-N, and evaluation at every M.

Shared by the training loop, checkpoint evaluation and :class:`~torchrl_sorl.algorithms.SORLEvaluationHook`.
Espinosa-Dice et al., arXiv 2505.22866 evaluate every k in {1, 2, 4, 8}. The loss may also be TorchRL's
``FQLLoss`` (``loss=fql``): FQL acts with its one-step policy, so M = 1 is its only step count, and best-of-N
scores its one-step candidates with its own critic (:func:`~torchrl_sorl.baselines.fql_policy`).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator, Mapping
from typing import Any

from tensordict.nn import TensorDictModuleBase
from torchrl.objectives.common import LossModule

from torchrl_sorl.evaluation import evaluate_policy
from torchrl_sorl.methods import method_of
from torchrl_sorl.modules.adaptive import AdaptiveSteps, step_entry, step_name
from torchrl_sorl.modules.verifier import DEFAULT_VERIFIER

__all__ = ["acting_policy", "as_list", "evaluate_steps", "make_policy", "policy_maker"]


def make_policy(loss: LossModule, num_steps: int | AdaptiveSteps, num_samples: int,
                verifier: str = DEFAULT_VERIFIER) -> TensorDictModuleBase:
    """The trained actor set to ``num_steps`` Euler steps, wrapped in best-of-``num_samples`` when N > 1 (ranked
    by ``verifier``, :class:`~torchrl_sorl.modules.verifier.Verifier`'s text form, with the loss's ``q_agg``):
    the loss's method's policy (:class:`~torchrl_sorl.methods.Method`).

    SORL: this sets ``loss.shortcut_actor.num_steps``; :func:`acting_policy` restores it afterwards. The policy
    acts through :class:`~torchrl_sorl.modules.FastPolicy` (plain tensors, eager: the same actions for the same
    noise) where the networks have a plain-tensor form, else through the modules (said once in the log). FQL:
    its one-step policy (best-of-N over its critic); ``num_steps`` must be 1. An adaptive rule as ``num_steps``
    (``"adaptive:agree:0.05"``): SORL's :class:`~torchrl_sorl.modules.AdaptiveActor`, at N = 1.

    Examples:
        >>> # policy = make_policy(loss, num_steps=8, num_samples=16)
    """
    return method_of(loss).policy(loss, num_steps, num_samples, verifier)


@contextlib.contextmanager
def policy_maker(loss: LossModule, verifier: str = DEFAULT_VERIFIER) -> Iterator[Callable[[int, int], TensorDictModuleBase]]:
    """:func:`make_policy` bound to ``loss`` (and ``verifier``) for a ``with`` block; a SORL actor's training step
    count is restored."""
    with method_of(loss).training_steps(loss):
        yield lambda num_steps, num_samples: make_policy(loss, num_steps, num_samples, verifier)


@contextlib.contextmanager
def acting_policy(loss: LossModule, num_steps: int | AdaptiveSteps, num_samples: int
                  ) -> Iterator[TensorDictModuleBase]:
    """:func:`make_policy` for the duration of a ``with`` block; the actor's training step count is restored."""
    with policy_maker(loss) as make:
        yield make(num_steps, num_samples)


def evaluate_steps(loss: LossModule, env, cfg_eval: Mapping[str, Any], seed: int) -> dict[str, float]:
    """Evaluate at every step count in ``cfg_eval.num_steps`` (the reference evaluates k = 1, 2, 4, 8).

    ``cfg_eval`` holds ``num_steps`` (an int or a list; an entry may be an adaptive rule, acting at N = 1),
    ``num_samples`` (best-of-N) and ``num_episodes``; metrics are named ``eval/M<m>/<metric>`` (``<m>`` an
    adaptive rule's text form for a rule: ``eval/Madaptive:agree:0.05/success_rate``), plus ``time/eval_s``.
    """
    start = time.perf_counter()
    metrics: dict[str, float] = {}
    for num_steps in map(step_entry, as_list(cfg_eval["num_steps"])):
        with acting_policy(loss, num_steps, int(cfg_eval["num_samples"])) as policy:
            result = evaluate_policy(policy, env, num_episodes=int(cfg_eval["num_episodes"]), seed=seed)
        metrics.update({f"eval/M{step_name(num_steps)}/{k}": float(v) for k, v in result.items()})
    metrics["time/eval_s"] = time.perf_counter() - start
    return metrics


def as_list(value: Any) -> list:
    """``value`` as a list: a list or tuple as is, anything else as a one-element list."""
    return list(value) if isinstance(value, (list, tuple)) else [value]
