"""`salat bench ready`: time from `make run` on a fresh clone to every skill answering ready.

What a new user waits for: the bench clones the checkout (`git clone`, so only what is
committed), runs `make run` in the clone (which makes its `.venv`, installs the package
and starts `salat serve`, training every shipped skill that has no version), and asks the
server for its skills through Zenoh every `--poll` seconds, from one client session, so
that the polling itself costs next to nothing. It reports when the environment was
installed (make's stamp file appeared) and when each skill first answered `ready`, then
stops the server with SIGTERM to `make` and removes the clone.

The paper's data are found as the checkout finds them (`$SALAT_PAPER_DATA`, else
`<checkout>/../shared/...`) and handed to the clone by `$SALAT_PAPER_DATA`, so that the
clone may live anywhere. `--venv` reuses an installed environment instead of making one
(then it is not a fresh clone's time; the tests use it).
"""

from __future__ import annotations

import argparse
import os
import shlex
import shutil
import signal
import subprocess
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ..errors import ConfigError
from ..network.client import SkillClient
from ..network.config import free_port
from ..network.wire import WireError
from ..tasks.dataset import DATA_ENV, default_data_root

__all__ = ["ReadyTimes", "register", "run_ready_bench"]

STAMP = ".installed"  # the Makefile's: `$(VENV)/.installed` once the package is installed


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `salat bench ready`."""
    p = subparsers.add_parser(
        "ready", help="time from `make run` on a fresh clone to every skill answering ready"
    )
    p.add_argument(
        "--repo",
        default=str(Path(__file__).resolve().parents[2]),
        help="the git checkout to clone (default: this package's)",
    )
    p.add_argument("--clone", help="where to clone it, removed afterwards (default: a temp folder)")
    p.add_argument("--venv", help="reuse this installed environment (not a fresh clone's time)")
    p.add_argument("--args", default="", help="more `salat serve` options (make's ARGS)")
    p.add_argument("--poll", type=float, default=1.0, help="seconds between polls (1)")
    p.add_argument("--timeout", type=float, default=1800.0, help="give up after [s] (1800)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    times = run_ready_bench(
        repo=Path(args.repo),
        clone=None if args.clone is None else Path(args.clone),
        venv=None if args.venv is None else Path(args.venv),
        args=args.args,
        poll=args.poll,
        timeout=args.timeout,
        log=print,
    )
    print(times.table())
    return 0


@dataclass(frozen=True)
class ReadyTimes:
    """What a `make run` from a fresh clone took.

    Attributes:
        installed: Seconds until the environment was installed; `None` with `--venv`.
        skills: Each skill's seconds until it first answered `ready`, in that order.
        commit: The commit that was cloned.
    """

    installed: float | None
    skills: dict[str, float]
    commit: str

    @property
    def total(self) -> float:
        """Seconds until the last skill was ready."""
        return max(self.skills.values())

    def table(self) -> str:
        """A Markdown table of the steps, the last one in bold."""
        lines = [f"`make run` of a fresh clone of {self.commit}", "", "| step | after [s] |"]
        lines.append("| --- | ---: |")
        if self.installed is not None:
            lines.append(f"| `.venv` made and the package installed | {self.installed:.0f} |")
        for name, seconds in self.skills.items():
            shown = f"**{seconds:.0f}**" if seconds == self.total else f"{seconds:.0f}"
            lines.append(f"| {name} ready | {shown} |")
        return "\n".join(lines)


def run_ready_bench(
    *,
    repo: Path,
    clone: Path | None = None,
    venv: Path | None = None,
    args: str = "",
    poll: float = 1.0,
    timeout: float = 1800.0,
    log: Callable[[str], None] = lambda _: None,
) -> ReadyTimes:
    """Clone `repo`, `make run` there until every skill is ready, stop it (module docstring).

    Raises:
        ConfigError: `repo` is not a git checkout, the clone folder exists, `make` is
            missing, the server stopped, a skill failed to train, or not every skill
            was ready within `timeout`.
    """
    if poll <= 0 or timeout <= 0:
        raise ConfigError("--poll and --timeout must be positive")
    if shutil.which("make") is None or shutil.which("git") is None:
        raise ConfigError("salat bench ready needs make and git")
    if clone is not None and clone.exists():
        raise ConfigError(f"{clone} exists already; name a new folder for the clone")
    where = clone or Path(tempfile.mkdtemp(prefix="salat-ready-")) / "clone"
    try:
        commit = _clone(repo, where)
        log(f"cloned {repo} at {commit} into {where}")
        installed, skills = _time_make_run(where, venv, args, poll, timeout, log)
        return ReadyTimes(installed, skills, commit)
    finally:
        shutil.rmtree(where if clone is not None else where.parent, ignore_errors=True)


def _clone(repo: Path, where: Path) -> str:
    """`git clone` of `repo` into `where`; returns the short commit."""
    done = subprocess.run(
        ["git", "clone", "-q", str(repo), str(where)], capture_output=True, text=True
    )
    if done.returncode != 0:
        raise ConfigError(f"cannot clone {repo}: {done.stderr.strip()}")
    head = subprocess.run(
        ["git", "-C", str(where), "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    )
    return head.stdout.strip()


def _time_make_run(
    where: Path, venv: Path | None, args: str, poll: float, timeout: float, log: Callable
) -> tuple[float | None, dict[str, float]]:
    """Run `make run` in the clone and poll it; SIGTERM to make at the end."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cmd = ["make", "-s", "run", f"ARGS=--listen {endpoint} {args}".strip()]
    stamp = where / ".venv" / STAMP
    if venv is not None:  # `-o`: make must not reinstall the environment it is given
        stamp = venv / STAMP
        cmd[2:2] = ["-o", str(stamp), f"VENV={venv}"]
    env = dict(os.environ)
    paper = default_data_root()
    if paper is not None:
        env[DATA_ENV] = str(paper)
    output = where / "make-run.log"  # removed with the clone
    log(f"running {shlex.join(cmd)} (its output in {output})")
    started = time.monotonic()
    with output.open("w") as out:
        proc = subprocess.Popen(
            cmd,
            cwd=where,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # its own group: the server's signals never reach this one
        )
    installed: float | None = None
    skills: dict[str, float] = {}
    client: SkillClient | None = None
    try:
        while True:
            time.sleep(poll)
            now = time.monotonic() - started
            if proc.poll() is not None:
                raise ConfigError(f"`make run` ended ({proc.returncode}): {_tail(output)}")
            if now > timeout:
                raise ConfigError(f"not every skill was ready after {timeout:g} s: {skills}")
            if venv is None and installed is None and stamp.exists():
                installed = now
                log(f"{now:6.0f} s  environment installed")
            if venv is None and installed is None:
                continue
            client, listed = _skill_states(client, endpoint)
            for name, state in listed.items():
                if state == "failed":
                    raise ConfigError(f"skill {name} failed to train: {_tail(output)}")
                if state == "ready" and name not in skills:
                    skills[name] = now
                    log(f"{now:6.0f} s  {name} ready")
            if listed and len(skills) == len(listed):
                return installed, skills
    finally:
        if client is not None:
            client.close()
        _stop(proc)


def _skill_states(client: SkillClient | None, endpoint: str) -> tuple[SkillClient | None, dict]:
    """The client (made once the server listens) and each skill's state, `{}` till then."""
    try:
        client = client or SkillClient(connect=[endpoint], timeout=5.0)
        return client, {s["name"]: s["state"] for s in client.skills()}
    except WireError:  # not listening or not answering yet
        return client, {}


def _stop(proc: subprocess.Popen) -> None:
    """SIGTERM to make (it forwards it to the server it exec'd); SIGKILL to the group after."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)


def _tail(path: Path, lines: int = 20) -> str:
    """The last lines of a file, for an error message."""
    return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
