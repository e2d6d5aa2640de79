"""A test cell from the real deploy/ files: certificates, localized configs, the router process.

The deploy configs name container paths (`/etc/salat/...`, `tls/router:7447`); `localize`
rewrites exactly those into a temporary folder and a free loopback port, and fails if one
of them is no longer in the file (so the tests always run the shipped configs).

Run as a script, this module is the server-side stand-in for what `salat serve` does not
host yet (teleop ingest and the train queryable), see `teleop_server`.
"""

from __future__ import annotations

import json
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import zenoh

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
CLI = "import sys; from salat_service.cli import main; sys.exit(main())"
ROLES = ("server", "robot", "teleop", "ops")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_certs(folder: Path) -> Path:
    """Run deploy/make-certs.sh into `folder`."""
    subprocess.run(
        ["sh", str(DEPLOY / "make-certs.sh"), str(folder)], check=True, capture_output=True
    )
    return folder


def localize(name: str, folder: Path, certs: Path, port: int) -> Path:
    """deploy/<name>.json5 with its cert, dictionary and endpoint paths made local."""
    text = (DEPLOY / f"{name}.json5").read_text()
    users = folder / "users.txt"
    if not users.exists():
        shutil.copy(DEPLOY / "users.txt", users)
    swaps = {"/etc/salat/certs": str(certs)}
    if name == "router":
        swaps |= {"/etc/salat/users.txt": str(users), "tls/0.0.0.0:7447": f"tls/127.0.0.1:{port}"}
    else:
        swaps["tls/router:7447"] = f"tls/localhost:{port}"
    for old, new in swaps.items():
        assert old in text, f"deploy/{name}.json5 no longer mentions {old}"
        text = text.replace(old, new)
    path = folder / f"{name}.json5"
    path.write_text(text)
    return path


def wait_port(port: int, proc: subprocess.Popen, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while True:
        assert proc.poll() is None, proc.communicate()[0]
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)


def start_router(config: Path, port: int) -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, "-c", CLI, "router", "--config", str(config)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    wait_port(port, proc)
    return proc


def stop(proc: subprocess.Popen, timeout: float = 10.0) -> str:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=timeout)
    return out or ""


class Cell:
    """Certificates, the localized configs of every role, and a running router."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.port = free_port()
        self.certs = make_certs(folder / "certs")
        self.configs = {
            name: localize(name, folder, self.certs, self.port) for name in ("router", *ROLES)
        }
        self.router = start_router(self.configs["router"], self.port)

    def zconfig(self, role: str) -> zenoh.Config:
        return zenoh.Config.from_file(str(self.configs[role]))

    def open(self, role: str) -> zenoh.Session:
        return zenoh.open(self.zconfig(role))

    def close(self) -> str:
        return stop(self.router)


# ---------------------------------------------------------------------------- script
def teleop_server(config: str, skills_dir: str, data_dir: str, seen_file: str) -> None:
    """The server-side process of the teleop and train tests.

    As the `server` role: a `TeleopService` on the skills of `skills_dir` storing into
    `data_dir`, a queryable on `salat/skills/*/train` that answers `{"status": "received"}`,
    and a subscriber on `salat/**`. Every train query and every publication it gets is
    appended to `seen_file` (JSON lines), so a test can tell what crossed the router.
    """
    from salat_service.errors import ConfigError
    from salat_service.skills import load_skills
    from salat_service.store import DemoStore
    from salat_service.teleop import TeleopService
    from salat_service.wire import Keys, pack

    specs = load_skills(skills_dir)
    keys = Keys()
    lock = threading.Lock()

    def spec(name: str):
        if name not in specs:
            raise ConfigError(f"unknown skill {name!r}")
        return specs[name]

    def record(kind: str, key: str) -> None:
        with lock, open(seen_file, "a") as f:
            f.write(json.dumps({"kind": kind, "key": key}) + "\n")

    def on_train(query: zenoh.Query) -> None:
        record("train", str(query.key_expr))
        with query:
            query.reply(query.key_expr, pack({"status": "received"}))

    stopped = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stopped.set())
    with (
        DemoStore(data_dir) as store,
        zenoh.open(zenoh.Config.from_file(config)) as session,
        TeleopService(session, spec, store, keys=keys),
        session.declare_queryable(keys.train("*"), on_train),
        session.declare_subscriber("salat/**", lambda s: record("put", str(s.key_expr))),
    ):
        print("ready", flush=True)
        stopped.wait()


if __name__ == "__main__":
    teleop_server(*sys.argv[1:])
