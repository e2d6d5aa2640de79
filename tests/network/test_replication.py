"""Replicas behind one router: model versions reach every replica, a late one catches up,
clients keep being answered while replicas are killed.

Topology: `salat router` with a plain tcp listener, and `salat serve` replicas `a`, `b`
(then `c`) as its clients, each with its own data folder, serving one small TP-GMM skill.
Where the test runs as root and `ip netns` works, every one of these processes runs in its
own network namespace with its own address (a veth pair to a bridge in the test's
namespace, 10.231.<n>.0/24: separate hosts as far as the network goes), and the tests'
ids say `[netns]`; elsewhere they are separate processes on 127.0.0.1 (`[loopback]`). The
test's clients connect to the router; a get with `QueryTarget.ALL` reaches every replica,
which is how each replica's own state is read.
"""

from __future__ import annotations

import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import zenoh
from helpers.server import CLI, QUERY, stop
from helpers.service import LINE, free_port, line_demos, write_skill

from salat_service.errors import ModelFormatError
from salat_service.network.client import SkillClient
from salat_service.network.config import session_config
from salat_service.network.wire import Keys, WireError, pack, unpack
from salat_service.skills.library import SkillLibrary
from salat_service.skills.spec import SkillSpec

SKILL = "reach"
SPEC = {
    **LINE,
    "name": SKILL,
    "model": {"kind": "tpgmm", "settings": {"n_components": 3}},
    "training": {"source": "synthetic:docker", "n_demos": 6, "seed": 1},
}
KEYS = Keys()
DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
HOSTS = ("router", "a", "b", "c")


def _netns_works() -> bool:
    if os.geteuid() != 0 or shutil.which("ip") is None:
        return False
    probe = f"salatprobe{os.getpid()}"
    if subprocess.run(["ip", "netns", "add", probe], capture_output=True).returncode:
        return False
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return True


TOPOLOGY = "netns" if _netns_works() else "loopback"


class Network:
    """A host per process: a network namespace each on a bridge, or 127.0.0.1 for all."""

    def __init__(self, topology: str) -> None:
        self.netns = topology == "netns"
        self.tag = str(os.getpid() % 100000)
        self.subnet = f"10.231.{random.randrange(1, 255)}"
        self.bridge = f"slbr{self.tag}"
        if self.netns:
            self._ip("link", "add", self.bridge, "type", "bridge")
            self._ip("addr", "add", f"{self.subnet}.1/24", "dev", self.bridge)
            self._ip("link", "set", self.bridge, "up")
            for name in HOSTS:
                ns, veth = self._ns(name), f"sl{self.tag}{name}"
                self._ip("netns", "add", ns)
                self._ip("link", "add", veth, "type", "veth", "peer", "name", "eth0", "netns", ns)
                self._ip("link", "set", veth, "master", self.bridge, "up")
                self._ip("-n", ns, "addr", "add", f"{self.address(name)}/24", "dev", "eth0")
                self._ip("-n", ns, "link", "set", "eth0", "up")
                self._ip("-n", ns, "link", "set", "lo", "up")

    def _ns(self, name: str) -> str:
        return f"salat{self.tag}-{name}"

    @staticmethod
    def _ip(*args: str) -> None:
        subprocess.run(["ip", *args], check=True, capture_output=True)

    def address(self, name: str) -> str:
        if not self.netns:
            return "127.0.0.1"
        return f"{self.subnet}.{HOSTS.index(name) + 2}"

    def run(self, name: str, *args: str) -> subprocess.Popen:
        """`salat <args>` on host `name` (`ip netns exec` execs it: the pid is salat's)."""
        wrap = ["ip", "netns", "exec", self._ns(name)] if self.netns else []
        return subprocess.Popen(
            [*wrap, sys.executable, "-c", CLI, *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )

    def close(self) -> None:
        if self.netns:
            for name in HOSTS:  # the veth pairs go with their namespaces
                subprocess.run(["ip", "netns", "del", self._ns(name)], capture_output=True)
            subprocess.run(["ip", "link", "del", self.bridge], capture_output=True)


@dataclass
class Cluster:
    root: Path
    network: Network
    endpoint: str
    router: subprocess.Popen
    replicas: dict[str, subprocess.Popen] = field(default_factory=dict)

    def start(self, name: str, *extra: str) -> subprocess.Popen:
        cmd = ["serve", "--mode", "client", "--connect", self.endpoint]
        cmd += ["--skills-dir", str(self.root / "skills"), "--data-dir", str(self.root / name)]
        keys = self.root / "keys"  # one trainer key for the cell, from deploy/make-keys.sh
        cmd += [
            "--signing-key",
            str(keys / "trainer.key"),
            "--trusted-key",
            str(keys / "trainer.pub"),
        ]
        # At the server's own priority: a test must not wait on a niced trainer.
        cmd += ["--server-id", name, "--no-progress", "--train-priority", "normal", *extra]
        proc = self.network.run(name, *cmd)
        self.replicas[name] = proc
        return proc

    def client(self, **kwargs: Any) -> SkillClient:
        return SkillClient(connect=[self.endpoint], **kwargs)

    def ask_all(self, key: str) -> list[dict[str, Any]]:
        """Every replica's answer on a key (a get with target ALL, no consolidation)."""
        with zenoh.open(session_config(mode="client", connect=[self.endpoint])) as s:
            replies = s.get(
                key,
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=5.0,
            )
            return [unpack(r.ok.payload.to_bytes(), max_bytes=1 << 30) for r in replies if r.ok]

    def current(self) -> dict[str, tuple[int, str]]:
        """Replica id → (version, sha256) of its current version of the skill."""
        answers = self.ask_all(KEYS.model(SKILL, "current"))
        return {a["server"]: (a["version"], a["sha256"]) for a in answers}

    def wait_for(self, names: set[str], what: Any, timeout: float = 120.0) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            current = self.current()
            if set(current) == names and what(current):
                return current
            for name in names:
                proc = self.replicas[name]
                assert proc.poll() is None, f"replica {name} died:\n{stop(proc)}"
            assert time.monotonic() < deadline, f"replicas never converged: {current}"
            time.sleep(0.1)


def wait_listening(host: str, port: int, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + 30
    while True:
        assert proc.poll() is None, proc.communicate()[0]
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return
        except OSError:
            assert time.monotonic() < deadline, f"nothing listens on {host}:{port}"
            time.sleep(0.05)


@pytest.fixture(scope="module", params=[TOPOLOGY])
def cluster(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Cluster]:
    root = tmp_path_factory.mktemp("replicas")
    subprocess.run(["sh", str(DEPLOY / "make-keys.sh"), str(root / "keys")], check=True)
    write_skill(root / "skills", SPEC)
    SkillLibrary({SKILL: SkillSpec.from_dict(SPEC)}, root / "a").train(SKILL, line_demos())
    shutil.copytree(root / "a", root / "b")  # both start from the same version 1
    network = Network(request.param)
    try:
        host = network.address("router")
        port = 7447 if network.netns else free_port()  # a fresh namespace has every port
        router = network.run("router", "router", "--listen", f"tcp/{host}:{port}")
        cluster = Cluster(root, network, f"tcp/{host}:{port}", router)
        try:
            wait_listening(host, port, router)
            for name in ("a", "b"):
                cluster.start(name, "--no-train")
            cluster.wait_for({"a", "b"}, lambda c: len(set(c.values())) == 1)
            if network.netns:  # each in a namespace of its own, not this process's
                here = os.readlink("/proc/self/ns/net")
                spaces = {
                    os.readlink(f"/proc/{p.pid}/ns/net")
                    for p in [router, *cluster.replicas.values()]
                }
                assert len(spaces) == 3 and here not in spaces
            yield cluster
        finally:
            for proc in cluster.replicas.values():
                stop(proc)
            stop(router)
    finally:
        network.close()


def test_a_retrained_version_reaches_the_other_replica(cluster: Cluster) -> None:
    before = cluster.current()
    assert {v for v, _ in before.values()} == {1}
    announced: list[dict[str, Any]] = []
    with (
        cluster.client(timeout=10) as ops,
        ops.session.declare_subscriber(
            KEYS.models(SKILL), lambda s: announced.append(unpack(s.payload.to_bytes()))
        ),
    ):
        time.sleep(0.3)  # the subscription reaches the router
        assert ops.request(KEYS.train(SKILL), pack({}))["status"] == "queued"
        after = cluster.wait_for(
            {"a", "b"}, lambda c: {v for v, _ in c.values()} == {2}, timeout=600
        )
        time.sleep(0.5)  # an import announced again (a loop) would arrive meanwhile
    assert len(set(after.values())) == 1  # the same version number and content everywhere
    ((_, sha),) = set(after.values())
    infos = cluster.ask_all(KEYS.info(SKILL))
    assert len(infos) == 2
    assert all(i["version"] == 2 and i["model_meta"]["sha256"] == sha for i in infos)
    # One replica trained it; the other imported it from that one.
    trained = [i for i in infos if "imported_from" not in i["model_meta"]]
    imported = [i for i in infos if "imported_from" in i["model_meta"]]
    assert len(trained) == len(imported) == 1
    assert imported[0]["model_meta"]["imported_from"] in {"a", "b"}
    assert imported[0]["model_meta"]["n_demos"] == trained[0]["model_meta"]["n_demos"] == 6
    # Announced once, by the trainer; the importer did not announce it again.
    assert [(m["version"], m["sha256"], m["epoch"]) for m in announced] == [(2, sha, 1)]
    assert announced[0]["origin"] == imported[0]["model_meta"]["imported_from"]


def test_a_replica_started_later_catches_up_without_training(cluster: Cluster) -> None:
    (expected,) = set(cluster.current().values())
    proc = cluster.start("c")  # may train at start: it must find version 2 first
    try:
        SkillClient.when_ready(alive=lambda: proc.poll() is None, connect=[cluster.endpoint])
    except WireError:
        raise AssertionError(stop(proc)) from None
    current = cluster.wait_for({"a", "b", "c"}, lambda c: "c" in c)
    assert current["c"] == expected
    with cluster.client(timeout=10) as client:
        history = next(i for i in cluster.ask_all(KEYS.info(SKILL)) if len(i["history"]) == 1)
        assert client.generate(SKILL, QUERY).version == 2
    assert [(h["version"], h["sha256"]) for h in history["history"]] == [expected]
    assert history["model_meta"]["imported_from"] in {"a", "b"}


def test_clients_are_answered_while_replicas_are_killed(cluster: Cluster) -> None:
    assert set(cluster.current()) == {"a", "b", "c"}
    answers: list[float] = []
    failures: list[Exception] = []
    done = threading.Event()

    def ask(client: SkillClient) -> None:
        while not done.is_set():
            try:
                client.generate(SKILL, QUERY)
                answers.append(time.monotonic())
            except Exception as exc:  # collected: the test thread asserts
                failures.append(exc)

    clients = [cluster.client(timeout=5, retries=4) for _ in range(4)]
    threads = [threading.Thread(target=ask, args=(c,)) for c in clients]
    for t in threads:
        t.start()
    kills = []
    try:
        for name in ("a", "b"):  # whichever the router picked, one of these two answered
            time.sleep(1.0)
            cluster.replicas[name].send_signal(signal.SIGKILL)
            kills.append(time.monotonic())
            cluster.replicas[name].wait(timeout=10)
        time.sleep(1.0)
    finally:
        done.set()
        for t in threads:
            t.join()
        for c in clients:
            c.close()
    assert failures == []
    assert answers and answers[0] < kills[0]
    assert any(kills[0] < t < kills[1] for t in answers)  # answered between the kills
    assert any(t > kills[1] + 0.5 for t in answers)  # and by the last replica alone


# ---------------------------------------------------------------------------- in process
def test_import_checks_the_hash_and_keeps_a_conflicting_file_aside(tmp_path: Path) -> None:
    spec = SkillSpec.from_dict(SPEC)
    source = SkillLibrary({SKILL: spec}, tmp_path / "source")
    theirs = source.train(SKILL, line_demos(seed=1))
    data = source.model_path(SKILL, 1).read_bytes()
    library = SkillLibrary({SKILL: spec}, tmp_path / "here")
    ours = library.train(SKILL, line_demos(seed=2))
    with pytest.raises(ModelFormatError, match=r"version 1: received \d+ bytes hash to"):
        library.import_version(SKILL, 1, data + b"x", theirs.meta["sha256"], theirs.meta)
    assert library.current(SKILL).meta["sha256"] == ours.meta["sha256"]
    mv = library.import_version(SKILL, 1, data, theirs.meta["sha256"], theirs.meta)
    assert library.current(SKILL) is mv and mv.meta["sha256"] == theirs.meta["sha256"]
    assert library.versions(SKILL) == [1] and library.version_meta(SKILL, 1)["n_demos"] == 12
    aside = library.skill_dir(SKILL) / f"v000001.{ours.meta['sha256'][:12]}.replaced.safetensors"
    assert aside.is_file()
    assert (library.skill_dir(SKILL) / f"{aside.name[: -len('.safetensors')]}.json").is_file()
    reloaded = SkillLibrary({SKILL: spec}, tmp_path / "here").current(SKILL)
    assert reloaded.version == 1 and reloaded.meta["sha256"] == theirs.meta["sha256"]


def see_each_other(servers: list[Any], wait: float = 120.0) -> None:
    """Wait until every server's session sees every server's liveliness token.

    A server declares its token after its queryables, so a session that sees the token
    reaches them too.
    """
    tokens = {KEYS.server(s.server_id) for s in servers}
    deadline = time.monotonic() + wait
    for server in servers:
        while True:
            replies = server.session.liveliness().get(KEYS.server("*"), timeout=5)
            seen = {str(r.ok.key_expr) for r in replies if r.ok is not None}
            if tokens <= seen:
                break
            assert time.monotonic() < deadline, (server.server_id, seen)
            time.sleep(0.05)


def _replica(
    tmp_path: Path, name: str, seed: int, endpoint: str, listen: bool
) -> tuple[SkillLibrary, Any, Any]:
    """An in-process replica that trained a version 1 (epoch 0) on `line_demos(seed)`.

    Returns its library, its replicator (not started) and its started server.
    """
    from salat_service.network.replication import Replicator
    from salat_service.network.server import ServerConfig, SkillServer
    from salat_service.network.service import SkillService

    library = SkillLibrary({SKILL: SkillSpec.from_dict(SPEC)}, tmp_path / name)
    library.train(SKILL, line_demos(seed=seed))
    replicator = Replicator(library, KEYS, name)
    server = SkillServer(
        SkillService(library),
        session_config(**{"listen" if listen else "connect": [endpoint]}),
        ServerConfig(server_id=name),
        handlers=replicator.handlers(),
    )
    server.start()
    return library, replicator, server


def test_replicas_that_trained_at_once_converge_on_the_larger_hash(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    libraries, servers, replicators = [], [], []
    try:
        for i, name in enumerate(("p", "q")):
            library, replicator, server = _replica(tmp_path, name, 10 + i, endpoint, i == 0)
            libraries.append(library)
            servers.append(server)
            replicators.append(replicator)
        shas = [lib.current(SKILL).meta["sha256"] for lib in libraries]
        assert shas[0] != shas[1]
        see_each_other(servers)  # else a catch-up may ask before the other's queryable is seen
        # Each catches up with the other: the same epoch, so the larger hash wins on both.
        for replicator, server in zip(replicators, servers, strict=True):
            replicator.start(server.session)
        winner = max(shas)
        deadline = time.monotonic() + 10
        while {lib.current(SKILL).meta["sha256"] for lib in libraries} != {winner}:
            assert time.monotonic() < deadline, [lib.current(SKILL).meta for lib in libraries]
            time.sleep(0.05)
        loser = libraries[shas.index(min(shas))]
        assert list(loser.skill_dir(SKILL).glob("v000001.*.replaced.safetensors"))
        # Later activations on either side win by epoch: a new version 2 on q (epoch 1),
        # then a rollback to version 1 on p (epoch 2); both replicas follow each.
        libraries[1].add_version(SKILL, libraries[1].current(SKILL).model)  # v2 here
        deadline = time.monotonic() + 10
        while {lib.current(SKILL).version for lib in libraries} != {2}:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        libraries[0].activate(SKILL, 1)
        while {lib.current(SKILL).version for lib in libraries} != {1}:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert {r.current(SKILL)["epoch"] for r in replicators} == {2}
    finally:
        for replicator in replicators:
            replicator.close()
        for server in servers:
            server.close()


@pytest.mark.parametrize("first_seed", [10, 11], ids=["first-seed10", "first-seed11"])
def test_replicas_that_trained_apart_converge_by_one_catch_up(
    tmp_path: Path, first_seed: int
) -> None:
    """The first replica catches up alone, the second when it sees the first: both end on
    the larger hash, whichever of them holds it (the second's query carries its own)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    libraries, servers, replicators = [], [], []
    try:
        for i, (name, seed) in enumerate((("p", first_seed), ("q", 21 - first_seed))):
            library, replicator, server = _replica(tmp_path, name, seed, endpoint, i == 0)
            if i == 0:
                replicator.start(server.session)  # no one to catch up from yet
            libraries.append(library)
            servers.append(server)
            replicators.append(replicator)
        shas = [lib.current(SKILL).meta["sha256"] for lib in libraries]
        see_each_other(servers)
        replicators[1].start(servers[1].session)
        winner = max(shas)
        deadline = time.monotonic() + 10
        while {lib.current(SKILL).meta["sha256"] for lib in libraries} != {winner}:
            assert time.monotonic() < deadline, [lib.current(SKILL).meta for lib in libraries]
            time.sleep(0.05)
    finally:
        for replicator in replicators:
            replicator.close()
        for server in servers:
            server.close()


def test_bench_replicas_measures_both_counts_and_the_propagation() -> None:
    from salat_service.cli.bench_replicas import format_replica_table, run_replica_bench

    figures = run_replica_bench(clients=2, seconds=0.3, rounds=1)
    assert [r.path.split(",")[0] for r in figures.rows] == ["1 replica(s)", "2 replica(s)"]
    assert all(r.errors == {} and r.rate > 0 for r in figures.rows)
    assert len(figures.propagation_ms) == 1 and figures.propagation_ms[0] > 0
    assert "New version to every replica (2 replicas" in format_replica_table(figures)


def test_the_cell_policy_lets_servers_and_ops_read_model_keys_and_not_robots(
    tmp_path: Path,
) -> None:
    """With deploy/router.json5 (TLS, logins, ACL): the model keys of replication."""
    from helpers.cell import Cell

    cell = Cell(tmp_path)
    received: dict[str, list[str]] = {"server": [], "ops": [], "robot": []}

    def answer(query: zenoh.Query) -> None:
        with query:
            query.reply(query.key_expr, pack({"skill": "docker"}))

    try:
        with (
            cell.open("server") as replica,
            replica.declare_queryable("salat/models/*/*", answer, complete=True),
        ):
            sessions = {role: cell.open(role) for role in received}
            try:
                subs = [
                    s.declare_subscriber(
                        "salat/models/*", lambda x, r=role: received[r].append(str(x.key_expr))
                    )
                    for role, s in sessions.items()
                ]
                time.sleep(0.3)  # the declarations reach the router
                answers = {
                    role: [
                        r.ok is not None for r in s.get("salat/models/docker/current", timeout=2)
                    ]
                    for role, s in sessions.items()
                }
                replica.put("salat/models/docker", pack({"skill": "docker"}))
                time.sleep(0.3)
                for sub in subs:
                    sub.undeclare()
            finally:
                for s in sessions.values():
                    s.close()
    finally:
        cell.close()
    assert answers == {"server": [True], "ops": [True], "robot": []}
    assert received == {
        "server": ["salat/models/docker"],
        "ops": ["salat/models/docker"],
        "robot": [],
    }
