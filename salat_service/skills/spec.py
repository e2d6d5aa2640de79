"""Skill specifications: what a skill is, loaded from `skills/<name>/skill.toml`.

A spec names the skill's frames and their task-parameter layouts, its dimension and
length T, the model kind and settings, where its training demonstrations come from, an
optional scene (obstacles, regions and path constraints, `salat_service.core.scene`), an
optional success checker, and how skill space is placed into a robot's base frame:

    name = "docker"
    description = "Leave the start docker through its slot, enter the goal docker."
    dim = 2
    n_steps = 30
    units = "tablet units (about cm)"
    duration = 3.0                      # [s] of one execution

    [[frames]]                          # one table per frame, in model order
    name = "start"
    layout = "pose2d"

    [model]
    kind = "salat"
    [model.settings]                    # fields of the kind's config dataclass
    seed = 0

    [training]
    source = "salat-paper:docker"       # or "synthetic:<demonstrator>", or "teleop"
    n_demos = 20
    synthetic_queries = 20              # demonstrations of the synthetic fallback
    retrain_every = 8                   # optional: retrain after 8 new accepted demos
    min_demos = 8                       # "teleop" skills: first training after 8 demos
    holdout_every = 5                   # demos with a store id divisible by 5 are held out
    priority = "low"                    # training child: "idle", "low" or "normal"

    [check]                             # optional
    kind = "scene"                      # the declared [scene]'s check, or <checker>:<experiment>
    criterion = "strict"                # "paper" or "strict"

    [[scene.obstacles]]                 # optional: see salat_service.core.scene
    name = "start_docker"
    kind = "polygon"
    frame = "start"
    vertices = [[-1.6, 1.5], [-1.6, -1.5], [2.4, -1.5], [2.4, 1.5]]

    [placement]                         # optional: `salat_service.kinematics.Placement`
    origin = [0.45, -0.15, 0.0]         # [m] skill origin in the robot's base frame
    rpy = [0.0, 0.0, 0.0]               # [rad]
    scale = 0.01                        # [m / skill unit]
    tool = "down"                       # "down" (tool ⟂ table) or "position"

A skill with a `[scene]` and no `[check]` is checked by its scene (`kind = "scene"`,
criterion `strict`). The same content arrives as a map when a skill is defined at run
time (`SkillSpec.from_dict`), and `to_dict` gives it back.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

from ..core.frames import FrameSpec, TaskSpec
from ..core.limits import MAX_STEPS, NAME_PATTERN
from ..core.scene import CRITERIA, Scene
from ..errors import ConfigError, choices
from ..kinematics import Placement

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover (Python 3.10)
    import tomli as tomllib

__all__ = [
    "SCENE_CHECK",
    "SKILL_FILE",
    "TRAINING_PRIORITIES",
    "TRAINING_SOURCES",
    "CheckSpec",
    "ModelSpec",
    "SkillSpec",
    "TrainingSpec",
    "check_priority",
    "default_skills_dir",
    "load_skill",
    "load_skills",
]

SKILL_FILE = "skill.toml"
TRAINING_SOURCES = ("salat-paper", "synthetic", "teleop")
# CPU priority of the spawned training child (`skills.training` says what each one sets).
TRAINING_PRIORITIES = ("idle", "low", "normal")
SCENE_CHECK = "scene"  # the check kind of a declared scene


def check_priority(priority: Any, what: str = "training.priority") -> str:
    """`priority` if it is one of `TRAINING_PRIORITIES`.

    Raises:
        ConfigError: It is not; the message names `what` and the valid ones.
    """
    if not isinstance(priority, str) or priority not in TRAINING_PRIORITIES:
        raise ConfigError(f"{what} {priority!r} is not one of {choices(TRAINING_PRIORITIES)}")
    return priority


def _check_name(name: Any, what: str) -> str:
    if not isinstance(name, str) or not NAME_PATTERN.match(name):
        raise ConfigError(
            f"{what} {name!r} must be 1-64 characters of a-z, 0-9 and _, starting with a letter"
        )
    return name


@dataclass(frozen=True)
class ModelSpec:
    """The model kind of a skill and its settings.

    Attributes:
        kind: A key of `salat_service.models.MODEL_KINDS`.
        settings: Fields of that kind's config dataclass; checked by `config()`.
    """

    kind: str
    settings: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        from ..models import MODEL_KINDS

        if self.kind not in MODEL_KINDS:
            raise ConfigError(
                f"unknown model kind {self.kind!r}; valid kinds: {choices(MODEL_KINDS)}"
            )

    def config(self) -> Any:
        """The kind's config dataclass with these settings (validated by it).

        Raises:
            ConfigError: A setting the kind does not have (the message lists those it
                has), or a value its config refuses.
        """
        from ..models import model_class

        try:
            cls = model_class(self.kind).config_class
        except ImportError as exc:
            raise ConfigError(f"model kind {self.kind!r} is not available here ({exc})") from exc
        valid = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(self.settings) - valid)
        if unknown:
            raise ConfigError(
                f"model.settings: {self.kind} has no setting {unknown[0]!r}; "
                f"valid settings: {choices(valid)}"
            )
        return cls(**self.settings)


@dataclass(frozen=True)
class TrainingSpec:
    """Where a skill's demonstrations come from, and when it is retrained.

    Attributes:
        source: `"salat-paper:<experiment>"` (the paper's human data when present, else
            the synthetic demonstrator of that experiment), `"synthetic:<demonstrator>"`,
            or `"teleop"` (no source: only demonstrations recorded live, e.g. a skill
            defined at run time).
        n_demos: Demonstrations to train on; `None` means all the source has (paper) or
            `synthetic_queries` (synthetic).
        synthetic_queries: Demonstrations the synthetic demonstrator makes.
        seed: Seed of the synthetic demonstrator and of training.
        retrain_every: Retrain after this many new accepted demonstrations in the demo
            store (counted since the newest version was trained); `None`: only on request.
        min_demos: A skill without a version is first trained once the store holds this
            many accepted demonstrations of it (for `teleop` skills).
        holdout_every: Stored demonstrations whose store id is a multiple of this are
            held out of training and used to compare a retrained candidate with the
            current version (5: about 20 %); 0 holds nothing out.
        priority: CPU priority of the spawned training process, one of
            `TRAINING_PRIORITIES`: `"idle"` (only CPU time nothing else wants: never
            slows queries, but never progresses on a saturated host), `"low"` (nice +5:
            a share of a busy host) or `"normal"` (the server's own priority);
            `salat serve --train-priority` overrides it for every skill.
    """

    source: str
    n_demos: int | None = None
    synthetic_queries: int = 20
    seed: int = 0
    retrain_every: int | None = None
    min_demos: int = 8
    holdout_every: int = 5
    priority: str = "low"

    def __post_init__(self) -> None:
        origin, _, name = self.source.partition(":")
        if origin not in TRAINING_SOURCES or (not name) != (origin == "teleop"):
            raise ConfigError(
                f"training.source {self.source!r} must be '<origin>:<name>' with origin one "
                f"of {choices(TRAINING_SOURCES)} (just 'teleop' for live demonstrations only)"
            )
        for key, low in (
            ("n_demos", 1),
            ("synthetic_queries", 1),
            ("seed", 0),
            ("retrain_every", 1),
            ("min_demos", 1),
            ("holdout_every", 0),
        ):
            value = getattr(self, key)
            if value is None and key in ("n_demos", "retrain_every"):
                continue
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise ConfigError(f"training.{key} must be an integer >= {low}, got {value!r}")
        if self.holdout_every == 1:
            raise ConfigError("training.holdout_every 1 would hold out every demonstration")
        check_priority(self.priority)

    @property
    def origin(self) -> str:
        """`salat-paper`, `synthetic` or `teleop`."""
        return self.source.partition(":")[0]

    @property
    def dataset(self) -> str:
        """The experiment or demonstrator name after the colon."""
        return self.source.partition(":")[2]


@dataclass(frozen=True)
class CheckSpec:
    """A skill's success checker.

    Attributes:
        kind: `"scene"` (the check built from the skill's declared scene) or
            `"<checker>:<experiment>"`, e.g. `"profile:profile_transfer"`.
        criterion: The checker's criterion, e.g. `"paper"` or `"strict"`.
        scene: For kind `"scene"`, the skill's scene (given by `SkillSpec`, not a key of
            the `[check]` table).
    """

    kind: str
    criterion: str = "strict"
    scene: Scene | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.kind == SCENE_CHECK:
            if self.scene is None:
                raise ConfigError(
                    f"check.kind {SCENE_CHECK!r} needs a [scene] table to build the check from"
                )
            if self.criterion not in CRITERIA:
                raise ConfigError(
                    f"check.criterion {self.criterion!r} unknown; valid: {choices(CRITERIA)}"
                )
            return
        checker, _, experiment = self.kind.partition(":")
        if not checker or not experiment:
            raise ConfigError(
                f"check.kind {self.kind!r} must be {SCENE_CHECK!r} or '<checker>:<experiment>'"
            )


@dataclass(frozen=True)
class SkillSpec:
    """One skill.

    Attributes:
        name: Skill name (lower-case identifier; used in key expressions).
        description: One or two sentences for humans.
        frames: The frames, in the order the model sees them.
        dim: Trajectory dimension D (2 or 3).
        n_steps: Points per trajectory T.
        units: Length unit of skill space.
        duration: Time one execution takes [s].
        model: Model kind and settings.
        training: Where first demonstrations come from.
        check: Success checker, if the skill has one; a skill with a scene and no
            `[check]` gets its scene's (`"scene"`, `strict`).
        placement: Placement into a robot's base frame (`salat_service.kinematics`), if
            the skill can drive a robot.
        scene: Obstacles, regions and path constraints in skill space, if declared.
        source: Where the spec was read from (file path or `"<define>"`).
    """

    name: str
    description: str
    frames: tuple[FrameSpec, ...]
    dim: int
    n_steps: int
    units: str
    model: ModelSpec
    training: TrainingSpec
    duration: float = 5.0
    check: CheckSpec | None = None
    placement: Placement | None = None
    scene: Scene | None = None
    source: str = ""

    def __post_init__(self) -> None:
        _check_name(self.name, "skill name")
        if not isinstance(self.n_steps, int) or not 2 <= self.n_steps <= MAX_STEPS:
            raise ConfigError(
                f"n_steps must be an integer in [2, {MAX_STEPS}], got {self.n_steps!r}"
            )
        if not isinstance(self.duration, int | float) or not 0 < self.duration <= 3600:
            raise ConfigError(f"duration must be in (0, 3600] seconds, got {self.duration!r}")
        task = self.task  # validates frames against dim
        if self.scene is not None and self.scene.task != task:
            raise ConfigError(
                f"scene: declared for the frames {list(self.scene.task.names)} in "
                f"{self.scene.task.dim}D, the skill has {list(task.names)} in {task.dim}D"
            )
        if self.check is None and self.scene is not None:
            object.__setattr__(self, "check", CheckSpec(SCENE_CHECK, scene=self.scene))
        if self.check is not None and self.check.kind == SCENE_CHECK:
            if self.check.scene != self.scene:
                raise ConfigError("check: kind 'scene' checks a scene other than the skill's")

    @cached_property  # built once: every query turns its parameters into frames with it
    def task(self) -> TaskSpec:
        """The frames and dimension, which turn task parameters into frames."""
        return TaskSpec(tuple(self.frames), self.dim)

    @cached_property
    def frame_names(self) -> tuple[str, ...]:
        """Frame names in model order."""
        return self.task.names

    def trained_as(self, kind: str, settings: Mapping[str, Any] | None = None) -> SkillSpec:
        """This skill with a model of `kind`: its own settings where that is its kind.

        Args:
            kind: A model kind.
            settings: Settings laid over those (e.g. a run's seed).
        """
        own = dict(self.model.settings) if kind == self.model.kind else {}
        return dataclasses.replace(self, model=ModelSpec(kind, {**own, **(settings or {})}))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "<define>") -> SkillSpec:
        """Build and validate a spec from the content of a `skill.toml`.

        Raises:
            ConfigError: The first problem, prefixed with `source`.
        """
        try:
            return cls._from_dict(data, source)
        except ConfigError as exc:
            raise ConfigError(f"{source}: {exc}") from None

    @classmethod
    def _from_dict(cls, data: Mapping[str, Any], source: str) -> SkillSpec:
        if not isinstance(data, Mapping):
            raise ConfigError(f"a skill spec is a table, got {type(data).__name__}")
        top = {f.name for f in dataclasses.fields(cls)} - {"source"}
        unknown = sorted(set(data) - top)
        if unknown:
            raise ConfigError(f"unknown key {unknown[0]!r}; valid keys: {choices(top)}")
        for key in ("name", "dim", "n_steps", "frames", "model", "training"):
            if key not in data:
                raise ConfigError(f"missing required key {key!r}")
        frames = data["frames"]
        if not isinstance(frames, list) or not all(isinstance(f, Mapping) for f in frames):
            raise ConfigError("frames must be an array of tables ([[frames]] name, layout)")
        frame_specs = tuple(_table(FrameSpec, f, "frames[]") for f in frames)
        scene = None
        if "scene" in data:
            scene = Scene.from_mapping(data["scene"], TaskSpec(frame_specs, data["dim"]))
        return cls(
            name=data["name"],
            description=str(data.get("description", "")),
            frames=frame_specs,
            dim=data["dim"],
            n_steps=data["n_steps"],
            units=str(data.get("units", "")),
            duration=data.get("duration", 5.0),
            model=_table(ModelSpec, data["model"], "model"),
            training=_table(TrainingSpec, data["training"], "training"),
            check=None if "check" not in data else _check(data["check"], scene),
            placement=None if "placement" not in data else _placement(data["placement"]),
            scene=scene,
            source=source,
        )

    def to_dict(self) -> dict[str, Any]:
        """The spec as the content of a `skill.toml` (plain lists, numbers and strings)."""
        # The scene (also inside a scene check) is written by its own `to_dict`.
        out = dataclasses.asdict(dataclasses.replace(self, check=None, scene=None))
        out.pop("source")
        out["frames"] = [dict(f) for f in out["frames"]]
        out["model"]["settings"] = dict(self.model.settings)
        if self.check is not None:
            out["check"] = {"kind": self.check.kind, "criterion": self.check.criterion}
        if self.placement is not None:
            out["placement"] = {
                k: list(v) if isinstance(v, tuple) else v for k, v in out["placement"].items()
            }
        if self.scene is not None:
            out["scene"] = self.scene.to_dict()
        return {k: v for k, v in out.items() if v is not None}


def _check(data: Any, scene: Scene | None) -> CheckSpec:
    """The `[check]` table; kind `"scene"` checks by the skill's declared scene."""
    by_scene = isinstance(data, Mapping) and data.get("kind") == SCENE_CHECK
    return _table(CheckSpec, data, "check", scene=scene if by_scene else None)


def _placement(data: Any) -> Placement:
    try:
        return Placement.from_mapping(data)
    except ConfigError as exc:
        raise ConfigError(f"placement: {exc}") from None


def _table(cls: type, data: Any, where: str, **given: Any) -> Any:
    """Build a spec dataclass from a TOML table, naming unknown and missing keys.

    Args:
        cls: The dataclass.
        data: The table.
        where: Its name in messages.
        **given: Fields the caller fills in (not keys of the table).
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where} must be a table, got {type(data).__name__}")
    valid = {f.name for f in dataclasses.fields(cls)} - set(given)
    unknown = sorted(set(data) - valid)
    if unknown:
        raise ConfigError(f"{where}: unknown key {unknown[0]!r}; valid keys: {choices(valid)}")
    try:
        return cls(**data, **given)
    except TypeError as exc:  # a required key is missing
        raise ConfigError(f"{where}: {exc}") from None
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def load_skill(path: str | Path) -> SkillSpec:
    """Read and validate one `skill.toml` (or the folder holding it).

    Raises:
        ConfigError: Unreadable file, bad TOML (with line), or an invalid spec; the
            message names the file. A spec whose name differs from its folder is refused.
    """
    path = Path(path)
    if path.is_dir():
        path = path / SKILL_FILE
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such skill file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    spec = SkillSpec.from_dict(data, source=str(path))
    if path.name == SKILL_FILE and spec.name != path.parent.name:
        raise ConfigError(
            f"{path}: name {spec.name!r} differs from its folder {path.parent.name!r}"
        )
    return spec


def load_skills(directory: str | Path | None = None) -> dict[str, SkillSpec]:
    """Read every `<directory>/<name>/skill.toml`.

    Args:
        directory: The skills folder; default `default_skills_dir()`.

    Returns:
        Skill name → spec, sorted by name.
    """
    directory = Path(directory) if directory is not None else default_skills_dir()
    if not directory.is_dir():
        raise ConfigError(f"{directory}: no such skills folder")
    specs = [load_skill(p) for p in sorted(directory.glob(f"*/{SKILL_FILE}"))]
    return {s.name: s for s in specs}


def default_skills_dir() -> Path:
    """The `skills/` folder shipped beside the package."""
    return Path(__file__).resolve().parents[2] / "skills"
