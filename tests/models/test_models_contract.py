"""The `SkillModel` contract, checked for every model kind in `MODEL_KINDS`.

Each kind is fitted once on the synthetic two-frame task (conftest) with its fast settings
below; a kind whose module is not written yet is skipped with the reason.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
from helpers.models import FAST_SETTINGS
from helpers.synthetic import SyntheticTask, draw_queries

from salat_service.errors import FrameError, InputError, ModelFormatError, NotFittedError
from salat_service.models import MODEL_KINDS, SkillModel, load_model, make_model

# Mean distance allowed between a training demonstration and the model's generation for
# its own query [unit]; the scene spans about 15 units and the demos about 0.15 of wobble.
REPRODUCTION_TOLERANCE: dict[str, float] = {"tpgmm": 1.0, "alpha_tpgmm": 1.0}
DEFAULT_REPRODUCTION_TOLERANCE = 1.0
# Exact for float64 models; float32 networks round at about 1e-6 of the scene size.
EQUIVARIANCE_ATOL = 1e-4


def _require_kind(kind: str) -> None:
    module = MODEL_KINDS[kind].split(":")[0]
    if importlib.util.find_spec(module) is None:
        pytest.skip(f"model kind {kind!r}: module {module} is not written yet")


@pytest.fixture(scope="module", params=sorted(MODEL_KINDS))
def kind(request: pytest.FixtureRequest) -> str:
    _require_kind(request.param)
    return request.param


@pytest.fixture(scope="module")
def fitted(kind: str, synthetic_task: SyntheticTask) -> SkillModel:
    """The kind fitted once on the synthetic task; shared, so tests must not refit it."""
    t = synthetic_task
    return make_model(kind, **FAST_SETTINGS.get(kind, {})).fit(t.trajectories, t.A, t.b)


def _rotation(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


# ---------------------------------------------------------------------------- behaviour
def test_generate_shapes(fitted: SkillModel, synthetic_task: SyntheticTask) -> None:
    A, b = synthetic_task.frames(draw_queries(5, seed=11))
    out = fitted.generate(A, b)
    assert out.trajectories.shape == (5, 30, 2)
    assert np.isfinite(out.trajectories).all()
    if out.attention is not None:
        assert out.attention.shape == (5, 30, 2)
        np.testing.assert_allclose(out.attention.sum(-1), 1.0, atol=1e-6)
        assert (out.attention >= 0).all()
    if out.per_frame is not None:
        assert out.per_frame.shape == (5, 2, 30, 2)
    longer = fitted.generate(A, b, n_steps=47)
    assert longer.trajectories.shape == (5, 47, 2)
    np.testing.assert_allclose(longer.trajectories[:, [0, -1]], out.trajectories[:, [0, -1]])


def test_reproduces_training_demos(fitted: SkillModel, synthetic_task: SyntheticTask) -> None:
    t = synthetic_task
    out = fitted.generate(t.A, t.b).trajectories
    error = np.linalg.norm(out - t.trajectories, axis=-1).mean()
    tolerance = REPRODUCTION_TOLERANCE.get(fitted.kind, DEFAULT_REPRODUCTION_TOLERANCE)
    assert error < tolerance, f"{fitted.kind}: mean reproduction error {error:.3f}"


def test_save_load_gives_identical_output(
    fitted: SkillModel, synthetic_task: SyntheticTask, tmp_path: Path
) -> None:
    A, b = synthetic_task.frames(draw_queries(4, seed=12))
    path = tmp_path / "model.safetensors"
    fitted.save(path)
    loaded = load_model(path)
    assert type(loaded) is type(fitted)
    assert loaded.config == fitted.config
    before, after = fitted.generate(A, b), loaded.generate(A, b)
    np.testing.assert_array_equal(after.trajectories, before.trajectories)
    for name in ("attention", "per_frame"):
        x, y = getattr(before, name), getattr(after, name)
        assert (x is None) == (y is None)
        if x is not None:
            np.testing.assert_array_equal(y, x)
    assert type(fitted).load(path).is_fitted


def test_translating_the_scene_translates_the_trajectory(
    fitted: SkillModel, synthetic_task: SyntheticTask
) -> None:
    A, b = synthetic_task.frames(draw_queries(6, seed=13))
    shift = np.array([7.5, -3.25])
    base = fitted.generate(A, b).trajectories
    moved = fitted.generate(A, b + shift).trajectories
    np.testing.assert_allclose(moved, base + shift, atol=EQUIVARIANCE_ATOL)


def test_rotating_the_scene_rotates_the_trajectory(
    fitted: SkillModel, synthetic_task: SyntheticTask
) -> None:
    # Both frames are pose2d: every frame turns with the scene.
    A, b = synthetic_task.frames(draw_queries(6, seed=14))
    R, pivot = _rotation(2.1), np.array([4.0, -6.0])
    base = fitted.generate(A, b).trajectories
    turned = fitted.generate(R @ A, (b - pivot) @ R.T + pivot).trajectories
    np.testing.assert_allclose(turned, (base - pivot) @ R.T + pivot, atol=EQUIVARIANCE_ATOL)


# ---------------------------------------------------------------------------- bad input
def test_generate_before_fit_raises(kind: str, synthetic_task: SyntheticTask) -> None:
    model = make_model(kind, **FAST_SETTINGS.get(kind, {}))
    with pytest.raises(NotFittedError):
        model.generate(synthetic_task.A, synthetic_task.b)
    with pytest.raises(NotFittedError):
        model.save("never-written.safetensors")


def _bad_queries(A: np.ndarray, b: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray, type]]:
    nan_b = b.copy()
    nan_b[1, 0, 1] = np.nan
    singular = A.copy()
    singular[0, 1] = 0.0
    sheared = A.copy()
    sheared[0, 0, 0, 1] += 0.5
    A3 = np.tile(np.eye(3), (*A.shape[:2], 1, 1))
    return {
        "three frames": (
            np.concatenate([A, A[:, :1]], 1),
            np.concatenate([b, b[:, :1]], 1),
            InputError,
        ),
        "3D frames": (A3, np.zeros((*A.shape[:2], 3)), InputError),
        "NaN origin": (A, nan_b, InputError),
        "singular rotation": (singular, b, FrameError),
        "not a rotation": (sheared, b, FrameError),
        "origins do not match": (A, b[:, :, :1], InputError),
    }


@pytest.mark.parametrize(
    "case",
    [
        "three frames",
        "3D frames",
        "NaN origin",
        "singular rotation",
        "not a rotation",
        "origins do not match",
    ],
)
def test_bad_query_raises(fitted: SkillModel, synthetic_task: SyntheticTask, case: str) -> None:
    A, b = synthetic_task.frames(draw_queries(3, seed=15))
    bad_A, bad_b, error = _bad_queries(A, b)[case]
    with pytest.raises(error):
        fitted.generate(bad_A, bad_b)


@pytest.mark.parametrize("case", ["three frames", "3D frames", "origins do not match"])
def test_checked_frames_of_another_shape_raise(
    fitted: SkillModel, synthetic_task: SyntheticTask, case: str
) -> None:
    # `checked` skips the values' check only: frames the model cannot take still raise.
    A, b = synthetic_task.frames(draw_queries(3, seed=15))
    np.testing.assert_array_equal(
        fitted.generate(A, b, checked=True).trajectories, fitted.generate(A, b).trajectories
    )
    bad_A, bad_b, error = _bad_queries(A, b)[case]
    with pytest.raises(error):
        fitted.generate(bad_A, bad_b, checked=True)
    with pytest.raises(InputError, match="to match the rotations"):
        fitted.generate(A, b[:-1], checked=True)


@pytest.mark.parametrize("case", ["2D array", "NaN point", "infinite point", "frames for fewer"])
def test_bad_demonstrations_raise(kind: str, synthetic_task: SyntheticTask, case: str) -> None:
    t = synthetic_task
    x, A, b = t.trajectories.copy(), t.A, t.b
    if case == "2D array":
        x = x[0]
    elif case == "NaN point":
        x[3, 7, 1] = np.nan
    elif case == "infinite point":
        x[0, 0, 0] = np.inf
    else:
        A, b = A[:-1], b[:-1]
    with pytest.raises(InputError):
        make_model(kind, **FAST_SETTINGS.get(kind, {})).fit(x, A, b)


def test_model_file_from_the_future_is_refused(fitted: SkillModel, tmp_path: Path) -> None:
    from safetensors import safe_open
    from safetensors.numpy import load_file, save_file

    path = tmp_path / "model.safetensors"
    fitted.save(path)
    with safe_open(str(path), framework="np") as f:
        meta = dict(f.metadata())
    assert json.loads(meta["state"])  # a real model file, rewritten below with a newer version
    save_file(load_file(str(path)), str(path), metadata={**meta, "version": "999"})
    with pytest.raises(ModelFormatError, match="newer"):
        load_model(path)


def test_truncated_model_file_is_refused(fitted: SkillModel, tmp_path: Path) -> None:
    path = tmp_path / "model.safetensors"
    fitted.save(path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelFormatError):
        load_model(path)
    with pytest.raises(ModelFormatError):
        type(fitted).load(path)
