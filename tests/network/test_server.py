"""The skill server as robots meet it: a separate `salat serve` process on 127.0.0.1."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from helpers.server import QUERY, connect, scheduling_of, spawned_children, start_server, stop
from helpers.service import LINE, free_port, line_demos, line_spec, write_skill

from salat_service.errors import ConfigError
from salat_service.kinematics import load_robot
from salat_service.network.client import SkillClient
from salat_service.network.config import session_config
from salat_service.network.server import declared_queryables
from salat_service.network.service import SkillService
from salat_service.network.wire import (
    MAX_STEPS,
    ErrorCode,
    GenerateRequest,
    Keys,
    WireError,
    encode_array,
    pack,
)
from salat_service.skills.library import SkillLibrary


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, subprocess.Popen]]:
    root = tmp_path_factory.mktemp("server")
    write_skill(root / "skills", LINE)
    write_skill(root / "skills", {**LINE, "name": "idle"})
    SkillLibrary({"line": line_spec()}, root / "data").train("line", line_demos())
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = start_server(
        root / "skills", root / "data", endpoint, "--no-train", "--queue-size", "16"
    )
    try:
        connect(endpoint, proc).close()
        yield endpoint, proc
        proc.send_signal(signal.SIGINT)  # Ctrl-C stops it as cleanly as SIGTERM
        assert proc.wait(timeout=10) == 0
    finally:
        stop(proc)


@pytest.fixture
def client(server: tuple[str, subprocess.Popen]) -> Iterator[SkillClient]:
    endpoint, proc = server
    with SkillClient(connect=[endpoint], timeout=10) as c:
        yield c
    assert proc.poll() is None, "the server died"


def error_of(fn, *args, **kwargs) -> WireError:
    with pytest.raises(WireError) as info:
        fn(*args, **kwargs)
    return info.value


def still_answers(client: SkillClient) -> None:
    reply = client.generate("line", QUERY)
    assert reply.trajectory.shape == (20, 2)


# ---------------------------------------------------------------------------- answers
def test_the_skills_list_is_declared_after_every_other_queryable() -> None:
    # A client waits for a new server by asking for the list (`SkillClient.when_ready`,
    # helpers.server.connect): a define asked right after must find its queryable.
    keys = Keys("salat")
    handlers = {keys.define("*"): None, keys.train("*"): None, "salat/other/*": None}
    order = declared_queryables(keys, "s1", handlers)
    kinds = [kind for kind, _ in order]
    assert kinds[-2:] == ["list", "list"] and "list" not in kinds[:-2]
    assert [key for _, key in order[-2:]] == [keys.skills, keys.on_server("s1", keys.skills)]
    define = f"handler:{keys.define('*')}"
    assert (define, keys.define("*")) in order
    assert (define, keys.on_server("s1", keys.define("*"))) in order
    assert ("handler:salat/other/*", "salat/other/*") in order and len(order) == 11


def test_list_and_info(client: SkillClient) -> None:
    skills = {s["name"]: s for s in client.skills()}
    assert skills["line"]["state"] == "ready" and skills["line"]["version"] == 1
    assert skills["idle"]["state"] == "not_trained" and skills["idle"]["version"] is None
    info = client.info("line")
    assert [f["name"] for f in info["frames"]] == ["start", "goal"]
    assert info["frames"][0]["fields"] == ["x", "y", "theta"]
    assert info["n_steps"] == 20 and info["modes"] == ["mean"] and info["versions"] == [1]
    assert "panda" in info["robots"]


def test_generate_cartesian(client: SkillClient) -> None:
    reply = client.generate("line", QUERY, n_steps=50, duration=4.0)
    assert reply.skill == "line" and reply.version == 1 and reply.kind == "tpgmm"
    assert reply.trajectory.shape == (50, 2) and reply.frames == ("start", "goal")
    np.testing.assert_allclose(reply.times[[0, -1]], [0.0, 4.0])
    assert np.linalg.norm(reply.trajectory[0] - QUERY["start"][:2]) < 1.0
    assert np.linalg.norm(reply.trajectory[-1] - QUERY["goal"][:2]) < 1.0
    assert reply.robot is None


def test_generate_joint_trajectory_on_panda(client: SkillClient) -> None:
    reply = client.generate("line", QUERY, robot="panda")
    robot = reply.robot
    assert robot is not None and robot.ik_ok and robot.robot == "panda"
    assert robot.q.shape == (20, 7) and len(robot.joint_names) == 7
    np.testing.assert_allclose(robot.times, reply.times)
    # The joint trajectory really reaches the placed Cartesian one (checked by FK here).
    panda = load_robot("panda")
    reached = panda.ee_poses(robot.q)[:, :3, 3]
    assert np.abs(reached - robot.positions).max() < 1.1e-3
    expected = 0.01 * reply.trajectory + np.array([0.35, -0.1])
    np.testing.assert_allclose(robot.positions[:, :2], expected, atol=1e-9)
    assert (robot.position_error <= 1e-3).all()
    assert panda.within_limits(robot.q).all()


def test_liveliness_token(server: tuple[str, subprocess.Popen]) -> None:
    endpoint, _ = server
    conf = session_config(mode="client", connect=[endpoint])
    with zenoh.open(conf) as session:
        replies = list(session.liveliness().get("salat/servers/*", timeout=5))
    keys = [str(r.ok.key_expr) for r in replies if r.ok is not None]
    assert len(keys) == 1 and keys[0].startswith("salat/servers/")


# ---------------------------------------------------------------------------- bad input
def test_garbage_bytes(client: SkillClient) -> None:
    err = error_of(client.request, client.keys.generate("line"), b"\xc1\x00\xffgarbage")
    assert err.code is ErrorCode.BAD_REQUEST and "not msgpack" in err.message
    still_answers(client)


@pytest.mark.parametrize(
    ("message", "words"),
    [
        ([1, 2, 3], "must be a msgpack map"),
        ({"v": 1}, "params must be a non-empty map"),
        ({"v": 1, "params": {"start": "1,2,3"}}, "params.start: expected an array"),
        ({"v": 1, "params": {"start": {"dtype": "<f8", "shape": [3]}}}, "exactly the keys"),
        ({"v": 7, "params": {}}, "unsupported protocol version 7"),
    ],
)
def test_msgpack_of_the_wrong_shape(client: SkillClient, message, words: str) -> None:
    payload = msgpack.packb(message, use_bin_type=True)
    err = error_of(client.request, client.keys.generate("line"), payload)
    assert err.code is ErrorCode.BAD_REQUEST and words in err.message
    still_answers(client)


def test_no_payload(client: SkillClient) -> None:
    err = error_of(client.request, client.keys.generate("line"))
    assert err.code is ErrorCode.BAD_REQUEST and "needs a msgpack request" in err.message


def test_unknown_skill(client: SkillClient) -> None:
    err = error_of(client.generate, "nope", QUERY)
    assert err.code is ErrorCode.UNKNOWN_SKILL and "skills: idle, line" in err.message
    assert error_of(client.info, "nope").code is ErrorCode.UNKNOWN_SKILL
    err = error_of(client.request, "salat/skills/No-Such!/info")
    assert err.code is ErrorCode.BAD_REQUEST and "skill name" in err.message


def test_missing_and_extra_frames(client: SkillClient) -> None:
    err = error_of(client.generate, "line", {"start": QUERY["start"]})
    assert err.code is ErrorCode.BAD_REQUEST and "missing ['goal']" in err.message
    err = error_of(client.generate, "line", {**QUERY, "obstacle": [1.0, 2.0]})
    assert "unexpected ['obstacle']" in err.message
    err = error_of(client.generate, "line", {**QUERY, "goal": [1.0, 2.0]})
    assert "frame 'goal' (pose2d) needs 3 values (x, y, theta)" in err.message
    still_answers(client)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_parameters(client: SkillClient, value: float) -> None:
    params = {"start": encode_array([1.0, value, 0.0]), "goal": encode_array(QUERY["goal"])}
    err = error_of(client.request, client.keys.generate("line"), pack({"params": params}))
    assert err.code is ErrorCode.BAD_REQUEST and "params.start" in err.message
    assert "NaN or infinite" in err.message
    still_answers(client)


def test_100_mb_payload(client: SkillClient) -> None:
    payload = pack({"params": {"start": encode_array(np.zeros(100 * 2**20 // 8))}})
    err = error_of(client.request, client.keys.generate("line"), payload)
    assert err.code is ErrorCode.BAD_REQUEST and "exceeds the limit" in err.message
    still_answers(client)


def test_huge_number_of_steps(client: SkillClient) -> None:
    err = error_of(client.generate, "line", QUERY, n_steps=10**7)
    assert err.code is ErrorCode.BAD_REQUEST
    assert f"n_steps must be an integer in [2, {MAX_STEPS}]" in err.message
    still_answers(client)


def test_unknown_robot(client: SkillClient) -> None:
    err = error_of(client.generate, "line", QUERY, robot="kuka")
    assert err.code is ErrorCode.BAD_REQUEST and "unknown robot 'kuka'; robots:" in err.message
    assert "panda" in err.message
    err = error_of(client.generate, "line", QUERY, robot="panda", seed_joints=[0.0, 1.0])
    assert err.code is ErrorCode.BAD_REQUEST and "must have shape (7,)" in err.message
    still_answers(client)


def test_unreachable_target(client: SkillClient) -> None:
    far = {"start": [1.0, 1.0, 0.3], "goal": [400.0, 12.0, 3.5]}  # 4 m away
    err = error_of(client.generate, "line", far, robot="panda")
    assert err.code is ErrorCode.UNREACHABLE and "not reached on panda" in err.message
    k = err.details["first_failure"]
    assert isinstance(k, int) and 0 < k < 20 and err.details["position_error"] > 1e-3
    still_answers(client)


def test_not_trained_answers_at_once_with_progress(client: SkillClient) -> None:
    err = error_of(client.generate, "idle", QUERY)
    assert err.code is ErrorCode.NOT_TRAINED and "has no trained model" in err.message
    assert err.details["progress"]["fraction"] == 0.0


def test_wrong_parameters_are_refused_before_asking_for_a_model(client: SkillClient) -> None:
    # Wrong whether or not the skill has a model yet: bad_request, not not_trained.
    err = error_of(client.generate, "idle", {"start": QUERY["start"]})
    assert err.code is ErrorCode.BAD_REQUEST and "missing ['goal']" in err.message
    err = error_of(client.generate, "idle", QUERY, robot="kuka")
    assert err.code is ErrorCode.BAD_REQUEST and "unknown robot 'kuka'" in err.message
    err = error_of(client.generate, "idle", QUERY, mode="best")
    assert err.code is ErrorCode.BAD_REQUEST and "no checker" in err.message


def at_once(endpoint: str, n: int, ask) -> list[str]:
    """`ask(client, i)` from n clients (own sessions) released together; outcome per client."""
    clients = [SkillClient(connect=[endpoint], timeout=60) for _ in range(n)]
    barrier = threading.Barrier(n)
    outcomes: list[str] = []

    def one(c: SkillClient, i: int) -> None:
        barrier.wait()
        try:
            outcomes.append(ask(c, i))
        except WireError as exc:
            outcomes.append(exc.code.value)

    threads = [threading.Thread(target=one, args=(c, i)) for i, c in enumerate(clients)]
    try:
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
    finally:
        for c in clients:
            c.close()
    assert len(outcomes) == n
    return outcomes


def test_64_concurrent_clients(server: tuple[str, subprocess.Popen]) -> None:
    endpoint, _ = server

    def ask(c: SkillClient, i: int) -> str:
        query = {"start": [1.0, 1.0, 0.3], "goal": [12.0 + i / 64, 12.0, 3.5]}
        reply = c.generate("line", query, robot="panda" if i % 4 == 0 else None)
        return "ok" if abs(reply.trajectory[-1, 0] - query["goal"][0]) < 1.0 else "wrong answer"

    outcomes = at_once(endpoint, 64, ask)
    assert set(outcomes) <= {"ok", "overloaded"}, outcomes
    assert outcomes.count("ok") >= 16  # the queue holds 16, and the workers drain it
    with SkillClient(connect=[endpoint]) as c:
        still_answers(c)


# ---------------------------------------------------------------------------- lifecycle
def test_serve_trains_in_the_background_and_stops_on_sigterm(tmp_path: Path) -> None:
    docker = json.loads(json.dumps(LINE))
    docker.update(
        name="docker",
        n_steps=30,
        training={"source": "synthetic:docker", "n_demos": 6, "seed": 1},
        model={"kind": "tpgmm", "settings": {"n_components": 5}},
    )
    write_skill(tmp_path / "skills", docker)
    port = free_port()
    config = tmp_path / "zenoh.json5"
    config.write_text(  # a Zenoh config file and a namespace instead of --listen
        f'{{ mode: "peer", listen: {{ endpoints: ["tcp/127.0.0.1:{port}"] }},\n'
        "  scouting: { multicast: { enabled: false } } }\n"
    )
    endpoint = f"tcp/127.0.0.1:{port}"
    proc = start_server(
        tmp_path / "skills",
        tmp_path / "data",
        None,
        "--config",
        str(config),
        "--namespace",
        "cell7/salat",
    )
    try:
        with connect(endpoint, proc, namespace="cell7/salat") as c:
            states = set()
            deadline = time.monotonic() + 600  # generous: a loaded machine trains slowly
            while time.monotonic() < deadline:
                try:
                    reply = c.generate("docker", QUERY)
                    break
                except WireError as exc:  # answered at once while training, never hangs
                    assert exc.code is ErrorCode.NOT_TRAINED, exc
                    states.add(exc.details["progress"]["state"])
                    time.sleep(0.05)
            assert states <= {"queued", "training"}
            assert reply.version == 1 and reply.trajectory.shape == (30, 2)
            assert (tmp_path / "data/models/docker/v000001.safetensors").is_file()
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=60)
        assert proc.returncode == 0
    finally:
        out = stop(proc)
    assert "docker: version 1 trained (synthetic docker: 6 demonstrations" in out


def test_full_queue_answers_overloaded_at_once(server: tuple[str, subprocess.Popen]) -> None:
    endpoint, _ = server

    def slow(c: SkillClient, _i: int) -> str:
        # Long joint trajectories keep both workers busy while the others arrive.
        c.generate("line", QUERY, robot="panda", n_steps=3000)
        return "ok"

    outcomes = at_once(endpoint, 24, slow)
    assert sorted(set(outcomes)) == ["ok", "overloaded"], outcomes
    assert outcomes.count("ok") <= 16 + 2  # the queue bound (16), plus any finished meanwhile
    with SkillClient(connect=[endpoint]) as c:
        still_answers(c)


# ---------------------------------------------------------------------------- salat query
def test_salat_query_prints_and_saves(
    server: tuple[str, subprocess.Popen], tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    from salat_service.cli import main

    endpoint, _ = server
    base = ["query", "--connect", endpoint]
    assert main(base) == 0
    assert "line" in capsys.readouterr().out
    out = tmp_path / "out"
    args = [*base, "line", "--param", "start=1,1,0.3", "--param", "goal=12,12,3.5"]
    assert main([*args, "--robot", "panda", "--save", str(out)]) == 0
    text = capsys.readouterr().out
    assert "skill line  version 1 (tpgmm)" in text and "ik_ok True" in text
    assert np.load(out / "trajectory.npy").shape == (20, 2)
    assert np.load(out / "robot_q.npy").shape == (20, 7)
    meta = json.loads((out / "reply.json").read_text())
    assert meta["robot"]["joint_names"][0] == "panda_joint1" and meta["version"] == 1
    assert (out / "plot.png").read_bytes()[:4] == b"\x89PNG"
    assert main([*base, "line", "--param", "start=1,1"]) == 2
    assert "bad_request" in capsys.readouterr().err


# ---------------------------------------------------------------------------- hot swap
def test_versions_swap_while_clients_query(tmp_path: Path) -> None:
    from salat_service.network.server import ServerConfig, SkillServer
    from salat_service.network.service import SkillService

    library = SkillLibrary({"line": line_spec()}, tmp_path)
    library.train("line", line_demos(seed=0))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conf = session_config(listen=[endpoint])
    seen: list[int] = []
    failures: list[Exception] = []
    done = threading.Event()

    with SkillServer(SkillService(library), conf, ServerConfig(server_id="swap")):
        with SkillClient(connect=[endpoint], timeout=10) as client:

            def ask() -> None:
                while not done.is_set():
                    try:
                        seen.append(client.generate("line", QUERY).version)
                    except Exception as exc:  # collected: the test thread asserts
                        failures.append(exc)

            asker = threading.Thread(target=ask)
            asker.start()
            deadline = time.monotonic() + 300  # a failure, not a hang, if answers stop
            try:
                for seed in (1, 2, 3):
                    while len(seen) < 5 * seed:  # some answers from each version
                        assert time.monotonic() < deadline and not failures, failures
                        time.sleep(0.01)
                    library.train("line", line_demos(seed=seed))
                while seen[-1] != 4:
                    assert time.monotonic() < deadline and not failures, failures
                    time.sleep(0.01)
            finally:
                done.set()
                asker.join()
    assert failures == []
    assert seen == sorted(seen) and set(seen) == {1, 2, 3, 4}


class Recording(SkillService):
    """The real service, noting the thread of each answer and holding IK until released."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.threads: list[tuple[str, str]] = []  # (what was asked, thread name)
        self.hold = threading.Event()

    def generate_batch(self, skill, requests):
        for r in requests:
            what = "ik" if r.robot else f"T={r.n_steps or 20}"
            self.threads.append((what, threading.current_thread().name))
        if any(r.robot is not None for r in requests):
            assert self.hold.wait(60)
        return super().generate_batch(skill, requests)


WORKERS = {"salat-worker-0", "salat-worker-1"}


def recorded(tmp_path: Path) -> tuple[Recording, str]:
    """The line skill's real service, recording, and a free endpoint for its server."""
    library = SkillLibrary({"line": line_spec()}, tmp_path)
    library.train("line", line_demos())
    return Recording(library), f"tcp/127.0.0.1:{free_port()}"


def test_a_quick_mean_is_answered_on_the_callback_thread_when_the_pool_is_idle(
    tmp_path: Path,
) -> None:
    from salat_service.network.server import ServerConfig, SkillServer

    service, endpoint = recorded(tmp_path)
    local = service.generate("line", GenerateRequest(QUERY)).trajectory
    service.threads.clear()
    # Any timed mean counts as quick here, so that a loaded machine does not change the path.
    config = ServerConfig(quick_answer_ms=60_000.0)
    with (
        SkillServer(service, session_config(listen=[endpoint]), config),
        SkillClient(connect=[endpoint], timeout=30) as client,
    ):
        answers = [client.generate("line", QUERY).trajectory for _ in range(4)]
        long = client.generate("line", QUERY, n_steps=3000)  # a length not timed yet
        # With an IK query held on a worker, the next mean goes to the other worker.
        held = threading.Thread(
            target=client.generate, args=("line", QUERY), kwargs={"robot": "panda"}
        )
        held.start()
        deadline = time.monotonic() + 60
        while not any(what == "ik" for what, _ in service.threads):
            assert time.monotonic() < deadline
            time.sleep(0.01)
        answers.append(client.generate("line", QUERY).trajectory)
        service.hold.set()
        held.join(60)
    for trajectory in answers:
        np.testing.assert_allclose(trajectory, local)  # the same answer either way
    assert long.trajectory.shape == (3000, 2)
    seen = service.threads
    assert [what for what, _ in seen] == ["T=20"] * 4 + ["T=3000", "ik", "T=20"]
    assert seen[0][1] in WORKERS  # the version's first mean: timed on a worker
    assert all(name not in WORKERS for _, name in seen[1:4]), seen  # then on the callback
    assert seen[4][1] in WORKERS  # its length was never timed
    assert seen[6][1] in WORKERS and seen[6][1] != seen[5][1], seen  # the pool was busy


def test_means_slower_than_quick_answer_ms_stay_on_the_workers(tmp_path: Path) -> None:
    from salat_service.network.server import ServerConfig, SkillServer

    service, endpoint = recorded(tmp_path)
    with (
        SkillServer(service, session_config(listen=[endpoint]), ServerConfig(quick_answer_ms=0)),
        SkillClient(connect=[endpoint], timeout=30) as client,
    ):
        for _ in range(4):
            client.generate("line", QUERY)
    assert [name in WORKERS for _, name in service.threads] == [True] * 4
    with pytest.raises(ConfigError, match=r"quick_answer_ms must be in \[0, 1e6\), got -1"):
        ServerConfig(quick_answer_ms=-1)


def test_heavy_queries_hold_at_most_the_client_share_of_the_workers(tmp_path: Path) -> None:
    from salat_service.network.server import ServerConfig, SkillServer

    service, endpoint = recorded(tmp_path)
    replies: list = []

    def ask_ik(client: SkillClient) -> None:
        replies.append(client.generate("line", QUERY, robot="panda"))

    config = ServerConfig(workers=2, client_share=0.5)
    with (
        SkillServer(service, session_config(listen=[endpoint]), config) as server,
        SkillClient(connect=[endpoint], timeout=60) as client,
    ):
        held = [threading.Thread(target=ask_ik, args=(client,)) for _ in range(2)]
        deadline = time.monotonic() + 60
        # One after the other, so that they are not batched together on one worker: the
        # first is held on a worker, then the second is in.
        steps = (lambda: service.threads, lambda: server._pending == 2)
        for t, ready in zip(held, steps, strict=True):
            t.start()
            while not ready():
                assert time.monotonic() < deadline
                time.sleep(0.01)
        # The second IK query waits for the heavy slot instead of taking the other worker,
        # which answers a mean meanwhile (it would wait for the held IK otherwise).
        with SkillClient(connect=[endpoint], timeout=20) as other:
            mean = other.generate("line", QUERY)
        assert [what for what, _ in service.threads] == ["ik", "T=20"]
        service.hold.set()
        for t in held:
            t.join(60)
    assert [what for what, _ in service.threads] == ["ik", "T=20", "ik"]
    assert len(replies) == 2 and mean.trajectory.shape == (20, 2)
    assert ServerConfig(workers=4, client_share=0.5).heavy_slots == 2
    assert ServerConfig(workers=3, client_share=0.5).heavy_slots == 1
    assert ServerConfig(workers=1, client_share=0.1).heavy_slots == 1
    with pytest.raises(ConfigError, match=r"client_share must be in \(0, 1\], got 0"):
        ServerConfig(client_share=0)


def test_sigterm_during_training_exits_cleanly(tmp_path: Path) -> None:
    docker = json.loads(json.dumps(LINE))
    docker.update(
        name="docker",
        n_steps=30,
        # The skill asks for "idle"; the server's --train-priority (normal) overrides it.
        training={"source": "synthetic:docker", "n_demos": 4, "priority": "idle"},
        # Far more epochs than the test waits for: the run is cut short by the signal.
        model={"kind": "salat", "settings": {"flow_epochs": 3000, "patience": 3000}},
    )
    write_skill(tmp_path / "skills", docker)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = start_server(tmp_path / "skills", tmp_path / "data", endpoint)
    try:
        with connect(endpoint, proc) as c:
            deadline = time.monotonic() + 600  # generous: a loaded machine trains slowly
            while True:
                err = error_of(c.generate, "docker", QUERY)
                assert err.code is ErrorCode.NOT_TRAINED
                if err.details["progress"]["step"] > 0:
                    break
                assert time.monotonic() < deadline, err.details
                time.sleep(0.1)
            (trainer,) = spawned_children(proc.pid)  # the training child, read from /proc
            assert scheduling_of(trainer) == (scheduling_of(proc.pid)[0], os.SCHED_OTHER)
            assert err.details["progress"]["stage"] == "flow[3 runs]"  # 3 runs train together
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    finally:
        stop(proc)
    assert not list((tmp_path / "data").glob("models/docker/v*.safetensors"))


def test_events_and_extra_handlers(tmp_path: Path) -> None:
    from salat_service.errors import InputError
    from salat_service.network.server import SkillServer
    from salat_service.network.service import SkillService
    from salat_service.network.wire import unpack

    library = SkillLibrary({"line": line_spec()}, tmp_path)
    endpoint = f"tcp/127.0.0.1:{free_port()}"

    def echo(key: str, message: dict | None) -> dict:
        if message is None:
            raise InputError("echo needs a message")
        return {"key": key, "got": message}

    events: list[dict] = []
    handlers = {"salat/skills/*/echo": echo}
    with SkillServer(SkillService(library), session_config(listen=[endpoint]), handlers=handlers):
        with zenoh.open(session_config(mode="client", connect=[endpoint])) as session:
            with session.declare_subscriber(
                "salat/events/*", lambda s: events.append(unpack(s.payload.to_bytes()))
            ):
                time.sleep(0.2)  # let the subscription reach the server
                library.train("line", line_demos())
                deadline = time.monotonic() + 60
                while not any(e.get("state") == "idle" for e in events):  # the last event
                    assert time.monotonic() < deadline, events
                    time.sleep(0.01)
            with SkillClient(session, timeout=5) as client:
                answer = client.request("salat/skills/line/echo", pack({"a": 1}))
                err = error_of(client.request, "salat/skills/line/echo")
    assert answer == {"key": "salat/skills/line/echo", "got": {"a": 1}}
    assert err.code is ErrorCode.BAD_REQUEST and err.message == "echo needs a message"
    training = [e for e in events if e["event"] == "training"]
    assert training[0]["state"] == "training" and training[-1]["state"] == "idle"
    assert any(e["step"] > 0 for e in training)
    version = next(e for e in events if e["event"] == "version")
    assert version["skill"] == "line" and version["version"] == 1 and len(version["sha256"]) == 64


def test_serve_defaults_to_a_loopback_peer_on_7447() -> None:
    from salat_service.network.server import ServeOptions

    conf = ServeOptions().zenoh_config()
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    router = ServeOptions(connect=("tcp/127.0.0.1:7000",)).zenoh_config()
    assert json.loads(router.get_json("listen/endpoints")) == []  # only connects to a router
