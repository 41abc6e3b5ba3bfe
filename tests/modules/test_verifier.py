"""Best-of-N's ranking rules (torchrl_sorl.modules.verifier) against hand-computed scores and choices."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from tests.helpers import ACTION_DIM, OBS_DIM
from torchrl_sorl import BestOfNActor, ShortcutActor, ShortcutNet, Verifier, make_sorl_critic

# [E=2 members, N=3 candidates, B=2 states]
MEMBERS = torch.tensor([[[-10.0, -4.0], [-8.0, -4.0], [-2.0, -5.0]],
                        [[-10.0, -4.0], [-9.0, -4.0], [-12.0, -5.0]]])
CANDIDATES = torch.arange(3 * 2 * 1, dtype=torch.float32).reshape(3, 2, 1)  # candidate n, state b: 2n + b


def test_scores_by_hand():
    # means: [[-10, -4], [-8.5, -4], [-7, -5]]; population stds: [[0, 0], [0.5, 0], [5, 0]]
    torch.testing.assert_close(Verifier().scores(MEMBERS), torch.tensor([[-10.0, -4.0], [-8.5, -4.0], [-7.0, -5.0]]))
    torch.testing.assert_close(Verifier(q_agg="min").scores(MEMBERS),
                               torch.tensor([[-10.0, -4.0], [-9.0, -4.0], [-12.0, -5.0]]))
    torch.testing.assert_close(Verifier("lcb", beta=1.0).scores(MEMBERS),  # two members: mean - std = min
                               Verifier(q_agg="min").scores(MEMBERS))
    torch.testing.assert_close(Verifier("lcb", beta=0.5).scores(MEMBERS)[:, 0], torch.tensor([-10.0, -8.75, -9.5]))


def test_choices_by_hand():
    action, value, scores = Verifier().choose(CANDIDATES, MEMBERS)
    # state 0: candidate 2 (mean -7); state 1: a tie of candidates 0 and 1 at -4 goes to the first
    assert action.squeeze(-1).tolist() == [4.0, 1.0] and value.squeeze(-1).tolist() == [-7.0, -4.0]
    action, _, _ = Verifier("lcb", beta=1.0).choose(CANDIDATES, MEMBERS)  # the contested candidate 2 loses
    assert action.squeeze(-1).tolist() == [2.0, 1.0]
    # margin: candidate 2 gains 3 over candidate 0's -10 at state 0: kept below a 30% margin, taken above
    action, value, _ = Verifier("margin", margin=0.31).choose(CANDIDATES, MEMBERS)
    assert action.squeeze(-1).tolist() == [0.0, 1.0] and value.squeeze(-1).tolist() == [-10.0, -4.0]
    action, _, _ = Verifier("margin", margin=0.29).choose(CANDIDATES, MEMBERS)
    assert action.squeeze(-1).tolist() == [4.0, 1.0]


def test_consensus_penalises_the_outlying_candidate_by_hand():
    # state 0: actions 0, 1, 0.2 (mean distances to the others 0.6, 0.9, 0.5), Q -10, -9, -10 (|mean| 29/3);
    # state 1: actions 0, 5, 0 (distances 2.5, 5, 2.5), Q -4 for all (|mean| 4)
    candidates = torch.tensor([[[0.0], [0.0]], [[1.0], [5.0]], [[0.2], [0.0]]])
    members = torch.tensor([[[-10.0, -4.0], [-9.0, -4.0], [-10.0, -4.0]]] * 2)
    action, value, scores = Verifier("consensus", weight=0.05).choose(candidates, members)
    per_unit = 0.05 * 29 / 3
    expected = torch.tensor([[-10 - 0.6 * per_unit, -4.5], [-9 - 0.9 * per_unit, -5.0], [-10 - 0.5 * per_unit, -4.5]])
    torch.testing.assert_close(scores, expected)
    assert action.squeeze(-1).tolist() == [1.0, 0.0] and value.squeeze(-1).tolist() == pytest.approx(
        [expected[1, 0].item(), -4.5])  # the higher Q still wins at state 0; the outlier loses at state 1
    action, _, _ = Verifier("consensus", weight=1.0).choose(candidates, members)
    assert action.squeeze(-1).tolist() == pytest.approx([0.2, 0.0])  # a large weight keeps the medoid
    assert torch.equal(Verifier("consensus").choose(candidates, members)[0], Verifier().choose(candidates, members)[0])


def test_improve_bounds_each_candidate_s_gain_over_the_policy_sample_by_hand():
    # MEMBERS, state 0: gains over candidate 0 per member [0, 2, 8] and [0, 1, -2]: mean [0, 1.5, 3], std [0, 0.5, 5]
    # state 1: gains [0, 0, -1] in both members: mean [0, 0, -1], std 0
    action, value, scores = Verifier("improve", beta=1.0).choose(CANDIDATES, MEMBERS)
    torch.testing.assert_close(scores, torch.tensor([[0.0, 0.0], [1.0, 0.0], [-2.0, -1.0]]))
    assert action.squeeze(-1).tolist() == [2.0, 1.0] and value.squeeze(-1).tolist() == [1.0, 0.0]
    action, _, scores = Verifier("improve").choose(CANDIDATES, MEMBERS)  # beta 0: the mean gain, argmax's choice
    assert action.squeeze(-1).tolist() == Verifier().choose(CANDIDATES, MEMBERS)[0].squeeze(-1).tolist()
    # where it differs from lcb: the members disagree about candidate 0 by 10 and candidate 1 beats it in only one
    members = torch.tensor([[[0.0], [-1.0]], [[-10.0], [-5.0]]])  # [E=2, N=2, B=1]
    candidates = torch.tensor([[[0.0]], [[1.0]]])
    assert Verifier("lcb", beta=1.0).choose(candidates, members)[0].item() == 1.0  # its min Q: -5 beats -10
    assert Verifier("improve", beta=1.0).choose(candidates, members)[0].item() == 0.0  # gains -1 and +5: kept


def test_the_text_form_round_trips_and_bad_rules_are_named():
    for text in ("argmax", "lcb:0.5", "margin:0.05", "consensus:0.01", "improve:1"):
        assert Verifier.parse(text).name == text
    assert Verifier.parse("margin:0.1", q_agg="min").q_agg == "min"
    assert Verifier.parse("lcb:1", q_agg="min").q_agg == "mean"  # lcb replaces the aggregation
    for bad in ("best", "lcb", "lcb:x", "argmax:1", "margin:-0.1", "lcb:nan", "consensus", "consensus:-1",
                "improve", "improve:-1"):
        with pytest.raises(ValueError, match="verifier"):
            Verifier.parse(bad)
    with pytest.raises(ValueError, match="needs q_agg='mean'"):
        Verifier("lcb", q_agg="min", beta=1.0)
    assert Verifier.parse("improve:1", q_agg="min").q_agg == "mean"
    with pytest.raises(ValueError, match="rule 'improve' ranks by mean - beta"):
        Verifier("improve", q_agg="min", beta=1.0)
    with pytest.raises(ValueError, match="used by rule 'lcb' or 'improve' only"):
        Verifier("argmax", beta=1.0)
    with pytest.raises(ValueError, match="used by rule 'consensus' only"):
        Verifier("margin", margin=0.1, weight=1.0)
    with pytest.raises(ValueError, match="q_agg must be"):
        Verifier(q_agg="max")


def _best_of_n(**kwargs) -> BestOfNActor:
    torch.manual_seed(0)
    actor = ShortcutActor(ShortcutNet(OBS_DIM, ACTION_DIM, hidden_sizes=(16,)), num_steps=2)
    return BestOfNActor(actor, make_sorl_critic(OBS_DIM, ACTION_DIM, hidden_sizes=(16,)), num_samples=8,
                        return_all_values=True, **kwargs)


def _act(policy: BestOfNActor) -> TensorDict:
    torch.manual_seed(4)
    with torch.no_grad():
        return policy(TensorDict(observation=torch.randn(16, OBS_DIM, generator=torch.Generator().manual_seed(1)),
                                 batch_size=[16]))


def test_best_of_n_ranks_by_its_verifier():
    default, by_min, by_lcb = _best_of_n(), _best_of_n(q_agg="min"), _best_of_n(verifier="lcb:1")
    assert default.verifier == Verifier() and by_min.verifier == Verifier(q_agg="min")
    torch.testing.assert_close(_act(by_lcb)["action"], _act(by_min)["action"])  # two members: lcb:1 is the min
    assert not torch.equal(_act(default)["action"], _act(by_min)["action"])
    keep_own = _best_of_n(verifier="margin:1e9")  # no candidate can beat candidate 0 by that much
    out = _act(keep_own)
    torch.testing.assert_close(out["chosen_action_value"].squeeze(-1), out["action_value"][:, 0])
    by_min.verifier = "lcb:1"
    assert by_min.verifier == Verifier("lcb", beta=1.0)
    with pytest.raises(ValueError, match="q_agg='min' but the verifier aggregates by 'mean'"):
        _best_of_n(q_agg="min", verifier=Verifier())
    with pytest.raises(ValueError, match="needs q_agg='mean'"):
        by_min.q_agg = "min"
