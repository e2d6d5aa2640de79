"""The retrain policy and the training thread, on a real library and SQLite store.

These run the `Retrainer` in this process (`spawn=False`), but for the retrain beside busy
processes: the spawned path and Zenoh are covered end to end by test_define.py and
test_e2e_teleop.py.
"""

from __future__ import annotations

import json
import os
import re
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
from helpers.service import LINE, line_demos

from salat_service.cli.bench_retrain import busy_loops
from salat_service.cli.skills import define_spec
from salat_service.core.demos import Demonstration
from salat_service.errors import ConfigError, InputError
from salat_service.network.server import ServeOptions
from salat_service.skills.library import SkillLibrary, defined_specs
from salat_service.skills.retrain import DEFAULT_JOBS, Retrainer
from salat_service.skills.spec import SkillSpec
from salat_service.store.sqlite import DemoStore

TELEOP = {
    **LINE,
    "name": "wave",
    "model": {"kind": "tpgmm", "settings": {"n_components": 2}},
    "training": {"source": "teleop", "min_demos": 4, "retrain_every": 3},
}


@pytest.fixture
def rig(tmp_path: Path):
    library = SkillLibrary({}, tmp_path)
    library.define(SkillSpec.from_dict(TELEOP))
    events: list[tuple[str, dict]] = []
    library.subscribe(lambda skill, e: events.append((skill, e)))
    with DemoStore(tmp_path) as store:
        yield library, store, Retrainer(library, store, spawn=False), events


def add(store: DemoStore, demos: list[Demonstration], success: bool | None = None) -> list[int]:
    return [store.add_demo("wave", d, success=success) for d in demos]


def test_policy_first_training_after_min_demos_then_every_n_new(rig) -> None:
    library, store, retrainer, events = rig
    with pytest.raises(InputError, match="no demonstrations to train on yet"):
        retrainer.request("wave")
    add(store, line_demos(3))
    assert retrainer.due("wave") == ""
    add(store, line_demos(1, seed=3))
    assert retrainer.due("wave") == "4 demonstrations (min_demos 4)"
    first = retrainer.train("wave")
    assert first.version == 1 and library.current("wave").version == 1
    assert first.meta["n_store"] == 4 and first.meta["last_demo_id"] == 4
    assert first.meta["evaluation"] == {
        "held_out": 0,
        "reason": "no held-out demonstrations to compare on yet",
    }
    add(store, line_demos(2, seed=4))
    assert retrainer.due("wave") == ""
    add(store, line_demos(1, seed=6))  # ids 5..7: three new, one of them held out
    assert retrainer.due("wave") == "3 new demonstrations (retrain_every 3)"
    second = retrainer.train("wave")
    assert second.meta["n_store"] == 6 and second.meta["evaluation"]["held_out"] == 1
    assert library.current("wave").version == 2
    assert retrainer.due("wave") == ""
    assert [e["version"] for _, e in events if e["event"] == "version"] == [1, 2]


def test_a_worse_candidate_is_kept_aside_with_its_reason(rig) -> None:
    library, store, retrainer, events = rig
    add(store, line_demos(8))  # id 5 is held out
    retrainer.train("wave")
    # Three demonstrations played backwards (ids 9, 11, 12) and a good one held out (10).
    bad = [Demonstration(d.trajectory[::-1].copy(), d.params) for d in line_demos(3, seed=8)]
    add(store, bad[:1])
    add(store, line_demos(1, seed=20))
    add(store, bad[1:])
    assert retrainer.due("wave") == "4 new demonstrations (retrain_every 3)"
    mv = retrainer.train("wave")
    assert mv.version == 2 and library.current("wave").version == 1
    evaluation = mv.meta["evaluation"]
    assert evaluation["held_out"] == 2
    assert evaluation["candidate"]["error"] > 1.05 * evaluation["current"]["error"]
    assert mv.meta["rejected"] == evaluation["reason"]
    assert "held-out reproduction error" in mv.meta["rejected"]
    rejected = [e for _, e in events if e["event"] == "rejected"]
    assert rejected == [
        {
            "event": "rejected",
            "version": 2,
            "run": mv.meta["run"],
            "outcome": "kept aside",
            "reason": mv.meta["rejected"],
        }
    ]
    history = library.history("wave")
    assert [(h["version"], h["current"], "rejected" in h) for h in history] == [
        (1, True, False),
        (2, False, True),
    ]
    # The policy counts from the newest version, kept aside or not: nothing due again.
    assert retrainer.due("wave") == ""
    assert library.activate("wave", 2).version == 2  # a rollback may still choose it


def test_defined_skills_persist_and_conflicts_are_refused(tmp_path: Path) -> None:
    library = SkillLibrary({"line": SkillSpec.from_dict(LINE)}, tmp_path)
    library.define(SkillSpec.from_dict(TELEOP))
    with pytest.raises(ConfigError, match="skill 'line' exists already"):
        library.define(SkillSpec.from_dict({**TELEOP, "name": "line"}))
    with pytest.raises(ConfigError, match="skill 'wave' exists already"):
        library.define(SkillSpec.from_dict(TELEOP))
    again = defined_specs(tmp_path)
    assert (
        list(again) == ["wave"] and again["wave"].to_dict() == SkillSpec.from_dict(TELEOP).to_dict()
    )
    (tmp_path / "skills" / "bad.json").write_text(json.dumps({**TELEOP, "dim": 5}))
    with pytest.raises(ConfigError, match=r"bad.json: .*dim"):
        defined_specs(tmp_path)


@pytest.mark.parametrize(
    ("training", "words"),
    [
        ({"source": "teleop:x"}, "just 'teleop' for live demonstrations only"),
        ({"source": "synthetic"}, "must be '<origin>:<name>'"),
        ({"source": "teleop", "holdout_every": 1}, "would hold out every demonstration"),
        ({"source": "teleop", "retrain_every": 0}, "training.retrain_every must be an integer"),
        ({"source": "teleop", "min_demos": 0}, "training.min_demos must be an integer"),
    ],
)
def test_training_policy_fields_are_validated(training: dict, words: str) -> None:
    with pytest.raises(ConfigError, match=words.replace("(", r"\(").replace(")", r"\)")):
        SkillSpec.from_dict({**TELEOP, "training": training})


def test_the_command_line_definition_is_a_valid_spec() -> None:
    spec = define_spec(
        "wipe",
        ["start=pose2d", "goal=pose3d"],
        3,
        model="tpgmm",
        settings=["n_components=3"],
        placement=["origin=0.4,0,0.1", "scale=1", "tool=down"],
    )
    parsed = SkillSpec.from_dict(spec)
    assert parsed.frame_names == ("start", "goal") and parsed.dim == 3
    assert parsed.model.config().n_components == 3
    assert parsed.placement.origin == (0.4, 0.0, 0.1)
    assert parsed.training.origin == "teleop" and parsed.training.min_demos == 8
    with pytest.raises(ConfigError, match="--frame 'start' must be KEY=VALUE"):
        define_spec("wipe", ["start"], 3)


def test_accepted_demos_queue_one_run_and_the_thread_trains_it(rig) -> None:
    library, store, retrainer, _ = rig
    ids = add(store, line_demos(4))
    retrainer.on_outcome(SimpleNamespace(skill="wave"), ids[-1])  # due: 4 >= min_demos
    assert library.status("wave").state == "queued"
    retrainer.on_outcome(SimpleNamespace(skill="wave"), None)  # not accepted: ignored
    more = add(store, line_demos(1, seed=5))
    retrainer.on_outcome(SimpleNamespace(skill="wave"), more[0])  # queued already: no second
    retrainer.start(train_untrained=False)
    try:
        deadline = time.monotonic() + 30
        while library.status("wave").state != "idle" or "wave" in library.untrained():
            assert time.monotonic() < deadline, library.status("wave")
            time.sleep(0.02)
    finally:
        retrainer.close()
    assert library.versions("wave") == [1]
    assert library.current("wave").meta["n_store"] == 4  # ids 1-4; 5 is held out


def test_every_event_of_a_run_carries_the_id_its_request_answered(rig) -> None:
    library, store, retrainer, events = rig
    add(store, line_demos(6))
    first = retrainer.request("wave")
    again = retrainer.request("wave")  # still waiting: the same run, which reads the new demos
    assert first["status"] == "queued" and len(first["run"]) == 12
    assert again["status"] == "already_queued" and again["run"] == first["run"]
    retrainer.start(train_untrained=False)
    try:
        deadline = time.monotonic() + 30
        while "wave" in library.untrained() or library.status("wave").state != "idle":
            assert time.monotonic() < deadline, library.status("wave")
            time.sleep(0.02)
        second = retrainer.request("wave")
        while library.versions("wave") != [1, 2] or library.status("wave").state != "idle":
            assert time.monotonic() < deadline + 30, library.status("wave")
            time.sleep(0.02)
    finally:
        retrainer.close()
    assert second["run"] not in ("", first["run"])
    of_run = {
        run: [e for _, e in events if e.get("run") == run] for run in (first["run"], second["run"])
    }
    for run, version in ((first["run"], 1), (second["run"], 2)):
        kinds = [(e["event"], e.get("state")) for e in of_run[run]]
        assert kinds[0] == ("training", "queued") and ("training", "training") in kinds
        outcome = of_run[run][-1]
        assert outcome["event"] in ("version", "rejected") and outcome["version"] == version
        assert outcome["outcome"] == (
            "activated" if outcome["event"] == "version" else "kept aside"
        )
        assert outcome["reason"] and library.version_meta("wave", version)["run"] == run
    assert of_run[first["run"]][-1] == {
        "event": "version",
        "version": 1,
        "kind": "tpgmm",
        "sha256": library.version_meta("wave", 1)["sha256"],
        "run": first["run"],
        "outcome": "activated",
        "reason": "first version",
    }
    # The end of a run that made a version is an idle status of no run.
    assert [e for _, e in events][-1] == {"event": "training", **library.status("wave").to_dict()}
    assert "run" not in events[-1][1]


def test_two_skills_train_at_once_and_one_skill_never_twice(tmp_path: Path) -> None:
    library = SkillLibrary({}, tmp_path)
    for name in ("wave", "wipe"):
        library.define(SkillSpec.from_dict({**TELEOP, "name": name}))
    both = threading.Event()
    running: dict[str, str] = {}  # skill -> the run training it now
    overlaps: list[dict[str, str]] = []  # `running` whenever a run starts
    twice: list[tuple[str, str, str]] = []  # a skill's run starting while another trains it
    lock = threading.Lock()

    def watch(skill: str, event: dict) -> None:  # on the run's own training thread
        if event["event"] != "training":
            return
        with lock:
            starts = event.get("state") == "training" and skill not in running
            if event.get("state") == "training":
                if running.setdefault(skill, event["run"]) != event["run"]:
                    twice.append((skill, running[skill], event["run"]))
            else:
                running.pop(skill, None)
            if starts:
                overlaps.append(dict(running))
                if len(running) == 2:
                    both.set()
        # The first run to start waits for the other skill's: with one run at a time the
        # wait times out and the runs never overlap.
        if starts and len(overlaps) == 1:
            both.wait(timeout=60)

    library.subscribe(watch)
    with DemoStore(tmp_path) as store:
        for name in ("wave", "wipe"):
            for demo in line_demos(6):
                store.add_demo(name, demo)
        retrainer = Retrainer(library, store, spawn=False)  # jobs: DEFAULT_JOBS = 2
        assert retrainer.jobs == DEFAULT_JOBS == 2
        first = retrainer.request("wave")["run"]
        retrainer.request("wipe")
        retrainer.start(train_untrained=False)
        try:
            assert both.wait(timeout=120), overlaps
            again = retrainer.request("wave")  # waits while wave's first run trains
            assert again["status"] == "queued" and again["run"] != first
            deadline = time.monotonic() + 120
            while library.versions("wave") != [1, 2] or library.versions("wipe") != [1]:
                assert time.monotonic() < deadline, (library.status("wave"), overlaps)
                time.sleep(0.02)
        finally:
            retrainer.close()
    assert sorted(overlaps[1]) == ["wave", "wipe"] and len(overlaps) == 3, overlaps
    assert twice == []


def test_a_run_whose_source_cannot_be_read_reports_failed_not_queued(tmp_path: Path) -> None:
    library = SkillLibrary({}, tmp_path)
    library.define(SkillSpec.from_dict({**LINE, "training": {"source": "synthetic:nowhere"}}))
    with DemoStore(tmp_path) as store:
        retrainer = Retrainer(library, store, spawn=False)
        run = retrainer.request("line")["run"]
        assert library.status("line").state == "queued"
        retrainer.start(train_untrained=False)
        try:
            deadline = time.monotonic() + 60
            while library.status("line").state != "failed":
                assert time.monotonic() < deadline, library.status("line")
                time.sleep(0.02)
        finally:
            retrainer.close()
    status = library.status("line")
    assert status.run == run and "no synthetic demonstrator 'nowhere'" in status.error


@pytest.mark.parametrize("jobs", [0, -1, 1.5, True, "2"])
def test_a_bad_number_of_training_jobs_is_a_clear_error(tmp_path: Path, jobs: object) -> None:
    message = re.escape(f"training jobs must be a positive integer, got {jobs!r}")
    with DemoStore(tmp_path) as store:
        with pytest.raises(ConfigError, match=message):
            Retrainer(SkillLibrary({}, tmp_path), store, jobs=jobs)
    with pytest.raises(ConfigError, match=message):
        ServeOptions(train_jobs=jobs)  # `salat serve --train-jobs`, before anything opens


def test_a_spawned_retrain_at_the_default_priority_completes_beside_busy_processes(rig) -> None:
    library, store, _, events = rig
    add(store, line_demos(6))
    retrainer = Retrainer(library, store)  # spawned, at the skill's priority: "low"
    outcome = threading.Event()
    library.subscribe(lambda _s, e: e["event"] in ("version", "rejected") and outcome.set())
    # As many CPU-bound processes as cores, at this process's priority: at "idle"
    # (SCHED_IDLE) the training child would get next to no CPU until they end.
    with busy_loops(os.cpu_count() or 2):
        run = retrainer.request("wave")["run"]
        retrainer.start(train_untrained=False)
        try:
            assert outcome.wait(timeout=600), library.status("wave")
        finally:
            retrainer.close()
    final = [e for _, e in events if e.get("run") == run][-1]
    assert final["event"] == "version" and final["outcome"] == "activated"
    assert library.current("wave").version == 1
