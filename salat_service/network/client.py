"""`SkillClient`: the Python side of wire protocol v1 for robot processes.

    with SkillClient(connect=["tcp/127.0.0.1:7447"]) as client:
        client.skills()                                    # [{"name": "docker", ...}]
        reply = client.generate(
            "docker", {"start": [1, 2, 0.5], "goal": [12, 12, 3.5]}, robot="panda"
        )
        reply.trajectory          # (T, 2) [skill unit]
        reply.robot.q             # (T, 7) [rad], reply.robot.times (T,) [s]

Every call is one Zenoh get with an explicit timeout. A `reply_err` raises `WireError`
with the server's code (`bad_request`, `unknown_skill`, `not_trained`, `unreachable`,
`overloaded`, `unavailable`, `internal`); no answer in time raises `timeout`, and no
server on the key raises `no_server`.

Facing several replicas, the client spreads its queries over them: it follows the
servers' liveliness tokens (`<ns>/servers/<id>`) and sends each query under the next live
server's own prefix (`Keys.on_server`), in turn. A server that does not answer there
(`no_server`: gone, or older than per-server keys, or not allowed by a router's policy;
`timeout`) is left out for `SHUN_SECONDS`; after `no_server` the same query goes at once
to the plain key, which any replica answers, and after `timeout` the next retry goes to
another server.
"""

from __future__ import annotations

import bisect
import json
import logging
import re
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
import zenoh

from .config import DEFAULT_ENDPOINT, session_config
from .wire import (
    ENCODING,
    ErrorCode,
    GenerateReply,
    GenerateRequest,
    Keys,
    WireError,
    check_name,
    pack,
    unpack,
)

__all__ = ["SHUN_SECONDS", "SkillClient"]

log = logging.getLogger(__name__)

# How long a server that did not answer on its own keys is left out of the spreading [s].
SHUN_SECONDS = 10.0
# What `SkillClient.answered` counts the answers of the plain keys under.
ANY_SERVER = "any"

_ENCODING = zenoh.Encoding(ENCODING)
# `no_server` too: a query routed to a replica that dies gets no reply at all, and
# asked again it reaches a live one.
_RETRIED = (ErrorCode.OVERLOADED, ErrorCode.TIMEOUT, ErrorCode.NO_SERVER)


def _unreachable(config: zenoh.Config, exc: zenoh.ZError) -> str:
    """Why a client session did not open, said without Zenoh's Rust source location."""
    endpoints = json.loads(config.get_json("connect/endpoints"))
    if isinstance(endpoints, dict):  # endpoints per mode: {"router": [...], ...}
        endpoints = [e for per_mode in endpoints.values() for e in per_mode]
    message = f"no skill server or router answers at {', '.join(endpoints) or '(no endpoint)'}"
    reason = re.sub(r"\s+at \S+\.rs:\d+\.?$", "", str(exc).strip())
    # Zenoh's usual reason only repeats the endpoints; any other is worth saying.
    return message if reason.startswith("Unable to connect") else f"{message} ({reason})"


class _Route(NamedTuple):
    """Where the queries of one key go, declared once (`SkillClient._route`)."""

    querier: zenoh.Querier
    key: str  # the key asked: the plain one, or on one server's own prefix
    server: str  # whom its answers count for (`SkillClient.answered`)


class _Replicas:
    """The live skill servers, from their liveliness tokens; one per query, in turn.

    Args:
        session: The client's session.
        keys: Key expressions of the deployment.
    """

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self._prefix = keys.server("")
        self._live: list[str] = []  # sorted server ids
        self._shunned: dict[str, float] = {}  # server id → until when (monotonic) [s]
        self._turn = 0
        self._lock = threading.Lock()
        self._subscriber = session.liveliness().declare_subscriber(
            keys.server("*"), self._on_token, history=True
        )

    def _on_token(self, sample: zenoh.Sample) -> None:
        # Zenoh's thread: a set update under a lock, nothing else.
        try:
            server = str(sample.key_expr)[len(self._prefix) :]
            with self._lock:
                known = server in self._live
                if sample.kind == zenoh.SampleKind.DELETE and known:
                    self._live.remove(server)
                elif sample.kind == zenoh.SampleKind.PUT and not known:
                    bisect.insort(self._live, server)
        except Exception:
            log.exception("liveliness callback failed")

    def live(self) -> list[str]:
        """The ids of the servers whose tokens are up, sorted."""
        with self._lock:
            return list(self._live)

    def pick(self) -> str | None:
        """The next live server not left out, `None` if there is none."""
        now = time.monotonic()
        with self._lock:
            servers = [s for s in self._live if self._shunned.get(s, 0.0) <= now]
            if not servers:
                return None
            self._turn += 1
            return servers[self._turn % len(servers)]

    def shun(self, server: str) -> None:
        """Leave a server out for `SHUN_SECONDS`."""
        with self._lock:
            self._shunned[server] = time.monotonic() + SHUN_SECONDS

    def close(self) -> None:
        self._subscriber.undeclare()


class SkillClient:
    """Queries a skill server; one client may be shared by several threads.

    Either give an open session (the client then neither opens nor closes one), or let
    the client open its own from `config` or `connect` (a `client`-mode session, multicast
    scouting off) and close it with `close()` or a `with` block.

    Args:
        session: An open Zenoh session to use.
        config: A Zenoh config for the client's own session.
        connect: Endpoints to connect to when no config is given; default
            `tcp/127.0.0.1:7447`.
        namespace: The servers' key namespace.
        timeout: Seconds to wait for an answer.
        retries: How many times to ask again after `overloaded`, `timeout` or
            `no_server` (every query is idempotent), waiting 50 ms, 100 ms, 200 ms, ...
            in between; with several replicas the repeat goes to the next one (a killed
            replica's queries in flight end as `no_server` or `timeout`).
        spread: Spread the queries of `<ns>/skills...` over the live servers (see the
            module docstring); `False`: always the plain keys, routed by Zenoh.

    Attributes:
        answered: Server id → answers it gave this client (`"any"`: on the plain keys,
            whichever replica Zenoh routed them to; a request to a per-server key counts
            for its server).

    Raises:
        WireError: `no_server` when a client-mode session finds nothing to connect to.
    """

    def __init__(
        self,
        session: zenoh.Session | None = None,
        *,
        config: zenoh.Config | None = None,
        connect: Sequence[str] = (DEFAULT_ENDPOINT,),
        namespace: str = "salat",
        timeout: float = 10.0,
        retries: int = 0,
        spread: bool = True,
    ) -> None:
        self.keys = Keys(namespace)
        self.timeout = float(timeout)
        self.retries = int(retries)
        self._owned = session is None
        if session is None:
            config = config or session_config(mode="client", connect=connect)
            try:
                session = zenoh.open(config)
            except zenoh.ZError as exc:  # a client-mode session needs a peer or router up
                raise WireError(ErrorCode.NO_SERVER, _unreachable(config, exc)) from None
        self.session = session
        self._routes: dict[tuple[str, str | None], _Route] = {}  # (key, server) → route
        self._lock = threading.Lock()
        self.answered: Counter[str] = Counter()
        self._replicas = _Replicas(session, self.keys) if spread else None

    @classmethod
    def when_ready(
        cls,
        *,
        wait: float = 30.0,
        alive: Callable[[], bool] | None = None,
        **kwargs: Any,
    ) -> SkillClient:
        """A client, once a server answers it (for a server that is just starting).

        Args:
            wait: Seconds to keep trying, every 50 ms.
            alive: Checked before every try (e.g. "the server process still runs");
                when it says False, give up at once.
            **kwargs: `SkillClient` arguments.

        Raises:
            WireError: `no_server` when no server answered in time, or `alive` said False.
        """
        deadline = time.monotonic() + wait
        while alive is None or alive():
            client = None
            try:
                client = cls(**kwargs)
                client.skills()
                return client
            except WireError:
                if client is not None:
                    client.close()
                if time.monotonic() > deadline:
                    break
                time.sleep(0.05)
        raise WireError(ErrorCode.NO_SERVER, f"no skill server answered within {wait:g} s")

    def __enter__(self) -> SkillClient:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Undeclare the client's queriers; close the session if the client opened it."""
        if not self.session.is_closed():
            if self._replicas is not None:
                self._replicas.close()
            for route in self._routes.values():
                route.querier.undeclare()
            if self._owned:
                self.session.close()
        self._routes.clear()

    # ------------------------------------------------------------------ calls
    def skills(self) -> list[dict[str, Any]]:
        """Every skill with its state (`ready`, `training`, `not_trained`, ...) and version."""
        return self._get(self.keys.skills)["skills"]

    def info(self, skill: str) -> dict[str, Any]:
        """A skill's description: frames and layouts, T, units, model, versions, state."""
        return self._get(self.keys.info(check_name(skill)))

    def generate(
        self,
        skill: str,
        params: Mapping[str, Any],
        *,
        robot: str | None = None,
        seed_joints: Any = None,
        mode: str | None = None,
        samples: int | None = None,
        seed: int = 0,
        n_steps: int | None = None,
        duration: float | None = None,
        max_candidates: int | None = None,
        max_compute_ms: float | None = None,
    ) -> GenerateReply:
        """Generate a trajectory.

        Args:
            skill: Skill name.
            params: Frame name → task parameters in the frame's layout, e.g.
                `{"start": [x, y, θ]}` [skill unit, rad].
            robot: Robot model for a joint trajectory, e.g. `"panda"`.
            seed_joints: `(n_joints,)` IK start configuration [rad].
            mode: `mean`, `sample`, `best` or `verified`; `None`: the skill's default
                (`verified` for a skill with a check or scene, else `mean`).
            samples: Draws for `sample` and `best` (default 1, and `BEST_SAMPLES`
                for `best`).
            seed: Seed of the draws.
            n_steps: Points per trajectory (default the skill's T).
            duration: Execution time [s] (default the skill's).
            max_candidates: `verified`: candidates to examine at most (default the
                server's).
            max_compute_ms: `verified`: compute time at most [ms] (default the server's).

        Returns:
            The reply; `reply.verified` says whether it passed the skill's checks.

        Raises:
            WireError: The server's error (`no_valid_trajectory` when a verified search
                found nothing: `details` holds `failures`, `candidates` and `closest`),
                `timeout` or `no_server`.
        """
        request = GenerateRequest(
            params={k: np.asarray(v, dtype=float).reshape(-1) for k, v in params.items()},
            robot=robot,
            seed_joints=None if seed_joints is None else np.asarray(seed_joints, dtype=float),
            mode=mode,
            samples=samples,
            seed=seed,
            n_steps=n_steps,
            duration=duration,
            max_candidates=max_candidates,
            max_compute_ms=max_compute_ms,
        )
        msg = self._get(self.keys.generate(check_name(skill)), pack(request.to_message()))
        return GenerateReply.from_message(msg)

    def request(self, key: str, payload: bytes | None = None) -> dict[str, Any]:
        """Send raw bytes to any key and decode the answer (for tools and tests).

        Raises:
            WireError: The server's error, `timeout` or `no_server`.
        """
        return self._get(key, payload)

    def servers(self) -> list[str]:
        """The ids of the live servers the client spreads over (`[]` without spreading)."""
        return [] if self._replicas is None else self._replicas.live()

    def _get(self, key: str, payload: bytes | None = None) -> dict[str, Any]:
        for attempt in range(self.retries + 1):
            try:
                return self._ask(key, payload)
            except WireError as exc:
                if exc.code not in _RETRIED or attempt == self.retries:
                    raise
            time.sleep(0.05 * 2**attempt)
        raise AssertionError("unreachable")  # the loop returns or raises

    def _ask(self, key: str, payload: bytes | None) -> dict[str, Any]:
        """One query: to the next live server's own key, else (after `no_server`) the plain one."""
        skills = self.keys.skills
        spreads = self._replicas is not None and (key == skills or key.startswith(f"{skills}/"))
        server = self._replicas.pick() if spreads else None  # type: ignore[union-attr]
        if server is not None:
            try:
                return self._get_once(self._route(key, server), payload)
            except WireError as exc:
                if exc.code not in (ErrorCode.NO_SERVER, ErrorCode.TIMEOUT):
                    raise
                self._replicas.shun(server)  # type: ignore[union-attr]
                if exc.code is ErrorCode.TIMEOUT:
                    raise  # asked again (retries), it goes to another server
        return self._get_once(self._route(key, None), payload)

    def _addressed(self, key: str) -> str:
        """The server a key addresses (`<ns>/servers/<id>/...`), else `ANY_SERVER`."""
        prefix = self.keys.server("")
        if not key.startswith(prefix):
            return ANY_SERVER
        server, _, rest = key[len(prefix) :].partition("/")
        return server if server and rest else ANY_SERVER

    def _route(self, key: str, server: str | None) -> _Route:
        """The route of `key`, on `server`'s own prefix unless `None`, declared once.

        A declared querier per key: a bare `session.get` declares one on every call, which
        costs about as much as the loopback round trip itself.
        """
        route = self._routes.get((key, server))
        if route is None:
            with self._lock:
                route = self._routes.get((key, server))
                if route is None:
                    target = key if server is None else self.keys.on_server(server, key)
                    querier = self.session.declare_querier(target, timeout=self.timeout)
                    route = _Route(querier, target, server or self._addressed(key))
                    self._routes[(key, server)] = route
        return route

    def _get_once(self, route: _Route, payload: bytes | None) -> dict[str, Any]:
        replies = route.querier.get(
            payload=payload, encoding=_ENCODING if payload is not None else None
        )
        for reply in replies:
            with self._lock:
                self.answered[route.server] += 1
            if reply.ok is not None:
                return unpack(reply.ok.payload.to_bytes(), max_bytes=1 << 31)
            raise WireError.from_payload(reply.err.payload.to_bytes())
        raise WireError(ErrorCode.NO_SERVER, f"no skill server answers on {route.key!r}")
