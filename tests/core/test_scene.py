import itertools
import math

import numpy as np
import pytest

from salat_service.core.frames import TaskSpec
from salat_service.core.scene import BOUNDARY_TOL, CHECK_POINTS, Placed, Scene, resample_by_index
from salat_service.core.scene.constraints import PassesThrough
from salat_service.core.scene.shapes import (
    Box,
    Cylinder,
    Disc,
    Plane,
    Polygon,
    Segment,
    Sphere,
)
from salat_service.errors import ConfigError, InputError

PI = math.pi
U = [[-1.6, 1.5], [-1.6, -1.5], [2.4, -1.5], [2.4, -0.9], [-0.8, -0.9], [-0.8, 0.9], [2.4, 0.9]]
U.append([2.4, 1.5])  # the docker benchmark's U polygon, slot open towards +x
TASK_2D = TaskSpec.from_pairs([("start", "pose2d"), ("goal", "pose2d")], dim=2)
TASK_3D = TaskSpec.from_pairs([("source", "pose2d"), ("goal", "position3d")], dim=3)
EVERY_SHAPE = [
    Polygon(tuple(map(tuple, U))),
    Disc((0.0, 0.0), 1.0),
    Segment((0.0, 0.0), (1.0, 1.0), 0.5),
    Box((0.0, 0.0), (1.0, 1.0)),
    Box((0.0, 0.0, 0.0), (1.0, 1.0, 1.0)),
    Sphere((0.0, 0.0, 0.0), 1.0),
    Cylinder((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 0.5),
    Plane((0.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
]


def line(*points: tuple[float, ...], n: int = 50) -> np.ndarray:
    """A polyline through `points`, `n` points per segment, shape (1, P, D)."""
    segs = [np.linspace(a, b, n, endpoint=False) for a, b in itertools.pairwise(points)]
    return np.concatenate([*segs, [points[-1]]])[None]


def frames(rows: list[list[float]], task: TaskSpec = TASK_2D) -> tuple[np.ndarray, np.ndarray]:
    return task.frames_from_params(np.array(rows, dtype=float))


# ---------------------------------------------------------------- shapes
def test_polygon_signed_distance_inside_outside_and_on_edges() -> None:
    u = Polygon(tuple(map(tuple, U)))
    pts = np.array(
        [
            [-1.2, 0.0],  # in the back wall, 0.4 from its inner face
            [0.8, 0.0],  # in the slot: outside, 0.9 from the side walls
            [3.4, 0.0],  # in front of the slot, 1 from the arms' ends
            [-0.8, 0.0],  # exactly on the back wall's inner face
            [-1.6, 1.5],  # a vertex
        ]
    )
    np.testing.assert_allclose(u.signed_distance(pts), [-0.4, 0.9, math.hypot(1.0, 0.9), 0, 0])
    assert u.strictly_inside(pts).tolist() == [True, False, False, False, False]
    assert u.contains(pts).tolist() == [True, False, False, True, True]
    np.testing.assert_allclose(u.penetration(pts), [0.4, 0, 0, 0, 0])


def test_polygon_boundary_tolerance() -> None:
    u = Polygon(tuple(map(tuple, U)))
    # Just inside the back wall's inner face: within the tolerance it is on the boundary.
    near, deeper = -0.8 - BOUNDARY_TOL / 10, -0.8 - 10 * BOUNDARY_TOL
    pts = np.array([[near, 0.0], [deeper, 0.0], [-0.8 + BOUNDARY_TOL / 10, 0.0]])
    assert u.strictly_inside(pts).tolist() == [False, True, False]
    assert u.contains(pts).tolist() == [True, True, True]


def test_disc_sphere_segment() -> None:
    disc = Disc((1.0, 2.0), 0.5)
    pts = np.array([[1.0, 2.0], [1.0, 2.5], [1.0, 3.0]])
    np.testing.assert_allclose(disc.signed_distance(pts), [-0.5, 0.0, 0.5])
    assert disc.strictly_inside(pts).tolist() == [True, False, False]
    assert disc.contains(pts).tolist() == [True, True, False]
    ball = Sphere((0.0, 0.0, 1.0), 2.0)
    np.testing.assert_allclose(ball.signed_distance(np.array([[0, 0, 4.0], [0, 0, 1.0]])), [1, -2])
    seg = Segment((0.0, 0.0), (2.0, 0.0), thickness=1.0)
    pts = np.array([[1.0, 0.0], [1.0, 0.5], [3.0, 0.0], [-1.0, 1.0]])
    np.testing.assert_allclose(seg.signed_distance(pts), [-0.5, 0.0, 0.5, math.sqrt(2) - 0.5])
    assert seg.strictly_inside(pts).tolist() == [True, False, False, False]


def test_box_2d_open_axes_and_3d_distance() -> None:
    slot = Box((-0.8, -0.9), (2.4, 0.9), open=("y",))
    pts = np.array([[0.0, 0.0], [2.4, 0.0], [-0.8, 0.5], [0.0, 0.9], [0.0, -0.9], [2.5, 0.0]])
    assert slot.contains(pts).tolist() == [True, True, True, False, False, False]
    assert slot.strictly_inside(pts).tolist() == [True, False, False, False, False, False]
    box = Box((0.0, 0.0, 0.0), (1.0, 2.0, 3.0))
    pts = np.array([[0.5, 1.0, 1.0], [2.0, 3.0, 5.0], [0.5, 1.0, 3.0]])
    np.testing.assert_allclose(box.signed_distance(pts), [-0.5, math.sqrt(1 + 1 + 4), 0.0])
    assert box.contains(pts).tolist() == [True, False, True]


def test_cylinder_and_plane() -> None:
    # Along the diagonal of the x-y plane, length 2·sqrt(2), radius 0.5.
    cyl = Cylinder((0.0, 0.0, 0.0), (2.0, 2.0, 0.0), radius=0.5)
    pts = np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 0.5], [1.0, 1.0, 1.5], [3.0, 3.0, 0.0]])
    np.testing.assert_allclose(cyl.signed_distance(pts), [-0.5, 0.0, 1.0, math.sqrt(2)], atol=1e-12)
    lower, upper = cyl.bounds()
    reach = 0.5 * math.sqrt(0.5)  # an end disc's reach along x and y
    np.testing.assert_allclose(lower, [-reach, -reach, -0.5])
    np.testing.assert_allclose(upper, [2 + reach, 2 + reach, 0.5])
    table = Plane((0.0, 0.0, 0.0), (0.0, 0.0, 2.0))
    pts = np.array([[5.0, -3.0, 0.1], [0.0, 0.0, 0.0], [1.0, 1.0, -0.25]])
    np.testing.assert_allclose(table.signed_distance(pts), [0.1, 0.0, -0.25])
    np.testing.assert_allclose(table.penetration(pts), [0.0, 0.0, 0.25])
    assert table.strictly_inside(pts).tolist() == [False, False, True]


def test_polygon_cover_leaves_out_the_slot() -> None:
    lower, upper = Polygon(tuple(map(tuple, U))).cover()
    boxes = sorted(zip(lower.tolist(), upper.tolist(), strict=True))
    # The back wall and the two arms; the slot between the arms is in no box.
    assert boxes == [
        ([-1.6, -1.5], [-0.8, 1.5]),
        ([-0.8, -1.5], [2.4, -0.9]),
        ([-0.8, 0.9], [2.4, 1.5]),
    ]


def test_polygon_cover_holds_every_point_it_contains() -> None:
    rng = np.random.default_rng(5)
    for _ in range(20):
        # A star-shaped polygon: simple, often with several stretches per slab.
        angle = np.sort(rng.uniform(0, 2 * PI, 9))
        radius = rng.uniform(0.3, 2.0, 9)
        poly = Polygon(tuple(zip(radius * np.cos(angle), radius * np.sin(angle), strict=True)))
        pts = rng.uniform(-2.1, 2.1, (4000, 2))
        lower, upper = poly.cover()
        covered = ((pts[:, None] >= lower) & (pts[:, None] <= upper)).all(axis=-1).any(axis=1)
        assert not (poly.contains(pts) & ~covered).any()
        assert covered.mean() < 1.0  # tighter than the square around it


@pytest.mark.parametrize("shape", EVERY_SHAPE, ids=lambda s: f"{s.kind}{s.dim}d")
def test_every_shape_is_vectorised_and_consistent(shape) -> None:
    pts = np.random.default_rng(0).uniform(-2.5, 2.5, size=(7, 300, shape.dim))
    sd = shape.signed_distance(pts)
    assert sd.shape == (7, 300)
    # Every test agrees with the signed distance away from the boundary.
    off = np.abs(sd) > 1e-6
    assert (shape.strictly_inside(pts)[off] == (sd < 0)[off]).all()
    assert (shape.contains(pts)[off] == (sd < 0)[off]).all()
    np.testing.assert_allclose(shape.penetration(pts), np.maximum(-sd, 0))
    assert (sd < 0).any() and (sd > 0).any()
    flat = shape.signed_distance(pts.reshape(-1, shape.dim)).reshape(7, 300)
    np.testing.assert_array_equal(flat, sd)


# ---------------------------------------------------------------- scenes and constraints
SCENE_2D = {
    "obstacles": [
        {"name": "start_docker", "kind": "polygon", "frame": "start", "vertices": U},
        {"name": "rock", "kind": "disc", "center": [10.0, 3.0], "radius": 1.0},
    ],
    "regions": [
        {
            "name": "goal_slot",
            "kind": "box",
            "frame": "goal",
            "lower": [-0.8, -0.9],
            "upper": [2.4, 0.9],
            "open": ["y"],
        },
        {"name": "gate", "kind": "disc", "center": [10.0, 0.0], "radius": 1.0},
        {
            "name": "corridor",
            "kind": "box",
            "frame": "goal",
            "lower": [3.0, -0.9],
            "upper": [7.0, 0.9],
            "open": ["y"],
        },
    ],
    "constraints": [
        {"kind": "start_within", "frame": "start", "distance": 2.0},
        {"kind": "goal_within", "frame": "goal", "distance": 2.0},
        {"kind": "ends_inside", "region": "goal_slot"},
        {"kind": "passes_through", "region": "gate"},
        {"kind": "enters", "region": "goal_slot", "along": "-x"},
        {"kind": "traverses", "region": "corridor", "axis": "x", "reach": [3.5, 6.5]},
    ],
}
SCENE = Scene.from_mapping(SCENE_2D, TASK_2D)
# Start at the origin (slot towards +x); goal at (20, 0) turned by π: its local x runs
# along global -x, so its slot (x in [17.6, 20.8]) faces the start, the corridor is
# x in [13, 17], and "enters along -x" is coming in from global x < 17.6.
ROWS = [[0.0, 0.0, 0.0, 20.0, 0.0, PI]]
# Out of the start slot, through the gate and the corridor, into the goal slot.
GOOD = line((0, 0), (10, 0), (20, 0))
ROCK = line((0, 0), (10, 2.5), (20, 0))  # through the rock's edge


def check(traj: np.ndarray, rows: list[list[float]] = ROWS) -> dict[str, bool]:
    rows = rows * len(traj)
    return {k: bool(v[0]) for k, v in SCENE.check(traj, *frames(rows)).items()}


def test_a_trajectory_keeping_every_constraint_passes_both_criteria() -> None:
    d = check(GOOD)
    assert all(d.values()), d
    assert list(d) == [
        "finite",
        "clear_start_docker",
        "clear_rock",
        "start_within_start",
        "goal_within_goal",
        "ends_inside_goal_slot",
        "passes_through_gate",
        "enters_goal_slot",
        "traverses_corridor",
        "paper",
        "strict",
    ]


def test_start_and_goal_within() -> None:
    d = check(line((2.0, 0.0), (10, 0), (20, 0)))  # starts exactly 2 from the origin
    assert not d["start_within_start"] and d["goal_within_goal"] and not d["paper"]
    d = check(line((1.9, 0.0), (10, 0), (20, 0), (17.5, 0)))  # ends 2.5 before the goal
    assert d["start_within_start"] and not d["goal_within_goal"] and not d["paper"]


def test_obstacles_by_frame_and_in_skill_space() -> None:
    d = check(ROCK)  # through the rock (skill space)
    assert not d["clear_rock"] and d["clear_start_docker"] and not d["paper"]
    d = check(line((0, 0), (10, 2.0), (20, 0)))  # touches the rock's boundary only
    assert d["clear_rock"]
    d = check(line((0, 0), (-5, 0)))  # through the start docker's back wall
    assert not d["clear_start_docker"] and not d["paper"] and not d["strict"]
    # The same path for a start docker turned by π has its slot towards -x: clear.
    turned = [[0.0, 0.0, PI, 20.0, 0.0, PI]]
    assert check(line((0, 0), (-5, 0)), turned)["clear_start_docker"]


def test_obstacle_crossed_between_two_samples_is_caught() -> None:
    # Two points only: the straight line between them crosses the rock.
    d = check(np.array([[[0.0, 0.0], [20.0, 6.0]]]))
    assert not d["clear_rock"] and d["clear_start_docker"]


def test_ends_inside_and_the_open_axis() -> None:
    end = line((0, 0), (10, 0), (20, 0), (19.0, 0.95))  # ends beside the slot, |y| > 0.9
    d = check(end)
    assert not d["ends_inside_goal_slot"] and d["goal_within_goal"] and d["paper"]
    assert not d["strict"]
    end = line((0, 0), (10, 0), (20, 0), (17.6, 0.0))  # on the slot's mouth, x = 2.4: closed
    assert check(end)["ends_inside_goal_slot"]


def test_passes_through() -> None:
    d = check(line((0, 0), (10, -2.5), (20, 0)))  # misses the gate
    assert not d["passes_through_gate"] and d["paper"] and not d["strict"]


def test_enters_along_an_axis() -> None:
    # Coming into the goal slot from its side (through the docker's arm would collide,
    # but the goal docker is no obstacle here): not along -x in the goal frame.
    d = check(line((0, 0), (10, 0), (19.0, 3.0), (19.0, 0.0)))
    assert not d["enters_goal_slot"] and d["ends_inside_goal_slot"]
    # From beyond the docker's back (global +x, the goal frame's -x side... its +x bound).
    d = check(line((0, 0), (10, 0), (23.0, 0.0), (20.0, 0.0)))
    assert not d["enters_goal_slot"]
    # Never leaving the slot is not entering it.
    d = check(line((19.0, 0.0), (20.0, 0.0)))
    assert not d["enters_goal_slot"]


def test_traverses_needs_one_unbroken_run_end_to_end() -> None:
    # Through the corridor (global x in [13, 17]) either way.
    assert check(line((10, 0), (20, 0)))["traverses_corridor"]
    assert check(line((20, 0), (10, 0)))["traverses_corridor"]
    # In the corridor, out through its side wall and back in: two runs, neither spanning.
    broken = line((10, 0), (15, 0), (15, 1.5), (15, 0), (20, 0))
    assert not check(broken)["traverses_corridor"]
    # Into the corridor and back out of the same end.
    back = line((10, 0), (16, 0), (10, 0))
    assert not check(back)["traverses_corridor"]
    # Two trajectories of one batch: the first ends in the corridor's one half, the second
    # starts in its other; their runs are not one.
    halves = np.concatenate([line((10, 0), (14, 0)), line((16, 0), (20, 0))])
    d = SCENE.check(halves, *frames(ROWS * 2))
    assert d["traverses_corridor"].tolist() == [False, False]


def test_non_finite_trajectories_fail_every_condition() -> None:
    bad = GOOD.copy()
    bad[0, 5, 1] = np.nan
    assert not any(check(bad).values())


def test_batches_are_scored_alike() -> None:
    trajs = np.concatenate([GOOD, ROCK] * 300)
    d = SCENE.check(trajs, *frames(ROWS * len(trajs)))
    assert d["strict"].tolist() == [True, False] * 300
    rows = np.array(ROWS * len(trajs))
    np.testing.assert_array_equal(SCENE.check_rows(trajs, rows)["paper"], d["paper"])
    assert SCENE.checker("paper")(trajs, rows).tolist() == d["paper"].tolist()


def _one_shape_scene(shape) -> tuple[Scene, TaskSpec, str]:
    """The shape as an obstacle and as a region passed through, in a rotated frame."""
    task, frame = (TASK_2D, "start") if shape.dim == 2 else (TASK_3D, "source")
    scene = Scene(
        task,
        obstacles=(Placed("thing", shape, frame),),
        regions=(Placed("zone", shape, frame),),
        constraints=(PassesThrough("zone"),),
    )
    return scene, task, frame


@pytest.mark.parametrize("shape", EVERY_SHAPE, ids=lambda s: f"{s.kind}{s.dim}d")
def test_every_check_point_is_tested(shape) -> None:
    """The check computes only the check points near a shape: the verdicts of all of them."""
    scene, task, frame = _one_shape_scene(shape)
    rng = np.random.default_rng(3)
    n = 60
    rows = np.column_stack([rng.uniform(-1, 1, (n, 2)), rng.uniform(-PI, PI, n)])
    rows = np.column_stack([rows, np.zeros((n, task.width - 3))])
    A, b = task.frames_from_params(rows)
    k = task.names.index(frame)
    # Short wandering paths around the shape (in its frame), some crossing it.
    local = np.cumsum(rng.normal(scale=0.6, size=(n, 30, shape.dim)), axis=1)
    local += rng.uniform(-2.5, 2.5, (n, 1, shape.dim))
    traj = np.einsum("nij,ntj->nti", A[:, k], local) + b[:, None, k]
    d = scene.check(traj, A, b)
    points = np.einsum("npi,nij->npj", resample_by_index(traj) - b[:, None, k], A[:, k])
    np.testing.assert_array_equal(d["clear_thing"], ~shape.strictly_inside(points).any(axis=1))
    np.testing.assert_array_equal(d["passes_through_zone"], shape.contains(points).any(axis=1))
    assert 0 < d["clear_thing"].sum() < n  # some paths hit it, some do not


def test_points_on_a_shape_bound_are_tested() -> None:
    """A path that only touches a region at its bound, or within the polygon tolerance."""
    box = Scene(
        TASK_2D,
        regions=(Placed("zone", Box((0.0, 0.0), (1.0, 1.0))),),
        constraints=(PassesThrough("zone"),),
    )
    polygon = Scene(
        TASK_2D,
        regions=(Placed("zone", Polygon(((0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)))),),
        constraints=(PassesThrough("zone"),),
    )
    A, b = frames([[0.0] * 6] * 3)
    touch = BOUNDARY_TOL / 2
    trajs = np.array(
        [
            [[1.0, 0.5], [3.0, 0.5]],  # from the upper x face outwards
            [[1.0 + touch, 0.5], [3.0, 0.5]],  # just outside it, within the tolerance
            [[1.0 + 2 * BOUNDARY_TOL, 0.5], [3.0, 0.5]],  # beyond the tolerance
        ]
    )
    assert box.check(trajs, A, b)["passes_through_zone"].tolist() == [True, False, False]
    assert polygon.check(trajs, A, b)["passes_through_zone"].tolist() == [True, True, False]


def test_a_point_no_check_point_uses_does_not_count() -> None:
    def used(i: int) -> bool:
        probe = np.where(np.arange(5000) == i, np.nan, 0.0)[None, :, None]
        return not np.isfinite(resample_by_index(probe)).all()

    assert not used(2) and used(5)  # 1000 check points of 5000: point 2 is skipped
    for i, finite in ((2, True), (5, False)):
        traj = np.stack([np.linspace(0, 10, 5000), np.zeros(5000)], axis=1)[None]
        traj[0, i] = np.nan
        assert SCENE.check(traj, *frames(ROWS))["finite"].tolist() == [finite]


def test_resample_by_index_keeps_the_ends() -> None:
    traj = np.random.default_rng(1).normal(size=(3, 7, 2))
    pts = resample_by_index(traj)
    assert pts.shape == (3, CHECK_POINTS, 2)
    np.testing.assert_array_equal(pts[:, 0], traj[:, 0])
    np.testing.assert_array_equal(pts[:, -1], traj[:, -1])


def test_penetration_per_point() -> None:
    traj = np.array([[[0.0, 0.0], [10.0, 2.5], [10.0, 3.0], [-1.2, 0.0]]])
    depth = SCENE.penetration(traj, *frames(ROWS))
    np.testing.assert_allclose(depth, [[0.0, 0.5, 1.0, 0.4]])


def test_3d_scene() -> None:
    scene = Scene.from_mapping(
        {
            "obstacles": [
                {"name": "table", "kind": "plane", "point": [0, 0, 0], "normal": [0, 0, 1]},
                {
                    "name": "post",
                    "kind": "cylinder",
                    "frame": "goal",
                    "start": [0, 0, 0],
                    "end": [0, 0, 0.3],
                    "radius": 0.05,
                },
            ],
            "regions": [
                {
                    "name": "slot",
                    "kind": "box",
                    "frame": "source",
                    "lower": [-0.1, -0.01, 0],
                    "upper": [0.1, 0.01, 0.02],
                },
            ],
            "constraints": [{"kind": "starts_inside", "region": "slot"}],
        },
        TASK_3D,
    )
    A, b = frames([[0.5, 0.0, PI / 2, 0.5, 0.4, 0.0]] * 3, TASK_3D)
    trajs = np.concatenate(
        [
            line((0.5, 0.05, 0.01), (0.5, 0.3, 0.2), (0.6, 0.4, 0.1)),  # along the slot (y)
            line((0.5, 0.05, 0.01), (0.5, 0.4, 0.2), (0.6, 0.4, 0.1)),  # through the post
            line((0.5, 0.05, 0.01), (0.5, 0.3, -0.01), (0.6, 0.4, 0.1)),  # under the table
        ]
    )
    d = scene.check(trajs, A, b)
    assert d["starts_inside_slot"].all()
    assert d["clear_post"].tolist() == [True, False, True]
    assert d["clear_table"].tolist() == [True, True, False]
    assert d["strict"].tolist() == [True, False, False]


def test_round_trip() -> None:
    again = Scene.from_mapping(SCENE.to_dict(), TASK_2D)
    assert again == SCENE and again.to_dict() == SCENE.to_dict()


def test_placed_shapes_can_be_built_in_code() -> None:
    scene = Scene(TASK_2D, obstacles=(Placed("rock", Disc((1.0, 1.0), 0.5), "goal"),))
    assert scene.to_dict() == {
        "obstacles": [
            {"name": "rock", "frame": "goal", "kind": "disc", "center": [1.0, 1.0], "radius": 0.5}
        ]
    }


def test_check_input_errors() -> None:
    A, b = frames(ROWS)
    with pytest.raises(InputError, match=r"shape \(N, T >= 2, 2\)"):
        SCENE.check(np.zeros((1, 5, 3)), A, b)
    with pytest.raises(InputError, match="1 trajectories but frames for 2"):
        SCENE.check(GOOD, *frames(ROWS * 2))
    with pytest.raises(InputError, match="expected 2 frames"):
        SCENE.check(GOOD, A[:, :1], b[:, :1])
    with pytest.raises(InputError, match="needs 6 values"):
        SCENE.check_rows(GOOD, [[0.0, 0.0, 0.0]])
    with pytest.raises(ConfigError, match="valid criteria: paper, strict"):
        SCENE.checker("lenient")


# ---------------------------------------------------------------- bad declarations
def _with(section: str, entry: dict, base: dict | None = None) -> dict:
    data = {k: list(v) for k, v in (base or SCENE_2D).items()}
    data[section] = [*data.get(section, []), entry]
    return data


OBSTACLE = "scene.obstacles[2] (x)"
REGION = "scene.regions[3] (x)"
CONSTRAINT = "scene.constraints[6]"


@pytest.mark.parametrize(
    ("data", "words"),
    [
        (
            _with("obstacles", {"name": "x", "kind": "blob"}),
            f"{OBSTACLE}: kind: unknown shape 'blob'; shapes of a 2D skill: box, disc, "
            "polygon, segment",
        ),
        (
            _with("obstacles", {"name": "x", "kind": "sphere", "center": [0, 0, 0], "radius": 1}),
            f"{OBSTACLE}: kind: 'sphere' is a 3D shape; shapes of a 2D skill: box, disc",
        ),
        (
            _with("constraints", {"kind": "avoids", "region": "gate"}),
            f"{CONSTRAINT}: kind: unknown constraint 'avoids'; valid kinds: ends_inside, "
            "enters, goal_within, passes_through, start_within, starts_inside, traverses",
        ),
        (
            _with(
                "obstacles",
                {"name": "x", "kind": "disc", "frame": "gripper", "center": [0, 0], "radius": 1},
            ),
            f"{OBSTACLE}: frame 'gripper' is not a frame of this skill; its frames: goal, start",
        ),
        (
            _with("obstacles", {"name": "x", "kind": "polygon", "vertices": [[0, 0], [1, 0]]}),
            f"{OBSTACLE}: vertices: a polygon needs at least 3, got 2",
        ),
        (
            _with(
                "obstacles",
                {"name": "x", "kind": "polygon", "vertices": [[0, 0], [1, 0], [1, 1], [1, 0]]},
            ),
            f"{OBSTACLE}: vertices: vertex 3 repeats vertex 1 [1.0, 0.0]",
        ),
        (
            _with(
                "obstacles", {"name": "x", "kind": "polygon", "vertices": [[0, 0], [1, 1], [2, 2]]}
            ),
            f"{OBSTACLE}: vertices: the polygon has no area",
        ),
        (
            _with(
                "obstacles",
                {"name": "x", "kind": "polygon", "vertices": [[0, 0], [1, 1], [1, 0], [0, 1]]},
            ),
            f"{OBSTACLE}: vertices: the polygon intersects itself (edges 0 and 2)",
        ),
        (
            _with(
                "obstacles",
                {"name": "x", "kind": "polygon", "vertices": [[0, 0], [2, 0], [1, 0], [1, 1]]},
            ),
            f"{OBSTACLE}: vertices: the polygon intersects itself",
        ),
        (
            _with("obstacles", {"name": "x", "kind": "disc", "center": [0, 0], "radius": -1}),
            f"{OBSTACLE}: radius must be positive, got -1",
        ),
        (
            _with("obstacles", {"name": "x", "kind": "disc", "center": [0, 0], "radius": 0}),
            f"{OBSTACLE}: radius must be positive, got 0",
        ),
        (
            _with(
                "obstacles",
                {"name": "x", "kind": "segment", "start": [0, 0], "end": [1, 0], "thickness": 0.0},
            ),
            f"{OBSTACLE}: thickness must be positive, got 0.0",
        ),
        (
            _with(
                "obstacles",
                {"name": "x", "kind": "segment", "start": [0, 0], "end": [1, 0], "thickness": -0.2},
            ),
            f"{OBSTACLE}: thickness must be positive, got -0.2",
        ),
        (
            _with(
                "obstacles",
                {"name": "x", "kind": "segment", "start": [1, 0], "end": [1, 0], "thickness": 1},
            ),
            f"{OBSTACLE}: end: equals start [1.0, 0.0]",
        ),
        (
            _with("obstacles", {"name": "x", "kind": "disc", "center": [0], "radius": 1}),
            f"{OBSTACLE}: center must be 2 numbers (the skill is 2D), got [0]",
        ),
        (
            _with("obstacles", {"name": "x", "kind": "disc", "center": [0, "a"], "radius": 1}),
            f"{OBSTACLE}: center[1] must be a finite number, got 'a'",
        ),
        (
            _with("obstacles", {"name": "x", "kind": "disc", "centre": [0, 0], "radius": 1}),
            f"{OBSTACLE}: disc: unknown key 'centre'; valid keys: center, radius",
        ),
        (
            _with("obstacles", {"name": "x", "kind": "disc", "radius": 1}),
            f"{OBSTACLE}: disc: missing key 'center'",
        ),
        (
            _with("obstacles", {"kind": "disc", "center": [0, 0], "radius": 1}),
            "scene.obstacles[2]: missing key 'name'",
        ),
        (
            _with("obstacles", {"name": "rock", "kind": "disc", "center": [0, 0], "radius": 1}),
            "scene.obstacles[2] (rock): name repeats scene.obstacles[1] (rock)'s",
        ),
        (
            _with("regions", {"name": "x", "kind": "box", "lower": [0, 1], "upper": [1, 1]}),
            f"{REGION}: upper: y 1.0 must be above lower 1.0",
        ),
        (
            _with(
                "regions",
                {"name": "x", "kind": "box", "lower": [0, 0], "upper": [1, 1], "open": ["z"]},
            ),
            f"{REGION}: open: unknown axis 'z'; valid axes: x, y",
        ),
        (
            _with("constraints", {"kind": "ends_inside", "region": "slot"}),
            f"{CONSTRAINT} (ends_inside_slot): region 'slot' does not exist; regions: corridor, "
            "gate, goal_slot",
        ),
        (
            _with("constraints", {"kind": "ends_inside", "region": "rock"}),
            f"{CONSTRAINT} (ends_inside_rock): region 'rock' is an obstacle, not a region",
        ),
        (
            _with("constraints", {"kind": "goal_within", "frame": "tool", "distance": 1}),
            f"{CONSTRAINT} (goal_within_tool): frame 'tool' is not a frame of this skill; "
            "its frames: goal, start",
        ),
        (
            _with("constraints", {"kind": "goal_within", "frame": "goal", "distance": 0}),
            f"{CONSTRAINT}: distance must be positive, got 0",
        ),
        (
            _with("constraints", {"kind": "start_within", "frame": "start", "distance": 3}),
            f"{CONSTRAINT} (start_within_start): name 'start_within_start' is taken",
        ),
        (
            _with("constraints", {"kind": "enters", "region": "gate", "along": "+z"}),
            f"{CONSTRAINT}: along: unknown axis '+z'; valid: +x, +y, -x, -y",
        ),
        (
            _with(
                "constraints",
                {"kind": "traverses", "region": "gate", "axis": "x", "reach": [1, -1]},
            ),
            f"{CONSTRAINT}: reach must be [low, high] with low < high, got [1.0, -1.0]",
        ),
        (
            _with("constraints", {"kind": "traverses", "region": "gate", "axis": "x"}),
            f"{CONSTRAINT}: traverses: missing key 'reach'",
        ),
        ({"obstacles": [], "regions": []}, "scene declares nothing"),
        ({"obstacle": []}, "scene: unknown key 'obstacle'; valid keys: constraints, obstacles"),
        ({"obstacles": {"name": "x"}}, "scene.obstacles must be an array of tables"),
        ([1, 2], "scene must be a table, got list"),
    ],
)
def test_bad_scenes_name_the_field(data: object, words: str) -> None:
    with pytest.raises(ConfigError) as info:
        Scene.from_mapping(data, TASK_2D)
    assert words in str(info.value), str(info.value)


def test_bad_3d_declarations() -> None:
    def obstacle(**entry: object) -> dict:
        return {"obstacles": [{"name": "x", **entry}]}

    cases = [
        (
            obstacle(kind="polygon", vertices=U),
            "'polygon' is a 2D shape; shapes of a 3D skill: box, cylinder, plane, sphere",
        ),
        (obstacle(kind="plane", point=[0, 0, 0], normal=[0, 0, 0]), "normal must not be zero"),
        (obstacle(kind="sphere", center=[0, 0, 0], radius=-0.1), "radius must be positive"),
        (obstacle(kind="cylinder", start=[0, 0, 0], end=[0, 0, 0], radius=1), "end: equals"),
        (obstacle(kind="box", lower=[0, 0], upper=[1, 1]), "lower must be 3 numbers"),
        (
            {
                "regions": [
                    {"name": "floor", "kind": "plane", "point": [0, 0, 0], "normal": [0, 0, 1]}
                ],
                "constraints": [{"kind": "enters", "region": "floor", "along": "+x"}],
            },
            "scene.constraints[0] (enters_floor): region 'floor' has no finite lower x bound "
            "to enter it along +x",
        ),
    ]
    for data, words in cases:
        with pytest.raises(ConfigError) as info:
            Scene.from_mapping(data, TASK_3D)
        assert words in str(info.value), str(info.value)
