"""Verified generation over real parts: a trained SALaT, the declared scenes, Panda (coal)."""

from __future__ import annotations

import numpy as np
import pytest
from helpers.skills import tiny_skill

from salat_service.core import docker
from salat_service.core.queries import sample_queries
from salat_service.errors import ConfigError, InputError
from salat_service.kinematics import collision_model, load_robot, verify_trajectory
from salat_service.models import SkillModel, load_model_bytes, model_bytes
from salat_service.skills.library import SkillLibrary
from salat_service.skills.robot_check import CHUNK, RobotCheck, scene_obstacles
from salat_service.skills.sources import training_demos
from salat_service.skills.spec import SkillSpec
from salat_service.skills.training import train_skill
from salat_service.skills.verified import (
    BATCH,
    STOPS,
    BudgetCaps,
    SkillCheck,
    _batch_seed,
    generate_verified,
    one_torch_thread,
    query_check,
    warm_draws,
)

CAPS = BudgetCaps()
# Slow enough for Panda's velocity and acceleration limits on the tiny model's handover.
DURATION = 8.0


@pytest.fixture(scope="module")
def docker_skill() -> tuple[SkillSpec, SkillModel]:
    one_torch_thread()
    spec = tiny_skill("docker")
    return spec, train_skill(spec, training_demos(spec)[0])


@pytest.fixture(scope="module")
def obstacle_skill() -> tuple[SkillSpec, SkillModel]:
    spec = tiny_skill("docker_obstacle")
    return spec, train_skill(spec, training_demos(spec)[0])


@pytest.fixture(scope="module")
def panda():
    return load_robot("panda")


def query(spec: SkillSpec, row: np.ndarray) -> tuple[dict, np.ndarray, np.ndarray]:
    params = {k: v[0] for k, v in spec.task.split_row(row[None]).items()}
    return (params, *spec.task.frames_from_params(params))


def robot_check(spec, panda, A, b, n_steps, duration=DURATION) -> RobotCheck:
    obstacles = scene_obstacles(
        spec.scene, spec.placement, A[0], b[0], allowed=collision_model(panda).tool_links
    )
    times = np.linspace(0.0, duration, n_steps)
    return RobotCheck(panda, spec.placement, times, obstacles=obstacles)


def test_verified_answers_pass_an_independent_recheck(docker_skill, panda) -> None:
    spec, model = docker_skill
    rows = sample_queries("docker", "test", 8, seed=0)
    verified = 0
    for i, row in enumerate(rows):
        params, A, b = query(spec, row)
        result = generate_verified(
            model, A, b, query_check(spec, params), budget=CAPS.budget(None, None), seed=i
        )
        if not result.verified:
            continue
        verified += 1
        answer = result.candidate.trajectory
        # The scene's check and the docker benchmark's own code, called again.
        assert spec.scene.check(answer[None], A, b)["strict"][0]
        assert docker.check("docker", answer[None], row[None], "strict")[0]
        assert result.failures.get("skill", {}) == {} or result.candidates > 1
    assert verified >= 6  # the tiny model's mean and draws pass on most test queries

    found = 0
    for i, row in enumerate(rows[:4]):
        params, A, b = query(spec, row)
        check = robot_check(spec, panda, A, b, spec.n_steps)
        result = generate_verified(
            model,
            A,
            b,
            query_check(spec, params),
            budget=CAPS.budget(None, CAPS.max_compute_ms),
            robot=check,
            seed=i,
        )
        if not result.verified:
            continue
        found += 1
        outcome = result.candidate.robot
        assert outcome.ok and len(outcome.ik.q) == spec.n_steps
        again = verify_trajectory(
            panda,
            outcome.ik.q,
            np.linspace(0.0, DURATION, spec.n_steps),
            targets=spec.placement.to_base(result.candidate.trajectory),
            obstacles=check.obstacles,
        )
        assert again.ok, again.message
        assert docker.check("docker", result.candidate.trajectory[None], row[None], "strict")[0]
        assert result.checked["robot"]["obstacles"] == ["goal_docker", "start_docker", "table"]
        assert result.verification()["robot"]["passed"] is True
    assert found >= 1


def test_candidates_come_mean_first_then_most_likely_draws(docker_skill) -> None:
    spec, model = docker_skill
    _, A, b = query(spec, sample_queries("docker", "test", 1, seed=3)[0])
    seen: list[np.ndarray] = []

    def refuse(trajectories: np.ndarray) -> dict[str, np.ndarray]:
        seen.append(trajectories.copy())
        return {"never": np.zeros(len(trajectories), bool)}

    never = SkillCheck(refuse, "never", ("never",), {"check": "never"})
    result = generate_verified(model, A, b, never, budget=CAPS.budget(20, None), seed=7)
    assert not result.verified and result.candidates == 20 and result.stopped == "max_candidates"
    assert result.failures == {"skill": {"never": 20}}
    assert result.candidate.index == 0  # every miss alike: the earliest is the closest
    examined = np.concatenate(seen)
    # Checked in groups growing over the search, the mean included: 1, 2, 4, then the
    # batch's 13 left (fewer than 8 and the 16 after it).
    assert [len(x) for x in seen] == [1, 2, 4, 13]
    np.testing.assert_array_equal(examined[0], model.generate(A, b).trajectories[0])
    # Then the batch's draws, most likely first.
    draws = model.sample(A, b, 19, seed=_batch_seed(7, 0))
    order = np.argsort(-draws.log_prior[0], kind="stable")
    assert not np.array_equal(order, np.arange(19))
    np.testing.assert_array_equal(examined[1:], draws.trajectories[0][order])


def _count_inverse_flows(model, monkeypatch) -> list[int]:
    """The batch sizes the model's inverse flows are asked for from now on."""
    calls: list[int] = []
    inverse = model.flow_.inverse
    monkeypatch.setattr(model.flow_, "inverse", lambda z: calls.append(len(z)) or inverse(z))
    return calls


def test_warm_draws_spare_a_search_its_inverse_flows(docker_skill, monkeypatch) -> None:
    spec, model = docker_skill
    _, A, b = query(spec, sample_queries("docker", "test", 1, seed=3)[0])
    never = SkillCheck(
        lambda x: {"never": np.zeros(len(x), bool)}, "never", ("never",), {"check": "never"}
    )
    calls = _count_inverse_flows(model, monkeypatch)
    warm_draws(model, seed=4321, candidates=1 + 2 * BATCH)
    assert calls == [BATCH, BATCH]
    generate_verified(model, A, b, never, budget=CAPS.budget(1 + 2 * BATCH, None), seed=4321)
    assert calls == [BATCH, BATCH]  # both batches were drawn already
    generate_verified(model, A, b, never, budget=CAPS.budget(1 + 3 * BATCH, None), seed=4321)
    assert calls == [BATCH] * 3  # the third was not


def test_a_served_version_has_its_draws_made(docker_skill, monkeypatch, tmp_path) -> None:
    spec, trained = docker_skill
    model = load_model_bytes(model_bytes(trained), "a copy")  # one that has drawn nothing
    calls = _count_inverse_flows(model, monkeypatch)
    SkillLibrary({spec.name: spec}, tmp_path).add_version(spec.name, model)
    batches = (CAPS.default_candidates - 1) // BATCH
    assert calls == [BATCH] * batches  # the default search's, for seed 0
    calls.clear()
    _, A, b = query(spec, sample_queries("docker", "test", 1, seed=3)[0])
    model.sample(A, b, BATCH, seed=_batch_seed(0, batches - 1))
    assert calls == []


def test_no_valid_trajectory_when_the_goal_lies_inside_the_obstacle(obstacle_skill) -> None:
    spec, model = obstacle_skill
    goal = [20.0, 15.0, 0.5]
    params = {
        "start": np.array([2.0, 3.0, 0.3]),
        "goal": np.array(goal),
        "obstacle": np.array(goal[:2]),  # the disc (radius 4.5) covers the goal docker
    }
    A, b = spec.task.frames_from_params(params)
    check = query_check(spec, params)
    assert "clear_obstacle" in check.conditions
    result = generate_verified(model, A, b, check, budget=CAPS.budget(65, None), seed=0)
    assert not result.verified and result.stopped == "max_candidates"
    assert result.candidates == 65
    # Every candidate ends in the goal docker, inside the disc: each one fails there.
    assert result.failures["skill"]["clear_obstacle"] == 65
    assert "robot" not in result.failures
    closest = result.candidate
    assert closest.stage == "skill" and "clear_obstacle" in closest.failed
    assert 0 < closest.depth <= 4.5
    assert not spec.scene.check(closest.trajectory[None], A, b)["clear_obstacle"][0]
    verification = result.verification()
    assert verification["skill"]["passed"] is False
    assert "clear_obstacle" in verification["skill"]["failed"]


def test_a_model_without_a_distribution_stops_after_the_mean(obstacle_skill) -> None:
    spec = tiny_skill("docker_obstacle", kind="tpgmm")
    model = train_skill(spec, training_demos(spec)[0])
    goal = [20.0, 15.0, 0.5]
    params = {"start": np.array([2.0, 3.0, 0.3]), "goal": np.array(goal)}
    params["obstacle"] = np.array(goal[:2])
    A, b = spec.task.frames_from_params(params)
    result = generate_verified(
        model, A, b, query_check(spec, params), budget=CAPS.budget(None, None)
    )
    assert not result.verified and result.stopped == "mean_only" and result.candidates == 1


def test_an_out_of_reach_5000_step_request_stops_within_its_budget(docker_skill, panda) -> None:
    spec, model = docker_skill
    params = {"start": np.array([300.0, 300.0, 0.5]), "goal": np.array([320.0, 320.0, 3.5])}
    A, b = spec.task.frames_from_params(params)
    check = robot_check(spec, panda, A, b, 5000, duration=spec.duration)
    budget = CAPS.budget(None, 300.0)
    result = generate_verified(
        model, A, b, query_check(spec, params), budget=budget, robot=check, n_steps=5000
    )
    assert not result.verified and result.stopped in STOPS
    work = result.work()
    assert 1 <= work["robot_checks"] <= work["candidates"] <= budget.max_candidates
    # Every robot check failed unreachable, but for one the deadline cut short (not counted).
    cut = int(result.stopped == "max_compute_ms")
    robot = result.failures.get("robot", {})
    assert set(robot) <= {"unreachable"}
    assert robot.get("unreachable", 0) in (work["robot_checks"], work["robot_checks"] - cut)
    # IK stopped in the first chunk of each: never the 5000 waypoints of a failed path.
    iterations = panda.ik.max_iterations + 1
    assert work["ik_iterations"] <= work["robot_checks"] * CHUNK * iterations
    assert result.candidate.robot.waypoint < CHUNK


def test_budgets_beyond_the_caps_are_refused_naming_the_cap() -> None:
    assert CAPS.budget(None, None).max_candidates == CAPS.default_candidates
    assert CAPS.budget(3, 10).max_compute_ms == 10.0
    with pytest.raises(InputError, match=r"max_candidates = 1025"):
        CAPS.budget(1026, None)
    with pytest.raises(InputError, match=r"max_compute_ms = 2000"):
        CAPS.budget(None, 2000.5)
    with pytest.raises(ConfigError, match="default_candidates 9 exceeds max_candidates 8"):
        BudgetCaps(max_candidates=8, default_candidates=9)
    with pytest.raises(ConfigError, match="max_compute_ms must be a positive number"):
        BudgetCaps(max_compute_ms=float("nan"))


def test_scene_obstacles_follow_the_query_frames(docker_skill) -> None:
    spec, _ = docker_skill
    params = {"start": np.array([5.0, 5.0, 0.0]), "goal": np.array([25.0, 20.0, np.pi / 2])}
    A, b = spec.task.frames_from_params(params)
    obstacles = scene_obstacles(spec.scene, spec.placement, A[0], b[0], allowed=("panda_hand",))
    assert obstacles[0].name == "table" and obstacles[0].allowed == ("panda_hand",)
    assert {o.name for o in obstacles} == {"table", "start_docker", "goal_docker"}
    # The goal docker's polygon, turned by the goal's 90° about the goal origin, on the
    # table plane (the prisms' lower corners, back in skill space).
    corners = np.concatenate([o.points for o in obstacles if o.name == "goal_docker"])
    base = spec.placement.to_skill(corners, 3)
    on_table = spec.placement.to_skill(corners[np.isclose(base[:, 2], 0.0)], 2)
    placed = np.array(spec.scene.obstacles[1].shape.vertices) @ A[0, 1].T + b[0, 1]
    for v in placed:
        assert np.min(np.linalg.norm(on_table - v, axis=1)) < 1e-9
    # The table reaches past both dockers.
    table = obstacles[0]
    centre = spec.placement.to_skill(table.pose[None, :3, 3], 2)[0]
    half = np.asarray(table.size[:2]) / spec.placement.scale
    assert np.all(centre - half < placed.min(axis=0)) and np.all(centre + half > placed.max(axis=0))


def test_a_skill_without_a_check_cannot_be_verified() -> None:
    spec = tiny_skill("docker")
    bare = SkillSpec.from_dict(
        {k: v for k, v in spec.to_dict().items() if k not in ("check", "scene")}
    )
    with pytest.raises(ConfigError, match="no check to verify against"):
        query_check(bare, {"start": np.zeros(3), "goal": np.zeros(3)})


def test_the_mean_is_examined_whatever_the_budget(obstacle_skill) -> None:
    spec, model = obstacle_skill
    goal = [20.0, 15.0, 0.5]
    params = {"start": np.array([2.0, 3.0, 0.3]), "goal": np.array(goal)}
    params["obstacle"] = np.array(goal[:2])
    A, b = spec.task.frames_from_params(params)
    result = generate_verified(
        model, A, b, query_check(spec, params), budget=CAPS.budget(None, 1e-6)
    )
    assert not result.verified and result.stopped == "max_compute_ms"
    assert result.candidates == 1 and result.candidate.index == 0
