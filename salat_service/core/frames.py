"""Task frames: rotations `A` and origins `b`, batched transforms, task-parameter layouts.

A frame maps a local point `y` to the global point `x = A y + b`. Whole trajectory
sets are transformed at once: trajectories `(N, T, D)` against frames `A: (N, K, D, D)`,
`b: (N, K, D)` give local trajectories `(N, K, T, D)`. Every transform accepts numpy
arrays or torch tensors and returns the same kind.

A layout turns the task parameters of one frame (a row of numbers) into `(A, b)` for a
skill of dimension 2 or 3:

| layout       | parameters              | frame                                   |
| ------------ | ----------------------- | --------------------------------------- |
| `pose2d`     | `x, y, θ` [unit, rad]   | rotation by θ about z, origin (x, y[, 0]) |
| `position2d` | `x, y` [unit]           | no rotation, origin (x, y[, 0])         |
| `position3d` | `x, y, z` [unit]        | no rotation (3D skills only)            |
| `pose3d`     | `x, y, z, qx, qy, qz, qw` | quaternion rotation (3D skills only)  |
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from ..errors import ConfigError, FrameError, InputError, choices

__all__ = [
    "LAYOUTS",
    "MAX_PARAMETER",
    "FrameSpec",
    "Layout",
    "TaskSpec",
    "check_frames",
    "to_global",
    "to_local",
]

# Largest magnitude of a task parameter [skill unit, rad]: a million units is beyond any
# workspace, and 1e308 overflowed to NaN inside the models while counting as finite.
MAX_PARAMETER = 1e6
# A rotation whose determinant is below this is treated as singular.
_MIN_ABS_DET = 1e-9
# Orthonormality tolerance: layouts build exact rotations, user frames may carry rounding.
_ORTHO_TOL = 1e-6


def _backend(x: Any) -> Any:
    """Return the array module (numpy or torch) of `x`."""
    if type(x).__module__.startswith("torch"):
        import torch

        return torch
    return np


def _swap_last(x: Any) -> Any:
    """Transpose the last two axes of a numpy array or torch tensor."""
    return x.transpose(-1, -2) if _backend(x) is not np else np.swapaxes(x, -1, -2)


def to_local(trajectories: Any, A: Any, b: Any) -> Any:
    """Express global trajectories in every frame.

    The frames are rotations, so `A⁻¹ = Aᵀ`; `check_frames` enforces that for
    frames that come from outside.

    Args:
        trajectories: `(N, T, D)` global points [unit].
        A: `(N, K, D, D)` frame rotations.
        b: `(N, K, D)` frame origins [unit].

    Returns:
        `(N, K, T, D)` local points, `y = Aᵀ (x − b)` [unit].
    """
    diff = trajectories[:, None, :, :] - b[:, :, None, :]
    return diff @ A  # row-vector form of Aᵀ (x − b)


def to_global(local: Any, A: Any, b: Any) -> Any:
    """Map per-frame local trajectories back to global coordinates.

    Args:
        local: `(N, K, T, D)` local points [unit].
        A: `(N, K, D, D)` frame rotations.
        b: `(N, K, D)` frame origins [unit].

    Returns:
        `(N, K, T, D)` global points, `x = A y + b` [unit].
    """
    return local @ _swap_last(A) + b[:, :, None, :]


def check_frames(A: Any, b: Any, n_frames: int | None = None, dim: int | None = None) -> None:
    """Validate a batch of frames.

    Args:
        A: `(N, K, D, D)` rotations.
        b: `(N, K, D)` origins [unit].
        n_frames: The K the caller expects, if any.
        dim: The D the caller expects, if any.

    Raises:
        InputError: Wrong shapes or non-finite values.
        FrameError: A rotation that is singular or not orthonormal.
    """
    A_np = np.asarray(A.detach() if hasattr(A, "detach") else A, dtype=float)
    b_np = np.asarray(b.detach() if hasattr(b, "detach") else b, dtype=float)
    if A_np.ndim != 4 or A_np.shape[-1] != A_np.shape[-2]:
        raise InputError(f"frame rotations must have shape (N, K, D, D), got {A_np.shape}")
    if b_np.shape != A_np.shape[:-1]:
        raise InputError(
            f"frame origins must have shape {A_np.shape[:-1]} to match the rotations, "
            f"got {b_np.shape}"
        )
    _, k, d, _ = A_np.shape
    if n_frames is not None and k != n_frames:
        raise InputError(f"expected {n_frames} frames per query, got {k}")
    if dim is not None and d != dim:
        raise InputError(f"expected frames of dimension {dim}, got {d}")
    err = np.abs(np.swapaxes(A_np, -1, -2) @ A_np - np.eye(d)).max(axis=(-1, -2))  # (N, K)
    # Orthonormal within the tolerance means finite with |det| = 1 (NaN, infinities and
    # overflow all fail `<=`): the usual frames need no determinant. Any other is
    # diagnosed in the order below, so that the error names the same problem.
    if (err <= _ORTHO_TOL).all() and np.isfinite(b_np).all():
        return
    if not (np.isfinite(A_np).all() and np.isfinite(b_np).all()):
        raise InputError("frames contain NaN or infinite values")
    det = np.linalg.det(A_np)
    bad = np.argwhere(np.abs(det) < _MIN_ABS_DET)
    if len(bad):
        n, kk = bad[0]
        raise FrameError(
            f"frame {kk} of query {n} has a singular rotation (det = {det[n, kk]:.3g})"
        )
    n, kk = np.argwhere(~(err <= _ORTHO_TOL))[0]
    raise FrameError(
        f"frame {kk} of query {n} is not a rotation (|AᵀA − I| = {err[n, kk]:.3g}); "
        "frames must be orthonormal"
    )


def _rot_z(theta: np.ndarray, A: np.ndarray) -> None:
    """Write rotations about z by `(N,)` angles [rad] into zeroed `A: (N, D, D)`."""
    c, s = np.cos(theta), np.sin(theta)
    A[:, 0, 0], A[:, 0, 1], A[:, 1, 0], A[:, 1, 1] = c, -s, s, c
    if A.shape[-1] == 3:
        A[:, 2, 2] = 1.0


def _quat_to_rot(q: np.ndarray) -> np.ndarray:
    """Unit quaternions `(N, 4)` in `qx, qy, qz, qw` order → `(N, 3, 3)` rotations."""
    norm = np.linalg.norm(q, axis=1)
    if (norm < 1e-9).any():
        raise FrameError(f"quaternion of row {int(np.argmin(norm))} has zero norm")
    x, y, z, w = (q / norm[:, None]).T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    )


@dataclass(frozen=True)
class Layout:
    """How one frame's task parameters become `(A, b)`.

    Attributes:
        name: Layout name, as written in a skill spec.
        fields: Names of the parameters, in order.
        dims: The skill dimensions this layout can serve.
    """

    name: str
    fields: tuple[str, ...]
    dims: tuple[int, ...]

    @property
    def width(self) -> int:
        """Number of parameters."""
        return len(self.fields)

    def fill(self, params: np.ndarray, A: np.ndarray, b: np.ndarray) -> None:
        """Write the frames of parameter rows into zeroed arrays (views of a batch).

        Args:
            params: `(N, width)` task parameters [unit, rad].
            A: `(N, D, D)` rotations to fill, D the skill's dimension (2 or 3).
            b: `(N, D)` origins to fill [unit].
        """
        if self.name in ("pose2d", "position2d"):
            b[:, :2] = params[:, :2]
        else:
            b[:] = params[:, :3]
        if self.name == "pose2d":
            _rot_z(params[:, 2], A)
        elif self.name == "pose3d":
            A[:] = _quat_to_rot(params[:, 3:7])
        else:
            for i in range(A.shape[-1]):
                A[:, i, i] = 1.0


LAYOUTS: dict[str, Layout] = {
    layout.name: layout
    for layout in (
        Layout("pose2d", ("x", "y", "theta"), (2, 3)),
        Layout("position2d", ("x", "y"), (2, 3)),
        Layout("position3d", ("x", "y", "z"), (3,)),
        Layout("pose3d", ("x", "y", "z", "qx", "qy", "qz", "qw"), (3,)),
    )
}


@dataclass(frozen=True)
class FrameSpec:
    """One named frame of a skill and its task-parameter layout.

    Attributes:
        name: Frame name, e.g. `"start"`.
        layout: A key of `LAYOUTS`.
    """

    name: str
    layout: str

    def __post_init__(self) -> None:
        if not self.name or not self.name.replace("_", "").isalnum():
            raise ConfigError(f"frame name {self.name!r} must be a non-empty identifier")
        if self.layout not in LAYOUTS:
            raise ConfigError(
                f"frame {self.name!r}: unknown layout {self.layout!r}; "
                f"valid layouts: {choices(LAYOUTS)}"
            )


def _refuse_values(name: str, p: np.ndarray) -> None:
    """Raise for a frame's parameters that are not finite or beyond `MAX_PARAMETER`.

    Raises:
        InputError: Always, naming the frame and what is wrong.
    """
    if not np.isfinite(p).all():
        raise InputError(f"frame {name!r} has NaN or infinite parameters")
    raise InputError(
        f"frame {name!r} has a parameter of magnitude {np.abs(p).max():.3g}, beyond the "
        f"{MAX_PARAMETER:g} a task may have (finite but huge values overflow the model's "
        "arithmetic)"
    )


@dataclass(frozen=True)
class TaskSpec:
    """The frames a skill declares and its dimension; turns queries into frames.

    Attributes:
        frames: The frames, in the order the models see them.
        dim: Dimension D of the skill's trajectories (2 or 3).
    """

    frames: tuple[FrameSpec, ...]
    dim: int

    def __post_init__(self) -> None:
        if self.dim not in (2, 3):
            raise ConfigError(f"skill dimension must be 2 or 3, got {self.dim}")
        if not self.frames:
            raise ConfigError("a skill needs at least one frame")
        names = [f.name for f in self.frames]
        if len(set(names)) != len(names):
            raise ConfigError(f"frame names must be unique, got {names}")
        for f in self.frames:
            if self.dim not in LAYOUTS[f.layout].dims:
                raise ConfigError(
                    f"frame {f.name!r}: layout {f.layout!r} does not serve dimension {self.dim}"
                )

    @classmethod
    def from_pairs(cls, pairs: Sequence[tuple[str, str]], dim: int) -> TaskSpec:
        """Build from `(name, layout)` pairs."""
        return cls(tuple(FrameSpec(n, lay) for n, lay in pairs), dim)

    @cached_property
    def names(self) -> tuple[str, ...]:
        """Frame names in order."""
        return tuple(f.name for f in self.frames)

    @property
    def width(self) -> int:
        """Number of parameters of one query row (all frames concatenated)."""
        return sum(LAYOUTS[f.layout].width for f in self.frames)

    def split_row(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        """Split concatenated query rows into per-frame parameters.

        Args:
            rows: `(N, width)` query rows, the frames' parameters in frame order.

        Returns:
            Frame name → `(N, layout width)` parameters.
        """
        rows = np.atleast_2d(np.asarray(rows, dtype=float))
        if rows.ndim != 2 or rows.shape[1] != self.width:
            raise InputError(
                f"a query row needs {self.width} values "
                f"({', '.join(self._field_names())}), got {rows.shape[-1]}"
            )
        out, start = {}, 0
        for f in self.frames:
            w = LAYOUTS[f.layout].width
            out[f.name] = rows[:, start : start + w]
            start += w
        return out

    def join_rows(self, params: Mapping[str, Any]) -> np.ndarray:
        """Concatenate per-frame parameters into query rows: the inverse of `split_row`.

        Args:
            params: Frame name → `(N, layout width)` parameters.

        Returns:
            `(N, width)` query rows, the frames' parameters in frame order.
        """
        return np.concatenate([np.atleast_2d(params[f.name]) for f in self.frames], axis=1)

    def _field_names(self) -> list[str]:
        return [f"{f.name}.{p}" for f in self.frames for p in LAYOUTS[f.layout].fields]

    def frames_from_params(
        self, params: Mapping[str, Any] | np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Turn task parameters into frames.

        Args:
            params: Frame name → `(N, width)` or `(width,)` parameters, or `(N, width)`
                concatenated query rows.

        Returns:
            `A: (N, K, D, D)` and `b: (N, K, D)`: rotations and finite origins by
            construction, frames that pass `check_frames`.

        Raises:
            InputError: Missing, extra or mis-sized frames, non-finite values, or values
                beyond `MAX_PARAMETER`.
        """
        if not isinstance(params, Mapping):
            params = self.split_row(params)
        missing = [n for n in self.names if n not in params]
        extra = [n for n in params if n not in self.names]
        if missing or extra:
            raise InputError(
                f"task parameters must name exactly the frames {list(self.names)}; "
                f"missing {missing}, unexpected {extra}"
            )
        A = b = None  # allocated once the first frame gives N
        for k, f in enumerate(self.frames):
            layout = LAYOUTS[f.layout]
            p = np.atleast_2d(np.asarray(params[f.name], dtype=float))
            if p.ndim != 2 or p.shape[1] != layout.width:
                raise InputError(
                    f"frame {f.name!r} ({f.layout}) needs {layout.width} values "
                    f"({', '.join(layout.fields)}), got shape {np.shape(params[f.name])}"
                )
            # One test for the usual parameters: NaN fails `<=` as infinities do.
            if not (np.abs(p) <= MAX_PARAMETER).all():
                _refuse_values(f.name, p)
            if A is None:
                A = np.zeros((len(p), len(self.frames), self.dim, self.dim))
                b = np.zeros((len(p), len(self.frames), self.dim))
            elif len(p) != len(A):
                raise InputError(f"frame {f.name!r} has {len(p)} rows, the others {len(A)}")
            layout.fill(p, A[:, k], b[:, k])
        return A, b
