"""Path constraints of a declared scene: where a trajectory starts, ends and passes.

Each constraint turns the points of a batch of trajectories (as seen by a `View`) into
one boolean per trajectory. The endpoint constraints (`start_within`, `goal_within`)
belong to the `paper` criterion, the others only to `strict`:

- `start_within` (`frame`, `distance`): the first point lies closer than `distance` to
  the frame's origin; `goal_within`: the last point does;
- `starts_inside`, `ends_inside` (`region`): the first, the last point lies in it;
- `passes_through` (`region`): some point lies in it;
- `enters` (`region`, `along`): it ends in the region and came into it moving along
  `along` (`"+x"`: the last point outside lies below the region's lower x bound);
- `traverses` (`region`, `axis`, `reach`): one unbroken run of points in the region
  reaches below `reach[0]` and above `reach[1]` along `axis`, in either order: it goes
  through from one end to the other and leaves only by the ends.

A region is a shape of the scene's `regions`, tested in its own frame (`Shape.contains`);
axes are those of that frame.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any, ClassVar, Protocol

import numpy as np

from ...errors import ConfigError, choices
from ._fields import check_keys, name, number, plain, positive
from .shapes import AXES, Shape, norm

__all__ = [
    "CONSTRAINTS",
    "Constraint",
    "EndsInside",
    "Enters",
    "GoalWithin",
    "PassesThrough",
    "StartWithin",
    "StartsInside",
    "Traverses",
    "View",
    "constraint_from_mapping",
]


class View(Protocol):
    """The P check points of each of N trajectories, as the constraints need them."""

    def at(self, frame: str | None, index: int | np.ndarray) -> np.ndarray:
        """`(N, D)` one point per trajectory, `index` (an int or `(N,)` ints) [unit].

        In a frame of the skill; `None`: skill space.
        """

    def region_shape(self, region: str) -> Shape:
        """The region's shape."""

    def region_frame(self, region: str) -> str | None:
        """The frame the region is attached to (`None`: skill space)."""

    def inside(self, region: str) -> np.ndarray:
        """`(N, P)` whether each point lies in the region."""

    def inside_points(self, region: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The points in the region, row by row.

        Returns:
            `(M,)` their trajectories and point indices, and `(M, D)` their coordinates
            in the region's frame [unit].
        """


@dataclass(frozen=True)
class Constraint(ABC):
    """A path constraint; `name` defaults to `<kind>_<region or frame>`."""

    kind: ClassVar[str]
    criterion: ClassVar[str] = "strict"

    def __post_init__(self) -> None:
        if not getattr(self, "name", ""):
            target = getattr(self, "region", None) or getattr(self, "frame", None)
            object.__setattr__(self, "name", f"{self.kind}_{target}")

    def evaluate(self, view: View) -> np.ndarray:
        """`(N,)` booleans: whether each trajectory of the view keeps the constraint."""
        return self._evaluate(view)

    @abstractmethod
    def _evaluate(self, view: View) -> np.ndarray: ...

    def to_dict(self) -> dict[str, Any]:
        """The constraint as its scene table."""
        out: dict[str, Any] = {"kind": self.kind}
        for f in fields(self):
            out[f.name] = plain(getattr(self, f.name))
        return out


@dataclass(frozen=True)
class StartWithin(Constraint):
    """The first point lies closer than `distance` [unit] to the origin of `frame`."""

    kind: ClassVar[str] = "start_within"
    criterion: ClassVar[str] = "paper"
    frame: str
    distance: float
    name: str = ""
    _index: ClassVar[int] = 0

    def _evaluate(self, view: View) -> np.ndarray:
        return norm(view.at(self.frame, self._index)) < self.distance


@dataclass(frozen=True)
class GoalWithin(StartWithin):
    """The last point lies closer than `distance` [unit] to the origin of `frame`."""

    kind: ClassVar[str] = "goal_within"
    _index: ClassVar[int] = -1


@dataclass(frozen=True)
class StartsInside(Constraint):
    """The first point lies in `region`."""

    kind: ClassVar[str] = "starts_inside"
    region: str
    name: str = ""
    _index: ClassVar[int] = 0

    def _evaluate(self, view: View) -> np.ndarray:
        # One point each: testing it alone spares the region test of the whole path.
        points = view.at(view.region_frame(self.region), self._index)
        return view.region_shape(self.region).contains(points)


@dataclass(frozen=True)
class EndsInside(StartsInside):
    """The last point lies in `region`."""

    kind: ClassVar[str] = "ends_inside"
    _index: ClassVar[int] = -1


@dataclass(frozen=True)
class PassesThrough(StartsInside):
    """Some point lies in `region`."""

    kind: ClassVar[str] = "passes_through"

    def _evaluate(self, view: View) -> np.ndarray:
        return view.inside(self.region).any(axis=1)


def _axis(value: Any, key: str, dim: int, signed: bool) -> str:
    axes = AXES[:dim]
    valid = [f"{s}{a}" for a in axes for s in "+-"] if signed else list(axes)
    if value not in valid:
        raise ConfigError(f"{key}: unknown axis {value!r}; valid: {choices(valid)}")
    return value


@dataclass(frozen=True)
class Enters(Constraint):
    """The trajectory ends in `region` and came into it moving along `along`.

    `along = "+x"`: the last point outside the region before its final stay there lies
    below the region's lower x bound (it came in through the −x side); `"-x"`: above
    its upper x bound. A trajectory that never leaves the region did not enter it.
    """

    kind: ClassVar[str] = "enters"
    region: str
    along: str
    name: str = ""

    @property
    def axis(self) -> int:
        """Index of the axis along which it enters."""
        return AXES.index(self.along[1])

    def _evaluate(self, view: View) -> np.ndarray:
        inside = view.inside(self.region)
        p = inside.shape[1]
        outside = ~inside
        last_out = p - 1 - outside[:, ::-1].argmax(axis=1)
        came_from = view.at(view.region_frame(self.region), last_out)[:, self.axis]
        lower, upper = view.region_shape(self.region).bounds()
        if self.along[0] == "+":
            beyond = came_from < lower[self.axis]
        else:
            beyond = came_from > upper[self.axis]
        return inside[:, -1] & outside.any(axis=1) & beyond


@dataclass(frozen=True)
class Traverses(Constraint):
    """One unbroken run inside `region` reaches below `reach[0]` and above `reach[1]`.

    Coordinates along `axis` of the region's frame, in either order: the trajectory
    passes through the region from one end to the other, without leaving it on the way.
    """

    kind: ClassVar[str] = "traverses"
    region: str
    axis: str
    reach: tuple[float, float]
    name: str = ""

    def __post_init__(self) -> None:
        super().__post_init__()
        if len(self.reach) != 2 or not self.reach[0] < self.reach[1]:
            raise ConfigError(f"reach must be [low, high] with low < high, got {list(self.reach)}")

    def _evaluate(self, view: View) -> np.ndarray:
        rows, cols, points = view.inside_points(self.region)
        through = np.zeros(len(view.inside(self.region)), bool)
        if not len(rows):
            return through
        # A run starts at a trajectory's first point inside, or after a point outside.
        starts = np.ones(len(rows), bool)
        starts[1:] = (rows[1:] != rows[:-1]) | (cols[1:] != cols[:-1] + 1)
        run = np.cumsum(starts) - 1
        coord = points[:, AXES.index(self.axis)]
        low = np.bincount(run[coord < self.reach[0]], minlength=run[-1] + 1) > 0
        high = np.bincount(run[coord > self.reach[1]], minlength=run[-1] + 1) > 0
        through[rows[starts][low & high]] = True
        return through


CONSTRAINTS: dict[str, type[Constraint]] = {
    cls.kind: cls
    for cls in (
        EndsInside,
        Enters,
        GoalWithin,
        PassesThrough,
        StartWithin,
        StartsInside,
        Traverses,
    )
}


def constraint_from_mapping(data: Mapping[str, Any], dim: int) -> Constraint:
    """Build a constraint from its scene table (`kind` and the kind's fields).

    References to regions and frames are checked by the scene, which knows them.

    Args:
        data: The table.
        dim: The skill's dimension D (the valid axes).

    Raises:
        ConfigError: Unknown kind (the message lists the valid ones), unknown or missing
            fields, or invalid values; the message names the field.
    """
    kind = data.get("kind")
    if kind not in CONSTRAINTS:
        raise ConfigError(f"kind: unknown constraint {kind!r}; valid kinds: {choices(CONSTRAINTS)}")
    cls = CONSTRAINTS[kind]
    check_keys(cls, data, kind)
    keys = {f.name for f in fields(cls)}
    args: dict[str, Any] = {"name": name(data["name"], "name") if "name" in data else ""}
    for key in ("frame", "region"):
        if key in keys:
            args[key] = name(data[key], key)
    if "distance" in keys:
        args["distance"] = positive(data["distance"], "distance")
    if "along" in keys:
        args["along"] = _axis(data["along"], "along", dim, signed=True)
    if "axis" in keys:
        args["axis"] = _axis(data["axis"], "axis", dim, signed=False)
    if "reach" in keys:
        reach = data["reach"]
        if not isinstance(reach, list | tuple) or len(reach) != 2:
            raise ConfigError(f"reach must be [low, high], got {reach!r}")
        args["reach"] = tuple(number(r, f"reach[{i}]") for i, r in enumerate(reach))
    return cls(**args)
