"""The skill server: a `SkillService` behind Zenoh queryables.

Queryables (under the namespace, default `salat`):

- `salat/skills`: the list of skills with state and version;
- `salat/skills/*/info`: one skill's description, frames, state and versions;
- `salat/skills/*/generate`: a `GenerateRequest` in, a `GenerateReply` out.

Zenoh runs the callbacks of one entity one at a time on one thread, so the callbacks
only enqueue the query and return; a bounded pool of worker threads decodes, answers and
drops it. When the queue is full the callback answers `overloaded` at once. Every
failure becomes `reply_err` with a protocol code (nothing a client sends reaches the
callback thread's stack). The server also holds the liveliness token
`salat/servers/<server-id>`.

The queryables are declared `complete`, so a query that several replicas could answer
is routed to one of them.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import uuid
from collections import defaultdict
from dataclasses import dataclass
from typing import Any

import zenoh

from .errors import ConfigError
from .service import SkillService, to_wire_error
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

__all__ = ["ServerConfig", "SkillServer"]

log = logging.getLogger(__name__)

_STOP = object()


@dataclass(frozen=True)
class ServerConfig:
    """Settings of a skill server.

    Attributes:
        namespace: Key namespace (`salat` gives `salat/skills/...`).
        server_id: Name in the liveliness token; default a random 12-hex-digit id.
        workers: Worker threads answering queries.
        queue_size: Queries waiting beyond which new ones get `overloaded`.
        max_batch: Most queued generate requests of one skill answered in one forward pass.
    """

    namespace: str = "salat"
    server_id: str | None = None
    workers: int = 2
    queue_size: int = 64
    max_batch: int = 32

    def __post_init__(self) -> None:
        for name in ("workers", "queue_size", "max_batch"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ConfigError(f"server {name} must be a positive integer, got {value!r}")
        Keys(self.namespace)
        if self.server_id is None:
            object.__setattr__(self, "server_id", uuid.uuid4().hex[:12])
        if not self.server_id.replace("-", "").replace("_", "").isalnum():
            raise ConfigError(f"server id {self.server_id!r} must be letters, digits, - and _")


@dataclass
class _Job:
    kind: str  # "list", "info" or "generate"
    query: Any  # zenoh.Query
    key: str
    received: float


class SkillServer:
    """Serve a `SkillService` over a Zenoh session.

    Use as a context manager (the session and every entity are closed on exit):

        with SkillServer(service, session_config(listen=["tcp/127.0.0.1:7447"])) as server:
            server.wait()

    Args:
        service: What answers the queries.
        zenoh_config: The session's config (`network.session_config`).
        config: Server settings.
    """

    def __init__(
        self,
        service: SkillService,
        zenoh_config: zenoh.Config,
        config: ServerConfig | None = None,
    ) -> None:
        self.service = service
        self.config = config or ServerConfig()
        self.keys = Keys(self.config.namespace)
        self._zenoh_config = zenoh_config
        self._queue: queue.Queue = queue.Queue()
        self._workers: list[threading.Thread] = []
        self._entities: list[Any] = []
        self._session: zenoh.Session | None = None
        self._stopped = threading.Event()

    @property
    def server_id(self) -> str:
        """The id in this server's liveliness token."""
        return str(self.config.server_id)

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
            for kind, key in (
                ("list", self.keys.skills),
                ("info", self.keys.info("*")),
                ("generate", self.keys.generate("*")),
            ):
                self._entities.append(s.declare_queryable(key, self._enqueuer(kind), complete=True))
            self._entities.append(s.liveliness().declare_token(self.keys.server(self.server_id)))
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
        for entity in self._entities:
            try:
                entity.undeclare()
            except Exception:  # already gone with a closed session
                log.debug("undeclare failed", exc_info=True)
        self._entities.clear()
        for _ in self._workers:
            self._queue.put(_STOP)
        for t in self._workers:
            t.join(timeout=2.0)
        self._workers.clear()
        while True:
            try:
                job = self._queue.get_nowait()
            except queue.Empty:
                break
            if job is not _STOP:
                self._refuse(job.query, WireError(ErrorCode.OVERLOADED, "server shutting down"))
        if self._session is not None:
            self._session.close()
            self._session = None

    # ------------------------------------------------------------------ callback thread
    def _enqueuer(self, kind: str) -> Any:
        def on_query(query: zenoh.Query) -> None:
            # Runs on Zenoh's thread: no decoding, no work, nothing that can raise.
            try:
                if self._stopped.is_set():
                    self._refuse(query, WireError(ErrorCode.OVERLOADED, "server shutting down"))
                elif self._queue.qsize() >= self.config.queue_size:
                    self._refuse(
                        query,
                        WireError(
                            ErrorCode.OVERLOADED,
                            f"server {self.server_id} has {self.config.queue_size} queries "
                            "waiting; retry later or on another server",
                        ),
                    )
                else:
                    job = _Job(kind, query, str(query.key_expr), time.perf_counter())
                    self._queue.put_nowait(job)
            except Exception:
                log.exception("query callback failed")

        return on_query

    @staticmethod
    def _refuse(query: zenoh.Query, error: WireError) -> None:
        try:
            with query:
                query.reply_err(error.to_payload(), encoding=ENCODING)
        except Exception:
            log.debug("could not send %s", error.code, exc_info=True)

    # ------------------------------------------------------------------ workers
    def _work(self) -> None:
        while True:
            job = self._queue.get()
            if job is _STOP:
                return
            batch = [job]
            # Queued generate requests are answered together: one forward pass per skill.
            while len(batch) < self.config.max_batch:
                try:
                    more = self._queue.get_nowait()
                except queue.Empty:
                    break
                if more is _STOP:
                    self._queue.put(_STOP)
                    break
                batch.append(more)
            try:
                self._answer(batch)
            except Exception:  # a bug in _answer must not kill the worker
                log.exception("worker failed on a batch")
                for j in batch:
                    self._refuse(j.query, WireError(ErrorCode.INTERNAL, "worker failure"))

    def _answer(self, batch: list[_Job]) -> None:
        generate: dict[str, list[tuple[_Job, GenerateRequest]]] = defaultdict(list)
        for job in batch:
            try:
                if job.kind == "list":
                    self._reply(job, self.service.list_skills())
                    continue
                skill = self.keys.skill_of(job.key)
                if job.kind == "info":
                    self._reply(job, self.service.info(skill))
                    continue
                generate[skill].append((job, GenerateRequest.from_message(self._payload(job))))
            except Exception as exc:
                self._error(job, exc)
        for skill, items in generate.items():
            results = self.service.generate_batch(skill, [req for _, req in items])
            for (job, _), result in zip(items, results, strict=True):
                if isinstance(result, GenerateReply):
                    self._reply(job, result.to_message())
                else:
                    self._error(job, result)

    @staticmethod
    def _payload(job: _Job) -> dict:
        payload = job.query.payload
        if payload is None:
            raise WireError(ErrorCode.BAD_REQUEST, "generate needs a msgpack request payload")
        if len(payload) > MAX_MESSAGE_BYTES:  # before copying it out of Zenoh
            raise WireError(
                ErrorCode.BAD_REQUEST,
                f"message of {len(payload)} bytes exceeds the limit of {MAX_MESSAGE_BYTES} bytes",
            )
        return unpack(payload.to_bytes())

    def _reply(self, job: _Job, message: dict) -> None:
        try:
            with job.query as q:
                q.reply(job.key, pack(message), encoding=ENCODING)
        except Exception:
            log.warning("could not reply on %s", job.key, exc_info=True)

    def _error(self, job: _Job, exc: BaseException) -> None:
        error = to_wire_error(exc)
        log.debug("%s on %s: %s", error.code.value, job.key, error.message)
        self._refuse(job.query, error)
