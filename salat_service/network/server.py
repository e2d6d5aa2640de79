"""The skill server: a `SkillService` behind Zenoh queryables.

Queryables (under the namespace, default `salat`):

- `salat/skills`: the list of skills with state and version;
- `salat/skills/*/info`: one skill's description, frames, state and versions;
- `salat/skills/*/generate`: a `GenerateRequest` in, a `GenerateReply` out;
- any extra queryables given as `handlers` (`serve` gives the operations ones: define,
  train, rollback, demos; see `operations.py`).

It publishes the library's events (training progress, new current versions) on
`salat/events/<skill>`, each naming the server (`server`: its id).

Zenoh runs the callbacks of one entity one at a time on one thread, so the callbacks
mostly enqueue the query and return; a bounded pool of worker threads decodes, answers
and drops it. One case is answered on the callback thread itself, saving the hand-off
to a worker and the worker's reply: a generate request of a small payload, when no query
is waiting or being answered, that is a plain mean (mode `mean`, asked or the skill's
default, no robot) of a skill version whose mean answers of that length have taken at
most `ServerConfig.quick_answer_ms` so far (`_AnswerCosts`; the first ones go to the
pool). A query arriving meanwhile on the same entity waits that long at most. Heavy
queries (a robot, or mode `verified` or `best`) hold at most `ServerConfig.client_share`
of the workers (`jobs.py`), so that one client cannot take them all. When the queue is
full the callback answers `overloaded` at once. Every failure becomes `reply_err` with a
protocol code. The server also holds the liveliness token `salat/servers/<server-id>`.

The queryables are declared `complete`, so a query that several replicas could answer
is routed to one of them. Every queryable under `salat/skills` is also declared under the
server's own prefix, `salat/servers/<server-id>/skills...` (`Keys.on_server`), answered
the same way, so that a client can address one replica: `SkillClient` spreads its
queries over the live servers so.
"""

from __future__ import annotations

import logging
import os
import threading
import time
import uuid
from collections import defaultdict
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import zenoh

from ..errors import ConfigError
from ..skills.retrain import DEFAULT_JOBS, check_jobs
from .config import wait_until_set
from .jobs import JobQueue
from .service import SkillService, default_mode, to_wire_error
from .wire import (
    ENCODING,
    MAX_MESSAGE_BYTES,
    ErrorCode,
    GenerateReply,
    GenerateRequest,
    Keys,
    WireError,
    pack,
    unpack,
)

if TYPE_CHECKING:
    from ..store import Store, VersionStore

__all__ = [
    "Handler",
    "ServeOptions",
    "ServerConfig",
    "SkillServer",
    "declared_queryables",
    "serve",
]

log = logging.getLogger(__name__)

_ENCODING = zenoh.Encoding(ENCODING)
# Answered on the callback thread when the pool is idle (module docstring): a request of
# at most this many bytes.
QUICK_PAYLOAD_BYTES = 4096
# Generate modes whose answer may take up to its budget: heavy, as is any with a robot.
HEAVY_MODES = frozenset({"verified", "best"})


@dataclass(frozen=True)
class ServerConfig:
    """Settings of a skill server.

    Attributes:
        namespace: Key namespace (`salat` gives `salat/skills/...`).
        server_id: Name in the liveliness token; default a random 12-hex-digit id.
        workers: Worker threads answering queries.
        queue_size: Most queries waiting or being answered; beyond it new ones get
            `overloaded` at once.
        max_batch: Most queued generate requests of one skill answered in one forward pass.
        quick_answer_ms: A plain mean expected to take at most this long [ms] is answered
            on Zenoh's callback thread when no query waits (module docstring); 0: never.
        client_share: The share of the workers that heavy queries (a robot, or mode
            `verified` or `best`) may hold at once, at least one worker (`network.jobs`):
            what one client can hold, since Zenoh names no client the server could trust.
    """

    namespace: str = "salat"
    server_id: str | None = None
    workers: int = 2
    queue_size: int = 64
    max_batch: int = 32
    quick_answer_ms: float = 1.0
    client_share: float = 0.5

    def __post_init__(self) -> None:
        for name in ("workers", "queue_size", "max_batch"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ConfigError(f"server {name} must be a positive integer, got {value!r}")
        quick = self.quick_answer_ms
        if isinstance(quick, bool) or not isinstance(quick, int | float) or not 0 <= quick < 1e6:
            raise ConfigError(f"server quick_answer_ms must be in [0, 1e6), got {quick!r}")
        share = self.client_share
        if isinstance(share, bool) or not isinstance(share, int | float) or not 0 < share <= 1:
            raise ConfigError(f"server client_share must be in (0, 1], got {share!r}")
        Keys(self.namespace)
        if self.server_id is None:
            object.__setattr__(self, "server_id", uuid.uuid4().hex[:12])
        if not self.server_id.replace("-", "").replace("_", "").isalnum():
            raise ConfigError(f"server id {self.server_id!r} must be letters, digits, - and _")

    @property
    def heavy_slots(self) -> int:
        """Workers that may answer heavy queries at once: `client_share` of them, ≥ 1."""
        return max(1, int(self.workers * self.client_share))


# An extra queryable's handler: (key of the query, decoded message or None) → reply map.
Handler = Callable[[str, dict[str, Any] | None], dict[str, Any]]


@dataclass(eq=False)  # compared by identity
class _Job:
    kind: str  # "list", "info", "generate" or "handler:<key expression>"
    query: Any  # zenoh.Query
    key: str  # as `<namespace>/skills/...`, also when asked on this server's own prefix
    reply_key: zenoh.KeyExpr  # the query's key, which the reply must be on (parsed once)
    request: GenerateRequest | None = None  # decoded already (on the callback thread)
    counted_out: bool = False  # no longer waiting or being answered (`SkillServer._count_out`)


class _AnswerCosts:
    """How long plain mean answers take, per skill, model version and number of points.

    A moving average of the forward passes timed; the oldest entries go beyond
    `MAX_ENTRIES`. Thread-safe enough without a lock: each entry is replaced whole, and a
    stale read only sends one more query to the pool or answers one on the callback thread.
    """

    MAX_ENTRIES = 256

    def __init__(self) -> None:
        self._seconds: dict[tuple[str, int, int], float] = {}  # (skill, version, T) -> s

    def expected(self, skill: str, version: int, n_points: int) -> float | None:
        """Seconds a plain mean answer is expected to take; `None` while none was timed."""
        return self._seconds.get((skill, version, n_points))

    def record(self, skill: str, version: int, n_points: int, seconds: float) -> None:
        """Time a forward pass of plain mean answers of `n_points` points each took."""
        key = (skill, version, n_points)
        known = self._seconds.pop(key, None)
        self._seconds[key] = seconds if known is None else 0.8 * known + 0.2 * seconds
        if len(self._seconds) > self.MAX_ENTRIES:
            del self._seconds[next(iter(self._seconds))]


def declared_queryables(
    keys: Keys, server_id: str, handlers: Mapping[str, Any]
) -> list[tuple[str, str]]:
    """`(kind, key expression)` of every queryable a server declares, in declaration order.

    The skills list comes last, on both keys: a client waits for a new server by asking
    it for the list (`SkillClient.when_ready`), so once the list answers, every other
    queryable is declared. Those under `<namespace>/skills` are also declared under the
    server's own prefix (`Keys.on_server`).
    """
    skills = keys.skills
    shared = [("info", keys.info("*")), ("generate", keys.generate("*"))]
    shared += [(f"handler:{key}", key) for key in handlers]
    under = f"{skills}/"
    own = [(k, keys.on_server(server_id, key)) for k, key in shared if key.startswith(under)]
    return [*shared, *own, ("list", skills), ("list", keys.on_server(server_id, skills))]


class SkillServer:
    """Serve a `SkillService` over a Zenoh session.

    Use as a context manager (the session and every entity are closed on exit):

        with SkillServer(service, session_config(listen=["tcp/127.0.0.1:7447"])) as server:
            server.wait()

    Args:
        service: What answers the queries.
        zenoh_config: The session's config (`network.session_config`).
        config: Server settings.
        handlers: Extra queryables: key expression → `Handler`, answered by the same
            worker pool with the same error replies (for train, define, teleop control).
        on_open: Called with the open session before any queryable is declared (to catch
            up with other replicas and queue training before the first query arrives).
    """

    def __init__(
        self,
        service: SkillService,
        zenoh_config: zenoh.Config,
        config: ServerConfig | None = None,
        handlers: Mapping[str, Handler] | None = None,
        on_open: Callable[[zenoh.Session], None] | None = None,
    ) -> None:
        self.service = service
        self.config = config or ServerConfig()
        self.keys = Keys(self.config.namespace)
        self._zenoh_config = zenoh_config
        self._handlers = dict(handlers or {})
        self._on_open = on_open
        self._jobs: JobQueue[_Job] = JobQueue(self.config.heavy_slots)  # bounded by _admit
        self._workers: list[threading.Thread] = []
        self._entities: list[Any] = []
        self._session: zenoh.Session | None = None
        self._stopped = threading.Event()
        self._pending = 0  # queries admitted and not yet answered
        self._pending_lock = threading.Lock()
        self._costs = _AnswerCosts()
        # Held by every event put and by the session's close: no put races the close.
        self._publish_lock = threading.Lock()

    @property
    def server_id(self) -> str:
        """The id in this server's liveliness token."""
        return str(self.config.server_id)

    @property
    def session(self) -> zenoh.Session:
        """The open Zenoh session (for services sharing it, e.g. teleop ingest).

        Raises:
            ConfigError: The server is not started or already closed.
        """
        if self._session is None:
            raise ConfigError("the skill server is not running")
        return self._session

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> SkillServer:
        self.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def start(self) -> None:
        """Open the session, start the workers, declare the queryables and the token."""
        self._session = zenoh.open(self._zenoh_config)
        try:
            for i in range(self.config.workers):
                t = threading.Thread(target=self._work, name=f"salat-worker-{i}", daemon=True)
                t.start()
                self._workers.append(t)
            s = self._session
            if self._on_open is not None:
                self._on_open(s)
            for kind, key in declared_queryables(self.keys, self.server_id, self._handlers):
                self._entities.append(s.declare_queryable(key, self._enqueuer(kind), complete=True))
            self._entities.append(s.liveliness().declare_token(self.keys.server(self.server_id)))
            self.service.library.subscribe(self._publish_event)
        except Exception:
            self.close()
            raise
        log.info("skill server %s serving %s", self.server_id, self.keys.namespace)

    def wait(self, timeout: float | None = None) -> bool:
        """Block until `close` is called (from another thread or a signal handler)."""
        return self._stopped.wait(timeout)

    def close(self) -> None:
        """Stop answering, refuse what is still queued, close every entity and the session."""
        if self._stopped.is_set():
            return
        self._stopped.set()
        self.service.library.unsubscribe(self._publish_event)
        for entity in self._entities:
            try:
                entity.undeclare()
            except Exception:  # already gone with a closed session
                log.debug("undeclare failed", exc_info=True)
        self._entities.clear()
        left = self._jobs.close()
        deadline = time.monotonic() + 0.5  # a worker deep in a long IK is not waited for
        for t in self._workers:
            t.join(timeout=max(0.0, deadline - time.monotonic()))
        self._workers.clear()
        for job in left:
            self._refuse(job.query, WireError(ErrorCode.OVERLOADED, "server shutting down"))
        with self._publish_lock:
            if self._session is not None:
                self._session.close()
                self._session = None

    # ------------------------------------------------------------------ callback thread
    def _enqueuer(self, kind: str) -> Any:
        def on_query(query: zenoh.Query) -> None:
            # Runs on Zenoh's thread: no work but a quick answer with the pool idle.
            try:
                if self._stopped.is_set():
                    self._refuse(query, WireError(ErrorCode.OVERLOADED, "server shutting down"))
                    return
                before = self._admit()
                if before is None:
                    self._refuse(
                        query,
                        WireError(
                            ErrorCode.OVERLOADED,
                            f"server {self.server_id} has {self.config.queue_size} queries "
                            "waiting; retry later or on another server",
                        ),
                    )
                    return
                key_expr = query.key_expr
                job = _Job(kind, query, self.keys.off_server(str(key_expr)), key_expr)
                if kind == "generate" and before == 0 and self._quick(job):
                    self._answer_all([job])
                else:
                    self._jobs.put(job)
            except Exception:
                log.exception("query callback failed")

        return on_query

    def _quick(self, job: _Job) -> bool:
        """Whether a generate query is a plain mean known to be quick (module docstring).

        Decodes a small payload into `job.request`; anything else, and any problem with
        the request, is left to the workers (which decode it, or answer the error).
        """
        quick_ms = self.config.quick_answer_ms
        payload = job.query.payload
        if quick_ms == 0 or payload is None or len(payload) > QUICK_PAYLOAD_BYTES:
            return False
        try:
            skill = self.keys.skill_of(job.key)
            job.request = GenerateRequest.from_message(unpack(payload.to_bytes()))
            if not self._plain_mean(skill, job.request):
                return False
            version = self.service.library.current(skill).version
            spec = self.service.library.spec(skill)
            expected = self._costs.expected(skill, version, job.request.n_steps or spec.n_steps)
        except Exception:  # a bad request, an unknown or untrained skill: the workers say so
            return False
        return expected is not None and expected * 1e3 <= quick_ms

    def _plain_mean(self, skill: str, request: GenerateRequest) -> bool:
        """Mode `mean` and no robot: no search, no IK."""
        return request.robot is None and self._mode(skill, request) == "mean"

    def _mode(self, skill: str, request: GenerateRequest) -> str:
        """The request's mode: asked, or the skill's default."""
        return request.mode or default_mode(self.service.library.spec(skill))

    def _publish_event(self, skill: str, event: dict[str, Any]) -> None:
        """Put a library event on `<namespace>/events/<skill>` (from the emitting thread)."""
        with self._publish_lock:
            session = self._session
            if session is not None and not self._stopped.is_set():
                message = {"skill": skill, "server": self.server_id, **event}
                session.put(self.keys.events(skill), pack(message), encoding=_ENCODING)

    def _admit(self) -> int | None:
        """Count a query in if fewer than `queue_size` are waiting or being answered.

        Returns:
            How many were waiting or being answered before it; `None`: refused.
        """
        with self._pending_lock:
            before = self._pending
            if before >= self.config.queue_size:
                return None
            self._pending += 1
            return before

    def _count_out(self, job: _Job) -> None:
        """Count an admitted query out, once: its answer is known, if not yet sent.

        Called before the reply goes out, so that a client's next query finds the pool
        idle and the answer's cost recorded.
        """
        if not job.counted_out:
            job.counted_out = True
            with self._pending_lock:
                self._pending -= 1

    @staticmethod
    def _refuse(query: zenoh.Query, error: WireError) -> None:
        try:
            with query:
                query.reply_err(error.to_payload(), encoding=_ENCODING)
        except Exception:
            log.debug("could not send %s", error.code, exc_info=True)

    # ------------------------------------------------------------------ workers
    def _work(self) -> None:
        # Queued generate requests are answered together: one forward pass per skill.
        while (taken := self._jobs.take(self.config.max_batch)) is not None:
            batch, holding_slot = taken
            if holding_slot:
                self._answer_heavy(batch)
                continue
            heavy = [job for job in batch if self._heavy(job)]
            self._answer_all([job for job in batch if job not in heavy])
            if heavy and self._jobs.try_acquire():
                self._answer_heavy(heavy)
            elif heavy:
                self._jobs.defer(heavy)

    def _answer_heavy(self, batch: list[_Job]) -> None:
        """Answer heavy queries on a heavy slot taken for them, then give it back."""
        try:
            self._answer_all(batch)
        finally:
            self._jobs.release()

    def _heavy(self, job: _Job) -> bool:
        """Whether a query may hold its worker up to its budget (`HEAVY_MODES`, a robot).

        Decodes a generate request into `job.request`; a request that does not decode,
        or names no skill, is light: `_answer` answers its error.
        """
        if job.kind != "generate":
            return False
        try:
            job.request = job.request or GenerateRequest.from_message(self._payload(job))
            mode = self._mode(self.keys.skill_of(job.key), job.request)
        except Exception:
            return False
        return job.request.robot is not None or mode in HEAVY_MODES

    def _answer_all(self, batch: list[_Job]) -> None:
        """Answer admitted queries and count them out, whatever happens."""
        try:
            self._answer(batch)
        except Exception:  # a bug in _answer must not kill the worker (or the callback)
            log.exception("failed on a batch")
            for j in batch:
                self._error(j, WireError(ErrorCode.INTERNAL, "worker failure"))
        finally:
            for j in batch:
                self._count_out(j)

    def _answer(self, batch: list[_Job]) -> None:
        generate: dict[str, list[tuple[_Job, GenerateRequest]]] = defaultdict(list)
        for job in batch:
            try:
                if job.kind.startswith("handler:"):
                    message = None if job.query.payload is None else self._payload(job)
                    self._reply(job, self._handlers[job.kind[8:]](job.key, message))
                    continue
                if job.kind == "list":
                    self._reply(job, self.service.list_skills())
                    continue
                skill = self.keys.skill_of(job.key)
                if job.kind == "info":
                    self._reply(job, self.service.info(skill))
                    continue
                request = job.request or GenerateRequest.from_message(self._payload(job))
                generate[skill].append((job, request))
            except Exception as exc:
                self._error(job, exc)
        for skill, items in generate.items():
            requests = [req for _, req in items]
            started = time.perf_counter()
            results = self.service.generate_batch(skill, requests)
            seconds = time.perf_counter() - started
            self._time(skill, requests, results, seconds)
            for (job, _), result in zip(items, results, strict=True):
                if isinstance(result, GenerateReply):
                    self._reply(job, result.to_message())
                else:
                    self._error(job, result)

    def _time(
        self, skill: str, requests: list[GenerateRequest], results: list, seconds: float
    ) -> None:
        """Record a forward pass of plain mean answers of one length (`_AnswerCosts`)."""
        replies = [r for r in results if isinstance(r, GenerateReply)]
        lengths = {len(r.trajectory) for r in replies}
        if len(replies) != len(results) or len(lengths) != 1:
            return
        if all(self._plain_mean(skill, r) for r in requests):
            # A pass over several answers bounds the time of one.
            self._costs.record(skill, replies[0].version, lengths.pop(), seconds)

    @staticmethod
    def _payload(job: _Job) -> dict:
        payload = job.query.payload
        if payload is None:
            raise WireError(ErrorCode.BAD_REQUEST, f"{job.key} needs a msgpack request payload")
        if len(payload) > MAX_MESSAGE_BYTES:  # before copying it out of Zenoh
            raise WireError(
                ErrorCode.BAD_REQUEST,
                f"message of {len(payload)} bytes exceeds the limit of {MAX_MESSAGE_BYTES} bytes",
            )
        return unpack(payload.to_bytes())

    def _reply(self, job: _Job, message: dict) -> None:
        self._count_out(job)
        try:
            with job.query as q:
                q.reply(job.reply_key, pack(message), encoding=_ENCODING)
        except Exception:
            log.warning("could not reply on %s", job.key, exc_info=True)

    def _error(self, job: _Job, exc: BaseException) -> None:
        error = to_wire_error(exc)
        log.debug("%s on %s: %s", error.code.value, job.key, error.message)
        self._count_out(job)
        self._refuse(job.query, error)


@dataclass(frozen=True)
class ServeOptions:
    """What `salat serve` runs.

    Attributes:
        data_dir: Data folder; default `$SALAT_HOME` or `./.salat/`.
        store: Store URL (`store.factory`): `sqlite:PATH`, or `postgresql://...` for a
            database that replicas share (demonstrations, sessions, run-time skill
            definitions, model versions and the current ones); default `$SALAT_STORE`,
            else `<data_dir>/demos.sqlite` with versions in the data folder.
        skills_dir: Folder of `<name>/skill.toml`; default the shipped `skills/`.
        listen: Endpoints to listen on; default `tcp/127.0.0.1:7447` unless a config file
            or `connect` is given.
        connect: Endpoints to connect to (a router, other peers).
        config_file: A Zenoh JSON5 config file.
        mode: Zenoh mode; default the config file's, else `peer`.
        train: Train skills that have no model yet, in the background while serving.
        progress: Show a progress bar while training.
        replicate: Publish new current versions to the other replicas and import theirs
            (`replication.Replicator`); catch up with them at start, before training.
            `None` (the default): on exactly when `trusted_keys` are given, so that
            versions are authenticated; `True` without them is unauthenticated.
        signing_key: This replica's Ed25519 trainer key (PEM), signing its announcements.
        trusted_keys: The trainers' public keys (PEM) whose announcements are imported.
        train_priority: CPU priority of every skill's training process, one of
            `skills.spec.TRAINING_PRIORITIES`; default each skill's `[training] priority`.
        train_jobs: Training runs at once, each of another skill (`retrain.Retrainer`).
        server: Server settings (namespace, id, workers, queue).
    """

    data_dir: str | None = None
    store: str | None = None
    skills_dir: str | None = None
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    config_file: str | None = None
    mode: str | None = None
    train: bool = True
    progress: bool = True
    replicate: bool | None = None
    signing_key: str | None = None
    trusted_keys: tuple[str, ...] = ()
    train_priority: str | None = None
    train_jobs: int = DEFAULT_JOBS
    server: ServerConfig = field(default_factory=ServerConfig)

    def __post_init__(self) -> None:
        from ..skills.spec import check_priority

        if self.train_priority is not None:
            check_priority(self.train_priority, "train priority")
        check_jobs(self.train_jobs)

    def replicator(self, library: Any, keys: Keys) -> Any:
        """The `Replicator` these options ask for, or `None` (replication off).

        Off with a shared version store: the replicas of a database share their versions
        through it (one mechanism per situation; docs/deploy.md).

        Raises:
            ConfigError: A key file that cannot be read or is not Ed25519, or replication
                asked for (`replicate=True`) with a shared version store.
        """
        from .replication import Replicator
        from .signing import Signer, Verifier

        if library.version_store.shared:
            if self.replicate:
                raise ConfigError(
                    f"--replicate shares model versions between data folders; the store "
                    f"{library.version_store.location} shares them between its replicas "
                    "already (leave --replicate out)"
                )
            return None
        verifier = Verifier.from_files(self.trusted_keys) if self.trusted_keys else None
        signer = Signer.from_file(self.signing_key) if self.signing_key else None
        if not (self.replicate if self.replicate is not None else verifier is not None):
            return None
        if verifier is None:
            log.warning(
                "REPLICATION IS UNAUTHENTICATED: no --trusted-key given, so any process that "
                "can publish on %s/models/** can make any model version current here. "
                "Make trainer keys with deploy/make-keys.sh (docs/deploy.md).",
                keys.namespace,
            )
        server_id = str(self.server.server_id)
        return Replicator(library, keys, server_id, signer=signer, verifier=verifier)

    def zenoh_config(self) -> zenoh.Config:
        """The session config: a peer on `tcp/127.0.0.1:7447` unless told otherwise."""
        from .config import DEFAULT_ENDPOINT, session_config

        listen = self.listen
        if not listen and self.config_file is None and not self.connect:
            listen = (DEFAULT_ENDPOINT,)
        return session_config(
            mode=self.mode, listen=listen, connect=self.connect, config_file=self.config_file
        )


def serve(options: ServeOptions, stop: threading.Event) -> None:
    """Load the skills, start the server, train what is missing, serve until `stop` is set.

    The process serves the shipped skills and those defined at run time, hosts teleop
    ingest on the server's session (the store `options.store`, recovered first: sessions a
    killed server left open are reported lost), and answers the operations queryables
    (define, train, rollback, demos; `operations.Operations`). Training, first and re-,
    runs in spawned processes at lower CPU priority (`options.train_priority`, else each
    skill's `[training] priority`), `options.train_jobs` at a time, driven by background
    threads (`retrain.Retrainer`, threads `retrain.TRAINING_THREAD`…), so that queries
    keep this process's GIL; skills without a model answer `not_trained` meanwhile. On
    stop, the training processes are terminated.

    Replicas share versions one of two ways. With a PostgreSQL store, definitions, versions
    and current versions are the database's: a `following.VersionFollower` serves what
    another replica commits, and one replica at a time trains a skill (`Retrainer`'s
    lease). With data folders, replication over Zenoh (`options.replicator`,
    `replication.py`): the process first catches up with the others, then trains what is
    still missing.
    """
    from ..skills.versions import default_data_dir
    from ..store import open_store, open_version_store

    data_dir = options.data_dir if options.data_dir is not None else default_data_dir()
    with open_version_store(options.store, data_dir) as versions:
        with open_store(options.store, data_dir) as store:
            _serve(options, stop, data_dir, versions, store)


def _serve(
    options: ServeOptions,
    stop: threading.Event,
    data_dir: str | os.PathLike[str],
    versions: VersionStore,
    store: Store,
) -> None:
    """`serve` once its version store and demonstration store are open."""
    from ..skills.following import VersionFollower
    from ..skills.library import SkillLibrary, defined_specs
    from ..skills.retrain import Retrainer
    from ..skills.spec import load_skills
    from .operations import Operations
    from .teleop import TeleopService

    specs = load_skills(options.skills_dir)
    for name, spec in defined_specs(versions=versions).items():
        if name in specs:
            log.warning("skill %s (%s) is now shipped: serving the shipped one", name, spec.source)
        else:
            specs[name] = spec
    library = SkillLibrary(specs, data_dir, versions=versions)
    zconf = options.zenoh_config()
    service = SkillService(library)
    for name in service.robots.names:  # load now, not on a robot's first query
        service.robots.get(name)
    keys = Keys(options.server.namespace)
    server_id = str(options.server.server_id)
    retrainer = Retrainer(
        library,
        store,
        progress=options.progress,
        priority=options.train_priority,
        holder=server_id,
        jobs=options.train_jobs,
    )
    handlers = Operations(library, retrainer, store, keys).handlers()
    replicator = options.replicator(library, keys)
    if replicator is not None:
        handlers.update(replicator.handlers())
    follower = VersionFollower(library) if versions.shared else None
    teleop: TeleopService | None = None

    def on_open(session: zenoh.Session) -> None:
        nonlocal teleop
        # Before the queryables: what another replica has is imported, not retrained,
        # and untrained skills answer `queued` from the first query on.
        if replicator is not None:
            replicator.start(session)
        if follower is not None:
            follower.start()
        retrainer.start(train_untrained=options.train)
        # Teleop too, so that a station that sees the server answer finds it taking sessions.
        teleop = TeleopService(
            session,
            library.spec,
            store,
            keys=keys,
            on_outcome=retrainer.on_outcome,
            server_id=server_id,
        )
        lost = teleop.start()
        if lost:
            log.warning("%d teleop sessions cut off by the last stop: lost", len(lost))

    try:
        with SkillServer(
            service, zconf, options.server, handlers=handlers, on_open=on_open
        ) as server:
            try:
                log.info(
                    "server %s: %d skills (%s) on %s, demonstrations in %s, versions in %s",
                    server.server_id,
                    len(library.names),
                    ", ".join(library.names),
                    f"listen {zconf.get_json('listen/endpoints')}, connect {list(options.connect)}",
                    store.location,
                    versions.location,
                )
                wait_until_set(stop)
                log.info("server %s: stopping", server.server_id)
            finally:
                library.close()  # a training process is terminated now
                retrainer.close(timeout=3.0)  # its last events go out before the close
                if replicator is not None:
                    replicator.close()
                if follower is not None:
                    follower.close()
                teleop.close()
    finally:  # also when the server could not start
        library.close()
        retrainer.close()
        if replicator is not None:
            replicator.close()
        if follower is not None:
            follower.close()
        if teleop is not None:
            teleop.close()
