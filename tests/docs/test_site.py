"""The documentation site builds with ``mkdocs build --strict``, offline, and a broken link or reference fails it."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def build(tmp_path: Path, docs_dir: Path | None = None) -> subprocess.CompletedProcess:
    """``mkdocs build --strict`` of this repository's site (or of a copy of its pages) into ``tmp_path/site``."""
    config = ROOT / "mkdocs.yml"
    if docs_dir is not None:
        config = tmp_path / "mkdocs.yml"
        config.write_text(f"INHERIT: {ROOT / 'mkdocs.yml'}\ndocs_dir: {docs_dir}\n")
    return subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(config), "-d", str(tmp_path / "site")],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
        # mkdocstrings' paths are relative to the config file, which may be a copy elsewhere: the sources by path
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1",
             "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "examples" / "sorl")])},
    )  # fmt: skip


def test_site_builds_strict_with_api_reference_and_tutorial_outputs(tmp_path):
    run = build(tmp_path)
    assert run.returncode == 0, run.stderr[-5000:]
    site = tmp_path / "site"
    api = (site / "api/objectives/index.html").read_text()
    assert 'id="torchrl_sorl.objectives.sorl.SORLLoss"' in api
    assert 'href="../modules/#torchrl_sorl.modules.actors.ShortcutActor"' in api  # a Sphinx role, now a link
    modules = (site / "api/modules/index.html").read_text()
    for path in ("actors.ShortcutActor", "actors.BestOfNActor", "networks.ShortcutNet", "networks.make_sorl_critic"):
        assert f'id="torchrl_sorl.modules.{path}"' in modules
    tutorial = (site / "tutorials/loss_in_your_loop/index.html").read_text()
    assert "updater.step" in tutorial and "loss(batch) terms" in tutorial  # the script and its recorded output
    assert (site / "tutorials/output/scaling_success_vs_steps.png").is_file()
    assert "fonts.googleapis.com" not in (site / "index.html").read_text()  # nothing fetched when read offline


def test_a_broken_link_and_a_broken_reference_fail_the_build(tmp_path):
    docs = shutil.copytree(ROOT / "docs", tmp_path / "docs")
    with (docs / "architecture.md").open("a") as page:
        page.write("\nSee [a page that does not exist](nowhere.md) and [`SORLLoss`][torchrl_sorl.objectives.sorl.NoSuch].\n")
    run = build(tmp_path, docs)
    assert run.returncode != 0
    assert "nowhere.md" in run.stderr and "torchrl_sorl.objectives.sorl.NoSuch" in run.stderr, run.stderr[-3000:]
