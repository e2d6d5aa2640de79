"""Verified generation: the first candidate trajectory that passes every check of a skill.

    check = query_check(spec, params)                        # the skill-space check
    result = generate_verified(model, *frames, check, budget=caps.budget(None, None))
    result.verified, result.candidate.trajectory, result.candidates

Candidates come in order: the model's mean first, then latent samples drawn `BATCH` per
forward pass, each batch in order of prior likelihood where the model gives it
(`Generation.log_prior`; in draw order otherwise). Checks run in order of cost:

1. the skill-space check (the skill's declared scene or checker), vectorised over groups
   of candidates that grow 1, 2, 4, ... up to `CHECK_BATCH` over the search;
2. only for a candidate that passes it, and only when a robot is named: IK and the robot
   check (`robot_check.RobotCheck`: limits, self- and scene collision), which stop at the
   first failing waypoint.

The answer is the first candidate that passes every check, or, when the budget (`Budget`:
candidates and compute time, each bounded by the server's `BudgetCaps`) runs out or the
model has no distribution to draw from, a failure with the number of candidates that
failed each condition and the closest candidate: one that passed the skill-space check and
failed the robot check latest on its path, else the one failing the fewest skill-space
conditions, least deep in the obstacles.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import ConfigError, InputError
from ..models import SkillModel
from .checkers import Checker, resolve_checker
from .robot_check import RobotCheck, RobotOutcome
from .spec import SkillSpec

__all__ = [
    "BATCH",
    "CHECK_BATCH",
    "STOPS",
    "Budget",
    "BudgetCaps",
    "Candidate",
    "SkillCheck",
    "VerifiedResult",
    "can_sample",
    "generate_verified",
    "one_torch_thread",
    "query_check",
    "warm_draws",
]

# Latent samples per forward pass: one pass of 64 costs about as much as one of 1.
BATCH = 64
# Most candidates skill-checked at once. The check is vectorised: a call has a fixed cost
# of several trajectories' checks, so groups grow while candidates keep failing, yet a
# search whose first candidates pass pays for few checks.
CHECK_BATCH = BATCH
# Why a search ended without a verified candidate.
STOPS = ("max_candidates", "max_compute_ms", "mean_only")


@dataclass(frozen=True)
class Budget:
    """What one verified request may spend.

    Attributes:
        max_candidates: Candidates examined at most (the mean counts as one).
        max_compute_ms: Compute time at most [ms], from the start of the request; checked
            between forward passes, between skill-check batches and inside the robot check
            (between IK chunks).
    """

    max_candidates: int
    max_compute_ms: float


def _positive_int(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(f"{name} must be a positive integer, got {value!r}")
    return value


def _positive_ms(value: Any, name: str) -> float:
    if (
        isinstance(value, bool)
        or not isinstance(value, int | float)
        or not (math.isfinite(value) and value > 0)
    ):
        raise ConfigError(f"{name} must be a positive number of milliseconds, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class BudgetCaps:
    """The server-side bounds of a verified request's budget, and its defaults.

    Attributes:
        max_candidates: Most candidates a request may ask for.
        max_compute_ms: Most compute time a request may ask for [ms].
        default_candidates: Candidates of a request that names none (the mean and four
            batches).
        default_compute_ms: Compute time of a request that names none [ms].
    """

    max_candidates: int = 1 + 16 * BATCH
    max_compute_ms: float = 2000.0
    default_candidates: int = 1 + 4 * BATCH
    default_compute_ms: float = 500.0

    def __post_init__(self) -> None:
        for name in ("max_candidates", "default_candidates"):
            _positive_int(getattr(self, name), name)
        for name in ("max_compute_ms", "default_compute_ms"):
            object.__setattr__(self, name, _positive_ms(getattr(self, name), name))
        if self.default_candidates > self.max_candidates:
            raise ConfigError(
                f"default_candidates {self.default_candidates} exceeds max_candidates "
                f"{self.max_candidates}"
            )
        if self.default_compute_ms > self.max_compute_ms:
            raise ConfigError(
                f"default_compute_ms {self.default_compute_ms:g} exceeds max_compute_ms "
                f"{self.max_compute_ms:g}"
            )

    def budget(self, max_candidates: int | None, max_compute_ms: float | None) -> Budget:
        """A request's budget: what it asks for, or the defaults.

        Raises:
            InputError: A value beyond its cap, naming the cap.
        """
        if max_candidates is not None and max_candidates > self.max_candidates:
            raise InputError(
                f"max_candidates {max_candidates} exceeds the server's cap max_candidates = "
                f"{self.max_candidates}"
            )
        if max_compute_ms is not None and max_compute_ms > self.max_compute_ms:
            raise InputError(
                f"max_compute_ms {max_compute_ms:g} exceeds the server's cap max_compute_ms = "
                f"{self.max_compute_ms:g}"
            )
        return Budget(
            self.default_candidates if max_candidates is None else int(max_candidates),
            self.default_compute_ms if max_compute_ms is None else float(max_compute_ms),
        )


# ---------------------------------------------------------------------------- skill space
class SkillCheck:
    """The skill-space check of one query: which trajectories pass, and what the others fail.

    Args:
        details: `(S, T, D)` trajectories → condition name → `(S,)` booleans, holding
            `criterion` and every name of `conditions`.
        criterion: The key that decides.
        conditions: The conditions reported when a trajectory fails, in check order.
        description: What is checked (for a reply's `verification`).
        depth: `(S, T, D)` trajectories → `(S,)` how deep each lies in the obstacles
            [unit], to rank near misses; `None` when the check has no obstacles to measure.
    """

    def __init__(
        self,
        details: Callable[[np.ndarray], Mapping[str, np.ndarray]],
        criterion: str,
        conditions: Sequence[str],
        description: Mapping[str, Any],
        depth: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> None:
        self._details = details
        self.criterion = criterion
        self.conditions = tuple(conditions)
        self.description = dict(description)
        self._depth = depth

    @property
    def reasons(self) -> tuple[str, ...]:
        """What a trajectory can fail: the conditions, then the criterion itself."""
        return (*self.conditions, self.criterion)

    def __call__(self, trajectories: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Check `(S, T, D)` trajectories.

        Returns:
            `(S,)` passed, and `(S, len(reasons))` which of the `reasons` each fails: the
            conditions it fails, or the criterion alone when it fails none of them yet
            does not pass (nothing for one that passes).
        """
        d = self._details(trajectories)
        passed = np.asarray(d[self.criterion], dtype=bool)
        fails = np.stack([~np.asarray(d[c], dtype=bool) for c in self.conditions], axis=1)
        fails &= ~passed[:, None]
        return passed, np.column_stack([fails, ~passed & ~fails.any(axis=1)])

    def depth(self, trajectories: np.ndarray) -> np.ndarray:
        """`(S,)` deepest penetration into the obstacles [unit]; zeros without obstacles."""
        if self._depth is None:
            return np.zeros(len(trajectories))
        return self._depth(trajectories)


def query_check(
    spec: SkillSpec,
    params: Mapping[str, np.ndarray],
    checker: Checker | None = None,
) -> SkillCheck:
    """The skill-space check of one query of a skill.

    A scene check (`check.kind = "scene"`) reports each of the scene's conditions that
    decides the criterion; another checker is one condition, named after its kind.

    Args:
        spec: The skill; it must have a check.
        params: Frame name → `(width,)` task parameters of the query.
        checker: The skill's resolved checker (`resolve_checker(spec.check)`), to reuse.

    Raises:
        ConfigError: The skill has no check.
    """
    check = spec.check
    if check is None:
        raise ConfigError(f"skill {spec.name!r} has no check to verify against")
    row = np.concatenate([np.asarray(params[f], float).reshape(-1) for f in spec.frame_names])
    described = {"check": check.kind, "criterion": check.criterion}
    scene = check.scene
    if scene is None:
        run = checker if checker is not None else resolve_checker(check)

        def details(trajectories: np.ndarray) -> dict[str, np.ndarray]:
            return {check.kind: run(trajectories, np.repeat(row[None], len(trajectories), 0))}

        return SkillCheck(details, check.kind, (check.kind,), described)
    A, b = scene.task.frames_from_params(row[None])

    conditions = (
        "finite",
        *(f"clear_{o.name}" for o in scene.obstacles),
        *(
            c.name
            for c in scene.constraints
            if check.criterion == "strict" or c.criterion == "paper"
        ),
    )
    return SkillCheck(
        scene.check_at(A, b),
        check.criterion,
        conditions,
        described,
        depth=lambda x: scene.penetration(
            x, np.repeat(A, len(x), axis=0), np.repeat(b, len(x), axis=0)
        ).max(axis=1),
    )


# ---------------------------------------------------------------------------- the search
@dataclass(frozen=True)
class Candidate:
    """One examined candidate.

    Attributes:
        index: 0 for the mean, k for the k-th draw examined.
        trajectory: `(T, D)` [skill unit].
        attention: `(T, K)` frame weights, for models that have them.
        stage: `""` when it passed every check, else where it failed: `skill` or `robot`.
        failed: The skill-space conditions it fails, or its robot check's reason.
        depth: Its deepest penetration into the scene's obstacles [skill unit].
        robot: Its robot check, if it had one.
    """

    index: int
    trajectory: np.ndarray
    attention: np.ndarray | None
    stage: str = ""
    failed: tuple[str, ...] = ()
    depth: float = 0.0
    robot: RobotOutcome | None = None

    def closeness(self) -> tuple[float, ...]:
        """Sort key, smaller is closer.

        Robot-stage misses first, by how far along the path they got, then skill-stage
        ones by conditions failed and depth; ties go to the earlier candidate.
        """
        if self.stage == "robot":
            reached = (
                -1 if self.robot is None or self.robot.waypoint is None else self.robot.waypoint
            )
            return (0.0, -float(reached), 0.0, 0.0, float(self.index))
        return (1.0, 0.0, float(len(self.failed)), self.depth, float(self.index))

    def to_dict(self) -> dict[str, Any]:
        """As plain values (the trajectory stays an array)."""
        out: dict[str, Any] = {
            "candidate": self.index,
            "stage": self.stage,
            "failed": list(self.failed),
            "depth": float(self.depth),
            "trajectory": self.trajectory,
        }
        if self.robot is not None:
            out["robot"] = self.robot.to_dict()
        return out


@dataclass(frozen=True)
class VerifiedResult:
    """The outcome of a verified generation.

    Attributes:
        verified: Whether `candidate` passed every check.
        candidate: The verified candidate, or the closest miss.
        candidates: Candidates examined (the mean counts as one).
        repaired: Whether the answer was repaired (near misses are not repaired yet: always
            False).
        failures: Stage (`skill`, `robot`) → reason → candidates that failed it (a
            candidate failing several skill-space conditions counts under each).
        stopped: `""` when verified; else why the search ended: a `STOPS` entry.
        compute_ms: Time spent [ms], from the start of the request.
        robot_checks: Candidates given to the robot check.
        ik_iterations: Newton steps of every IK solve.
        checked: What was checked: the skill-space check (`check`, `criterion`) and, with
            a robot, `robot` (its name, the robot checks and the obstacles).
    """

    verified: bool
    candidate: Candidate
    candidates: int
    repaired: bool
    failures: dict[str, dict[str, int]]
    stopped: str
    compute_ms: float
    robot_checks: int
    ik_iterations: int
    checked: dict[str, Any] = field(default_factory=dict)

    def verification(self) -> dict[str, Any]:
        """What was checked and what `candidate` gave, as plain values.

        A reply's `verification`: `skill` and, with a robot, `robot`, each with `passed`.
        """
        c = self.candidate
        out: dict[str, Any] = {
            "skill": {
                **self.checked["skill"],
                "passed": c.stage != "skill",
                "failed": list(c.failed) if c.stage == "skill" else [],
            }
        }
        if "robot" in self.checked:
            robot = {} if c.robot is None else c.robot.to_dict()
            out["robot"] = {**self.checked["robot"], "passed": False, **robot}
        return out

    def work(self) -> dict[str, Any]:
        """What the search spent, as plain values."""
        return {
            "candidates": self.candidates,
            "robot_checks": self.robot_checks,
            "ik_iterations": self.ik_iterations,
            "compute_ms": float(self.compute_ms),
        }


class _Search:
    """The running state of one search: counts, the closest miss, the clock."""

    def __init__(
        self,
        check: SkillCheck,
        robot: RobotCheck | None,
        budget: Budget,
        started: float,
    ) -> None:
        self.check, self.robot, self.budget = check, robot, budget
        self.started = started
        self.deadline = started + budget.max_compute_ms / 1e3
        self.examined = 0
        self.robot_checks = 0
        self.ik_iterations = 0
        self.failures: dict[str, Counter] = {"skill": Counter(), "robot": Counter()}
        # The closest robot-stage miss (closer than any skill-stage one), and the
        # skill-stage misses failing fewest conditions (index, trajectory, attention,
        # reasons failed): their depths, which rank them, are measured only if the
        # search ends without a verified candidate.
        self.closest: Candidate | None = None
        self.near: list[tuple[int, np.ndarray, np.ndarray | None, np.ndarray]] = []
        self.found: Candidate | None = None
        self.stopped = ""
        self.group = 1

    def out_of_time(self) -> bool:
        """Whether the compute budget is spent; the mean is examined whatever the budget."""
        if self.examined and time.perf_counter() > self.deadline:
            self.stopped = "max_compute_ms"
        return self.stopped == "max_compute_ms"

    def left(self) -> int:
        return self.budget.max_candidates - self.examined

    def examine(self, trajectories: np.ndarray, attention: np.ndarray | None) -> bool:
        """Check candidates `(S, T, D)` in order; True once one passes every check.

        They are skill-checked in groups of 1, 2, 4, ... up to `CHECK_BATCH`, growing
        across calls (a group takes the rest of the batch where that is less than the next
        group): a search whose first candidates pass pays for few checks, one whose
        candidates fail for few calls.
        """
        start = 0
        while start < len(trajectories):
            if self.out_of_time():
                return False
            rest = len(trajectories) - start
            size = rest if rest < self.group + min(2 * self.group, CHECK_BATCH) else self.group
            group = trajectories[start : start + size][: self.left()]
            att = None if attention is None else attention[start : start + len(group)]
            if self._examine_group(group, att):
                return self.found is not None
            if self.left() <= 0:
                self.stopped = "max_candidates"
                return False
            start, self.group = start + len(group), min(2 * self.group, CHECK_BATCH)
        return False

    def _examine_group(self, group: np.ndarray, attention: np.ndarray | None) -> bool:
        """Skill-check a group, then robot-check its passers in order.

        Returns:
            True once one passes every check or the search must stop; the candidates up
            to there count as examined.
        """
        passed, fails = self.check(group)
        base, end, done = self.examined, len(group), False
        for i in np.flatnonzero(passed):
            att = None if attention is None else attention[i]
            if self._robot_passes(Candidate(base + int(i), group[i], att)) or self.stopped:
                end, done = int(i) + 1, True
                break
        self.examined = base + end
        self._count_misses(group[:end], attention, fails[:end], base)
        return done

    def _count_misses(
        self, group: np.ndarray, attention: np.ndarray | None, fails: np.ndarray, base: int
    ) -> None:
        """Count a group's skill-stage misses per reason; keep those failing fewest."""
        n_failed = fails.sum(axis=1)
        missed = n_failed > 0
        if not missed.any():
            return
        for reason, n in zip(self.check.reasons, fails[missed].sum(axis=0), strict=True):
            if n:
                self.failures["skill"][reason] += int(n)
        fewest = int(n_failed[missed].min())
        kept = int(self.near[0][3].sum()) if self.near else None
        if kept is not None and fewest > kept:
            return
        if kept is None or fewest < kept:
            self.near = []
        for i in np.flatnonzero(n_failed == fewest):
            att = None if attention is None else attention[i]
            self.near.append((base + int(i), group[i], att, fails[i]))

    def _robot_passes(self, candidate: Candidate) -> bool:
        if self.robot is None:
            self.found = candidate
            return True
        outcome = self.robot(candidate.trajectory, deadline=self.deadline)
        self.robot_checks += 1
        self.ik_iterations += outcome.iterations
        checked = dataclasses.replace(
            candidate,
            stage="" if outcome.ok else "robot",
            failed=() if outcome.ok else (outcome.reason,),
            robot=outcome,
        )
        if outcome.ok:
            self.found = checked
            return True
        if outcome.reason == "max_compute_ms":
            self.stopped = "max_compute_ms"  # not a verdict on the candidate: not counted
        else:
            self.failures["robot"][outcome.reason] += 1
        if self.closest is None or checked.closeness() < self.closest.closeness():
            self.closest = checked
        return False

    def _closest(self) -> Candidate:
        """The closest miss: the robot-stage one, else the shallowest of the nearest."""
        if self.closest is not None:
            return self.closest
        depths = self.check.depth(np.stack([m[1] for m in self.near]))
        index, trajectory, attention, fails = self.near[int(np.argmin(depths))]  # first of ties
        failed = tuple(r for r, f in zip(self.check.reasons, fails, strict=True) if f)
        return Candidate(index, trajectory, attention, "skill", failed, float(depths.min()))

    def result(self) -> VerifiedResult:
        found = self.found
        answer = found if found is not None else self._closest()
        return VerifiedResult(
            verified=found is not None,
            candidate=answer,
            candidates=self.examined,
            repaired=False,
            failures={k: dict(v) for k, v in self.failures.items() if v},
            stopped="" if found is not None else self.stopped,
            compute_ms=(time.perf_counter() - self.started) * 1e3,
            robot_checks=self.robot_checks,
            ik_iterations=self.ik_iterations,
            checked=self._checked(),
        )

    def _checked(self) -> dict[str, Any]:
        out: dict[str, Any] = {"skill": dict(self.check.description)}
        if self.robot is not None:
            out["robot"] = self.robot.describe()
        return out


def one_torch_thread() -> None:
    """Let torch compute on one thread in this process, as query workers should.

    Workers answer queries side by side; torch's intra-op threads on top of them compete
    for the same cores: on a busy 2-core machine a 64-sample pass took 1.6 s with torch's
    default 2 threads and 64 ms with 1. Training runs set their own count
    (`models.training.torch_session`) and restore this one.
    """
    try:
        import torch
    except ImportError:  # pragma: no cover (torch is a dependency)
        return
    torch.set_num_threads(1)


def can_sample(model: SkillModel) -> bool:
    """Whether the model's kind draws samples (has a distribution), not only its mean."""
    return type(model)._sample is not SkillModel._sample


def _batch_seed(seed: int, batch: int) -> int:
    """The draw seed of batch `batch` of a request seeded `seed` (distinct per batch)."""
    return int(np.random.SeedSequence([seed, batch]).generate_state(1)[0])


def generate_verified(
    model: SkillModel,
    A: np.ndarray,
    b: np.ndarray,
    check: SkillCheck,
    *,
    budget: Budget,
    robot: RobotCheck | None = None,
    seed: int = 0,
    n_steps: int | None = None,
    started: float | None = None,
) -> VerifiedResult:
    """Search the model's candidates for one query until one passes every check.

    Args:
        model: The fitted model.
        A: `(1, K, D, D)` the query's frame rotations.
        b: `(1, K, D)` the query's frame origins [unit].
        check: The query's skill-space check (`query_check`).
        budget: What the search may spend.
        robot: The robot check of the query, or `None` for skill space only.
        seed: Seed of the draws (equal seeds give equal answers).
        n_steps: Points per trajectory; default the model's T.
        started: `time.perf_counter()` at the start of the request (the budget counts
            from there); default now.

    Returns:
        The verified candidate, or the closest miss with the counts.
    """
    search = _Search(check, robot, budget, time.perf_counter() if started is None else started)
    mean = model.generate(A, b, n_steps=n_steps)
    if search.examine(mean.trajectories, mean.attention):
        return search.result()
    if not can_sample(model) and not search.stopped:
        search.stopped = "mean_only"
    batch = 0
    while not search.stopped and not search.out_of_time():
        n = min(BATCH, search.left())
        gen = model.sample(A, b, n, seed=_batch_seed(seed, batch), n_steps=n_steps)
        batch += 1
        order = _by_likelihood(gen.log_prior, n)
        draws = gen.trajectories[0][order]
        att = None if gen.attention is None else gen.attention[0][order]
        if search.examine(draws, att):
            break
    return search.result()


def warm_draws(
    model: SkillModel, *, seed: int = 0, candidates: int = BudgetCaps.default_candidates
) -> None:
    """Draw now the sample batches that a verified search seeded `seed` asks for first.

    A sampling model keeps its draws per seed and batch size (`SALaT`: its inverse flows
    cost most of a sampled generation), and they do not depend on the query; drawn here,
    with any frames, they are not paid for by the first requests. A model that only
    generates its mean has nothing to draw.

    Args:
        model: The fitted model.
        seed: The requests' seed (the wire's default is 0).
        candidates: The search's candidates, the mean included: its batches are drawn.
    """
    if not can_sample(model):
        return
    k, d = model.n_frames_, model.dim_
    A, b = np.broadcast_to(np.eye(d), (1, k, d, d)), np.zeros((1, k, d))
    for batch in range(math.ceil((candidates - 1) / BATCH)):
        model.sample(A, b, BATCH, seed=_batch_seed(seed, batch))


def _by_likelihood(log_prior: np.ndarray | None, n: int) -> np.ndarray:
    """Indices of n draws, most likely under the prior first (draw order without one)."""
    if log_prior is None:
        return np.arange(n)
    return np.argsort(-np.asarray(log_prior)[0], kind="stable")
