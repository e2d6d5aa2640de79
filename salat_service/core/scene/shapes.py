"""Shapes of a declared scene, each in the frame it is attached to.

2D skills: `polygon`, `disc`, `segment` (a thick segment) and `box`; 3D skills: `box`,
`sphere`, `cylinder` and `plane` (a half-space). Every shape answers, for points
`(..., D)` in its own frame, vectorised over all leading axes:

- `signed_distance`: distance to the boundary, negative inside [unit];
- `strictly_inside`: the obstacle test, a point on the boundary does not collide;
- `contains`: the region test, the boundary belongs to the region (a box can leave
  the bounds of some axes out: `open = ["y"]` makes `|y| < h` rather than `|y| <= h`);
- `penetration`: how deep a point lies inside, 0 outside [unit].

Polygons decide inside/outside by even-odd ray crossing, which cannot place a point that
lies on an edge; a point closer than `BOUNDARY_TOL` to an edge counts as on it (not
strictly inside, but contained), as in the docker benchmark's checker. The other shapes
compare their exact distance with 0.
"""

from __future__ import annotations

import itertools
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, fields
from functools import cached_property
from typing import Any, ClassVar

import numpy as np

from ...errors import ConfigError, choices
from ._fields import check_keys, plain, point, positive

__all__ = [
    "AXES",
    "BOUNDARY_TOL",
    "SHAPES",
    "Box",
    "Cylinder",
    "Disc",
    "Plane",
    "Polygon",
    "Segment",
    "Shape",
    "Sphere",
    "shape_from_mapping",
]

# A point closer than this to a polygon edge counts as on the boundary [unit].
BOUNDARY_TOL = 1e-9
AXES = ("x", "y", "z")
# Vertices whose spread across their main direction is below this fraction of the spread
# along it are collinear: the polygon has no area.
_MIN_RELATIVE_SPREAD = 1e-9


def norm(v: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis `(..., D)` → `(...)`, by `hypot`.

    Coordinate by coordinate (not `hypot.reduce`, slow on a short last axis); for 2D it is
    `hypot(x, y)`, as in the docker benchmark's checker.
    """
    out = np.hypot(v[..., 0], v[..., 1])
    for i in range(2, v.shape[-1]):
        out = np.hypot(out, v[..., i])
    return out


def _segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of `(..., D)` points to the segment from `a` to `b` `(D,)` → `(...)`."""
    ab = b - a
    t = np.clip(((points - a) @ ab) / (ab @ ab), 0.0, 1.0)
    return norm(points - (a + t[..., None] * ab))


def _combine(gaps: np.ndarray) -> np.ndarray:
    """Signed distance from per-direction gaps `(..., G)` (negative: inside along it)."""
    return norm(np.maximum(gaps, 0.0)) + np.minimum(gaps.max(axis=-1), 0.0)


class Shape(ABC):
    """A shape in its own frame; see the module docstring for the tests it answers."""

    kind: ClassVar[str]
    dims: ClassVar[tuple[int, ...]]

    @property
    def dim(self) -> int:
        """Dimension D of the points it takes."""
        return self.dims[0]

    def signed_distance(self, points: Any) -> np.ndarray:
        """Distance of `(..., D)` points to the boundary, negative inside → `(...)` [unit]."""
        return self._distance(np.asarray(points, dtype=float))

    def strictly_inside(self, points: Any) -> np.ndarray:
        """Whether `(..., D)` points lie inside, off the boundary → `(...)` booleans."""
        return self._strictly_inside(np.asarray(points, dtype=float))

    def contains(self, points: Any) -> np.ndarray:
        """Whether `(..., D)` points lie inside or on the boundary → `(...)` booleans."""
        return self._contains(np.asarray(points, dtype=float))

    def penetration(self, points: Any) -> np.ndarray:
        """How deep `(..., D)` points lie inside → `(...)`, 0 outside [unit]."""
        return np.maximum(-self.signed_distance(points), 0.0)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds in its frame: `(D,)` lower and upper corners (may be ±inf)."""
        return self._bounds()

    def cover(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned boxes whose union holds the shape, boundary included.

        Returns:
            `(B, D)` lower and `(B, D)` upper corners in its frame (may be ±inf); by
            default the one box of its bounds.
        """
        lower, upper = self._bounds()
        return lower[None], upper[None]

    @abstractmethod
    def _distance(self, points: np.ndarray) -> np.ndarray: ...

    @abstractmethod
    def _bounds(self) -> tuple[np.ndarray, np.ndarray]: ...

    def _strictly_inside(self, points: np.ndarray) -> np.ndarray:
        return self._distance(points) < 0

    def _contains(self, points: np.ndarray) -> np.ndarray:
        return self._distance(points) <= 0

    def to_dict(self) -> dict[str, Any]:
        """The shape as its scene table: `kind` and its fields as plain lists and numbers."""
        out: dict[str, Any] = {"kind": self.kind}
        for f in fields(self):  # type: ignore[arg-type]
            out[f.name] = plain(getattr(self, f.name))
        return out

    @classmethod
    @abstractmethod
    def _parse(cls, data: Mapping[str, Any], dim: int) -> Shape:
        """Build from a scene table's fields (without `kind`, `name`, `frame`)."""


@dataclass(frozen=True)
class Polygon(Shape):
    """A simple polygon (2D).

    Attributes:
        vertices: `(V, 2)` vertices in order, V >= 3, distinct, edges not crossing [unit].
    """

    kind: ClassVar[str] = "polygon"
    dims: ClassVar[tuple[int, ...]] = (2,)
    vertices: tuple[tuple[float, float], ...]

    def __post_init__(self) -> None:
        v = np.array(self.vertices, dtype=float).reshape(-1, 2)
        if len(v) < 3:
            raise ConfigError(f"vertices: a polygon needs at least 3, got {len(v)}")
        same = np.argwhere(np.triu((v[:, None] == v[None]).all(axis=-1), k=1))
        if len(same):
            i, j = same[0]
            raise ConfigError(f"vertices: vertex {j} repeats vertex {i} {v[i].tolist()}")
        centred = v - v.mean(axis=0)
        spread = np.linalg.svd(centred, compute_uv=False)
        if spread[1] <= _MIN_RELATIVE_SPREAD * spread[0]:
            raise ConfigError("vertices: the polygon has no area (its vertices are collinear)")
        crossing = _crossing_edges(v)
        if crossing is not None:
            raise ConfigError(
                f"vertices: the polygon intersects itself (edges {crossing[0]} and {crossing[1]})"
            )

    @classmethod
    def _parse(cls, data: Mapping[str, Any], dim: int) -> Polygon:
        value = data["vertices"]
        if not isinstance(value, list | tuple):
            raise ConfigError(f"vertices must be a list of [x, y] points, got {value!r}")
        return cls(tuple(point(p, f"vertices[{i}]", 2) for i, p in enumerate(value)))  # type: ignore[arg-type]

    @cached_property
    def _array(self) -> np.ndarray:
        return np.array(self.vertices, dtype=float)

    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self._array.min(axis=0), self._array.max(axis=0)

    @cached_property
    def _cover(self) -> tuple[np.ndarray, np.ndarray]:
        v, w = self._array, np.roll(self._array, -1, axis=0)
        left, right = np.minimum(v[:, 0], w[:, 0]), np.maximum(v[:, 0], w[:, 0])
        lower, upper = [], []
        xs = np.unique(v[:, 0])
        # No vertex lies strictly between two consecutive vertex x's: in that slab the
        # edges spanning it do not cross, and the polygon is what lies between the 1st
        # and 2nd of them from below, the 3rd and 4th, ... One box per such stretch.
        for x0, x1 in itertools.pairwise(xs):
            span = (left <= x0) & (right >= x1)
            a, b = v[span], w[span]
            slope = (b[:, 1] - a[:, 1]) / (b[:, 0] - a[:, 0])
            y0, y1 = a[:, 1] + (x0 - a[:, 0]) * slope, a[:, 1] + (x1 - a[:, 0]) * slope
            order = np.argsort(y0 + y1)
            low, high = np.minimum(y0, y1)[order], np.maximum(y0, y1)[order]
            for i in range(0, len(order) - 1, 2):
                lower.append((x0, low[i]))
                upper.append((x1, high[i + 1]))
        return np.array(lower), np.array(upper)

    def cover(self) -> tuple[np.ndarray, np.ndarray]:
        """One box per stretch of the polygon in each slab between its vertices' x's.

        A U-shaped docker's boxes are its back wall and its two arms, not the slot
        between them that its bounds hold.
        """
        return self._cover

    @cached_property
    def _edges(self) -> tuple[np.ndarray, ...]:
        """`(V,)` vertex x and y, edge vectors x and y, and each edge's end y."""
        vx, vy = self._array.T
        end_y = np.roll(vy, -1)
        return vx, vy, np.roll(vx, -1) - vx, end_y - vy, end_y

    def _offsets(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`(M, V)` x and y from each vertex to each of `(M, 2)` points."""
        vx, vy, *_ = self._edges
        return points[:, 0, None] - vx, points[:, 1, None] - vy

    def _parity(self, points: np.ndarray, rx: np.ndarray, ry: np.ndarray) -> np.ndarray:
        """Even-odd inside of `(M, 2)` points (their `_offsets` `rx`, `ry`) → `(M,)`."""
        _, vy, ex, ey, end_y = self._edges
        # The ray from a point towards +x crosses an edge that straddles the point's
        # height where the edge passes to its right: there cross(e, r) has the sign of e_y.
        y = points[:, 1, None]
        straddles = (vy > y) != (end_y > y)
        crosses = straddles & ((ex * ry - ey * rx) * ey > 0)
        return crosses.sum(axis=1) % 2 == 1

    def _edge_distance(self, rx: np.ndarray, ry: np.ndarray) -> np.ndarray:
        """Distance to the nearest edge → `(M,)`, from points' `_offsets` `rx`, `ry`."""
        _, _, ex, ey, _ = self._edges
        t = np.clip((rx * ex + ry * ey) / (ex * ex + ey * ey), 0.0, 1.0)
        return np.hypot(rx - t * ex, ry - t * ey).min(axis=1)

    def _distance(self, points: np.ndarray) -> np.ndarray:
        flat = points.reshape(-1, 2)
        rx, ry = self._offsets(flat)
        inside, distance = self._parity(flat, rx, ry), self._edge_distance(rx, ry)
        return np.where(inside, -distance, distance).reshape(np.shape(points)[:-1])

    def _test(self, points: np.ndarray, margin: float, contained: bool) -> np.ndarray:
        """Strictly-inside (`margin` −tol) or contains (`margin` +tol), bounding box first."""
        lo, hi = self.bounds()
        # Only points within the bounding box (grown or shrunk by the margin) need the test.
        x, y = points[..., 0], points[..., 1]
        near = (x > lo[0] - margin) & (x < hi[0] + margin) & (y > lo[1] - margin)
        near &= y < hi[1] + margin
        out = np.zeros(points.shape[:-1], dtype=bool)
        candidates = points[near]
        rx, ry = self._offsets(candidates)
        inside = self._parity(candidates, rx, ry)
        # The distance to the edges decides only the points outside (contains: within tol
        # of an edge) or inside (strictly inside: farther than tol from every edge).
        ask = ~inside if contained else inside
        close = np.zeros(len(candidates), dtype=bool)
        close[ask] = self._edge_distance(rx[ask], ry[ask]) <= BOUNDARY_TOL
        out[near] = (inside | close) if contained else (inside & ~close)
        return out

    def _strictly_inside(self, points: np.ndarray) -> np.ndarray:
        return self._test(points, -BOUNDARY_TOL, contained=False)

    def _contains(self, points: np.ndarray) -> np.ndarray:
        return self._test(points, BOUNDARY_TOL, contained=True)


def _crossing_edges(v: np.ndarray) -> tuple[int, int] | None:
    """The first pair of edges of a closed polyline `(V, 2)` that touch or cross.

    Adjacent edges share a vertex; they count only where one runs back over the other.
    `None` for a simple polygon.
    """
    n = len(v)
    i, j = np.triu_indices(n, k=1)
    a1, b1, a2, b2 = v[i], v[(i + 1) % n], v[j], v[(j + 1) % n]

    def orient(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
        cross = (q[:, 0] - p[:, 0]) * (r[:, 1] - p[:, 1]) - (q[:, 1] - p[:, 1]) * (
            r[:, 0] - p[:, 0]
        )
        return np.sign(cross)

    def on(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
        """R lies on the segment p-q."""
        within = ((np.minimum(p, q) <= r) & (r <= np.maximum(p, q))).all(axis=1)
        return (orient(p, q, r) == 0) & within

    o1, o2, o3, o4 = orient(a1, b1, a2), orient(a1, b1, b2), orient(a2, b2, a1), orient(a2, b2, b1)
    proper = (o1 * o2 < 0) & (o3 * o4 < 0)
    touch = on(a1, b1, a2) | on(a1, b1, b2) | on(a2, b2, a1) | on(a2, b2, b1)
    # Edges j = i + 1 share b1 = a2, edges (0, n - 1) share a1 = b2: each folds back if
    # the other's far end lies on it.
    follows = j == i + 1
    closes = (i == 0) & (j == n - 1)
    fold = (follows & (on(a1, b1, b2) | on(a2, b2, a1))) | (
        closes & (on(a1, b1, a2) | on(a2, b2, b1))
    )
    bad = np.flatnonzero((~follows & ~closes & (proper | touch)) | fold)
    return None if not len(bad) else (int(i[bad[0]]), int(j[bad[0]]))


@dataclass(frozen=True)
class Disc(Shape):
    """A disc (2D).

    Attributes:
        center: `(2,)` centre [unit].
        radius: Radius, positive [unit].
    """

    kind: ClassVar[str] = "disc"
    dims: ClassVar[tuple[int, ...]] = (2,)
    center: tuple[float, ...]
    radius: float

    def __post_init__(self) -> None:
        positive(self.radius, "radius")

    @classmethod
    def _parse(cls, data: Mapping[str, Any], dim: int) -> Disc:
        return cls(point(data["center"], "center", dim), positive(data["radius"], "radius"))

    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        c = np.array(self.center)
        return c - self.radius, c + self.radius

    def _distance(self, points: np.ndarray) -> np.ndarray:
        return norm(points - np.array(self.center)) - self.radius


@dataclass(frozen=True)
class Sphere(Disc):
    """A ball (3D): a disc's fields, centre `(3,)`."""

    kind: ClassVar[str] = "sphere"
    dims: ClassVar[tuple[int, ...]] = (3,)


def _ends_and_size(data: Mapping[str, Any], dim: int, size: str) -> tuple[Any, ...]:
    """`start`, `end` and the positive `size` of a shape around a segment."""
    return (
        point(data["start"], "start", dim),
        point(data["end"], "end", dim),
        positive(data[size], size),
    )


def _check_length(start: tuple[float, ...], end: tuple[float, ...], what: str) -> None:
    if tuple(start) == tuple(end):
        raise ConfigError(f"end: equals start {list(start)}; a {what} needs length")


@dataclass(frozen=True)
class Segment(Shape):
    """A thick segment (2D): all points closer than `thickness / 2` to a segment.

    Attributes:
        start: `(2,)` one end of the centre line [unit].
        end: `(2,)` the other end, not equal to `start` [unit].
        thickness: Full width, positive [unit].
    """

    kind: ClassVar[str] = "segment"
    dims: ClassVar[tuple[int, ...]] = (2,)
    start: tuple[float, ...]
    end: tuple[float, ...]
    thickness: float

    def __post_init__(self) -> None:
        positive(self.thickness, "thickness")
        _check_length(self.start, self.end, "segment")

    @classmethod
    def _parse(cls, data: Mapping[str, Any], dim: int) -> Segment:
        return cls(*_ends_and_size(data, dim, "thickness"))

    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        ends = np.array([self.start, self.end])
        return ends.min(0) - self.thickness / 2, ends.max(0) + self.thickness / 2

    def _distance(self, points: np.ndarray) -> np.ndarray:
        a, b = np.array(self.start), np.array(self.end)
        return _segment_distance(points, a, b) - self.thickness / 2


@dataclass(frozen=True)
class Box(Shape):
    """An axis-aligned box in its frame (2D or 3D).

    Attributes:
        lower: `(D,)` lower corner [unit].
        upper: `(D,)` upper corner, above `lower` on every axis [unit].
        open: Axes (`"x"`, `"y"`, `"z"`) whose bounds a region excludes: `contains`
            tests `lower < p < upper` on them and `lower <= p <= upper` on the others.
    """

    kind: ClassVar[str] = "box"
    dims: ClassVar[tuple[int, ...]] = (2, 3)
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    open: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if len(self.lower) not in self.dims or len(self.upper) != len(self.lower):
            raise ConfigError(
                f"lower and upper must both be 2 or 3 numbers, got {list(self.lower)} "
                f"and {list(self.upper)}"
            )
        axes = AXES[: len(self.lower)]
        for axis, lo, hi in zip(axes, self.lower, self.upper, strict=True):
            if not hi > lo:
                raise ConfigError(f"upper: {axis} {hi} must be above lower {lo}")
        for axis in self.open:
            if axis not in axes:
                raise ConfigError(f"open: unknown axis {axis!r}; valid axes: {choices(axes)}")
        if len(set(self.open)) != len(self.open):
            raise ConfigError(f"open: repeats an axis, got {list(self.open)}")

    @property
    def dim(self) -> int:
        """Dimension D: the length of its corners."""
        return len(self.lower)

    @classmethod
    def _parse(cls, data: Mapping[str, Any], dim: int) -> Box:
        open_axes = data.get("open", [])
        if not isinstance(open_axes, list | tuple) or not all(
            isinstance(a, str) for a in open_axes
        ):
            raise ConfigError(f"open must be a list of axis names, got {open_axes!r}")
        return cls(
            point(data["lower"], "lower", dim), point(data["upper"], "upper", dim), tuple(open_axes)
        )

    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return np.array(self.lower), np.array(self.upper)

    def _gaps(self, points: np.ndarray) -> np.ndarray:
        """Per axis, how far outside the bounds `(..., D)` points lie (negative inside)."""
        p = points
        return np.maximum(np.array(self.lower) - p, p - np.array(self.upper))

    def _distance(self, points: np.ndarray) -> np.ndarray:
        return _combine(self._gaps(points))

    def _contains(self, points: np.ndarray) -> np.ndarray:
        gaps = self._gaps(points)
        out = np.ones(gaps.shape[:-1], dtype=bool)
        for i, axis in enumerate(AXES[: self.dim]):
            out &= gaps[..., i] < 0 if axis in self.open else gaps[..., i] <= 0
        return out


@dataclass(frozen=True)
class Cylinder(Shape):
    """A solid cylinder with flat ends (3D), around the segment from `start` to `end`.

    Attributes:
        start: `(3,)` centre of one end face [unit].
        end: `(3,)` centre of the other, not equal to `start` [unit].
        radius: Radius, positive [unit].
    """

    kind: ClassVar[str] = "cylinder"
    dims: ClassVar[tuple[int, ...]] = (3,)
    start: tuple[float, ...]
    end: tuple[float, ...]
    radius: float

    def __post_init__(self) -> None:
        positive(self.radius, "radius")
        _check_length(self.start, self.end, "cylinder")

    @classmethod
    def _parse(cls, data: Mapping[str, Any], dim: int) -> Cylinder:
        return cls(*_ends_and_size(data, dim, "radius"))

    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        a, b = np.array(self.start), np.array(self.end)
        u = (b - a) / np.linalg.norm(b - a)
        # An end disc reaches radius·sqrt(1 − u_i²) from its centre along axis i.
        reach = self.radius * np.sqrt(np.maximum(1.0 - u * u, 0.0))
        return np.minimum(a, b) - reach, np.maximum(a, b) + reach

    def _distance(self, points: np.ndarray) -> np.ndarray:
        a, b = np.array(self.start), np.array(self.end)
        length = float(np.linalg.norm(b - a))
        rel = points - a
        along = rel @ ((b - a) / length)
        radial = norm(rel - along[..., None] * ((b - a) / length))
        gaps = np.stack([radial - self.radius, np.abs(along - length / 2) - length / 2], axis=-1)
        return _combine(gaps)


@dataclass(frozen=True)
class Plane(Shape):
    """A half-space (3D): everything on the side of the plane opposite to its normal.

    Attributes:
        point: `(3,)` a point of the plane [unit].
        normal: `(3,)` normal pointing out of the solid side (free space), non-zero.
    """

    kind: ClassVar[str] = "plane"
    dims: ClassVar[tuple[int, ...]] = (3,)
    point: tuple[float, ...]
    normal: tuple[float, ...]

    def __post_init__(self) -> None:
        if not any(self.normal):
            raise ConfigError("normal must not be zero")

    @classmethod
    def _parse(cls, data: Mapping[str, Any], dim: int) -> Plane:
        return cls(point(data["point"], "point", dim), point(data["normal"], "normal", dim))

    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return np.full(3, -np.inf), np.full(3, np.inf)

    def _distance(self, points: np.ndarray) -> np.ndarray:
        n = np.array(self.normal)
        return (points - np.array(self.point)) @ (n / np.linalg.norm(n))


SHAPES: dict[str, type[Shape]] = {
    cls.kind: cls for cls in (Box, Cylinder, Disc, Plane, Polygon, Segment, Sphere)
}


def shape_from_mapping(data: Mapping[str, Any], dim: int) -> Shape:
    """Build a shape from its scene table.

    Args:
        data: `kind` and the kind's fields (a scene's `name` and `frame` already removed).
        dim: The skill's dimension D.

    Raises:
        ConfigError: Unknown kind (the message lists those of dimension D), a kind of the
            other dimension, unknown or missing fields, or invalid values; the message
            names the field.
    """
    kind = data.get("kind")
    valid = sorted(k for k, cls in SHAPES.items() if dim in cls.dims)
    if kind not in SHAPES:
        raise ConfigError(
            f"kind: unknown shape {kind!r}; shapes of a {dim}D skill: {choices(valid)}"
        )
    cls = SHAPES[kind]
    if dim not in cls.dims:
        raise ConfigError(
            f"kind: {kind!r} is a {cls.dims[0]}D shape; shapes of a {dim}D skill: {choices(valid)}"
        )
    check_keys(cls, data, kind)
    return cls._parse(data, dim)
