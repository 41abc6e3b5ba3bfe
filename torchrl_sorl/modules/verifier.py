"""Best-of-N's verifier: how the Q ensemble's member values pick one of N candidates (parallel test-time scaling).

SORL (Espinosa-Dice et al., arXiv 2505.22866, Sec. 4.2) keeps the candidate whose ensemble-aggregated Q is
highest: ``rule="argmax"`` with ``q_agg`` ``"mean"`` (their default) or ``"min"``; ``BestOfNActor`` does that by
default. The other rules guard against a verifier that is exploited away from the data as N grows:

- ``"lcb"``: rank by the lower confidence bound ``mean - beta * std`` over the members (population std), the
  pessimism of ensemble offline RL (An et al., 2021, "Uncertainty-Based Offline RL with Diversified Q-Ensemble";
  with 2 members ``beta = 1`` is the min). It replaces the aggregation, so it needs ``q_agg="mean"``.
- ``"margin"``: keep candidate 0 (a plain sample of the policy, what N = 1 acts with) unless another candidate's
  aggregated Q beats it by more than ``margin * |Q(candidate 0)|``: a candidate must win clearly to override the
  policy's own sample.
- ``"consensus"``: rank by ``Q - weight * |mean Q| * d``, where ``d`` is a candidate's mean distance to the other
  candidates. The N samples of the shortcut model (a behaviour-cloned model of the data) stand in for the
  policy's density: a candidate far from the others is an outlier of that model, where the critic is least
  trustworthy. ``weight = 0`` is ``argmax``; a large weight keeps the medoid, the sample estimate of the mode
  (the sample-consensus idea of Wang et al., 2023, "Self-Consistency Improves Chain of Thought Reasoning").
  Motivated by a diagnostic (the candidates' Q differ by about 1% of |Q|, and argmax keeps the largest
  actions), it did not help when measured: ``docs/results/verifier`` (it harmed more cells than argmax).
- ``"improve"``: rank by a lower bound on each candidate's improvement over candidate 0 (the policy's own
  sample), member by member: ``mean_e(Q_e(a) - Q_e(a_0)) - beta * std_e(...)``, so candidate 0 scores 0 and is
  kept unless another beats it on that bound. The pessimism is on the improvement, as in safe policy improvement
  (Laroche et al., 2019, "Safe Policy Improvement with Baseline Bootstrapping"), not on the values: an offset on
  which the members disagree for every action of a state cancels. With 2 members ``beta = 1`` keeps candidate 0
  unless a candidate beats it in both; ``beta = 0`` is ``argmax``. It needs ``q_agg="mean"``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch

from torchrl_sorl.modules.ensemble import aggregate_members, validate_q_agg

__all__ = ["DEFAULT_VERIFIER", "Verifier", "select_best"]

RULES = ("argmax", "lcb", "margin", "consensus", "improve")
OPTION = {"lcb": "beta", "margin": "margin", "consensus": "weight", "improve": "beta"}  # each rule's one number
MEAN_ONLY = ("lcb", "improve")  # the rules that rank by the members' mean and std: they need q_agg="mean"
#: ``BestOfNActor``'s rule when none is given, and the configs' ``sweep.verifier`` default: the authors' argmax
#: (the verifier study's two declared rounds, ``docs/results/verifier``, decide whether another rule replaces it).
DEFAULT_VERIFIER = "argmax"
#: The text forms :meth:`Verifier.parse` reads (the configs' ``sweep.verifier``).
FORMS = ("'argmax', 'lcb:<beta>', 'margin:<fraction>', 'consensus:<weight>' or 'improve:<beta>' (each number "
         "finite and >= 0)")


def select_best(candidates: torch.Tensor, values: torch.Tensor,
                index: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The highest-valued (or the ``index``-th, ``[*B]``) of N candidates per state: ``[N, *B, A]``, ``[N, *B]``
    -> ``[*B, A]``, ``[*B, 1]``.

    Examples:
        >>> action, value = select_best(torch.tensor([[[0.0]], [[1.0]]]), torch.tensor([[2.0], [5.0]]))
        >>> action, value
        (tensor([[1.]]), tensor([[5.]]))
    """
    best = values.argmax(0) if index is None else index
    gather = best.unsqueeze(0).unsqueeze(-1).expand(1, *candidates.shape[1:])
    return candidates.gather(0, gather).squeeze(0), values.gather(0, best.unsqueeze(0)).squeeze(0).unsqueeze(-1)


@dataclass(frozen=True)
class Verifier:
    """A best-of-N ranking rule (see the module docstring); ``Verifier()`` is the authors' (argmax of the mean).

    Examples:
        >>> values = torch.tensor([[[1.0], [3.0]], [[1.0], [-1.0]]])  # [E=2, N=2, B=1]: candidate 1 is contested
        >>> Verifier().scores(values).squeeze(-1), Verifier("lcb", beta=1.0).scores(values).squeeze(-1)
        (tensor([1., 1.]), tensor([ 1., -1.]))
        >>> Verifier.parse("lcb:0.5")
        Verifier(rule='lcb', q_agg='mean', beta=0.5, margin=0.0, weight=0.0)
    """

    rule: Literal["argmax", "lcb", "margin", "consensus", "improve"] = "argmax"
    q_agg: Literal["mean", "min"] = "mean"
    beta: float = 0.0  # lcb / improve: how many member standard deviations below the mean
    margin: float = 0.0  # margin: the relative gain a candidate needs over candidate 0
    weight: float = 0.0  # consensus: the penalty per unit of mean distance to the other candidates, times |mean Q|

    def __post_init__(self) -> None:
        if self.rule not in RULES:
            raise ValueError(f"verifier rule must be one of {RULES}, got {self.rule!r}.")
        validate_q_agg(self.q_agg)
        for name in OPTION.values():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise ValueError(f"verifier {name} must be a finite number >= 0, got {value!r}.")
        if self.rule in MEAN_ONLY and self.q_agg != "mean":
            raise ValueError(f"verifier rule {self.rule!r} ranks by mean - beta * std over the members: it needs "
                             f"q_agg='mean' (q_agg={self.q_agg!r} would be ignored).")
        for name in set(OPTION.values()) - {OPTION.get(self.rule)}:
            if getattr(self, name):
                users = " or ".join(repr(rule) for rule, field in OPTION.items() if field == name)
                raise ValueError(f"verifier {name}={getattr(self, name)} is used by rule {users} only "
                                 f"(rule={self.rule!r}).")

    @classmethod
    def parse(cls, text: str, q_agg: str = "mean") -> Verifier:
        """One of the text forms in ``FORMS``: ``"argmax"``, ``"lcb:<beta>"``, ... (the config and CLI form)."""
        rule, _, value = str(text).partition(":")
        if rule == "argmax" and not value:
            return cls("argmax", q_agg)
        if rule in OPTION and value:
            try:
                number = float(value)
            except ValueError:
                number = None
            if number is not None:
                return cls(rule, "mean" if rule in MEAN_ONLY else q_agg, **{OPTION[rule]: number})
        raise ValueError(f"verifier must be {FORMS}, got {text!r}.")

    @property
    def name(self) -> str:
        """The :meth:`parse` form: ``"argmax"``, ``"lcb:0.5"``, ``"margin:0.05"``, ``"improve:1"``, ..."""
        return self.rule if self.rule == "argmax" else f"{self.rule}:{getattr(self, OPTION[self.rule]):g}"

    def scores(self, member_values: torch.Tensor) -> torch.Tensor:
        """Each candidate's score from the members' values: ``[E, N, *B]`` -> ``[N, *B]``."""
        if self.rule == "lcb":
            return member_values.mean(0) - self.beta * member_values.std(0, correction=0)
        if self.rule == "improve":  # each member's gain over candidate 0, then its lower bound
            gain = member_values - member_values[:, :1]
            return gain.mean(0) - self.beta * gain.std(0, correction=0)
        return aggregate_members(member_values, self.q_agg)

    def choose(self, candidates: torch.Tensor, member_values: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The chosen action ``[*B, A]``, its score ``[*B, 1]`` and every candidate's score ``[N, *B]``, from
        ``candidates`` ``[N, *B, A]`` and their member values ``[E, N, *B]``."""
        scores = self.scores(member_values)
        if self.rule == "consensus":  # [N, *B]: each candidate's mean distance to the others (itself at 0)
            pairs = candidates.unsqueeze(1) - candidates.unsqueeze(0)  # [N, N, *B, A]: broadcast, exports everywhere
            distance = torch.linalg.vector_norm(pairs, dim=-1).sum(1) / max(candidates.shape[0] - 1, 1)
            scores = scores - self.weight * scores.mean(0).abs() * distance
        index = None
        if self.rule == "margin":
            own = scores[0]
            index = torch.where(scores.amax(0) - own > self.margin * own.abs(), scores.argmax(0),
                                torch.zeros_like(own, dtype=torch.long))
        action, value = select_best(candidates, scores, index)
        return action, value, scores
