"""End to end: new demonstrations of `docker_obstacle` through the simulator retrain the skill
while `salat serve` keeps answering, and the answers then come from the new version.

Separate processes on 127.0.0.1: the server (`salat serve`, real SQLite store) and this
test's stations and robot client. The skill is the shipped spec with a TP-GMM model (the
kind is not the point) and `retrain_every = 10`; version 1 is trained on the first 40
demonstrations of its source (the paper's human data where present, else the synthetic
demonstrator) before the server starts, and the simulator streams the 10 others as the
new demonstrations.
"""

from __future__ import annotations

import re
import threading
import time
from pathlib import Path

from helpers.server import connect, start_server, stop
from helpers.service import free_port

from salat_service.network.teleop_sim import SimOptions, simulate
from salat_service.skills.library import SkillLibrary
from salat_service.skills.sources import training_demos
from salat_service.skills.spec import SkillSpec, load_skills

SKILL = "docker_obstacle"
QUERY = {"start": [2.0, 2.0, 0.5], "goal": [13.0, 12.0, 3.8], "obstacle": [7.5, 7.0]}


def tpgmm_spec(n_demos: int) -> dict:
    data = load_skills()[SKILL].to_dict()
    data["model"] = {"kind": "tpgmm", "settings": {}}
    training = {k: v for k, v in data["training"].items() if v is not None}
    data["training"] = {**training, "n_demos": n_demos, "retrain_every": 10}
    return data


def test_ten_new_demonstrations_retrain_the_served_skill_without_a_failed_query(
    tmp_path: Path,
) -> None:
    # A skill defined in the data folder (its scene included), no shipped skills.
    (tmp_path / "skills").mkdir()
    library = SkillLibrary({}, tmp_path / "data")
    library.define(SkillSpec.from_dict(tpgmm_spec(40)))
    library.train(SKILL, training_demos(library.spec(SKILL))[0])
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = start_server(tmp_path / "skills", tmp_path / "data", endpoint, "--no-train")
    versions: list[int] = []
    failures: list[Exception] = []
    done = threading.Event()
    try:
        with connect(endpoint, proc) as client:

            def ask() -> None:
                while not done.is_set():
                    try:
                        reply = client.generate(SKILL, QUERY, mode="mean")  # not a search
                        versions.append(reply.version)
                    except Exception as exc:  # collected: the test thread asserts
                        failures.append(exc)
                    time.sleep(0.005)

            asker = threading.Thread(target=ask)
            asker.start()
            try:
                demos = training_demos(SkillSpec.from_dict(tpgmm_spec(50)))[0][40:]
                # One station, so that the demonstrations get store ids 1..10 in order and
                # the held-out ones (ids 5 and 10) are always the same two: with stations
                # in parallel the ids follow the order the sessions end in, and for some
                # orders (tried in-process) the retrained version is rightly kept aside,
                # worse on its two held-out demonstrations, so version 2 never comes.
                results = simulate(
                    SimOptions(SKILL, connect=(endpoint,), sessions=10, parallel=1, duration=1.0),
                    demos,
                )
                assert [r.status for r in results] == ["accepted"] * 10
                deadline = time.monotonic() + 600  # generous: a loaded machine is slow
                while not versions or versions[-1] != 2:
                    # On a timeout, say where the run got: queued, training, kept aside.
                    assert time.monotonic() < deadline and not failures, (
                        failures,
                        client.info(SKILL),
                    )
                    time.sleep(0.05)
            finally:
                done.set()
                asker.join()
            history = client.info(SKILL)["history"]
    finally:
        out = stop(proc)
    assert failures == []
    assert versions == sorted(versions) and set(versions) == {1, 2}
    assert versions.count(1) > 10  # answered all along, by version 1 until the swap
    assert [(h["version"], h["current"]) for h in history] == [(1, False), (2, True)]
    new = history[1]
    assert new["n_store"] == 8 and new["evaluation"]["held_out"] == 2
    assert new["evaluation"]["reason"].startswith("no worse than version 1")
    queued = r"training run [0-9a-f]{12} queued \(10 new demonstrations \(retrain_every 10\)\)"
    assert re.search(queued, out), out


def test_bench_retrain_measures_the_three_windows_without_errors() -> None:
    from salat_service.cli.bench_retrain import format_figures, run_retrain_bench

    figures = run_retrain_bench(kind="tpgmm", seconds=0.5, load=1, max_wait=600)
    assert figures.errors == {}
    names = [w.name for w in figures.windows]
    assert names == ["idle", "retraining", "under load (1 busy)"]
    for w in figures.windows:
        assert w.answers > 0 and 0 < w.p50_ms <= w.p99_ms
    assert all(w.finished and w.retrain_s > 0 for w in figures.windows[1:])
    text = format_figures(figures)
    assert "retrain under load / retrain idle = " in text and "error replies: 0" in text
