"""The `SkillModel` contract every model kind implements.

A model learns from demonstrations given in global coordinates together with the frames
they were shown for, and generates trajectories for new frames:

    model = make_model("salat", seed=0).fit(trajectories, A, b)
    out = model.generate(A_new, b_new)          # mean trajectory per query
    out.trajectories                            # (M, T, D) [unit]

Subclasses implement `_fit`, `_generate` (and `_sample` where they have a distribution)
and the state hooks `_state`, `_arrays`, `_set_state`;
this base class owns validation, resampling to a requested T, and save/load (in the
format of `file_format.py`).
"""

from __future__ import annotations

import dataclasses
import os
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

import numpy as np

from ..core.demos import resample
from ..core.frames import check_frames, to_local
from ..errors import InputError, ModelFormatError, NotFittedError
from .file_format import read_model_file, write_model_file

__all__ = ["Generation", "Progress", "SkillModel"]

M = TypeVar("M", bound="SkillModel")


@dataclass(frozen=True)
class Progress:
    """One progress event of a training run.

    A stage is a run of events of one `stage` name; `SkillModel.fit` numbers the stages
    of a fit in the events it passes on (`stage_index` of `n_stages`, which each kind
    plans up front: `SkillModel._n_stages`).

    Attributes:
        stage: What is being trained, e.g. `"em"`, `"flow[3 runs]"`, `"attention"`.
        step: Steps done in this stage.
        total: Steps planned in this stage (an upper bound when stopping early).
        loss: Current loss, if the stage has one.
        stage_index: The stage's place in the fit, from 0.
        n_stages: Stages the fit has.
    """

    stage: str
    step: int
    total: int
    loss: float | None = None
    stage_index: int = 0
    n_stages: int = 1


ProgressCallback = Callable[[Progress], None]
Score = Callable[[np.ndarray], float]


@dataclass(frozen=True)
class Generation:
    """What a model generates for M queries.

    Attributes:
        trajectories: `(M, T, D)` [unit], or `(M, S, T, D)` for S latent samples.
        attention: `(M, T, K)` (or `(M, S, T, K)`) frame weights, for models that have them.
        per_frame: `(M, K, T, D)` (or `(M, S, K, T, D)`) each frame's own trajectory in
            global coordinates, for models that have them.
        log_prior: `(M, S)` for samples: each draw's log density under the distribution
            it was drawn from, up to a constant (higher is more likely), for models that
            can say it.
    """

    trajectories: np.ndarray
    attention: np.ndarray | None = None
    per_frame: np.ndarray | None = None
    log_prior: np.ndarray | None = None


def _check_trajectories(trajectories: Any) -> np.ndarray:
    try:
        x = np.asarray(trajectories, dtype=float)
    except ValueError as exc:  # ragged: demonstrations of different lengths
        raise InputError(
            "trajectories must form one (N, T, D) array; resample demonstrations of "
            f"different lengths to one T first (demos.stack_demos): {exc}"
        ) from None
    if x.ndim != 3 or x.shape[1] < 2:
        raise InputError(f"trajectories must have shape (N, T >= 2, D), got {x.shape}")
    bad = np.argwhere(~np.isfinite(x))
    if len(bad):
        n, t, _ = bad[0]
        raise InputError(f"demonstration {n} has a NaN or infinite value at step {t}")
    return x


def _numbered(progress: ProgressCallback, n_stages: int) -> ProgressCallback:
    """`progress` with each event's `stage_index` (counted by stage name) and `n_stages`."""
    seen: list[str] = []

    def forward(event: Progress) -> None:
        if not seen or seen[-1] != event.stage:
            seen.append(event.stage)
        progress(dataclasses.replace(event, stage_index=len(seen) - 1, n_stages=n_stages))

    return forward


class SkillModel(ABC):
    """Base class of every model kind.

    Learned state (after `fit` or `load`): `n_frames_` (K), `dim_` (D), `n_steps_` (T).

    Args:
        config: The kind's configuration dataclass; `None` means its defaults.
        **overrides: Fields of the configuration to override.
    """

    kind: ClassVar[str]
    config_class: ClassVar[type]

    def __init__(self, config: Any = None, **overrides: Any) -> None:
        if config is None:
            config = self.config_class()
        if overrides:
            config = dataclasses.replace(config, **overrides)
        self.config = config
        self.n_frames_: int | None = None
        self.dim_: int | None = None
        self.n_steps_: int | None = None

    # ------------------------------------------------------------------ contract
    def fit(
        self: M,
        trajectories: Any,
        A: Any,
        b: Any,
        *,
        progress: ProgressCallback | None = None,
        score: Score | None = None,
    ) -> M:
        """Learn from demonstrations.

        Args:
            trajectories: `(N, T, D)` demonstrations in global coordinates [unit],
                equally spaced in time.
            A: `(N, K, D, D)` frame rotations each demonstration was shown for.
            b: `(N, K, D)` frame origins [unit].
            progress: Called with `Progress` events during training.
            score: Rates the mean trajectories `(N, T, D)` generated for the training
                queries, higher is better (e.g. the fraction a skill's checker accepts).
                Models that train several runs keep the best-rated one; others ignore it.

        Returns:
            `self`, fitted.
        """
        x = _check_trajectories(trajectories)
        A = np.asarray(A, dtype=float)
        b = np.asarray(b, dtype=float)
        check_frames(A, b, dim=x.shape[2])
        if len(A) != len(x):
            raise InputError(f"{len(x)} demonstrations but frames for {len(A)}")
        self.n_frames_, self.dim_, self.n_steps_ = A.shape[1], x.shape[2], x.shape[1]
        if progress is not None:
            progress = _numbered(progress, self._n_stages(len(x), x.shape[1]))
        self._fit(x, to_local(x, A, b), A, b, progress or (lambda _: None), score)
        return self

    def generate(
        self, A: Any, b: Any, *, n_steps: int | None = None, checked: bool = False
    ) -> Generation:
        """Generate the model's mean trajectory for each query.

        Args:
            A: `(M, K, D, D)` frame rotations of the queries.
            b: `(M, K, D)` frame origins [unit].
            n_steps: Points per trajectory; default the training T.
            checked: The frames passed `check_frames` already (as those of
                `TaskSpec.frames_from_params` do by construction): only their shapes are
                compared with the model's K and D, their values are not checked again.

        Returns:
            A `Generation` with `trajectories (M, n_steps, D)`.
        """
        A, b = self._check_query(A, b, checked)
        return self._resampled(self._generate(A, b), n_steps)

    def sample(
        self, A: Any, b: Any, n_samples: int, *, seed: int = 0, n_steps: int | None = None
    ) -> Generation:
        """Generate `n_samples` trajectories per query from the model's distribution.

        Args:
            A: `(M, K, D, D)` frame rotations.
            b: `(M, K, D)` frame origins [unit].
            n_samples: S, samples per query.
            seed: Seed of the random draw; equal seeds give equal samples.
            n_steps: Points per trajectory; default the training T.

        Returns:
            A `Generation` with `trajectories (M, S, n_steps, D)`.
        """
        if not isinstance(n_samples, int | np.integer) or n_samples < 1:
            raise InputError(f"n_samples must be a positive integer, got {n_samples!r}")
        A, b = self._check_query(A, b)
        return self._resampled(self._sample(A, b, int(n_samples), seed), n_steps)

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the fitted model to `path` atomically (a `.safetensors` file, `file_format`)."""
        self._require_fitted()
        state = {"n_frames": self.n_frames_, "dim": self.dim_, "n_steps": self.n_steps_}
        state.update(self._state())
        write_model_file(path, self.kind, dataclasses.asdict(self.config), state, self._arrays())

    @classmethod
    def load(cls: type[M], path: str | os.PathLike[str]) -> M:
        """Read a model written by `save`; the file's kind must be this class's kind.

        Use `salat_service.models.load_model` to load a file of any kind.
        """
        kind, config, state, arrays = read_model_file(path)
        if kind != cls.kind:
            raise ModelFormatError(f"{path}: holds a {kind!r} model, not {cls.kind!r}")
        return cls._from_parts(config, state, arrays, path)

    @classmethod
    def _from_parts(
        cls: type[M], config: dict, state: dict, arrays: dict[str, np.ndarray], path: Any
    ) -> M:
        try:
            model = cls(cls.config_class(**config))
            model.n_frames_ = int(state.pop("n_frames"))
            model.dim_ = int(state.pop("dim"))
            model.n_steps_ = int(state.pop("n_steps"))
            model._set_state(state, arrays)
        except (TypeError, KeyError, ValueError) as exc:
            raise ModelFormatError(f"{path}: inconsistent {cls.kind} model file ({exc})") from exc
        return model

    # ------------------------------------------------------------------ hooks
    @abstractmethod
    def _fit(
        self,
        trajectories: np.ndarray,
        local: np.ndarray,
        A: np.ndarray,
        b: np.ndarray,
        progress: ProgressCallback,
        score: Score | None,
    ) -> None:
        """Learn; `trajectories (N, T, D)` global, `local (N, K, T, D)` per frame."""

    @abstractmethod
    def _generate(self, A: np.ndarray, b: np.ndarray) -> Generation:
        """Mean generation at the training T for validated frames."""

    def _sample(self, A: np.ndarray, b: np.ndarray, n_samples: int, seed: int) -> Generation:
        """Sampled generation at the training T; kinds without a distribution refuse."""
        raise InputError(f"{self.kind} models generate the mean only; use generate()")

    def _n_stages(self, n_demos: int, n_steps: int) -> int:
        """How many stages (runs of one `Progress.stage` name) `_fit` reports on."""
        return 1

    def _state(self) -> dict[str, Any]:
        """JSON-serialisable learned scalars beyond K, D, T."""
        return {}

    @abstractmethod
    def _arrays(self) -> dict[str, np.ndarray]:
        """Learned arrays by name."""

    @abstractmethod
    def _set_state(self, state: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
        """Restore what `_state` and `_arrays` returned."""

    # ------------------------------------------------------------------ helpers
    @property
    def is_fitted(self) -> bool:
        """Whether the model has learned state."""
        return self.n_frames_ is not None

    def _require_fitted(self) -> None:
        if not self.is_fitted:
            raise NotFittedError(f"this {self.kind} model is not fitted; call fit() or load()")

    def _check_query(self, A: Any, b: Any, checked: bool = False) -> tuple[np.ndarray, np.ndarray]:
        self._require_fitted()
        A = np.asarray(A, dtype=float)
        b = np.asarray(b, dtype=float)
        k, d = self.n_frames_, self.dim_
        # Frames of other shapes (K, D, or N of A and b) get `check_frames`'s error.
        if not (checked and A.shape[1:] == (k, d, d) and b.shape == A.shape[:-1]):
            check_frames(A, b, n_frames=k, dim=d)
        return A, b

    def _resampled(self, gen: Generation, n_steps: int | None) -> Generation:
        if n_steps is None or n_steps == self.n_steps_:
            return gen
        if not isinstance(n_steps, int | np.integer) or not 2 <= n_steps <= 100_000:
            raise InputError(f"n_steps must be an integer in [2, 100000], got {n_steps!r}")

        def along_time(x: np.ndarray | None) -> np.ndarray | None:
            return None if x is None else resample(x, int(n_steps))

        return Generation(
            along_time(gen.trajectories),
            along_time(gen.attention),
            along_time(gen.per_frame),
            gen.log_prior,
        )
