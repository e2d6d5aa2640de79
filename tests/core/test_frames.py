import numpy as np
import pytest
import torch

from salat_service.core.frames import (
    LAYOUTS,
    FrameSpec,
    TaskSpec,
    check_frames,
    to_global,
    to_local,
)
from salat_service.errors import ConfigError, FrameError, InputError

DOCKER = TaskSpec.from_pairs([("start", "pose2d"), ("goal", "pose2d")], dim=2)
OBSTACLE = TaskSpec.from_pairs(
    [("start", "pose2d"), ("goal", "pose2d"), ("obstacle", "position2d")], dim=2
)
PROFILE = TaskSpec.from_pairs([("source", "pose2d"), ("goal", "pose3d")], dim=3)


def random_rows(task: TaskSpec, n: int, rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(-3, 3, size=(n, task.width))


@pytest.mark.parametrize("task", [DOCKER, OBSTACLE, PROFILE], ids=["docker", "obstacle", "3d"])
def test_local_global_round_trip(task: TaskSpec) -> None:
    rng = np.random.default_rng(0)
    A, b = task.frames_from_params(random_rows(task, 5, rng))
    traj = rng.normal(size=(5, 7, task.dim))
    local = to_local(traj, A, b)
    assert local.shape == (5, len(task.frames), 7, task.dim)
    back = to_global(local, A, b)
    np.testing.assert_allclose(back, np.broadcast_to(traj[:, None], back.shape), atol=1e-12)


def test_torch_matches_numpy() -> None:
    rng = np.random.default_rng(1)
    A, b = OBSTACLE.frames_from_params(random_rows(OBSTACLE, 4, rng))
    traj = rng.normal(size=(4, 6, 2))
    local_np = to_local(traj, A, b)
    local_t = to_local(torch.from_numpy(traj), torch.from_numpy(A), torch.from_numpy(b))
    assert isinstance(local_t, torch.Tensor)
    np.testing.assert_allclose(local_t.numpy(), local_np, atol=1e-12)
    glob_t = to_global(local_t, torch.from_numpy(A), torch.from_numpy(b))
    np.testing.assert_allclose(glob_t.numpy(), to_global(local_np, A, b), atol=1e-12)


def test_pose2d_frame_maps_local_x_axis_along_theta() -> None:
    A, b = DOCKER.frames_from_params({"start": [1.0, 2.0, np.pi / 2], "goal": [0.0, 0.0, 0.0]})
    local = np.zeros((1, 2, 1, 2))
    local[0, 0, 0] = [1.0, 0.0]
    glob = to_global(local, A, b)
    np.testing.assert_allclose(glob[0, 0, 0], [1.0, 3.0], atol=1e-12)


def test_local_coordinates_are_invariant_to_moving_the_whole_scene() -> None:
    rng = np.random.default_rng(2)
    rows = random_rows(DOCKER, 3, rng)
    traj = rng.normal(size=(3, 5, 2))
    A, b = DOCKER.frames_from_params(rows)
    phi, shift = 0.7, np.array([4.0, -2.0])
    R = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
    moved = rows.copy()
    for k in range(2):
        moved[:, 3 * k : 3 * k + 2] = rows[:, 3 * k : 3 * k + 2] @ R.T + shift
        moved[:, 3 * k + 2] += phi
    A2, b2 = DOCKER.frames_from_params(moved)
    np.testing.assert_allclose(
        to_local(traj @ R.T + shift, A2, b2), to_local(traj, A, b), atol=1e-12
    )


def test_position_frames_do_not_rotate_and_sit_on_the_table_in_3d() -> None:
    task = TaskSpec.from_pairs([("obstacle", "position2d")], dim=3)
    A, b = task.frames_from_params({"obstacle": [[1.0, 2.0]]})
    np.testing.assert_array_equal(A[0, 0], np.eye(3))
    np.testing.assert_array_equal(b[0, 0], [1.0, 2.0, 0.0])


def test_pose3d_quaternion_builds_a_rotation() -> None:
    task = TaskSpec.from_pairs([("goal", "pose3d")], dim=3)
    half = np.pi / 4  # 90° about z
    A, b = task.frames_from_params({"goal": [[1, 2, 3, 0, 0, np.sin(half), np.cos(half)]]})
    np.testing.assert_allclose(A[0, 0] @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_array_equal(b[0, 0], [1, 2, 3])
    check_frames(A, b)


def test_errors_name_the_problem() -> None:
    with pytest.raises(ConfigError, match="valid layouts: pose2d, pose3d, position2d"):
        FrameSpec("start", "pose6d")
    with pytest.raises(ConfigError, match="does not serve dimension 2"):
        TaskSpec.from_pairs([("goal", "pose3d")], dim=2)
    with pytest.raises(InputError, match=r"missing \['goal'\], unexpected \['gaol'\]"):
        DOCKER.frames_from_params({"start": [0, 0, 0], "gaol": [0, 0, 0]})
    with pytest.raises(InputError, match="needs 6 values"):
        DOCKER.frames_from_params(np.zeros((2, 5)))
    with pytest.raises(InputError, match="'goal' has NaN"):
        DOCKER.frames_from_params({"start": [0, 0, 0], "goal": [0, np.nan, 0]})
    with pytest.raises(FrameError, match="zero norm"):
        TaskSpec.from_pairs([("g", "pose3d")], 3).frames_from_params({"g": [0, 0, 0, 0, 0, 0, 0]})


def test_check_frames_rejects_singular_and_non_rotations() -> None:
    A = np.tile(np.eye(2), (1, 2, 1, 1))
    b = np.zeros((1, 2, 2))
    check_frames(A, b, n_frames=2, dim=2)
    singular = A.copy()
    singular[0, 1] = [[1.0, 2.0], [0.5, 1.0]]
    with pytest.raises(FrameError, match="frame 1 of query 0 has a singular rotation"):
        check_frames(singular, b)
    scaled = A.copy()
    scaled[0, 0] *= 2.0
    with pytest.raises(FrameError, match="not a rotation"):
        check_frames(scaled, b)
    with pytest.raises(InputError, match="expected 3 frames"):
        check_frames(A, b, n_frames=3)
    with pytest.raises(InputError, match="shape"):
        check_frames(A[0], b)


def test_check_frames_names_nan_before_the_rotation() -> None:
    A = np.tile(np.eye(2), (1, 2, 1, 1))
    b = np.zeros((1, 2, 2))
    nan_A = A.copy()
    nan_A[0, 1, 1, 0] = np.nan
    with pytest.raises(InputError, match="NaN or infinite"):
        check_frames(nan_A, b)
    nan_b = b.copy()
    nan_b[0, 0, 1] = np.inf
    with pytest.raises(InputError, match="NaN or infinite"):
        check_frames(A, nan_b)


POINTS_3D = TaskSpec.from_pairs([("p", "position3d"), ("q", "position2d")], dim=3)


@pytest.mark.parametrize(
    "task", [DOCKER, OBSTACLE, PROFILE, POINTS_3D], ids=["docker", "obstacle", "3d", "points"]
)
def test_frames_from_params_pass_check_frames(task: TaskSpec) -> None:
    # The service generates from them with `checked=True`: they must need no check.
    rng = np.random.default_rng(3)
    rows = rng.uniform(-1e6, 1e6, size=(200, task.width))
    A, b = task.frames_from_params(rows)
    check_frames(A, b, n_frames=len(task.frames), dim=task.dim)


def test_layout_table_is_complete() -> None:
    assert set(LAYOUTS) == {"pose2d", "position2d", "position3d", "pose3d"}
    assert [LAYOUTS[n].width for n in ("pose2d", "position2d", "position3d", "pose3d")] == [
        3,
        2,
        3,
        7,
    ]
