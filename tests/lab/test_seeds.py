"""Seed aggregation: the 95% Student-t interval by hand, the report files, and the study's report-only mode."""

from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path

import matplotlib.image
import pytest
from omegaconf import OmegaConf

from sorl_lab.seeds import (
    aggregate_seeds,
    chance_of_harm,
    fisher_exact,
    t_interval,
    wilson_interval,
    write_seed_report,
)
from tests.trainer.configs import compose_cfg

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "examples" / "sorl"))
import study  # noqa: E402


def test_t_interval_by_hand():
    # values 0.2, 0.4, 0.9: mean 0.5, sample sd sqrt(((-.3)^2 + (-.1)^2 + .4^2) / 2) = sqrt(0.13), t(0.975, 2) = 4.303
    mean, half = t_interval([0.2, 0.4, 0.9])
    assert mean == pytest.approx(0.5)
    assert half == pytest.approx(4.303 * math.sqrt(0.13) / math.sqrt(3))
    assert t_interval([0.7]) == (0.7, 0.0)
    with pytest.raises(ValueError, match="at least one"):
        t_interval([])


def test_aggregate_groups_clips_and_keeps_seed_values():
    rows = [{"variant": v, "num_steps": 1, "success_rate": s} for v, s in
            (("a", 1.0), ("a", 0.9), ("a", 0.2), ("b", 0.0), ("b", 0.0))]
    a, b = aggregate_seeds(rows, ["variant", "num_steps"])
    assert (a["variant"], a["n"], a["values"]) == ("a", 3, [1.0, 0.9, 0.2])
    assert a["high"] == 1.0 and a["low"] == 0.0  # clipped to [0, 1]
    assert (b["mean"], b["low"], b["high"]) == (0.0, 0.0, 0.0)
    with pytest.raises(KeyError, match="success_rate"):
        aggregate_seeds([{"variant": "a", "num_steps": 1}], ["variant", "num_steps"])


def test_seed_report_files(tmp_path):
    rows = [{"v": v, "num_steps": m, "success_rate": s} for v in ("x", "y") for m in (1, 2, 4) for s in (0.1, 0.3)]
    paths = write_seed_report(aggregate_seeds(rows, ["v", "num_steps"]), tmp_path, series_keys=["v"],
                              prefix="r", title="t", notes="n")
    with paths["csv"].open() as file:
        read = list(csv.DictReader(file))
    assert len(read) == 6 and read[0]["values"] == "0.1 0.3"
    assert "| 1 | 0.20 [0.00, 1.00] | 0.20 [0.00, 1.00] |" in paths["markdown"].read_text()
    assert paths["markdown"].read_text().endswith("\n![t](r.png)\n")  # the page shows its plot, beside it
    assert matplotlib.image.imread(paths["plot"]).shape[-1] in (3, 4)


def _write_rows(path, rows):
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=["num_steps", "num_samples", "success_rate", "num_episodes"])
        writer.writeheader()
        writer.writerows([{"num_episodes": 50, **row} for row in rows])


def test_fidelity_report_only_reads_runs_and_names_missing_ones(tmp_path, capsys):
    runs, authors = tmp_path / "runs", tmp_path / "authors"
    for seed, success in ((0, 1.0), (1, 0.5)):
        _write_rows(runs / "reference" / f"seed{seed}" / "scaling" / "scaling.csv",
                    [{"num_steps": m, "num_samples": n, "success_rate": success} for n in (1, 8) for m in (1, 2)])
    grid = [(m, n) for m in (1, 2, 4, 8, 16) for n in (1, 4, 8, 16)]
    for seed, success in ((0, 0.9), (1, 0.5)):  # complete authors' runs
        _write_rows(authors / f"seed{seed}.csv", [{"num_steps": m, "num_samples": n, "success_rate": success}
                                                  for m, n in grid])
    _write_rows(authors / "seed2.csv", [{"num_steps": 1, "num_samples": 1, "success_rate": 0.0}])  # unfinished
    study.main(["fidelity", "--runs", str(runs), "--authors", str(authors), "--out", str(tmp_path / "out"),
                "--variants", "reference", "--seeds", "0", "1", "2", "--report-only"])
    printed = capsys.readouterr().out
    assert "missing: " in printed and "seed2" in printed
    text = (tmp_path / "out" / "fidelity.md").read_text()
    assert "seeds 0, 1, evaluated" in text  # the unfinished authors' run is left out
    assert "| 1 | 1 | 1.00 / 0.50 | 0.90 / 0.50 | 1/2 |" in text
    assert "variant=authors, num_samples=8" in text


def test_fisher_exact_by_hand():
    # [[1, 2], [0, 5]]: margins 3 / 5 and 1 event; P(x=1) = 3/8, P(x=0) = 5/8
    assert fisher_exact(1, 2, 0, 5) == pytest.approx((3 / 8, 3 / 8))
    # [[2, 1], [0, 5]]: P(0) = 10/28, P(1) = 15/28, P(2) = 3/28
    assert fisher_exact(2, 1, 0, 5) == pytest.approx((3 / 28, 3 / 28))
    # [[0, 3], [2, 3]]: P(0) = 10/28, P(1) = 15/28, P(2) = 3/28; two-sided P(0) + P(2), one-sided P(x >= 0) = 1
    assert fisher_exact(0, 3, 2, 3) == pytest.approx((13 / 28, 1.0))
    with pytest.raises(ValueError, match="counts >= 0"):
        fisher_exact(-1, 1, 1, 1)


def test_collapse_report_counts_runs_by_the_declared_rule(tmp_path):
    runs, authors = tmp_path / "runs", tmp_path / "authors"
    grid = [(m, n) for m in (1, 2, 4, 8) for n in (1, 4, 8, 16)]

    def rates(drop: dict) -> list[dict]:
        return [{"num_steps": m, "num_samples": n, "success_rate": drop.get((m, n), 0.9 if m < 8 else 0.1)}
                for m, n in grid]

    _write_rows(runs / "reference" / "seed0" / "scaling" / "scaling.csv", rates({(1, 8): 0.25}))  # collapsed
    _write_rows(runs / "reference" / "seed1" / "scaling" / "scaling.csv", rates({(1, 8): 0.26}))  # not: > 0.25
    _write_rows(runs / "reference" / "seed2" / "scaling" / "scaling.csv",
                rates({(4, 1): 0.74, (4, 16): 0.0}))  # not: its N = 1 was below 0.75
    _write_rows(runs / "reference" / "seed3" / "scaling" / "scaling.csv", rates({(8, 4): 0.0}))  # not: M = 8
    for seed in range(3):
        _write_rows(authors / f"seed{seed}.csv", rates({}))
    study.main(["collapse", "--runs", str(runs), "--authors", str(authors), "--out", str(tmp_path / "out"),
                "--variants", "reference"])
    text = (tmp_path / "out" / "collapse.md").read_text()
    assert "| reference | 0, 1, 2, 3 | 1 of 4 | 0: M=1 N=8 0.25 / 0.90 |" in text
    assert "| authors | 0, 1, 2 | 0 of 3 | - |" in text
    two, one = fisher_exact(1, 3, 0, 3)
    assert f"| reference | 1 / 4 | 0 / 3 | {two:.3f} | {one:.3f} |" in text


def test_wilson_interval_by_hand():
    # 45 of 50: centre (0.9 + 1.96^2 / 100) / (1 + 1.96^2 / 50), half-width 1.96 / (1 + 1.96^2 / 50) * sqrt(...)
    z = 1.96
    centre = (0.9 + z * z / 100) / (1 + z * z / 50)
    half = z / (1 + z * z / 50) * (0.9 * 0.1 / 50 + z * z / 10_000) ** 0.5
    assert wilson_interval(0.9, 50) == pytest.approx((centre - half, centre + half))
    assert wilson_interval(1.0, 50)[1] == 1.0 and wilson_interval(0.0, 50)[0] == 0.0
    with pytest.raises(ValueError, match="n >= 1"):
        wilson_interval(0.5, 0)


def test_verifier_report_picks_the_rule_on_tuning_seeds_and_judges_it_on_the_others(tmp_path):
    runs = tmp_path / "runs"

    def write(seed: int, rule: str, rates: dict) -> None:
        finished = runs / "reference" / f"seed{seed}" / "scaling" / "scaling.csv"  # only finished runs count
        _write_rows(finished, [{"num_steps": 1, "num_samples": 1, "success_rate": 0.0}])
        _write_rows(runs / "reference" / f"seed{seed}" / "verifier" / rule.replace(":", "_") / "scaling.csv",
                    [{"num_steps": m, "num_samples": n, "success_rate": v} for (m, n), v in rates.items()])

    # N = 1 at 0.9 (Wilson 95% low 0.786 over 50 episodes) at M = 1, 0.6 (low 0.46) at M = 2
    for seed in (0, 1, 2):
        write(seed, "argmax", {(1, 1): 0.9, (2, 1): 0.6, (1, 4): 0.2 if seed < 2 else 0.8, (2, 4): 0.7})
        write(seed, "lcb:1", {(1, 4): 0.8 if seed else 0.95, (2, 4): 0.5})  # 0.8 >= 0.786: not harmed
    write(3, "argmax", {(1, 1): 0.9, (2, 1): 0.6})  # a run whose lcb:1 is missing: lcb:1 is not judged
    (runs / "reference" / "seed4" / "verifier" / "argmax").mkdir(parents=True)  # unfinished: left out
    study.main(["verifier", "--runs", str(runs), "--authors", str(tmp_path / "none"), "--out", str(tmp_path / "out"),
                "--variants", "reference", "--rules", "lcb:1", "--tune-seeds", "0", "--num-steps", "1", "2",
                "--num-samples", "1", "4", "--report-only"])
    text = (tmp_path / "out" / "verifier.md").read_text()
    assert "| `argmax` | 1 | 0.450 |" in text and "| `lcb:1` | 0 | 0.725 |" in text
    assert "Picked on the tuning runs: `lcb:1`." in text
    assert "held out: reference seed 1, reference seed 2, reference seed 3." in text
    assert "| `argmax` | 1 / 0 / 0 | M=2 N=4: 0.70 vs 0.60 | no |" in text  # seed 3 has no N = 4 cell: 0 harmed
    assert "`lcb:1` (picked)" not in text  # seed 3 lacks it: not judged until every held-out run has it

    write(3, "lcb:1", {(1, 4): 0.9, (2, 4): 0.7})
    study.main(["verifier", "--runs", str(runs), "--authors", str(tmp_path / "none"), "--out", str(tmp_path / "out"),
                "--variants", "reference", "--rules", "lcb:1", "--tune-seeds", "0", "--num-steps", "1", "2",
                "--num-samples", "1", "4", "--report-only"])
    text = (tmp_path / "out" / "verifier.md").read_text()
    assert "| `lcb:1` (picked) | 0 / 0 / 0 | M=2 N=4: 0.57 vs 0.60 | no |" in text  # (a) met, (b) not
    # the noise floor over the 3 held-out runs (N = 1 at 0.9 and 0.6, one N > 1 cell each), from chance_of_harm
    floor = [chance_of_harm(rate, 50, 1) for rate in (0.9, 0.6) * 3]
    expected, none = sum(e for e, _ in floor), math.prod(z for _, z in floor)
    assert f"would show {expected:.1f} harmed cells over these held-out runs by chance, and none at all with " \
           f"probability {none:.2f}" in text


def test_chance_of_harm_is_nothing_for_a_certain_outcome_and_grows_with_the_cells():
    assert chance_of_harm(0.0, 50, 3) == (0.0, 1.0) and chance_of_harm(1.0, 50, 3) == (0.0, 1.0)
    one, three = chance_of_harm(0.8, 50, 1), chance_of_harm(0.8, 50, 3)
    assert three[0] == pytest.approx(3 * one[0]) and three[1] < one[1]
    # more than a one-sided 2.5%: the interval allows for the N = 1 cell's noise only, and the other cell has its own
    assert 0.025 < one[0] < 0.1


def test_sequential_screening_report_shows_each_settings_rise(tmp_path):
    runs = tmp_path / "runs"
    rates = {1: 0.2, 2: 0.3, 4: 0.5, 8: 0.4, 16: 0.1}  # a rise of 0.3 (M = 4 over M = 1)
    _write_rows(runs / "cube-3x128" / "seed0" / "eval_step15000" / "scaling.csv",
                [{"num_steps": m, "num_samples": n, "success_rate": v} for m, v in rates.items() for n in (1, 4)])
    study.main(["sequential", "--runs", str(runs), "--out", str(tmp_path / "out"), "--report-only"])
    text = (tmp_path / "out" / "sequential_scaling.md").read_text()
    assert "| ours | cube | 3x128 | 15000 | 0 | 0.20 / 0.30 / 0.50 / 0.40 / 0.10 | +0.30 |" in text
    assert "task.generate.noise=0.1" in text  # the declared grid is written on the page
    assert "| ours | cube-3x128 | 15000 | 4 | 0.20 | 0.30 | 0.50 | 0.40 | 0.10 |" in text  # every cell, a row per run
    for figure in ("sequential_scaling.png",):  # no run reached the larger budget: no best-of-N figure
        assert f"]({figure})" in text and matplotlib.image.imread(tmp_path / "out" / figure).shape[-1] in (3, 4)
    assert "sequential_extrapolation.png" not in text


def test_sequential_runs_the_authors_code_on_candidates_only_with_the_runs_settings(tmp_path, monkeypatch):
    runs, jobs = tmp_path / "runs", []
    for setting, rates in (("cube-3x128", {1: 0.2, 4: 0.5, 8: 0.4}), ("scene-3x128", {1: 0.5, 4: 0.55, 8: 0.3}),
                           ("pointmaze_noise0.1-3x128", {1: 0.9, 4: 0.5, 8: 0.1})):
        run = runs / setting / "seed0"
        _write_rows(run / "eval_step15000" / "scaling.csv",
                    [{"num_steps": m, "num_samples": 1, "success_rate": v} for m, v in rates.items()])
        (run / ".hydra").mkdir(parents=True)
        task = {"cube": ["ogbench=cube-single-play"], "scene": ["ogbench=scene-play"],
                "pointmaze_noise0.1": ["task.generate.noise=0.1"]}[setting.split("-")[0]]
        config = compose_cfg([f"output_dir={run}", *task, "network=small", "task.generate.enabled=true",
                              "task.generate.num_episodes=300", "task.dataset_dir=data_cache/generated"])
        OmegaConf.save(OmegaConf.create(config), run / ".hydra" / "config.yaml")
    _write_rows(runs / "authors" / "cube-3x128" / "seed0" / "step15000.csv",
                [{"num_steps": m, "num_samples": 1, "success_rate": v} for m, v in {1: 0.1, 4: 0.3, 8: 0.2}.items()])
    monkeypatch.setattr(study, "_pool", lambda job_list, workers: jobs.extend(job_list))
    study.main(["sequential", "--runs", str(runs), "--out", str(tmp_path / "out"), "--python", "/jax/python",
                "--reference", "/their/SORL", "--num-steps", "1", "4", "8"])
    authors = [command for command, _, _ in jobs if "scripts/authors_reference_run.py" in command]
    assert len(authors) == 1  # scene's rise (+0.05) is under the bar; cube's (+0.30) is a candidate
    command = " ".join(authors[0])
    assert "--env-name=cube-single-play-singletask-task2-v0" in command and "--steps=15000" in command
    assert "cube-single-play-v0-300ep-defaultsteps-seed0" in command  # the run's own generated data
    for flag in ("--set=actor_layer_size=128", "--set=actor_num_layers=3", "--set=value_layer_size=128",
                 "--set=q_loss_coef=10.0", "--set=alpha=", "--set=discount=0.99", "--set=grad_clip_norm="):
        assert flag in command, flag
    assert "--eval-at 15000 " in command and "/authors/cube-3x128/seed0/step{step}.csv" in command
    text = (tmp_path / "out" / "sequential_scaling.md").read_text()
    assert "| authors | cube | 3x128 | 15000 | 0 | 0.10 / 0.30 / 0.20 | +0.20 |" in text
    jobs.clear()  # --authors-on all: every screened setting, not only the candidates
    study.main(["sequential", "--runs", str(runs), "--out", str(tmp_path / "out"), "--python", "/jax/python",
                "--reference", "/their/SORL", "--num-steps", "1", "4", "8", "--authors-on", "all"])
    authors = [" ".join(command) for command, _, _ in jobs if "scripts/authors_reference_run.py" in command]
    assert len(authors) == 2 and "--env-name=scene-play-singletask-task2-v0" in authors[1]
    # the pointmaze's separate Adams are not theirs: named on the page, not run, and the study goes on
    text = (tmp_path / "out" / "sequential_scaling.md").read_text()
    assert "Not run by the authors' code (pointmaze_noise0.1-3x128: " in text
    assert "optim.optimizer_mode=separate, loss.detach_next_action=true (theirs: reference, false)" in text
    jobs.clear()  # --seeds 0 1 2: the other seeds of both codes go to the candidate that stays, and only there
    for seed in (1, 2):  # our seeds' settings, as their training would have written them
        (runs / "cube-3x128" / f"seed{seed}" / ".hydra").mkdir(parents=True)
        (runs / "cube-3x128" / f"seed{seed}" / ".hydra" / "config.yaml").write_bytes(
            (runs / "cube-3x128" / "seed0" / ".hydra" / "config.yaml").read_bytes())
    study.main(["sequential", "--runs", str(runs), "--out", str(tmp_path / "out"), "--python", "/jax/python",
                "--reference", "/their/SORL", "--num-steps", "1", "4", "8", "--seeds", "0", "1", "2"])
    trained = [Path(next(a for a in c if a.startswith("hydra.run.dir=")).split("=", 1)[1]).relative_to(runs.resolve())
               for c, _, _ in jobs if "examples/sorl/train.py" in c]
    assert sorted(str(t) for t in trained if t.name != "seed0") == ["cube-3x128/seed1", "cube-3x128/seed2"]
    assert len([t for t in trained if t.name == "seed0"]) == len(study.SEQUENTIAL_TASKS) * len(study.SEQUENTIAL_NETWORKS)
    authors = [" ".join(c) for c, _, _ in jobs if "scripts/authors_reference_run.py" in c]
    assert [a.split("--seed=")[1][0] for a in authors] == ["0", "1", "2"] and all("cube" in a for a in authors)
    assert "--seeds 0 1 2 --python <jax venv>/bin/python" in (tmp_path / "out" / "sequential_scaling.md").read_text()
    # our seed 2 not started yet (no settings for the authors' run to take): both codes' seed 2 are named as not run
    (runs / "cube-3x128" / "seed2" / ".hydra" / "config.yaml").unlink()
    study.main(["sequential", "--runs", str(runs), "--out", str(tmp_path / "out"), "--python", "/jax/python",
                "--reference", "/their/SORL", "--num-steps", "1", "4", "8", "--seeds", "0", "1", "2", "--report-only"])
    missing = (tmp_path / "out" / "sequential_scaling.md").read_text().split("Not evaluated yet: ")[1].split(".\n")[0]
    assert "ours cube-3x128 seed 2 at 15000" in missing and "authors cube-3x128 seed 2 at 15000" in missing


def test_the_confirmation_needs_both_codes_rising_over_their_seeds():
    def rows(code, rises_per_seed):
        return [{"code": code, "task": "cube", "network": "3x128", "step": 40000, "seed": seed, "num_samples": 1,
                 "num_steps": m, "success_rate": rate} for seed, rise in enumerate(rises_per_seed)
                for m, rate in ((1, 0.1), (4, 0.1 + rise), (8, 0.1))]
    assert study.confirmation(rows("ours", [0.2])) == []  # one seed: screening, nothing to confirm
    both = study.confirmation(rows("ours", [0.20, 0.22, 0.24]) + rows("authors", [0.10, 0.12, 0.14]))
    # the rise is M = 4 over M = 1; the t interval of 3 seeds uses t(2) = 4.303: 0.22 +- 4.303 * 0.02 / sqrt(3)
    assert both[-1] == ("| cube-3x128 | 40000 | ours: +0.20 / +0.22 / +0.24, mean +0.22 [0.17, 0.27]; authors: +0.10 / "
                        "+0.12 / +0.14, mean +0.12 [0.07, 0.17] | yes |")
    one_fails = study.confirmation(rows("ours", [0.20, 0.22, 0.24]) + rows("authors", [0.3, -0.1, 0.1]))
    assert one_fails[-1].endswith("| no |")  # the authors' interval holds 0
    assert study.confirmation(rows("ours", [0.20, 0.22, 0.24]))[-1].endswith("| no |")  # their code is the judge
    one_seed = study.confirmation(rows("ours", [0.20, 0.22, 0.24]) + rows("authors", [0.3]))[-1]
    assert "authors: +0.30, mean +0.30 (one seed, no interval) | no |" in one_seed
    wide = study.confirmation(rows("ours", [0.9, 0.46, 0.8]) + rows("authors", [0.98, 0.82, 0.94]))[-1]
    assert "mean +0.72 [0.15, 1.00]" in wide and "mean +0.91 [0.71, 1.00]" in wide  # shown within [-1, 1]


def test_the_authors_settings_refuse_what_their_code_cannot_run():
    config = OmegaConf.create(compose_cfg(["output_dir=.", "optim.optimizer_mode=separate",
                                           "network.actor_hidden=[64,32]"]))
    with pytest.raises(ValueError, match=r"optimizer_mode=separate.*network.actor_hidden=\[64, 32\]"):
        study.authors_settings(config)
    reference = OmegaConf.create(compose_cfg(["output_dir=.", "optim.optimizer_mode=reference", "loss.detach_next_action=false",
                                              "optim.grad_clip_norm=null"]))
    assert "grad_clip_norm=0.0" in study.authors_settings(reference)  # their 0.0 is no clipping


def test_the_authors_job_asks_only_for_the_steps_not_evaluated_yet(tmp_path):
    runs = tmp_path / "runs"
    run = runs / "cube-3x128" / "seed0"
    (run / ".hydra").mkdir(parents=True)
    config = compose_cfg([f"output_dir={run}", "ogbench=cube-single-play", "network=small"])
    OmegaConf.save(OmegaConf.create(config), run / ".hydra" / "config.yaml")
    args = argparse.Namespace(runs=runs, python="/jax/python", reference="/their/SORL", num_steps=[1, 4],
                              num_samples=[1])
    command, log, done = study._authors_jobs(args, run, "cube-3x128", 0, [15000, 40000])
    csvs = study._authors_csvs(runs, "cube-3x128", 0, [15000, 40000])
    assert "--steps=40000" in command and command[command.index("--eval-at") + 1:][:2] == ["15000", "40000"]
    assert (log.name, done) == ("authors.log", csvs[40000])
    assert f"--checkpoint={run.parent.parent / 'authors' / 'cube-3x128' / 'seed0' / 'agent_to40000.ckpt'}" in command
    _write_rows(csvs[40000], [{"num_steps": 1, "num_samples": 1, "success_rate": 0.5}])  # the 40k grid is there
    command, log, done = study._authors_jobs(args, run, "cube-3x128", 0, [15000, 40000])
    assert "--steps=15000" in command and command[command.index("--eval-at") + 1] == "15000"
    assert command[command.index("--eval-at") + 2].startswith("--out=")  # 15k only, and the 40k log is kept
    assert (log.name, done) == ("authors_step15000.log", csvs[15000])
    assert any(c.endswith("agent_to15000.ckpt") for c in command)  # not the 40k run's checkpoint, which is past 15k
    _write_rows(csvs[15000], [{"num_steps": 1, "num_samples": 1, "success_rate": 0.5}])
    assert study._authors_jobs(args, run, "cube-3x128", 0, [15000, 40000])[2].is_file()  # all there: skipped
