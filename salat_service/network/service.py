"""What a skill query does, without any transport: request in, reply (or `WireError`) out.

The Zenoh server (`server.py`) and the in-process benchmark call the same
`SkillService`, so that the two differ only by the network:

    service = SkillService(library)
    reply = service.generate("docker", GenerateRequest(params={...}, robot="panda"))

A generation takes the skill's current model version once and finishes on it, builds
the frames from the task parameters, generates (the mean, latent samples with the
skill's checker choosing the best, or a verified search: `skills.verified`), places the
trajectory into the robot's base frame and solves IK. Concurrent mean queries of one
skill are generated in one forward pass (`generate_batch`).

A request without a mode gets the skill's default: `verified` for a skill with a check
(declared or from its scene), `mean` otherwise. A verified request spends at most its
budget (`max_candidates`, `max_compute_ms`), bounded by the service's `BudgetCaps`, and
answers a candidate that passed every check or the error `no_valid_trajectory`.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
import traceback
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..core.frames import LAYOUTS
from ..errors import ConfigError, InputError, SalatError, StoreUnavailableError, choices
from ..skills.checkers import Checker, resolve_checker
from ..skills.library import NotTrainedError, SkillLibrary, UnknownSkillError
from ..skills.robot_check import RobotCheck, scene_obstacles
from ..skills.spec import SkillSpec
from ..skills.verified import (
    BudgetCaps,
    VerifiedResult,
    can_sample,
    generate_verified,
    one_torch_thread,
    query_check,
)
from ..skills.versions import ModelVersion
from .wire import (
    ErrorCode,
    GenerateReply,
    GenerateRequest,
    RobotTrajectory,
    WireError,
    encode_array,
)

__all__ = ["RobotPool", "SkillService", "default_mode", "to_wire_error"]

log = logging.getLogger(__name__)


def to_wire_error(exc: BaseException) -> WireError:
    """Map any exception to the protocol error a client sees.

    Errors raised on purpose keep their message; anything else is `internal`, logged here
    with its traceback, and reported without internals.
    """
    if isinstance(exc, WireError):
        return exc
    if isinstance(exc, UnknownSkillError):
        return WireError(ErrorCode.UNKNOWN_SKILL, str(exc))
    if isinstance(exc, NotTrainedError):
        return WireError(ErrorCode.NOT_TRAINED, str(exc), progress=exc.status.to_dict())
    if isinstance(exc, InputError | ConfigError):
        return WireError(ErrorCode.BAD_REQUEST, str(exc))
    if isinstance(exc, StoreUnavailableError):
        log.warning("%s", exc)  # it names the database: for the log, not for clients
        return WireError(
            ErrorCode.UNAVAILABLE, "the store's database does not answer; try again once it is back"
        )
    log.error("internal error: %s", "".join(traceback.format_exception(exc)))
    if isinstance(exc, SalatError):
        return WireError(ErrorCode.INTERNAL, str(exc))
    return WireError(ErrorCode.INTERNAL, f"{type(exc).__name__} while answering; see server log")


class RobotPool:
    """Robot models by name, loaded once and shared by every worker thread.

    Args:
        models_dir: Folder of robot TOMLs; default `kinematics.default_models_dir()`.
    """

    def __init__(self, models_dir: str | None = None) -> None:
        from ..kinematics import available_robots

        self.models_dir = models_dir
        self.names = tuple(available_robots(models_dir))
        self._robots: dict[str, Any] = {}
        self._lock = threading.Lock()

    def check(self, name: str) -> None:
        """Refuse a robot that does not exist, without loading any model.

        Raises:
            WireError: `bad_request` listing the robots that exist.
        """
        if name not in self.names:
            raise WireError(
                ErrorCode.BAD_REQUEST,
                f"unknown robot {name!r}; robots: {choices(self.names) or '(none)'}",
            )

    def get(self, name: str) -> Any:
        """The `kinematics.Robot` of that name.

        Raises:
            WireError: `bad_request` for a robot that does not exist, listing those that do.
        """
        robot = self._robots.get(name)
        if robot is not None:
            return robot
        self.check(name)
        from ..kinematics import load_robot

        with self._lock:
            if name not in self._robots:
                self._robots[name] = load_robot(name, self.models_dir)
            return self._robots[name]


def default_mode(spec: SkillSpec) -> str:
    """The mode of a request that names none: `verified` where the skill has a check."""
    return "mean" if spec.check is None else "verified"


def _quaternions(rotations: np.ndarray) -> np.ndarray:
    """`(T, 3, 3)` rotations → `(T, 4)` unit quaternions `qx, qy, qz, qw`."""
    import pinocchio as pin

    return np.array([pin.Quaternion(r).coeffs() for r in rotations])


class SkillService:
    """Answers list, info and generate requests from a `SkillLibrary`.

    Thread-safe: several worker threads call it at once.

    Args:
        library: The skills and their current versions.
        robots: Robot models for joint-space answers; default the shipped ones.
        caps: Bounds and defaults of verified requests' budgets.
    """

    def __init__(
        self,
        library: SkillLibrary,
        robots: RobotPool | None = None,
        caps: BudgetCaps | None = None,
    ) -> None:
        self.library = library
        self.robots = robots if robots is not None else RobotPool()
        self.caps = caps if caps is not None else BudgetCaps()
        one_torch_thread()  # the workers are the parallelism
        self._checkers: dict[str, Checker] = {}
        self._checkers_lock = threading.Lock()

    # ------------------------------------------------------------------ list / info
    def list_skills(self) -> dict[str, Any]:
        """The `salat/skills` answer: every skill with its state and version."""
        return {"skills": [self._summary(name) for name in self.library.names]}

    def _summary(self, name: str) -> dict[str, Any]:
        try:
            mv = self.library.current(name)
            status = self.library.status(name)  # a retraining run, if any
        except NotTrainedError as exc:
            mv, status = None, exc.status
        state = (
            "ready" if mv is not None else {"idle": "not_trained"}.get(status.state, status.state)
        )
        out: dict[str, Any] = {"name": name, "state": state, "version": None}
        if mv is not None:
            out.update(version=mv.version, kind=mv.model.kind)
        if status.state in ("training", "queued", "failed"):
            out["training"] = status.to_dict()
        return out

    def info(self, name: str) -> dict[str, Any]:
        """The `salat/skills/<skill>/info` answer.

        Raises:
            UnknownSkillError: No such skill.
        """
        spec = self.library.spec(name)
        out = self._summary(name)
        out.update(
            description=spec.description,
            dim=spec.dim,
            n_steps=spec.n_steps,
            units=spec.units,
            duration=spec.duration,
            frames=[
                {"name": f.name, "layout": f.layout, "fields": list(LAYOUTS[f.layout].fields)}
                for f in spec.frames
            ],
            model={"kind": spec.model.kind, "settings": dict(spec.model.settings)},
            versions=self.library.versions(name),
            history=self.library.history(name),
            default_mode=default_mode(spec),
            check=None
            if spec.check is None
            else {"kind": spec.check.kind, "criterion": spec.check.criterion},
            scene=None if spec.scene is None else spec.scene.to_dict(),
            placement=None if spec.placement is None else spec.to_dict()["placement"],
            robots=list(self.robots.names) if spec.placement is not None else [],
        )
        try:
            mv = self.library.current(name)
        except NotTrainedError:
            out["modes"] = []
        else:
            sampling = ["sample", "best"] if spec.check is not None else ["sample"]
            modes = ["mean", *sampling] if can_sample(mv.model) else ["mean"]
            out["modes"] = modes if spec.check is None else [*modes, "verified"]
            out["model_meta"] = {
                k: v for k, v in mv.meta.items() if isinstance(v, str | int | float | bool)
            }
        return out

    # ------------------------------------------------------------------ generate
    def generate(self, skill: str, request: GenerateRequest) -> GenerateReply:
        """Answer one generation request.

        Raises:
            WireError: Any failure, with its protocol code.
        """
        (result,) = self.generate_batch(skill, [request])
        if isinstance(result, WireError):
            raise result
        return result

    def generate_batch(
        self, skill: str, requests: Sequence[GenerateRequest]
    ) -> list[GenerateReply | WireError]:
        """Answer several requests for one skill, mean requests in one forward pass.

        Returns:
            One reply or `WireError` per request, in order.
        """
        started = time.perf_counter()
        try:
            spec = self.library.spec(skill)
        except Exception as exc:
            return [to_wire_error(exc)] * len(requests)
        out: list[GenerateReply | WireError | None] = [None] * len(requests)
        frames: list[tuple[np.ndarray, np.ndarray] | None] = []
        requests = [
            r if r.mode else dataclasses.replace(r, mode=default_mode(spec)) for r in requests
        ]
        for i, req in enumerate(requests):
            try:
                frames.append(self._validated(spec, req))
            except Exception as exc:
                frames.append(None)
                out[i] = to_wire_error(exc)
        # Only requests the skill could answer learn that it has no model yet: a wrong
        # request is wrong whatever the training does.
        try:
            mv = self.library.current(skill)  # held for the whole batch
        except Exception as exc:
            missing = to_wire_error(exc)
            return [missing if o is None else o for o in out]
        # Mean requests of one T share a forward pass.
        groups: dict[int, list[int]] = {}
        for i, req in enumerate(requests):
            if out[i] is None and req.mode == "mean":
                groups.setdefault(req.n_steps or spec.n_steps, []).append(i)
        for n_steps, idx in groups.items():
            try:
                A, b = _joined([frames[i] for i in idx])
                # Built by `frames_from_params` (`_validated`): checked once, not twice.
                gen = mv.model.generate(A, b, n_steps=n_steps, checked=True)
            except Exception as exc:
                for i in idx:
                    out[i] = to_wire_error(exc)
                continue
            for j, i in enumerate(idx):
                att = None if gen.attention is None else gen.attention[j]
                out[i] = self._finish(spec, mv, requests[i], gen.trajectories[j], att, started)
        for i, req in enumerate(requests):
            if out[i] is None and req.mode == "verified":
                out[i] = self._verified(spec, mv, req, frames[i], started)
            elif out[i] is None:
                out[i] = self._sampled(spec, mv, req, frames[i], started)
        return out  # type: ignore[return-value]

    def _validated(self, spec: SkillSpec, req: GenerateRequest) -> tuple[np.ndarray, np.ndarray]:
        """Check a request against the skill's spec (no model needed); its frames.

        Returns:
            The frames of the task parameters, `A: (1, K, D, D)` and `b: (1, K, D)`.

        Raises:
            InputError, WireError: Parameters that do not fit the skill's frames, `best`
                or `verified` without a checker, a budget outside `verified` or beyond the
                caps, samples with `verified`, or a robot the skill cannot drive or that
                does not exist.
        """
        frames = spec.task.frames_from_params(req.params)
        if req.mode == "best" and spec.check is None:
            raise WireError(
                ErrorCode.BAD_REQUEST,
                f"skill {spec.name!r} has no checker to choose the best sample; use mode 'sample'",
            )
        if req.mode in ("mean", "verified") and req.samples != 1:
            raise WireError(
                ErrorCode.BAD_REQUEST,
                f"mode {req.mode!r} answers one trajectory; samples must be 1, got {req.samples}",
            )
        if req.mode == "verified":
            if spec.check is None:
                raise WireError(
                    ErrorCode.BAD_REQUEST,
                    f"skill {spec.name!r} has no check or scene to verify against; "
                    "use mode 'mean' or 'sample'",
                )
            self.caps.budget(req.max_candidates, req.max_compute_ms)
        elif req.max_candidates is not None or req.max_compute_ms is not None:
            raise WireError(
                ErrorCode.BAD_REQUEST,
                f"max_candidates and max_compute_ms are for mode 'verified', and skill "
                f"{spec.name!r} answers this request in mode {req.mode!r}",
            )
        if req.robot is not None:
            if spec.placement is None:
                raise WireError(
                    ErrorCode.BAD_REQUEST,
                    f"skill {spec.name!r} has no [placement]; it cannot drive a robot",
                )
            self.robots.check(req.robot)
        return frames

    def _sampled(
        self,
        spec: SkillSpec,
        mv: ModelVersion,
        req: GenerateRequest,
        frames: tuple[np.ndarray, np.ndarray],
        started: float,
    ) -> GenerateReply | WireError:
        try:
            if not can_sample(mv.model):
                raise WireError(
                    ErrorCode.BAD_REQUEST,
                    f"skill {spec.name!r} (version {mv.version}, {mv.model.kind}) generates "
                    f"the mean only; valid modes: mean"
                    + (", verified" if spec.check is not None else ""),
                )
            n_steps = req.n_steps or spec.n_steps
            gen = mv.model.sample(*frames, req.samples, seed=req.seed, n_steps=n_steps)
            samples = gen.trajectories[0]  # (S, T, D)
            checks = self._check(spec, req, samples)
            chosen = 0
            if req.mode == "best" and checks is not None and any(checks):
                chosen = checks.index(True)
            att = None if gen.attention is None else gen.attention[0, chosen]
            drawn = {"samples": samples, "checks": checks, "chosen": chosen}
            if req.mode == "best":
                return self._best(spec, mv, req, frames, samples[chosen], att, started, drawn)
            return self._finish(spec, mv, req, samples[chosen], att, started, **drawn)
        except Exception as exc:
            return to_wire_error(exc)

    def _checker(self, spec: SkillSpec) -> Checker:
        """The skill's checker, resolved once."""
        assert spec.check is not None  # modes that check were refused without one
        with self._checkers_lock:
            if spec.name not in self._checkers:
                self._checkers[spec.name] = resolve_checker(spec.check)
            return self._checkers[spec.name]

    def _check(
        self, spec: SkillSpec, req: GenerateRequest, samples: np.ndarray
    ) -> tuple[bool, ...] | None:
        if spec.check is None:  # `best` without a checker was refused by `_validated`
            return None
        row = np.concatenate([np.asarray(req.params[f], float) for f in spec.frame_names])
        passed = self._checker(spec)(samples, np.repeat(row[None], len(samples), axis=0))
        return tuple(bool(p) for p in passed)

    def _finish(
        self,
        spec: SkillSpec,
        mv: ModelVersion,
        req: GenerateRequest,
        trajectory: np.ndarray,
        attention: np.ndarray | None,
        started: float,
        **fields: Any,
    ) -> GenerateReply | WireError:
        """The reply for an answer that is not verified (`mean`, `sample`)."""
        try:
            times = _times(spec, req, len(trajectory))
            robot = None if req.robot is None else self._solve(spec, req, trajectory, times)
            return self._reply(spec, mv, trajectory, times, attention, started, robot, **fields)
        except Exception as exc:
            return to_wire_error(exc)

    def _best(
        self,
        spec: SkillSpec,
        mv: ModelVersion,
        req: GenerateRequest,
        frames: tuple[np.ndarray, np.ndarray],
        trajectory: np.ndarray,
        attention: np.ndarray | None,
        started: float,
        drawn: dict[str, Any],
    ) -> GenerateReply:
        """The `best` reply: the chosen draw, and whether it passes every check.

        With a robot, the whole joint trajectory is solved (a draw IK cannot follow is
        `unreachable`, as in `mean`) and then verified for limits and collisions.
        """
        assert spec.check is not None
        passed = bool(drawn["checks"][drawn["chosen"]])
        verification: dict[str, Any] = {
            "skill": {"check": spec.check.kind, "criterion": spec.check.criterion, "passed": passed}
        }
        times = _times(spec, req, len(trajectory))
        robot = None
        if req.robot is not None:
            robot = self._solve(spec, req, trajectory, times)
            check = self._robot_check(spec, req, frames, times)
            found = check.verify(robot.q, check.placement.to_base(trajectory))
            verification["robot"] = {**check.describe(), "passed": found.ok}
            if not found.ok:
                verification["robot"].update(
                    reason=found.reason, message=found.message, waypoint=found.waypoint
                )
            passed = passed and found.ok
        return self._reply(
            spec,
            mv,
            trajectory,
            times,
            attention,
            started,
            robot,
            verified=passed,
            verification=verification,
            **drawn,
        )

    def _verified(
        self,
        spec: SkillSpec,
        mv: ModelVersion,
        req: GenerateRequest,
        frames: tuple[np.ndarray, np.ndarray],
        started: float,
    ) -> GenerateReply | WireError:
        """The `verified` reply, or the error `no_valid_trajectory`."""
        try:
            budget = self.caps.budget(req.max_candidates, req.max_compute_ms)
            n_steps = req.n_steps or spec.n_steps
            times = _times(spec, req, n_steps)
            check = None if req.robot is None else self._robot_check(spec, req, frames, times)
            result = generate_verified(
                mv.model,
                *frames,
                query_check(spec, req.params, self._checker(spec)),
                budget=budget,
                robot=check,
                seed=req.seed,
                n_steps=n_steps,
                # Its own clock: a request batched behind others keeps its whole budget.
                started=time.perf_counter(),
            )
            if not result.verified:
                raise _no_valid(result, budget)
            answer = result.candidate
            robot = None
            if check is not None and answer.robot is not None:
                robot = _robot_trajectory(check.robot, answer.robot.targets, answer.robot.ik)
            return self._reply(
                spec,
                mv,
                answer.trajectory,
                times,
                answer.attention,
                started,
                robot,
                verified=True,
                candidates=result.candidates,
                repaired=result.repaired,
                verification=result.verification(),
            )
        except Exception as exc:
            return to_wire_error(exc)

    def _reply(
        self,
        spec: SkillSpec,
        mv: ModelVersion,
        trajectory: np.ndarray,
        times: np.ndarray,
        attention: np.ndarray | None,
        started: float,
        robot: RobotTrajectory | None,
        **fields: Any,
    ) -> GenerateReply:
        if fields.get("samples") is None:
            fields.pop("chosen", None)
        return GenerateReply(
            skill=spec.name,
            version=mv.version,
            kind=mv.model.kind,
            units=spec.units,
            frames=spec.frame_names,
            trajectory=trajectory,
            times=times,
            attention=attention,
            robot=robot,
            compute_ms=(time.perf_counter() - started) * 1e3,
            **fields,
        )

    def _robot_check(
        self,
        spec: SkillSpec,
        req: GenerateRequest,
        frames: tuple[np.ndarray, np.ndarray],
        times: np.ndarray,
    ) -> RobotCheck:
        """The robot check of one query: the robot among the skill's scene, placed for it."""
        from ..kinematics import collision_model

        robot = self.robots.get(req.robot)
        placement = spec.placement  # a skill without one was refused by `_validated`
        assert placement is not None
        A, b = frames
        obstacles = scene_obstacles(
            spec.scene,
            placement,
            A[0],
            b[0],
            allowed=collision_model(robot).tool_links,
        )
        return RobotCheck(robot, placement, times, q_init=req.seed_joints, obstacles=obstacles)

    def _solve(
        self, spec: SkillSpec, req: GenerateRequest, trajectory: np.ndarray, times: np.ndarray
    ) -> RobotTrajectory:
        from ..kinematics import solve_trajectory

        robot = self.robots.get(req.robot)
        placement = spec.placement  # a skill without one was refused by `_validated`
        assert placement is not None
        if not np.isfinite(trajectory).all():
            raise WireError(ErrorCode.INTERNAL, "the model generated NaN or infinite points")
        targets = placement.to_base(trajectory)
        result = solve_trajectory(
            robot, targets, times, q_init=req.seed_joints, position_only=not placement.full_pose
        )
        if not result.ok:
            k = int(result.first_failure)
            raise WireError(
                ErrorCode.UNREACHABLE,
                result.reason,
                first_failure=k,
                position_error=float(result.position_error[k]),
                robot=robot.name,
            )
        return _robot_trajectory(robot, targets, result)


def _joined(frames: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Queries' frames `[(A (1, K, D, D), b (1, K, D))]` as one batch `(M, K, D, D), (M, K, D)`."""
    if len(frames) == 1:  # the usual lone query: no copy
        return frames[0]
    return np.concatenate([A for A, _ in frames]), np.concatenate([b for _, b in frames])


def _times(spec: SkillSpec, req: GenerateRequest, n_steps: int) -> np.ndarray:
    """`(T,)` time stamps of an answer [s], `n_steps` ≥ 2.

    The same values as `np.linspace(0, duration, n_steps)`, bit for bit (its arithmetic
    when it starts at 0), at a third of its cost per answer.
    """
    duration = req.duration or spec.duration
    times = np.arange(n_steps) * (duration / (n_steps - 1))
    times[-1] = duration
    return times


def _robot_trajectory(robot: Any, targets: np.ndarray, ik: Any) -> RobotTrajectory:
    """The reply's joint part from IK that reached every target (`kinematics.IKResult`)."""
    if targets.ndim == 3:  # full poses
        positions, rotations = targets[:, :3, 3], targets[:, :3, :3]
    else:
        positions, rotations = targets, robot.ee_poses(ik.q)[:, :3, :3]
    return RobotTrajectory(
        robot=robot.name,
        joint_names=tuple(ik.joint_names),
        q=ik.q,
        times=ik.times,
        positions=positions,
        orientations=_quaternions(rotations),
        position_error=ik.position_error,
        orientation_error=ik.orientation_error,
        ik_ok=bool(ik.ok),
    )


_STOPPED = {
    "max_candidates": "max_candidates = {max_candidates} examined",
    "max_compute_ms": "max_compute_ms = {max_compute_ms:g} spent",
    "mean_only": "the model has no distribution to draw more candidates from",
}


def _no_valid(result: VerifiedResult, budget: Any) -> WireError:
    """The error of a verified search that found nothing, with its counts and closest miss."""
    why = _STOPPED[result.stopped].format(**dataclasses.asdict(budget))
    counts = "; ".join(
        f"{stage}: " + ", ".join(f"{reason} {n}" for reason, n in sorted(reasons.items()))
        for stage, reasons in result.failures.items()
    )
    closest = result.candidate.to_dict()
    closest["trajectory"] = encode_array(closest["trajectory"])
    return WireError(
        ErrorCode.NO_VALID_TRAJECTORY,
        f"none of {result.candidates} candidates passed every check ({why}); "
        f"failed: {counts or 'nothing checked'}",
        candidates=result.candidates,
        failures=result.failures,
        stopped=result.stopped,
        closest=closest,
        checked=result.checked,
        budget=dataclasses.asdict(budget),
        work=result.work(),
    )
