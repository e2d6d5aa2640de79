"""The transport-free query logic: batching, sampling with the checker, placement and IK."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from helpers.models import TINY_SALAT
from helpers.service import line_demos, line_spec

from salat_service.core import docker
from salat_service.core.demos import resample
from salat_service.network.service import SkillService, _times
from salat_service.network.wire import ErrorCode, GenerateRequest, WireError
from salat_service.skills.checkers import resolve_checker
from salat_service.skills.library import SkillLibrary
from salat_service.skills.sources import training_demos
from salat_service.skills.spec import CheckSpec, SkillSpec, load_skills
from salat_service.skills.training import train_skill
from salat_service.tasks import profile

QUERY = {"start": np.array([1.0, 1.0, 0.3]), "goal": np.array([12.0, 12.0, 3.5])}


def tiny_salat_docker() -> SkillSpec:
    """The shipped docker skill with a SALaT small enough to train in a second or two."""
    data = load_skills()["docker"].to_dict()
    data["model"] = {"kind": "salat", "settings": dict(TINY_SALAT)}
    data["training"] = {"source": "synthetic:docker", "n_demos": 6, "seed": 2}
    return SkillSpec.from_dict(data)


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> SkillService:
    docker = tiny_salat_docker()
    specs = {
        "line": line_spec(),
        "position": line_spec(
            name="position",
            placement={"origin": [0.35, -0.1, 0.15], "scale": 0.01, "tool": "position"},
        ),
        "docker": docker,
    }
    specs["planar"] = SkillSpec.from_dict(
        {k: v for k, v in line_spec(name="planar").to_dict().items() if k != "placement"}
    )
    lib = SkillLibrary(specs, tmp_path_factory.mktemp("data"))
    for name in ("line", "position", "planar"):
        lib.train(name, line_demos())
    lib.add_version("docker", train_skill(docker, training_demos(docker)[0]))
    return SkillService(lib)


def code_of(fn, *args) -> WireError:
    with pytest.raises(WireError) as info:
        fn(*args)
    return info.value


def test_batch_answers_each_request_as_alone(service: SkillService) -> None:
    rng = np.random.default_rng(0)
    reqs = [
        GenerateRequest({"start": rng.uniform(0, 5, 3), "goal": rng.uniform(10, 15, 3)})
        for _ in range(4)
    ]
    reqs.append(GenerateRequest(QUERY, n_steps=40))
    reqs.insert(2, GenerateRequest({"start": QUERY["start"]}))  # bad: its own error only
    results = service.generate_batch("line", reqs)
    assert isinstance(results[2], WireError) and results[2].code is ErrorCode.BAD_REQUEST
    for req, result in zip(reqs, results, strict=True):
        if req is reqs[2]:
            continue
        alone = service.generate("line", req)
        np.testing.assert_allclose(result.trajectory, alone.trajectory, atol=1e-12)
    assert results[-1].trajectory.shape == (40, 2)


def test_best_of_n_uses_the_skills_checker(service: SkillService) -> None:
    params = {"start": np.array([2.0, 2.0, 0.7]), "goal": np.array([12.0, 13.0, 3.8])}
    reply = service.generate("docker", GenerateRequest(params, mode="best", samples=8, seed=3))
    assert reply.samples.shape == (8, 30, 2) and len(reply.checks) == 8
    row = np.concatenate([params["start"], params["goal"]])
    expected = docker.check("docker", reply.samples, np.tile(row, (8, 1)), "strict")
    assert reply.checks == tuple(bool(c) for c in expected)
    assert reply.chosen == (reply.checks.index(True) if any(reply.checks) else 0)
    np.testing.assert_array_equal(reply.trajectory, reply.samples[reply.chosen])
    assert reply.attention.shape == (30, 2)
    np.testing.assert_allclose(reply.attention.sum(axis=1), 1.0, atol=1e-6)
    again = service.generate("docker", GenerateRequest(params, mode="sample", samples=8, seed=3))
    np.testing.assert_array_equal(again.samples, reply.samples)  # equal seeds, equal draws
    assert service.info("docker")["modes"] == ["mean", "sample", "best", "verified"]


def test_sampling_refused_where_the_model_or_skill_cannot(service: SkillService) -> None:
    err = code_of(service.generate, "line", GenerateRequest(QUERY, mode="sample", samples=2))
    assert err.code is ErrorCode.BAD_REQUEST and "valid modes: mean" in err.message
    assert service.info("line")["modes"] == ["mean"]


def test_position_only_placement(service: SkillService) -> None:
    reply = service.generate("position", GenerateRequest(QUERY, robot="panda"))
    r = reply.robot
    assert r.ik_ok and np.isnan(r.orientation_error).all()
    np.testing.assert_allclose(r.positions[:, :2], 0.01 * reply.trajectory + [0.35, -0.1])
    np.testing.assert_allclose(np.linalg.norm(r.orientations, axis=1), 1.0)


def test_seed_joints_start_the_ik(service: SkillService) -> None:
    first = service.generate("line", GenerateRequest(QUERY, robot="panda")).robot.q
    q0 = first[0] + 0.01  # the robot stands near the start, as it would in a cell
    reply = service.generate("line", GenerateRequest(QUERY, robot="panda", seed_joints=q0))
    assert reply.robot.ik_ok and reply.robot.q.shape == (20, 7)
    assert not np.array_equal(reply.robot.q, first)  # the seed was used


def test_skill_without_placement_cannot_drive_a_robot(service: SkillService) -> None:
    err = code_of(service.generate, "planar", GenerateRequest(QUERY, robot="panda"))
    assert err.code is ErrorCode.BAD_REQUEST and "has no [placement]" in err.message
    assert service.info("planar")["robots"] == []


def test_model_failure_is_internal_without_internals(
    service: SkillService, monkeypatch: pytest.MonkeyPatch
) -> None:
    model = service.library.current("line").model

    def broken(*_args, **_kwargs):
        raise ZeroDivisionError("secret detail")

    monkeypatch.setattr(model, "generate", broken)
    err = code_of(service.generate, "line", GenerateRequest(QUERY))
    assert err.code is ErrorCode.INTERNAL and "secret" not in err.message
    assert "ZeroDivisionError" in err.message


def test_checker_resolution() -> None:
    check = resolve_checker(CheckSpec("profile:profile_transfer"))
    rows = profile.train_queries()[:2]
    demos = profile.synthesize_profile(rows, mode=1)
    traj = np.stack([resample(d.trajectory, 100, d.times) for d in demos])
    assert check(traj, rows).all()
    with pytest.raises(Exception, match="unknown checker 'maze:x'"):
        resolve_checker(CheckSpec("maze:x"))
    with pytest.raises(Exception, match="valid: paper, strict"):
        resolve_checker(CheckSpec("docker:docker", criterion="lenient"))


def test_list_reports_states(tmp_path: Path) -> None:
    lib = SkillLibrary({"line": line_spec(), "idle": line_spec(name="idle")}, tmp_path)
    lib.train("line", line_demos())
    lib.mark_queued(["idle"])
    skills = {s["name"]: s for s in SkillService(lib).list_skills()["skills"]}
    assert skills["line"]["state"] == "ready" and skills["line"]["version"] == 1
    assert skills["idle"]["state"] == "queued" and skills["idle"]["training"]["state"] == "queued"


@pytest.mark.parametrize("duration", [5.0, 8.0, 0.3, 1e-3, 17.25])
@pytest.mark.parametrize("n_steps", [2, 3, 30, 100, 997])
def test_answer_times_are_linspace_bit_for_bit(duration: float, n_steps: int) -> None:
    times = _times(line_spec(), GenerateRequest(params={}, duration=duration), n_steps)
    np.testing.assert_array_equal(times, np.linspace(0.0, duration, n_steps))
    assert times.tobytes() == np.linspace(0.0, duration, n_steps).tobytes()
