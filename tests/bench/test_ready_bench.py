"""`salat bench ready` clones the checkout and times `make run` until its skills are ready.

The clone reuses this interpreter's environment (`--venv`), so the test does not install
one; the skill is a docker skill with a TP-GMM model that the server trains at start from
six synthetic demonstrations.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from helpers.service import LINE, write_skill

from salat_service.cli.bench_ready import run_ready_bench
from salat_service.errors import ConfigError
from salat_service.skills.library import SkillLibrary
from salat_service.skills.spec import load_skill

REPO = Path(__file__).resolve().parents[2]
VENV = Path(sys.prefix)

pytestmark = pytest.mark.skipif(
    shutil.which("make") is None
    or shutil.which("git") is None
    or not (REPO / ".git").exists()
    or not (VENV / "bin/salat").is_file(),
    reason="needs make, git, a git checkout and the salat script of this environment",
)


def test_make_run_of_a_clone_is_timed_until_its_skill_is_ready(tmp_path: Path) -> None:
    quick = {
        **LINE,
        "name": "docker",
        "n_steps": 30,
        "model": {"kind": "tpgmm", "settings": {"n_components": 3}},
        "training": {"source": "synthetic:docker", "n_demos": 6},
    }
    folder = write_skill(tmp_path / "skills", quick)
    data = tmp_path / "data"
    args = f"--skills-dir {tmp_path / 'skills'} --data-dir {data} --no-progress"
    log: list[str] = []
    clone = tmp_path / "clone"
    times = run_ready_bench(
        repo=REPO, clone=clone, venv=VENV, args=args, poll=0.2, timeout=300, log=log.append
    )
    head = subprocess.run(
        ["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    )
    assert times.commit == head.stdout.strip() and times.installed is None
    assert list(times.skills) == ["docker"] and times.total == times.skills["docker"] > 0
    assert f"| docker ready | **{times.total:.0f}** |" in times.table()
    assert any(line.endswith("docker ready") for line in log)
    # The server trained the skill's first version, and the clone is gone with the server.
    assert SkillLibrary({"docker": load_skill(folder)}, data).versions("docker") == [1]
    assert not clone.exists()


def test_a_clone_folder_that_exists_or_a_folder_that_is_no_checkout_is_refused(
    tmp_path: Path,
) -> None:
    with pytest.raises(ConfigError, match="exists already; name a new folder"):
        run_ready_bench(repo=REPO, clone=tmp_path)
    with pytest.raises(ConfigError, match=f"cannot clone {tmp_path}"):
        run_ready_bench(repo=tmp_path, clone=tmp_path / "clone")
