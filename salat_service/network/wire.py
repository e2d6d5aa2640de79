"""Wire protocol v1: message schema, array encoding, key expressions and error codes.

Every message is a msgpack map with `"v": 1` (encoding `application/msgpack`). Arrays
travel as `{"dtype": "<f8", "shape": [T, D], "data": <bytes>}` (little-endian, C order);
where a request takes a small vector, a plain list of numbers is accepted too. Errors
travel as `reply_err` payloads `{"v": 1, "code": "...", "message": "...", ...}`, with the
extra fields a code defines (`progress` for `not_trained`, `first_failure` for
`unreachable`). The module speaks no Zenoh: the server and the client do, with these
messages. `docs/wire-protocol.md` is the human-readable version of this file.

Decoding never trusts the sender: every function that reads a message either returns
validated values or raises `WireError` with code `bad_request` naming the field.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum
from typing import Any

import msgpack
import numpy as np

from ..core.limits import MAX_STEPS, NAME_PATTERN
from ..errors import SalatError, choices

__all__ = [
    "BEST_SAMPLES",
    "ENCODING",
    "MAX_CANDIDATES",
    "MAX_COMPUTE_MS",
    "MAX_MESSAGE_BYTES",
    "MAX_SAMPLES",
    "MAX_STEPS",
    "MODES",
    "NAME_PATTERN",
    "PROTOCOL_VERSION",
    "ErrorCode",
    "GenerateReply",
    "GenerateRequest",
    "Keys",
    "RobotTrajectory",
    "WireError",
    "check_name",
    "decode_array",
    "encode_array",
    "pack",
    "unpack",
]

PROTOCOL_VERSION = 1
ENCODING = "application/msgpack"
# Requests are a few task parameters and joint angles; anything this large is an attack or
# a bug, and refusing it before unpacking keeps a 100 MB payload from costing 100 MB twice.
MAX_MESSAGE_BYTES = 1 << 20
# Draws per request: each is a whole generation (and a checker run), so that one request
# cannot occupy a worker for long.
MAX_SAMPLES = 64
# Draws of `best` when a request gives none (one draw would make "best" the first draw):
# the number the docker benchmark's best-of figures use (`salat bench docker --best-of 16`).
BEST_SAMPLES = 16
# Largest array a request may carry (elements), e.g. seed joints or one frame's parameters.
MAX_REQUEST_ARRAY = 1024
MODES = ("mean", "sample", "best", "verified")
# Bounds of a verified request's budget on the wire; a server's own caps are lower
# (`skills.verified.BudgetCaps`) and a request beyond them is refused naming the cap.
MAX_CANDIDATES = 2**31 - 1
MAX_COMPUTE_MS = 3_600_000.0
# Skill and robot names end up inside key expressions (and folder names): no '/', '*', '$'.

_DTYPES = {name: np.dtype(name) for name in ("<f8", "<f4", "<i8", "<i4")}
_ARRAY_KEYS = frozenset({"dtype", "shape", "data"})


class ErrorCode(str, Enum):
    """Error codes of `reply_err` payloads; the client adds `timeout` and `no_server`."""

    BAD_REQUEST = "bad_request"
    UNKNOWN_SKILL = "unknown_skill"
    NOT_TRAINED = "not_trained"
    UNREACHABLE = "unreachable"
    OVERLOADED = "overloaded"
    CONFLICT = "conflict"
    UNAVAILABLE = "unavailable"
    NO_VALID_TRAJECTORY = "no_valid_trajectory"
    INTERNAL = "internal"
    TIMEOUT = "timeout"
    NO_SERVER = "no_server"


class WireError(SalatError):
    """A protocol-level error: what a server answers with `reply_err`, or a client raises.

    Args:
        code: One of `ErrorCode`.
        message: What was wrong, for a human.
        **details: Extra fields of the code (`progress`, `first_failure`, ...).

    Attributes:
        code: The `ErrorCode`.
        message: The message.
        details: The extra fields.
    """

    def __init__(self, code: ErrorCode | str, message: str, **details: Any) -> None:
        self.code = ErrorCode(code)
        self.message = message
        self.details = details
        super().__init__(f"{self.code.value}: {message}")

    def to_payload(self) -> bytes:
        """The `reply_err` payload of this error."""
        return pack({"code": self.code.value, "message": self.message, **self.details})

    @classmethod
    def from_payload(cls, payload: bytes) -> WireError:
        """Read a `reply_err` payload; never raises.

        A payload that is not a v1 error (Zenoh's own timeout reply is a plain string)
        becomes `timeout` when it says so, else `internal` carrying its text.
        """
        try:
            msg = unpack(payload)
            code = ErrorCode(msg.pop("code"))
            message = str(msg.pop("message"))
            return cls(code, message, **{str(k): v for k, v in msg.items()})
        except (WireError, KeyError, ValueError, TypeError):
            text = bytes(payload[:500]).decode("utf-8", errors="replace")
            code = ErrorCode.TIMEOUT if "timeout" in text.lower() else ErrorCode.INTERNAL
            return cls(code, f"non-protocol error reply: {text!r}")


def _bad(message: str) -> WireError:
    return WireError(ErrorCode.BAD_REQUEST, message)


# ---------------------------------------------------------------------------- envelope
def pack(message: Mapping[str, Any]) -> bytes:
    """Encode a message map as msgpack, adding `"v": 1`."""
    return msgpack.packb({"v": PROTOCOL_VERSION, **message}, use_bin_type=True)


def unpack(payload: bytes | bytearray | memoryview, *, max_bytes: int = MAX_MESSAGE_BYTES) -> dict:
    """Decode a v1 message map.

    Args:
        payload: The msgpack bytes.
        max_bytes: Refuse larger payloads before decoding them.

    Returns:
        The map without its `"v"` field, with string keys.

    Raises:
        WireError: `bad_request` for oversized, undecodable, non-map or other-version input.
    """
    if len(payload) > max_bytes:
        raise _bad(f"message of {len(payload)} bytes exceeds the limit of {max_bytes} bytes")
    try:
        msg = msgpack.unpackb(bytes(payload), raw=False, object_pairs_hook=_text_keyed)
    except _KeyTypeError as exc:
        raise _bad(str(exc)) from None
    except Exception as exc:  # msgpack raises many unrelated types on bad bytes
        raise _bad(f"payload is not msgpack ({type(exc).__name__}: {exc})") from None
    if not isinstance(msg, dict):
        raise _bad(f"a message must be a msgpack map, got {type(msg).__name__}")
    version = msg.pop("v", None)
    # `True == 1` and `1.0 == 1` in Python: only the integer 1 names v1.
    if type(version) is not int or version != PROTOCOL_VERSION:
        raise _bad(f"unsupported protocol version {version!r}; this server speaks v1")
    return msg


class _KeyTypeError(ValueError):
    """A map key that is not text (raised inside msgpack's decoder, caught by `unpack`)."""


def _text_keyed(pairs: list[tuple[Any, Any]]) -> dict[str, Any]:
    """Every map of a message, at any depth: text keys only, so that keys compare and sort."""
    for key, _ in pairs:
        if not isinstance(key, str):
            raise _KeyTypeError(f"map keys must be text strings, got {type(key).__name__} {key!r}")
    return dict(pairs)


# ---------------------------------------------------------------------------- arrays
def encode_array(array: Any) -> dict[str, Any]:
    """Encode an array as `{"dtype": "<f8", "shape": [...], "data": bytes}` (float64)."""
    a = np.ascontiguousarray(array, dtype="<f8")
    return {"dtype": "<f8", "shape": list(a.shape), "data": a.tobytes()}


def decode_array(
    obj: Any,
    name: str,
    *,
    ndim: int | None = None,
    max_size: int | None = None,
    finite: bool = True,
) -> np.ndarray:
    """Decode an array field into float64.

    Args:
        obj: An encoded array map, or (for small vectors) a list of numbers.
        name: Field name for error messages.
        ndim: Required number of dimensions, if any.
        max_size: Largest number of elements accepted, if bounded.
        finite: Refuse NaN and infinities.

    Returns:
        The array, float64, a fresh writable copy.

    Raises:
        WireError: `bad_request` naming the field.
    """
    if isinstance(obj, list | tuple):
        if not all(isinstance(x, int | float) and not isinstance(x, bool) for x in obj):
            raise _bad(f"{name}: a list must hold numbers only")
        a = np.array(obj, dtype=float)
    elif isinstance(obj, Mapping):
        if obj.keys() != _ARRAY_KEYS:
            raise _bad(f"{name}: an array map has exactly the keys dtype, shape, data")
        dtype, shape, data = obj["dtype"], obj["shape"], obj["data"]
        if dtype not in _DTYPES:
            raise _bad(f"{name}: dtype {dtype!r} not supported; valid: {choices(_DTYPES)}")
        if not isinstance(shape, list | tuple) or not all(
            isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape
        ):
            raise _bad(f"{name}: shape must be a list of non-negative integers, got {shape!r}")
        if len(shape) > 8:
            raise _bad(f"{name}: at most 8 dimensions, got {len(shape)}")
        if not isinstance(data, bytes):
            raise _bad(f"{name}: data must be msgpack bin, got {type(data).__name__}")
        size = math.prod(shape)
        itemsize = _DTYPES[dtype].itemsize
        if max_size is not None and size > max_size:
            raise _bad(f"{name}: {size} elements exceed the limit of {max_size}")
        if len(data) != size * itemsize:
            raise _bad(
                f"{name}: shape {list(shape)} of {dtype} needs {size * itemsize} bytes, "
                f"got {len(data)}"
            )
        a = np.frombuffer(data, dtype=_DTYPES[dtype]).reshape(shape).astype(float)
    else:
        raise _bad(f"{name}: expected an array map or a list of numbers, got {type(obj).__name__}")
    if max_size is not None and a.size > max_size:
        raise _bad(f"{name}: {a.size} elements exceed the limit of {max_size}")
    if ndim is not None and a.ndim != ndim:
        raise _bad(f"{name}: expected {ndim} dimensions, got shape {list(a.shape)}")
    if finite and not np.isfinite(a).all():
        raise _bad(f"{name}: contains NaN or infinite values")
    return a


# ---------------------------------------------------------------------------- keys
def check_name(name: Any, what: str = "skill") -> str:
    """Validate a skill or robot name: lower-case identifier, safe inside a key expression.

    Raises:
        WireError: `bad_request` when the name is malformed.
    """
    if not isinstance(name, str) or not NAME_PATTERN.match(name):
        raise _bad(
            f"{what} name {name!r} must be 1-64 characters of a-z, 0-9 and _, "
            "starting with a letter"
        )
    return name


@dataclass(frozen=True)
class Keys:
    """The key expressions of one deployment, under a namespace (default `salat`).

    Attributes:
        namespace: First chunk(s) of every key, e.g. `salat` or `cell3/salat`.
    """

    namespace: str = "salat"

    def __post_init__(self) -> None:
        chunks = self.namespace.split("/")
        if not all(re.match(r"^[A-Za-z0-9_.-]+$", c) for c in chunks):
            raise SalatError(
                f"namespace {self.namespace!r} must be '/'-separated chunks of letters, "
                "digits, '_', '-' or '.'"
            )

    @property
    def skills(self) -> str:
        """List of skills."""
        return f"{self.namespace}/skills"

    def info(self, skill: str = "*") -> str:
        """A skill's description and state (`*`: the queryable of all skills)."""
        return f"{self.namespace}/skills/{skill}/info"

    def generate(self, skill: str = "*") -> str:
        """Generation queries of a skill."""
        return f"{self.namespace}/skills/{skill}/generate"

    def train(self, skill: str = "*") -> str:
        """Retraining requests of a skill."""
        return f"{self.namespace}/skills/{skill}/train"

    def define(self, skill: str = "*") -> str:
        """Run-time skill definitions."""
        return f"{self.namespace}/skills/{skill}/define"

    def rollback(self, skill: str = "*") -> str:
        """Requests to make a stored version of a skill current."""
        return f"{self.namespace}/skills/{skill}/rollback"

    def demos(self, skill: str = "*") -> str:
        """Listing and deleting a skill's stored demonstrations (operations)."""
        return f"{self.namespace}/skills/{skill}/demos"

    def events(self, skill: str = "*") -> str:
        """A skill's events (training progress, new versions)."""
        return f"{self.namespace}/events/{skill}"

    def models(self, skill: str = "*") -> str:
        """Announcements of a skill's current model version (replication)."""
        return f"{self.namespace}/models/{skill}"

    def model(self, skill: str = "*", version: int | str = "*") -> str:
        """A model version's file (`<version>` a number), or `current` (replication)."""
        return f"{self.namespace}/models/{skill}/{version}"

    def teleop(self, skill: str = "*", session: str = "*") -> str:
        """A teleoperation sample stream."""
        return f"{self.namespace}/teleop/{skill}/{session}"

    def teleop_control(self, skill: str = "*", session: str = "*") -> str:
        """A teleoperation session's control queries (begin, end, abort)."""
        return f"{self.namespace}/teleop/{skill}/{session}/control"

    def server(self, server_id: str = "*") -> str:
        """A server's liveliness token."""
        return f"{self.namespace}/servers/{server_id}"

    def on_server(self, server_id: str, key: str) -> str:
        """`key` (under `<namespace>/skills` or `/teleop`) as one server answers it alone.

        `salat/skills/docker/generate` on server `a` is `salat/servers/a/skills/docker/generate`:
        every server declares its queryables of `<namespace>/skills...` and its teleop
        control queryable under its own prefix too, so that a client can address one
        replica (`SkillClient` spreads its queries so; a `Station` sends the rest of a
        session to the replica that answered its `begin`).

        Raises:
            SalatError: `key` is under neither.
        """
        prefix = f"{self.namespace}/"
        teleop = f"{self.namespace}/teleop/"
        if not (key == self.skills or key.startswith((f"{self.skills}/", teleop))):
            raise SalatError(f"key {key!r} is not under {self.skills} or {teleop}")
        return f"{self.server(server_id)}/{key[len(prefix) :]}"

    def off_server(self, key: str) -> str:
        """The key a per-server key (`on_server`) stands for; any other key as it is."""
        prefix = f"{self.namespace}/servers/"
        if not key.startswith(prefix):
            return key
        _, _, rest = key[len(prefix) :].partition("/")
        return f"{self.namespace}/{rest}"

    def skill_of(self, key: str) -> str:
        """The skill chunk of a key `<namespace>/skills/<skill>/<verb>`.

        Raises:
            WireError: `bad_request` when the key is not of that form or the name is bad.
        """
        prefix = f"{self.namespace}/skills/"
        rest = str(key)[len(prefix) :].split("/") if str(key).startswith(prefix) else []
        if len(rest) != 2:
            raise _bad(f"key {key!r} is not {prefix}<skill>/<verb>")
        return check_name(rest[0])


# ---------------------------------------------------------------------------- generate
def _int_field(msg: Mapping[str, Any], name: str, default: int | None, lo: int, hi: int) -> Any:
    value = msg.get(name, default)
    if value is None:
        return None
    if not isinstance(value, int) or isinstance(value, bool) or not lo <= value <= hi:
        raise _bad(f"{name} must be an integer in [{lo}, {hi}], got {value!r}")
    return value


@dataclass(frozen=True)
class GenerateRequest:
    """A generation query.

    Attributes:
        params: Frame name → that frame's task parameters `(width,)` in the skill's layout
            [skill unit, rad]; checked against the skill by the library.
        robot: Robot model to solve IK for, or `None` for the Cartesian answer only.
        seed_joints: `(n_joints,)` IK start configuration [rad] (default: the robot's
            reference posture).
        mode: `mean` (the model's mean), `sample` (`samples` latent draws), `best`
            (draw `samples`, answer the first that passes the skill's checker), or
            `verified` (search candidates until one passes every check: the skill-space
            check and, with a robot, IK, limits and collisions); `None` (or absent from
            the message): the skill's default, `verified` for a skill with a check or
            scene and `mean` otherwise.
        samples: Number of draws for `sample` and `best`; `None` (or absent from the
            message) means the mode's default: 1, or `BEST_SAMPLES` for `best`.
        seed: Seed of the draws.
        n_steps: Points per trajectory T (default the skill's).
        duration: Time the trajectory takes [s] (default the skill's), for joint time
            stamps and velocity limits.
        max_candidates: `verified` only: candidates examined at most (the mean counts as
            one); `None`: the server's default. Beyond the server's cap: `bad_request`.
        max_compute_ms: `verified` only: compute time at most [ms]; `None`: the server's
            default. Beyond the server's cap: `bad_request`.
    """

    params: Mapping[str, np.ndarray]
    robot: str | None = None
    seed_joints: np.ndarray | None = None
    mode: str | None = None
    samples: int | None = None
    seed: int = 0
    n_steps: int | None = None
    duration: float | None = None
    max_candidates: int | None = None
    max_compute_ms: float | None = None

    _FIELDS = (
        "params",
        "robot",
        "seed_joints",
        "mode",
        "samples",
        "seed",
        "n_steps",
        "duration",
        "max_candidates",
        "max_compute_ms",
    )

    def __post_init__(self) -> None:
        if self.samples is None:  # resolved here, so that every client gets the same default
            object.__setattr__(self, "samples", BEST_SAMPLES if self.mode == "best" else 1)

    def to_message(self) -> dict[str, Any]:
        """The request as a message map (without `"v"`)."""
        msg: dict[str, Any] = {
            "params": {
                k: encode_array(np.asarray(v, float).reshape(-1)) for k, v in self.params.items()
            },
            "samples": self.samples,
            "seed": self.seed,
        }
        if self.mode is not None:
            msg["mode"] = self.mode
        if self.robot is not None:
            msg["robot"] = self.robot
        if self.seed_joints is not None:
            msg["seed_joints"] = encode_array(self.seed_joints)
        if self.n_steps is not None:
            msg["n_steps"] = self.n_steps
        if self.duration is not None:
            msg["duration"] = self.duration
        if self.max_candidates is not None:
            msg["max_candidates"] = self.max_candidates
        if self.max_compute_ms is not None:
            msg["max_compute_ms"] = self.max_compute_ms
        return msg

    @classmethod
    def from_message(cls, msg: Mapping[str, Any]) -> GenerateRequest:
        """Validate a decoded message into a request.

        Raises:
            WireError: `bad_request` naming the first bad field.
        """
        unknown = sorted(set(msg) - set(cls._FIELDS))
        if unknown:
            raise _bad(f"unknown request fields {unknown}; valid: {choices(cls._FIELDS)}")
        params = msg.get("params")
        if not isinstance(params, Mapping) or not params:
            raise _bad("params must be a non-empty map from frame name to task parameters")
        decoded = {}
        for name, value in params.items():
            if not isinstance(name, str) or not name:
                raise _bad(f"params: frame names must be non-empty strings, got {name!r}")
            decoded[name] = decode_array(
                value, f"params.{name}", ndim=1, max_size=MAX_REQUEST_ARRAY
            )
        robot = msg.get("robot")
        if robot is not None:
            robot = check_name(robot, "robot")
        seed = msg.get("seed_joints")
        seed = None if seed is None else decode_array(seed, "seed_joints", ndim=1, max_size=64)
        mode = msg.get("mode")
        if mode is not None and mode not in MODES:
            raise _bad(f"mode {mode!r} unknown; valid modes: {choices(MODES)}")
        samples = _int_field(msg, "samples", None, 1, MAX_SAMPLES)
        if mode in ("mean", "verified") and samples not in (None, 1):
            raise _bad(f"mode {mode!r} gives one trajectory; samples must be 1, got {samples}")
        max_candidates = _int_field(msg, "max_candidates", None, 1, MAX_CANDIDATES)
        max_compute_ms = msg.get("max_compute_ms")
        if max_compute_ms is not None and (
            not isinstance(max_compute_ms, int | float)
            or isinstance(max_compute_ms, bool)
            or not 0 < max_compute_ms <= MAX_COMPUTE_MS
        ):
            raise _bad(
                f"max_compute_ms must be a number of milliseconds in (0, {MAX_COMPUTE_MS:g}], "
                f"got {max_compute_ms!r}"
            )
        budgeted = max_candidates is not None or max_compute_ms is not None
        if budgeted and mode not in (None, "verified"):
            raise _bad(f"max_candidates and max_compute_ms are for mode 'verified', not {mode!r}")
        duration = msg.get("duration")
        if duration is not None and (
            not isinstance(duration, int | float)
            or isinstance(duration, bool)
            or not 1e-3 <= duration <= 3600
        ):
            raise _bad(f"duration must be a number of seconds in [0.001, 3600], got {duration!r}")
        return cls(
            params=decoded,
            robot=robot,
            seed_joints=seed,
            mode=mode,
            samples=samples,
            seed=_int_field(msg, "seed", 0, 0, 2**32 - 1),
            n_steps=_int_field(msg, "n_steps", None, 2, MAX_STEPS),
            duration=None if duration is None else float(duration),
            max_candidates=max_candidates,
            max_compute_ms=None if max_compute_ms is None else float(max_compute_ms),
        )


def _opt_flag(msg: Mapping[str, Any], name: str) -> bool | None:
    value = msg.get(name)
    return None if value is None else bool(value)


def _opt(msg: Mapping[str, Any], name: str) -> np.ndarray | None:
    value = msg.get(name)
    return None if value is None else decode_array(value, name, finite=False)


@dataclass(frozen=True)
class RobotTrajectory:
    """The joint-space part of a reply.

    Attributes:
        robot: Robot model name.
        joint_names: The actuated joints, in the order of `q`'s columns.
        q: `(T, n_joints)` joint positions [rad or m].
        times: `(T,)` time stamps [s] from the start.
        positions: `(T, 3)` tool positions in the robot's base frame [m].
        orientations: `(T, 4)` tool orientations in the base frame, quaternions `qx, qy, qz, qw`.
        position_error: `(T,)` IK position error per waypoint [m].
        orientation_error: `(T,)` IK orientation error per waypoint [rad]; NaN for
            position-only skills.
        ik_ok: Whether every waypoint is within tolerance and the limits hold.
    """

    robot: str
    joint_names: tuple[str, ...]
    q: np.ndarray
    times: np.ndarray
    positions: np.ndarray
    orientations: np.ndarray
    position_error: np.ndarray
    orientation_error: np.ndarray
    ik_ok: bool

    _ARRAYS = ("q", "times", "positions", "orientations", "position_error", "orientation_error")

    def to_message(self) -> dict[str, Any]:
        """As a message map."""
        msg: dict[str, Any] = {"robot": self.robot, "joint_names": list(self.joint_names)}
        msg.update({k: encode_array(getattr(self, k)) for k in self._ARRAYS})
        msg["ik_ok"] = bool(self.ik_ok)
        return msg

    @classmethod
    def from_message(cls, msg: Mapping[str, Any]) -> RobotTrajectory:
        """From a message map."""
        return cls(
            robot=str(msg["robot"]),
            joint_names=tuple(msg["joint_names"]),
            ik_ok=bool(msg["ik_ok"]),
            **{k: decode_array(msg[k], k, finite=False) for k in cls._ARRAYS},
        )


@dataclass(frozen=True)
class GenerateReply:
    """The answer to a `GenerateRequest`.

    Attributes:
        skill: Skill name.
        version: Model version that answered.
        kind: Model kind of that version.
        units: The skill's length unit.
        frames: Frame names, the order of `attention`'s last axis.
        trajectory: `(T, D)` the answer [skill unit]: the mean (`mean`), the chosen draw
            (`best`), the first draw (`sample`), or the verified candidate (`verified`).
        times: `(T,)` time stamps [s].
        attention: `(T, K)` frame weights, for models that have them.
        samples: `(S, T, D)` every draw, for `sample` and `best`.
        checks: Per draw, whether it passes the skill's checker (`best`, and `sample` when
            the skill has a checker); `None` without a checker.
        chosen: Index of `trajectory` among `samples`, if drawn.
        robot: The joint trajectory, when a robot was named.
        compute_ms: Server time from dequeue to reply [ms].
        verified: Whether `trajectory` passed every check of `verification` (`verified`,
            always True, and `best`); `None` for `mean` and `sample`, which check nothing.
        candidates: `verified`: candidates examined to find it (the mean counts as one).
        repaired: `verified`: whether the answer is a repaired near miss.
        verification: What was checked and found (`verified` and `best`): `skill`
            (`check`, `criterion`, `passed`, and `failed` conditions) and, with a robot,
            `robot` (`robot`, `checks`, `obstacles`, `passed`, and for a failure `reason`,
            `message`, `waypoint`, `pair`, `penetration`).
    """

    skill: str
    version: int
    kind: str
    units: str
    frames: tuple[str, ...]
    trajectory: np.ndarray
    times: np.ndarray
    attention: np.ndarray | None = None
    samples: np.ndarray | None = None
    checks: tuple[bool, ...] | None = None
    chosen: int | None = None
    robot: RobotTrajectory | None = None
    compute_ms: float = 0.0
    verified: bool | None = None
    candidates: int | None = None
    repaired: bool | None = None
    verification: Mapping[str, Any] | None = None

    def to_message(self) -> dict[str, Any]:
        """As a message map."""
        msg: dict[str, Any] = {
            "skill": self.skill,
            "version": self.version,
            "kind": self.kind,
            "units": self.units,
            "frames": list(self.frames),
            "trajectory": encode_array(self.trajectory),
            "times": encode_array(self.times),
            "compute_ms": float(self.compute_ms),
        }
        if self.attention is not None:
            msg["attention"] = encode_array(self.attention)
        if self.samples is not None:
            msg["samples"] = encode_array(self.samples)
        if self.checks is not None:
            msg["checks"] = [bool(c) for c in self.checks]
        if self.chosen is not None:
            msg["chosen"] = int(self.chosen)
        if self.robot is not None:
            msg["robot"] = self.robot.to_message()
        if self.verified is not None:
            msg["verified"] = bool(self.verified)
        if self.candidates is not None:
            msg["candidates"] = int(self.candidates)
        if self.repaired is not None:
            msg["repaired"] = bool(self.repaired)
        if self.verification is not None:
            msg["verification"] = dict(self.verification)
        return msg

    @classmethod
    def from_message(cls, msg: Mapping[str, Any]) -> GenerateReply:
        """From a message map.

        Raises:
            WireError: `internal` when the server's answer does not follow the schema.
        """
        try:
            robot = msg.get("robot")
            checks = msg.get("checks")
            return cls(
                skill=str(msg["skill"]),
                version=int(msg["version"]),
                kind=str(msg["kind"]),
                units=str(msg["units"]),
                frames=tuple(msg["frames"]),
                trajectory=decode_array(msg["trajectory"], "trajectory", finite=False),
                times=decode_array(msg["times"], "times"),
                attention=_opt(msg, "attention"),
                samples=_opt(msg, "samples"),
                checks=None if checks is None else tuple(bool(c) for c in checks),
                chosen=msg.get("chosen"),
                robot=None if robot is None else RobotTrajectory.from_message(robot),
                compute_ms=float(msg.get("compute_ms", 0.0)),
                verified=_opt_flag(msg, "verified"),
                candidates=None if msg.get("candidates") is None else int(msg["candidates"]),
                repaired=_opt_flag(msg, "repaired"),
                verification=msg.get("verification"),
            )
        except (KeyError, TypeError, ValueError, WireError) as exc:
            raise WireError(ErrorCode.INTERNAL, f"malformed generate reply: {exc}") from None
