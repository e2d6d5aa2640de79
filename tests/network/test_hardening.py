"""Regressions of adversarial testing (issue 16): raw bytes over real Zenoh, documented answers.

`salat serve` processes on 127.0.0.1 serving the small TP-GMM skill `line`; every request
is raw msgpack sent by a client session, as an attacker on the network would send it; the
replication tests publish announcements as a rogue (or trusted) trainer would.
"""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import msgpack
import pytest
import zenoh
from helpers.server import CLI, QUERY, connect, start_server, stop
from helpers.service import LINE, free_port, line_demos, line_spec, write_skill

from salat_service.network.client import SkillClient
from salat_service.network.signing import Signer
from salat_service.network.station import Station
from salat_service.network.wire import ErrorCode, WireError, encode_array, pack, unpack
from salat_service.skills.library import SkillLibrary
from salat_service.skills.training import remove_stale_training_dirs


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Path]]:
    root = tmp_path_factory.mktemp("hardening")
    write_skill(root / "skills", LINE)
    SkillLibrary({"line": line_spec()}, root / "data").train("line", line_demos())
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = start_server(root / "skills", root / "data", endpoint, "--no-train")
    try:
        connect(endpoint, proc).close()
        yield endpoint, root / "data"
    finally:
        stop(proc)


@pytest.fixture
def client(served: tuple[str, Path]) -> Iterator[SkillClient]:
    with SkillClient(connect=[served[0]], timeout=10) as c:
        yield c


def answer_to(client: SkillClient, key: str, message: object) -> WireError:
    """The error a raw msgpack message gets; fails if it gets an answer instead."""
    with pytest.raises(WireError) as info:
        client.request(key, msgpack.packb(message, use_bin_type=True))
    return info.value


def generate_message(**extra: object) -> dict:
    params = {name: encode_array(value) for name, value in QUERY.items()}
    return {"params": params, **extra}


def still_answers(client: SkillClient) -> None:
    assert client.generate("line", QUERY).trajectory.shape == (20, 2)


@pytest.mark.parametrize("version", [True, 1.0, "1", None])
def test_only_the_integer_1_is_version_1(client: SkillClient, version: object) -> None:
    err = answer_to(client, client.keys.generate("line"), generate_message(v=version))
    assert err.code is ErrorCode.BAD_REQUEST
    assert f"unsupported protocol version {version!r}" in err.message
    still_answers(client)


def test_a_map_with_byte_and_text_keys_is_a_bad_request(client: SkillClient) -> None:
    message = {"v": 1, b"params": generate_message()["params"], "mode": "mean"}
    err = answer_to(client, client.keys.generate("line"), message)
    assert err.code is ErrorCode.BAD_REQUEST and "map keys must be text" in err.message
    nested = generate_message(v=1)
    nested["params"][b"start"] = nested["params"].pop("start")
    err = answer_to(client, client.keys.generate("line"), nested)
    assert err.code is ErrorCode.BAD_REQUEST and "map keys must be text" in err.message
    control = {"v": 1, "op": "begin", b"skill": "line"}
    err = answer_to(client, client.keys.teleop_control("line", "s1"), control)
    assert err.code is ErrorCode.BAD_REQUEST and "map keys must be text" in err.message
    still_answers(client)


@pytest.mark.parametrize("robot", [None, "panda"])
def test_finite_but_huge_parameters_are_a_bad_request_not_a_nan_answer(
    client: SkillClient, robot: str | None
) -> None:
    message = generate_message(v=1)
    message["params"]["goal"] = encode_array([1e308, 1e308, 0.0])
    if robot:
        message["robot"] = robot
    err = answer_to(client, client.keys.generate("line"), message)
    assert err.code is ErrorCode.BAD_REQUEST
    assert "frame 'goal' has a parameter of magnitude 1e+308" in err.message
    still_answers(client)


def test_a_name_with_a_final_newline_is_refused(
    client: SkillClient, served: tuple[str, Path]
) -> None:
    spec = {k: v for k, v in LINE.items() if k != "name"}
    err = answer_to(client, client.keys.define("abc\n"), {"v": 1, "spec": spec})
    assert err.code is ErrorCode.BAD_REQUEST and "skill name" in err.message
    assert not any(p.name.startswith("abc") for p in (served[1] / "skills").glob("*"))
    assert "abc\n" not in {s["name"] for s in client.skills()}


# ---------------------------------------------------------------------------- replication
DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


@dataclass
class Replica:
    """A `salat serve` that trusts key `a`, and the keys `a` (trusted) and `b` (not)."""

    endpoint: str
    log: Path
    keys: Path
    version2: tuple[bytes, str, dict]  # a model file the test can serve: data, sha256, meta

    def logged(self, words: str, timeout: float = 30.0) -> str:
        """The first line of the server's log with `words`, waiting for it."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in self.log.read_text().splitlines():
                if words in line:
                    return line
            time.sleep(0.1)
        raise AssertionError(f"no log line with {words!r}:\n{self.log.read_text()[-3000:]}")

    def current(self, client: SkillClient) -> dict:
        return client.request(client.keys.model("line", "current"))


@pytest.fixture(scope="module")
def replica(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Replica]:
    root = tmp_path_factory.mktemp("replica")
    subprocess.run(["sh", str(DEPLOY / "make-keys.sh"), str(root / "keys"), "a", "b"], check=True)
    write_skill(root / "skills", LINE)
    SkillLibrary({"line": line_spec()}, root / "data").train("line", line_demos())
    other = SkillLibrary({"line": line_spec()}, root / "other")
    other.train("line", line_demos(seed=5))
    mv = other.train("line", line_demos(seed=6))  # version 2, elsewhere
    data = other.model_path("line", 2).read_bytes()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = root / "server.log"
    cmd = [sys.executable, "-c", CLI, "serve", "--skills-dir", str(root / "skills")]
    cmd += ["--data-dir", str(root / "data"), "--no-progress", "--no-train", "--listen", endpoint]
    cmd += ["--trusted-key", str(root / "keys" / "a.pub"), "--server-id", "replica"]
    with log.open("w") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, text=True)
    try:
        connect(endpoint, proc).close()
        yield Replica(endpoint, log, root / "keys", (data, mv.meta["sha256"], dict(mv.meta)))
    finally:
        stop(proc)


def announce(client: SkillClient, replica: Replica, ann: dict, data: bytes | None = None) -> None:
    """Publish an announcement as a rogue or trusted trainer would, serving the file for it."""
    payload = {"skill": "line", "version": ann["version"], "sha256": ann["sha256"]}
    payload.update(meta=replica.version2[2], data=data if data is not None else replica.version2[0])

    def serve_file(query: zenoh.Query) -> None:
        query.reply(query.key_expr, pack(payload))

    key = client.keys.model("line", ann["version"])
    with client.session.declare_queryable(key, serve_file):
        client.session.put(client.keys.models("line"), pack(ann))
        time.sleep(1.0)  # the replica fetches the file while the queryable is up


def base_announcement(replica: Replica, **changes: object) -> dict:
    _, sha, _ = replica.version2
    ann = {"skill": "line", "version": 2, "sha256": sha, "size": 1, "kind": "tpgmm"}
    return {**ann, "epoch": 10**6, "origin": "rogue", "server": "rogue", **changes}


def test_replication_refuses_what_no_trusted_key_signed(replica: Replica) -> None:
    with SkillClient(connect=[replica.endpoint], timeout=10) as client:
        before = replica.current(client)
        assert before["version"] == 1
        announce(client, replica, base_announcement(replica))
        assert "unsigned announcement" in replica.logged("refused: unsigned")
        foreign = Signer.from_file(replica.keys / "b.key").sign(base_announcement(replica))
        announce(client, replica, foreign)
        replica.logged("which this replica does not trust")
        trusted = Signer.from_file(replica.keys / "a.key")
        forged = {**trusted.sign(base_announcement(replica)), "epoch": 10**7}
        announce(client, replica, forged)
        replica.logged("altered or forged")
        overflow = trusted.sign(base_announcement(replica, epoch=2**64 - 1))
        announce(client, replica, overflow)
        replica.logged("epoch in [0, ")
        tampered = trusted.sign(base_announcement(replica, epoch=10**6 + 1))
        announce(client, replica, tampered, data=replica.version2[0] + b"x")
        replica.logged("no replica sent version 2")
        assert replica.current(client) == before  # nothing of it became current
        still_answers(client)
        # The same rules accept what the trusted key signed over the right file.
        announce(client, replica, trusted.sign(base_announcement(replica, epoch=10**6 + 2)))
        after = replica.current(client)
        assert (after["version"], after["sha256"]) == (2, replica.version2[1])
        assert after["signature"] and after["origin"] == "rogue"  # the trainer's signature kept
        assert client.generate("line", QUERY).version == 2


def test_unicode_digits_in_a_model_key_are_a_bad_request(replica: Replica) -> None:
    with SkillClient(connect=[replica.endpoint], timeout=10) as client:
        for which in ("²", "١", "1 "):
            with pytest.raises(WireError) as info:
                client.request(client.keys.model("line", which))
            assert info.value.code is ErrorCode.BAD_REQUEST, which


def test_replication_is_off_without_keys_unless_asked(served: tuple[str, Path]) -> None:
    with SkillClient(connect=[served[0]], timeout=5) as client:
        with pytest.raises(WireError) as info:
            client.request(client.keys.model("line", "current"))
        assert info.value.code is ErrorCode.NO_SERVER


# ---------------------------------------------------------------------------- teleop
PARAMS = {"start": [1.0, 1.0, 0.3], "goal": [12.0, 12.0, 3.5]}


def station(client: SkillClient, session_id: str) -> Station:
    return Station(client.session, "line", session_id, keys=client.keys, timeout=10)


def stream(st: Station, n: int, start: int = 0) -> None:
    """`n` samples of a slow straight stroke from the start towards the goal."""
    for i in range(start, start + n):
        st.send(i, 0.01 * i, [1.0 + 0.001 * i, 1.0 + 0.001 * i])


def session_status(client: SkillClient, session_id: str) -> str:
    sessions = client.request(client.keys.demos("line"), pack({"op": "sessions"}))["sessions"]
    return next(s["status"] for s in sessions if s["session_id"] == session_id)


def test_a_resent_begin_is_answered_as_the_first(client: SkillClient) -> None:
    with station(client, "resent") as st:
        first = st.begin(PARAMS, operator="ada", device="tablet-resent", rate=100.0)
        assert st.begin(PARAMS, operator="ada", device="tablet-resent", rate=100.0) == first
        with pytest.raises(WireError) as info:
            st.begin({**PARAMS, "goal": [3.0, 3.0, 0.0]}, operator="ada", device="tablet-resent")
        assert info.value.code is ErrorCode.BAD_REQUEST
        assert "already open with another begin" in info.value.message
        st.abort()


def test_a_huge_sequence_number_refuses_the_session_it_does_not_break_it(
    client: SkillClient,
) -> None:
    live: list[dict] = []
    with (
        client.session.declare_subscriber(
            client.keys.events("line"), lambda s: live.append(unpack(s.payload.to_bytes()))
        ),
        station(client, "huge-seq") as st,
    ):
        st.begin(PARAMS, device="tablet-huge", rate=100.0)
        # First: one publisher delivers in order, so the server has it before the rest.
        st.send(2**63, 1.0, [1.0, 1.0])
        stream(st, 30)
        # The end waits only briefly for missing samples: end once the server has reported
        # the session live (its capture events come every 0.5 s from the ingest worker).
        deadline = time.monotonic() + 60
        while not any(e.get("event") == "capture" and e.get("session") == "huge-seq" for e in live):
            assert time.monotonic() < deadline, live[-3:]
            time.sleep(0.1)
        with pytest.raises(WireError) as info:
            st.end(last_seq=29)
        assert info.value.code is ErrorCode.BAD_REQUEST
        assert info.value.details["refusal"] == "malformed"
        assert f"sample seq {2**63}: sequence number beyond" in info.value.message
    assert session_status(client, "huge-seq") == "refused"


def test_a_silent_session_with_a_huge_sequence_number_times_out_with_its_event(
    client: SkillClient,
) -> None:
    events: list[dict] = []
    with client.session.declare_subscriber(
        client.keys.events("line"), lambda s: events.append(unpack(s.payload.to_bytes()))
    ):
        with station(client, "silent") as st:
            st.begin(PARAMS, device="tablet-silent", rate=100.0)
            st.send(2**63, 0.0, [1.0, 1.0])
        deadline = time.monotonic() + 30  # the silence timeout is 2 s
        while not any(e.get("session") == "silent" and e.get("status") for e in events):
            assert time.monotonic() < deadline, events[-5:]
            time.sleep(0.1)
    outcome = next(e for e in events if e.get("session") == "silent" and e.get("status"))
    assert outcome["status"] == "timed_out"
    assert session_status(client, "silent") == "timed_out"


def test_one_station_cannot_take_every_session_slot(client: SkillClient) -> None:
    stations = [station(client, f"hog-{i}") for i in range(5)]
    try:
        for st in stations[:4]:
            st.begin(PARAMS, operator="mallory", device="hog", rate=100.0)
        with pytest.raises(WireError) as info:
            stations[4].begin(PARAMS, operator="mallory", device="hog", rate=100.0)
        assert info.value.code is ErrorCode.BAD_REQUEST
        assert "max_per_station" in info.value.message
        with station(client, "honest") as other:  # another station is still admitted
            assert other.begin(PARAMS, operator="ada", device="tablet")["status"] == "open"
            other.abort()
    finally:
        for st in stations:
            try:
                st.abort()
            except WireError:
                pass  # the refused one was never open
            st.close()


def test_a_session_longer_than_its_duration_at_its_rate_is_refused_naming_the_limit(
    client: SkillClient,
) -> None:
    with station(client, "long") as st:
        st.begin(PARAMS, device="tablet-long", rate=10.0)  # 300 s x 10 Hz x 1.25: 3750
        stream(st, 3800)
        with pytest.raises(WireError) as info:
            st.end(last_seq=3799)
        assert info.value.details["refusal"] == "malformed"
        assert "more than the 3750 samples a session may send" in info.value.message
        assert "state the rate in begin" in info.value.message


# ---------------------------------------------------------------------------- training child
def _training_children(pid: int) -> list[int]:
    """The spawned training processes of a server (not multiprocessing's resource tracker)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            cmdline = (stat.parent / "cmdline").read_bytes()
        except OSError:
            continue  # gone meanwhile
        if int(fields[1]) == pid and b"spawn_main" in cmdline:
            out.append(int(stat.parent.name))
    return out


def test_the_training_child_dies_with_a_killed_server_and_its_folder_is_cleaned(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The server's own temporary folder: a training started by a test on another worker
    # removes stale folders from the shared one, this one's too once its server is killed.
    private = tmp_path / "tmp"
    private.mkdir()
    monkeypatch.setenv("TMPDIR", str(private))
    slow = {
        **LINE,
        "model": {"kind": "salat", "settings": {"flow_epochs": 100000, "restarts": 1}},
        "training": {"source": "synthetic:docker", "n_demos": 6, "seed": 1},
    }
    write_skill(tmp_path / "skills", slow)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # Normal priority: the child must get CPU to start training on a busy machine too.
    proc = start_server(
        tmp_path / "skills", tmp_path / "data", endpoint, "--train-priority", "normal"
    )
    try:
        with connect(endpoint, proc) as client:
            deadline = time.monotonic() + 120  # the child imports torch first
            while client.skills()[0].get("training", {}).get("state") != "training":
                assert time.monotonic() < deadline, client.skills()
                time.sleep(0.2)
        (child,) = _training_children(proc.pid)
        folders = list(private.glob(f"salat-train-{proc.pid}-*"))
        assert len(folders) == 1
        proc.kill()
        proc.wait(timeout=10)
        deadline = time.monotonic() + 30
        while Path(f"/proc/{child}").exists() and "Z" not in _state(child):
            assert time.monotonic() < deadline, "the training child outlived its server"
            time.sleep(0.1)
        assert folders[0].exists()  # nobody was left to remove it ...
        assert folders[0] in remove_stale_training_dirs(private)  # ... until the next training
        assert not folders[0].exists()
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=10)


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "Z"
