"""The library and the retrainer of two replicas on one real PostgreSQL store.

Each replica is a `SkillLibrary` on its own `PostgresVersionStore` connection (and a
`PostgresStore` for demonstrations) in this process; the multi-process replicas are
tests/network/test_fleet.py.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from helpers.service import LINE, line_demos, line_spec

from salat_service.errors import ConfigError
from salat_service.skills.following import VersionFollower
from salat_service.skills.library import NotTrainedError, SkillLibrary, defined_specs
from salat_service.skills.retrain import Retrainer
from salat_service.skills.spec import SkillSpec
from salat_service.skills.training import train_skill
from salat_service.store.folder import FileVersionStore
from salat_service.store.pg_versions import PostgresVersionStore
from salat_service.store.postgresql import PostgresStore

DEADLINE = 60.0  # generous: the machine is shared
TELEOP = {
    **LINE,
    "name": "wave",
    "model": {"kind": "tpgmm", "settings": {"n_components": 2}},
    "training": {"source": "teleop", "min_demos": 4, "retrain_every": 3},
}


@dataclass
class Replica:
    """One replica's library, with the events it emitted."""

    library: SkillLibrary
    versions: PostgresVersionStore
    events: list[tuple[str, dict]] = field(default_factory=list)
    seen: threading.Condition = field(default_factory=threading.Condition)

    def on_event(self, skill: str, event: dict) -> None:
        with self.seen:
            self.events.append((skill, event))
            self.seen.notify_all()

    def serves(self, skill: str, version: int) -> bool:
        """Wait until a `version` event of `version` (and the library serves it)."""

        def done() -> bool:
            return any(
                s == skill and e["event"] == "version" and e["version"] == version
                for s, e in self.events
            )

        with self.seen:
            self.seen.wait_for(done, DEADLINE)
        return done() and self.library.current(skill).version == version


@pytest.fixture
def url(postgres) -> str:
    return postgres.create_database()


@pytest.fixture
def replicas(url: str, tmp_path: Path) -> Iterator[list[Replica]]:
    made = []
    for name in ("a", "b"):
        versions = PostgresVersionStore(url)
        specs = {"line": line_spec(), **defined_specs(versions=versions)}
        replica = Replica(SkillLibrary(specs, tmp_path / name, versions=versions), versions)
        replica.library.subscribe(replica.on_event)
        made.append(replica)
    yield made
    for replica in made:
        replica.library.close()
        replica.versions.close()


def test_versions_definitions_and_rollbacks_reach_the_other_replica(
    replicas: list[Replica], url: str, tmp_path: Path
) -> None:
    a, b = replicas
    follower = VersionFollower(b.library)
    follower.start()
    try:
        assert a.library.train("line", line_demos(seed=0)).version == 1
        assert b.serves("line", 1)
        a.library.train("line", line_demos(seed=1))
        assert b.serves("line", 2)
        assert b.library.versions("line") == [1, 2]
        assert b.library.history("line")[-1]["current"] is True
        a.library.activate("line", 1)  # a rollback: one committed row, followed
        with b.seen:
            b.seen.wait_for(
                lambda: len([e for _, e in b.events if e["event"] == "version"]) >= 3, DEADLINE
            )
        assert b.library.current("line").version == 1

        a.library.define(SkillSpec.from_dict(TELEOP))
        # A followed definition adds the skill without an event: polled.
        deadline = time.monotonic() + DEADLINE
        while "wave" not in b.library.names and time.monotonic() < deadline:
            time.sleep(0.02)
        assert "wave" in b.library.names and b.library.spec("wave").dim == 2
        with pytest.raises(ConfigError, match="exists already"):
            b.library.define(SkillSpec.from_dict(TELEOP))
        # Not in the data folders: in the database, which a restarted replica reads.
        assert FileVersionStore(tmp_path / "a").definitions() == {}
        with PostgresVersionStore(url) as versions:
            again = SkillLibrary(
                {"line": line_spec(), **defined_specs(versions=versions)},
                tmp_path / "c",
                versions=versions,
            )
            assert again.current("line").version == 1 and "wave" in again.names
    finally:
        follower.close()


def test_a_model_that_does_not_fit_is_not_followed(replicas: list[Replica]) -> None:
    a, b = replicas
    a.library.train("line", line_demos(seed=0))
    b.library.follow(b.versions.listen().poll(0.0)[-1])
    assert b.library.current("line").version == 1
    # A replica whose `line` has other frames keeps what it serves.
    other = line_spec(frames=[{"name": "start", "layout": "pose2d"}])
    lone = SkillLibrary({"line": other}, Path("/nonexistent"), versions=b.versions, load=False)
    event = b.versions.listen().poll(0.0)[-1]
    with pytest.raises(ConfigError, match="a model of 2 frames in 2D does not fit"):
        lone.follow(event)
    with pytest.raises(NotTrainedError, match="has no trained model"):
        lone.current("line")


def test_two_replicas_asked_at_once_train_once(replicas: list[Replica], url: str) -> None:
    a, b = replicas
    for replica in replicas:
        replica.library.add_skill(SkillSpec.from_dict(TELEOP))
    with PostgresStore(url) as demos_a, PostgresStore(url) as demos_b:
        for demo in line_demos(6):
            demos_a.add_demo("wave", demo)
        ra = Retrainer(a.library, demos_a, spawn=False, holder="a")
        rb = Retrainer(b.library, demos_b, spawn=False, holder="b")
        # Both asked before either trained: what each asked for is the same.
        asked_a = ra._asked("wave", "run-a")
        asked_b = rb._asked("wave", "run-b")
        lease = a.versions.try_lock_training("wave", "a")
        assert lease is not None and b.versions.try_lock_training("wave", "b") is None
        assert a.versions.training_holder("wave") == "a"
        lease.release()

        ra._train_once("wave", asked_a)
        assert a.library.versions("wave") == [1]
        assert a.library.version_meta("wave", 1)["trainer"] == "a"
        rb._train_once("wave", asked_b)  # covered by a's version: not trained again
        assert b.library.versions("wave") == [1]
        covered = [e for s, e in b.events if e.get("run") == "run-b"]
        assert covered[-1]["state"] == "idle" and "version 1, trained by a" in covered[-1]["error"]

        # A demonstration newer than a's version: the next request is not covered.
        demos_b.add_demo("wave", line_demos(1, seed=9)[0])
        rb._train_once("wave", rb._asked("wave", "run-b2"))
        assert b.library.versions("wave") == [1, 2]


def test_a_run_waits_for_the_lease_and_trains_once_its_holder_is_gone(
    replicas: list[Replica], url: str
) -> None:
    a, b = replicas
    b.library.add_skill(SkillSpec.from_dict(TELEOP))
    with PostgresStore(url) as demos:
        for demo in line_demos(6):
            demos.add_demo("wave", demo)
        rb = Retrainer(b.library, demos, spawn=False, holder="b")
        held = a.versions.try_lock_training("wave", "a")
        asked = rb._asked("wave", "run-b")
        worker = threading.Thread(target=rb._train_once, args=("wave", asked))
        worker.start()
        with b.seen:
            b.seen.wait_for(
                lambda: any(e.get("stage") == "waiting: a trains it" for _, e in b.events),
                DEADLINE,
            )
        assert b.library.status("wave").stage == "waiting: a trains it"
        assert b.library.versions("wave") == []
        held.release()  # as when its holder dies: nothing was stored, so b trains
        worker.join(DEADLINE)
        assert not worker.is_alive() and b.library.versions("wave") == [1]


def test_imports_are_refused_on_a_shared_store(replicas: list[Replica]) -> None:
    a, _ = replicas
    model = train_skill(line_spec(), line_demos())
    a.library.add_version("line", model)
    data = a.library.model_bytes("line", 1)
    with pytest.raises(ConfigError, match="nothing to import"):
        a.library.import_version("line", 1, data, a.library.version_meta("line", 1)["sha256"])
