"""A declared scene: shapes attached to a skill's frames, path constraints, and the check.

The `[scene]` table of a `skill.toml` (the same map arrives with `define`):

    [[scene.obstacles]]            # no point of a trajectory may lie strictly inside
    name = "start_docker"
    kind = "polygon"               # any kind of `SHAPES` of the skill's dimension
    frame = "start"                # a frame of the skill; leave out for skill space
    vertices = [[-1.6, 1.5], [-1.6, -1.5], ...]

    [[scene.regions]]              # shapes the constraints refer to
    name = "start_slot"
    kind = "box"
    frame = "start"
    lower = [-0.8, -0.9]
    upper = [2.4, 0.9]
    open = ["y"]                   # |y| < 0.9, x in [-0.8, 2.4]

    [[scene.constraints]]          # a kind of `CONSTRAINTS` and its fields
    kind = "starts_inside"
    region = "start_slot"

`Scene.check` scores a batch as the docker benchmark does: each trajectory is resampled
linearly by index to `CHECK_POINTS` points, and every condition is tested on those
points, vectorised over the batch. Two criteria combine the conditions: `paper`: finite,
clear of every obstacle, and the endpoint constraints (`start_within`, `goal_within`);
`strict`: `paper` and every other constraint.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ...errors import ConfigError, InputError, choices
from ..frames import TaskSpec, check_frames
from ..limits import NAME_PATTERN
from .constraints import Constraint, Enters, constraint_from_mapping
from .shapes import BOUNDARY_TOL, Shape, shape_from_mapping

__all__ = ["CHECK_POINTS", "CRITERIA", "Placed", "Scene", "resample_by_index"]

CHECK_POINTS = 1000
CRITERIA = ("paper", "strict")
# Trajectories scored at once: bounds the (batch, CHECK_POINTS, ...) temporaries.
_BATCH = 256
# Relative rounding of a check point's frame coordinates against its segment's ends' (a
# few ulp of the largest coordinate; this is ten million times that).
_ROUNDING = 1e-8
# Points below this magnitude interpolate to finite points; others are resampled to see.
_HUGE = 1e300
_SECTIONS = ("obstacles", "regions", "constraints")
_RESERVED = ("finite", *CRITERIA)


def resample_by_index(trajectories: np.ndarray, n_points: int = CHECK_POINTS) -> np.ndarray:
    """Resample trajectories linearly by index, per coordinate (`DOCKER_BENCHMARK.md`).

    Args:
        trajectories: `(N, T, D)` points, T >= 2 [unit].
        n_points: Points of the result.

    Returns:
        `(N, n_points, D)` points, the first and last equal to the input's [unit].
    """
    t = trajectories.shape[1]
    index = np.linspace(0.0, t - 1, n_points)
    lo = np.minimum(index.astype(int), t - 2)
    w = (index - lo)[None, :, None]
    return trajectories[:, lo] * (1 - w) + trajectories[:, lo + 1] * w


def _to_frame(points: np.ndarray, A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """`(N, P, D)` points in the frames `A: (N, D, D)`, `b: (N, D)`: `Aᵀ (x − b)`.

    Products summed coordinate by coordinate in axis order, not by `matmul`, whose
    kernels may fuse the multiply-adds: the local coordinates are then bit-identical to
    `core.docker`'s, so a point on a boundary gets the same verdict from both checkers.
    """
    d = points - b[:, None, :]
    out = np.empty_like(d)
    for j in range(d.shape[-1]):
        acc = d[..., 0] * A[:, None, 0, j]
        for i in range(1, d.shape[-1]):
            acc = acc + d[..., i] * A[:, None, i, j]
        out[..., j] = acc
    return out


@dataclass(frozen=True)
class Placed:
    """A named shape of a scene, attached to a frame of the skill or fixed in skill space.

    Attributes:
        name: Unique in its scene (lower-case identifier).
        shape: The shape, in the frame's coordinates.
        frame: A frame name of the skill; `None`: skill space.
    """

    name: str
    shape: Shape
    frame: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """The entry as its scene table."""
        out: dict[str, Any] = {"name": self.name}
        if self.frame is not None:
            out["frame"] = self.frame
        return {**out, **self.shape.to_dict()}


def _in_frame(points: np.ndarray, A: np.ndarray, b: np.ndarray, k: int | None) -> np.ndarray:
    """`(N, P, D)` points in frame `k` of `A: (N, K, D, D)`, `b: (N, K, D)`.

    `k = None`: the points as they are, in skill space.
    """
    return points if k is None else _to_frame(points, A[:, k], b[:, k])


def _margin(trajectories: np.ndarray, b: np.ndarray) -> float:
    """How far outside a shape's cover a computed point of it may fall [unit].

    The rounding of frame coordinates computed from these points and origins, and the
    shapes' boundary tolerance, with room to spare.
    """
    scale = max(np.abs(trajectories).max(initial=0.0), np.abs(b).max(initial=0.0))
    return _ROUNDING * (1.0 + scale) + 10 * BOUNDARY_TOL


def _meets(low: np.ndarray, high: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Whether boxes `[low, high]` `(..., D)` overlap any of `[lower, upper]` `(B, D)`.

    Open boxes (touching is not overlapping: the callers inflate them), compared
    coordinate by coordinate: numpy's `all` over a short last axis costs several times
    the comparisons themselves.
    """
    out = np.zeros(low.shape[:-1], dtype=bool)
    for box_low, box_high in zip(lower, upper, strict=True):
        meets = (high[..., 0] > box_low[0]) & (low[..., 0] < box_high[0])
        for j in range(1, low.shape[-1]):
            meets &= (high[..., j] > box_low[j]) & (low[..., j] < box_high[j])
        out |= meets
    return out


@functools.lru_cache(maxsize=64)
def _layout(t: int, n_points: int) -> tuple[np.ndarray, ...]:
    """Where `resample_by_index` takes `n_points` check points from T input points.

    Returns:
        `(P,)` the segment `lo` of each check point and its weight `w` (the point is
        `x[lo] (1 - w) + x[lo + 1] w`), and `(T - 1,)` per segment its number of check
        points and its first one.
    """
    index = np.linspace(0.0, t - 1, n_points)
    lo = np.minimum(index.astype(int), t - 2)
    count = np.bincount(lo, minlength=t - 1)
    out = (lo, index - lo, count, np.cumsum(count) - count)
    for a in out:
        a.flags.writeable = False  # shared by every view
    return out


class _View:
    """The check points of one batch, computed only where a test needs them.

    The check points are `resample_by_index`'s: point k lies on the segment from input
    point `lo[k]` to `lo[k] + 1`, so in any frame its coordinates lie in the box spanned
    by that segment's ends there, up to rounding (`margin` covers it, and the shapes'
    boundary tolerance). A shape is tested only at the points whose segment box meets a
    box of the shape's cover (`Shape.cover`; most of a path is far from any one shape),
    and those points are computed with `resample_by_index`'s and `_to_frame`'s
    arithmetic, the same coordinates to the bit: the verdicts are those of testing every
    point.

    Args:
        scene: The scene, for its frames and regions.
        trajectories: `(N, T, D)` finite input points [unit].
        A: `(N, K, D, D)` the frames' rotations, or `(1, K, D, D)` shared by all.
        b: `(N, K, D)` the frames' origins, or `(1, K, D)` [unit].
        n_points: Check points per trajectory.
    """

    def __init__(
        self,
        scene: Scene,
        trajectories: np.ndarray,
        A: np.ndarray,
        b: np.ndarray,
        n_points: int = CHECK_POINTS,
    ) -> None:
        n, t, d = trajectories.shape
        self._traj, self._A, self._b = trajectories, A, b
        self._flat = trajectories.reshape(n * t, d)
        self._lo, self._w, self._count, self._first = _layout(t, n_points)
        self.shape = (n, n_points)
        self._margin = _margin(trajectories, b)
        self._frames = {name: k for k, name in enumerate(scene.task.names)}
        self._regions = {r.name: r for r in scene.regions}
        self._boxes: dict[str | None, tuple[np.ndarray, np.ndarray]] = {}
        self._inside: dict[str, tuple[np.ndarray, tuple[np.ndarray, ...]]] = {}
        self._at: dict[tuple[str | None, int], np.ndarray] = {}

    def at(self, frame: str | None, index: int | np.ndarray) -> np.ndarray:
        """`(N, D)` one check point per trajectory, `index` (an int or `(N,)` ints) [unit]."""
        n, p = self.shape
        if not isinstance(index, int):
            return self._points(frame, np.arange(n), np.asarray(index) % p)
        if (frame, index) not in self._at:  # the endpoints, asked by several constraints
            self._at[frame, index] = self._points(frame, np.arange(n), np.full(n, index % p))
        return self._at[frame, index]

    def test(self, placed: Placed, test: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
        """`(N, P)` a shape's pointwise `test`, False at points away from its cover.

        `test` must be False outside the shape's cover (inflated by the boundary
        tolerance), as `strictly_inside` and `contains` are.
        """
        return self._test(placed, test)[0]

    def region_shape(self, region: str) -> Shape:
        return self._regions[region].shape

    def region_frame(self, region: str) -> str | None:
        return self._regions[region].frame

    def inside(self, region: str) -> np.ndarray:
        return self._inside_region(region)[0]

    def inside_points(self, region: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self._inside_region(region)[1]

    def _inside_region(self, region: str) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
        if region not in self._inside:
            placed = self._regions[region]
            self._inside[region] = self._test(placed, placed.shape.contains)
        return self._inside[region]

    def _test(
        self, placed: Placed, test: Callable[[np.ndarray], np.ndarray]
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
        """`test`'s `(N, P)` verdicts, and the rows, columns and points where it holds."""
        rows, cols = self._near(placed)
        out = np.zeros(self.shape, dtype=bool)
        points = self._points(placed.frame, rows, cols)
        holds = test(points) if len(rows) else np.zeros(0, dtype=bool)
        out[rows, cols] = holds
        return out, (rows[holds], cols[holds], points[holds])

    def _points(self, frame: str | None, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        # `take`: faster than fancy indexing here, the same values.
        at = rows * self._traj.shape[1] + np.take(self._lo, cols)
        w = np.take(self._w, cols)[:, None]
        points = np.take(self._flat, at, axis=0) * (1 - w) + np.take(self._flat, at + 1, axis=0) * w
        if frame is None:
            return points
        k = self._frames[frame]
        at_rows = slice(None) if len(self._A) == 1 else rows  # one placement: nothing to gather
        return _to_frame(points[:, None], self._A[at_rows, k], self._b[at_rows, k])[:, 0]

    def _near(self, placed: Placed) -> tuple[np.ndarray, np.ndarray]:
        """The check points whose segment box meets a box of the shape's cover, row by row.

        Returns:
            `(M,)` trajectory and `(M,)` check point indices.
        """
        low, high = self._segment_boxes(placed.frame)
        lower, upper = placed.shape.cover()
        meets = _meets(low, high, lower - self._margin, upper + self._margin)
        rows, segments = np.nonzero(meets & (self._count > 0))
        count = self._count[segments]
        # Each segment's points in order: its first point plus 0, 1, ..., count - 1.
        shift = np.repeat(self._first[segments] - (np.cumsum(count) - count), count)
        return np.repeat(rows, count), np.arange(len(shift)) + shift

    def _segment_boxes(self, frame: str | None) -> tuple[np.ndarray, np.ndarray]:
        """`(N, T - 1, D)` lower and upper corners of each segment in a frame."""
        if frame not in self._boxes:
            ends = _in_frame(self._traj, self._A, self._b, self._frames.get(frame))
            first, second = ends[:, :-1], ends[:, 1:]
            self._boxes[frame] = np.minimum(first, second), np.maximum(first, second)
        return self._boxes[frame]


@dataclass(frozen=True)
class Scene:
    """Obstacles, regions and path constraints of one skill.

    Attributes:
        task: The skill's frames and dimension.
        obstacles: Shapes no point may lie strictly inside.
        regions: Shapes the constraints refer to by name.
        constraints: Path constraints (`constraints.CONSTRAINTS`).
    """

    task: TaskSpec
    obstacles: tuple[Placed, ...] = ()
    regions: tuple[Placed, ...] = ()
    constraints: tuple[Constraint, ...] = ()

    def __post_init__(self) -> None:
        if not (self.obstacles or self.regions or self.constraints):
            raise ConfigError(f"scene declares nothing; give it {choices(_SECTIONS)}")
        names: dict[str, str] = {}
        for section, entries in (("obstacles", self.obstacles), ("regions", self.regions)):
            for i, entry in enumerate(entries):
                where = f"scene.{section}[{i}] ({entry.name})"
                if not isinstance(entry.name, str) or not NAME_PATTERN.match(entry.name):
                    raise ConfigError(
                        f"scene.{section}[{i}]: name {entry.name!r} must be 1-64 characters "
                        "of a-z, 0-9 and _, starting with a letter"
                    )
                if entry.name in names:
                    raise ConfigError(f"{where}: name repeats {names[entry.name]}'s")
                names[entry.name] = where
                if entry.frame is not None and entry.frame not in self.task.names:
                    raise ConfigError(
                        f"{where}: frame {entry.frame!r} is not a frame of this skill; "
                        f"its frames: {choices(self.task.names)} (leave frame out for skill space)"
                    )
                if entry.shape.dim != self.task.dim:
                    raise ConfigError(
                        f"{where}: a {entry.shape.dim}D {entry.shape.kind} in a "
                        f"{self.task.dim}D skill"
                    )
        self._check_constraints()

    def _check_constraints(self) -> None:
        regions = {r.name: r for r in self.regions}
        taken = {*_RESERVED, *(f"clear_{o.name}" for o in self.obstacles)}
        for i, c in enumerate(self.constraints):
            where = f"scene.constraints[{i}] ({c.name})"
            if c.name in taken:
                raise ConfigError(
                    f"{where}: name {c.name!r} is taken (by another constraint, an obstacle's "
                    f"condition or {choices(_RESERVED)}); give it another `name`"
                )
            taken.add(c.name)
            frame = getattr(c, "frame", None)
            if frame is not None and frame not in self.task.names:
                raise ConfigError(
                    f"{where}: frame {frame!r} is not a frame of this skill; "
                    f"its frames: {choices(self.task.names)}"
                )
            region = getattr(c, "region", None)
            if region is not None and region not in regions:
                valid = choices(regions) if regions else "none declared (add [[scene.regions]])"
                what = (
                    "is an obstacle, not a region"
                    if region in {o.name for o in self.obstacles}
                    else "does not exist"
                )
                raise ConfigError(f"{where}: region {region!r} {what}; regions: {valid}")
            if isinstance(c, Enters):
                lower, upper = regions[c.region].shape.bounds()
                side = "lower" if c.along[0] == "+" else "upper"
                face = lower[c.axis] if side == "lower" else upper[c.axis]
                if not np.isfinite(face):
                    raise ConfigError(
                        f"{where}: region {c.region!r} has no finite {side} {c.along[1]} "
                        f"bound to enter it along {c.along}"
                    )

    # ------------------------------------------------------------------ parsing
    @classmethod
    def from_mapping(cls, data: Any, task: TaskSpec) -> Scene:
        """Build and validate a scene from its `[scene]` table.

        Args:
            data: The table: `obstacles`, `regions` and `constraints`, lists of tables.
            task: The skill's frames and dimension.

        Raises:
            ConfigError: The first problem, naming the entry (`scene.obstacles[2]`) and
                its field.
        """
        if not isinstance(data, Mapping):
            raise ConfigError(f"scene must be a table, got {type(data).__name__}")
        unknown = sorted(set(data) - set(_SECTIONS))
        if unknown:
            raise ConfigError(
                f"scene: unknown key {unknown[0]!r}; valid keys: {choices(_SECTIONS)}"
            )
        parsed: dict[str, tuple[Any, ...]] = {}
        for section in _SECTIONS:
            entries = data.get(section, [])
            if not isinstance(entries, list | tuple) or not all(
                isinstance(e, Mapping) for e in entries
            ):
                raise ConfigError(f"scene.{section} must be an array of tables")
            items = []
            for i, entry in enumerate(entries):
                label = f" ({entry['name']})" if isinstance(entry.get("name"), str) else ""
                try:
                    items.append(_entry(section, entry, task.dim))
                except ConfigError as exc:
                    raise ConfigError(f"scene.{section}[{i}]{label}: {exc}") from None
            parsed[section] = tuple(items)
        return cls(task, **parsed)

    def to_dict(self) -> dict[str, Any]:
        """The scene as its `[scene]` table (plain lists, numbers and strings)."""
        out = {
            "obstacles": [o.to_dict() for o in self.obstacles],
            "regions": [r.to_dict() for r in self.regions],
            "constraints": [c.to_dict() for c in self.constraints],
        }
        return {k: v for k, v in out.items() if v}

    # ------------------------------------------------------------------ checking
    def check(self, trajectories: Any, A: Any, b: Any) -> dict[str, np.ndarray]:
        """Every condition and both criteria, per trajectory.

        A trajectory with a NaN or infinite point fails every condition.

        Args:
            trajectories: `(N, T, D)` trajectories in skill space [unit].
            A: `(N, K, D, D)` the frames' rotations, in the skill's frame order.
            b: `(N, K, D)` the frames' origins [unit].

        Returns:
            Name → `(N,)` booleans, in this order: `finite`, `clear_<obstacle>` for each
            obstacle, each constraint by its name, then `paper` and `strict`.

        Raises:
            InputError: Wrong shapes, or frames that are not rotations.
        """
        traj, A, b = self._validate(trajectories, A, b)
        return self._check(traj, A, b)

    def check_at(self, A: Any, b: Any) -> Callable[[Any], dict[str, np.ndarray]]:
        """`check` of trajectories that all share one placement of the frames.

        The frames are validated once, here: a search that checks many candidates of one
        query pays for that once.

        Args:
            A: `(1, K, D, D)` the frames' rotations.
            b: `(1, K, D)` the frames' origins [unit].

        Returns:
            `(N, T, D)` trajectories → what `check` returns for them.

        Raises:
            InputError: Frames that are not one placement of rotations.
        """
        check_frames(A, b, n_frames=len(self.task.frames), dim=self.task.dim)
        A, b = np.asarray(A, dtype=float), np.asarray(b, dtype=float)
        if len(A) != 1:
            raise InputError(f"frames for one placement expected, got {len(A)}")

        def check(trajectories: Any) -> dict[str, np.ndarray]:
            return self._check(self._trajectories(trajectories), A, b)

        return check

    def check_rows(self, trajectories: Any, rows: Any) -> dict[str, np.ndarray]:
        """`check` for query rows `(N, width)` (the frames' parameters, in frame order)."""
        A, b = self.task.frames_from_params(np.atleast_2d(np.asarray(rows, dtype=float)))
        return self.check(trajectories, A, b)

    def checker(self, criterion: str = "strict") -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
        """One criterion as a skill checker: `(S, T, D)` trajectories, `(S, width)` rows → `(S,)`.

        Raises:
            ConfigError: Unknown criterion; the message lists the valid ones.
        """
        if criterion not in CRITERIA:
            raise ConfigError(
                f"unknown criterion {criterion!r}; valid criteria: {choices(CRITERIA)}"
            )
        return lambda trajectories, rows: self.check_rows(trajectories, rows)[criterion]

    def penetration(self, trajectories: Any, A: Any, b: Any) -> np.ndarray:
        """How deep each point lies in the obstacles, as given (not resampled).

        Args:
            trajectories: `(N, T, D)` trajectories in skill space [unit].
            A: `(N, K, D, D)` the frames' rotations.
            b: `(N, K, D)` the frames' origins [unit].

        Returns:
            `(N, T)` the largest penetration depth over the obstacles, 0 where clear, NaN
            at a point that is not finite [unit].
        """
        traj, A, b = self._validate(trajectories, A, b)
        depth = np.zeros(traj.shape[:2])
        frames = self.task.names
        margin = _margin(traj, b)
        for s in range(0, len(traj), _BATCH):
            rows = slice(s, s + _BATCH)
            for o in self.obstacles:
                k = None if o.frame is None else frames.index(o.frame)
                local = _in_frame(traj[rows], A[rows], b[rows], k)
                # Only points inside a shape have a depth, and those lie in its cover.
                lower, upper = o.shape.cover()
                near = _meets(local, local, lower - margin, upper + margin)
                block = depth[rows]  # a view: written through
                block[near] = np.maximum(block[near], o.shape.penetration(local[near]))
        depth[~np.isfinite(traj).all(axis=-1)] = np.nan  # no depth to speak of
        return depth

    def _trajectories(self, trajectories: Any) -> np.ndarray:
        traj = np.asarray(trajectories, dtype=float)
        d = self.task.dim
        if traj.ndim != 3 or traj.shape[1] < 2 or traj.shape[2] != d:
            raise InputError(f"trajectories must have shape (N, T >= 2, {d}), got {traj.shape}")
        return traj

    def _validate(self, trajectories: Any, A: Any, b: Any) -> tuple[np.ndarray, ...]:
        traj = self._trajectories(trajectories)
        check_frames(A, b, n_frames=len(self.task.frames), dim=self.task.dim)
        A, b = np.asarray(A, dtype=float), np.asarray(b, dtype=float)
        if len(A) != len(traj):
            raise InputError(f"{len(traj)} trajectories but frames for {len(A)}")
        return traj, A, b

    def _check(self, traj: np.ndarray, A: np.ndarray, b: np.ndarray) -> dict[str, np.ndarray]:
        def rows(x: np.ndarray, s: int) -> np.ndarray:
            return x if len(x) == 1 else x[s : s + _BATCH]

        parts = [
            self._check_batch(traj[s : s + _BATCH], rows(A, s), rows(b, s))
            for s in range(0, max(len(traj), 1), _BATCH)
        ]
        return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}

    def _check_batch(self, traj: np.ndarray, A: np.ndarray, b: np.ndarray) -> dict[str, np.ndarray]:
        finite = _finite_points(traj)
        # Every point a finite trajectory's check points use is finite: the others go.
        view = _View(self, np.where(finite[:, None, None] & np.isfinite(traj), traj, 0.0), A, b)
        d = {"finite": finite}
        for o in self.obstacles:
            d[f"clear_{o.name}"] = ~view.test(o, o.shape.strictly_inside).any(axis=1)
        paper = np.logical_and.reduce(list(d.values()))
        strict = paper.copy()
        for c in self.constraints:
            d[c.name] = c.evaluate(view)
            if c.criterion == "paper":
                paper &= d[c.name]
            strict &= d[c.name]
        out = {key: value & finite for key, value in d.items()}
        out["paper"], out["strict"] = paper & finite, strict & finite
        return out


def _finite_points(trajectories: np.ndarray) -> np.ndarray:
    """`(N,)` whether every check point of each `(N, T, D)` trajectory is finite.

    Resampled only for trajectories with a non-finite or huge input point: a point that
    no check point uses (T > `CHECK_POINTS`) does not count, as in `resample_by_index`.
    """
    finite = (np.abs(trajectories) < _HUGE).all(axis=(1, 2))  # NaN compares False
    odd = ~finite
    if odd.any():
        finite[odd] = np.isfinite(resample_by_index(trajectories[odd])).all(axis=(1, 2))
    return finite


def _entry(section: str, data: Mapping[str, Any], dim: int) -> Placed | Constraint:
    """One table of `section`: a placed shape, or a constraint."""
    if section == "constraints":
        return constraint_from_mapping(data, dim)
    if "name" not in data:
        raise ConfigError("missing key 'name'")
    frame = data.get("frame")
    if frame is not None and not isinstance(frame, str):
        raise ConfigError(f"frame must be a frame name, got {frame!r}")
    shape = shape_from_mapping({k: v for k, v in data.items() if k not in ("name", "frame")}, dim)
    return Placed(data["name"], shape, frame)
