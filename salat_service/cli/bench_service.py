"""`salat bench service`: query latency in-process vs through Zenoh, and throughput.

One run, side by side on this machine: the same `SkillService.generate` called directly
and through a `salat serve` server in a second (spawned) process over
`tcp/127.0.0.1`, for a planar skill without IK (its mean, and mode `verified` with the
server's default budget and seed: an answer that passed the skill's check, or the error
`no_valid_trajectory`), and for `profile_transfer` with Panda IK (T = 100); then answers
per second with several concurrent clients, each its own Zenoh session.

What the server adds to Zenoh itself is measured in the same run: a raw Zenoh echo
queryable in a third (spawned) process, answering from its callback a request and a reply
of the planar mean's sizes, against the planar mean through the server, `--rounds` rounds
of `--n` queries each, alternating; each is reported as the median of the rounds' p50s.
Between them, the same request sent to the server as bytes packed once, its reply's
bytes not decoded ("bytes only"): the server's part without the client's. Last, where a
round trip goes: each phase of the echo's and of the planar mean's queries timed apart
(building and packing the request, sending it, waiting for the reply, of that the
service's own compute as the reply states it, decoding the reply).

Models come from `--data-dir` when it holds a version of the skill; otherwise the bench
trains one into a temporary folder with `--kind` (default `tpgmm`, seconds to fit; the
service overhead, not the model, is what this measures) and says so in the table.
"""

from __future__ import annotations

import argparse
import multiprocessing
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError
from ..network.config import free_port
from ..network.wire import ENCODING, GenerateReply, GenerateRequest, WireError, pack, unpack
from ..skills.sources import training_demos
from ..skills.training import train_skill

__all__ = ["BenchRow", "PhaseRow", "format_table", "register", "run_service_bench"]


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `salat bench service`."""
    p = subparsers.add_parser(
        "service", help="query latency in-process vs through Zenoh, and throughput"
    )
    p.add_argument("--data-dir", help="use trained models from here when it has them")
    p.add_argument("--kind", default="tpgmm", help="model kind to train when none is stored")
    p.add_argument("--planar", default="docker", help="planar skill (no IK) to measure")
    p.add_argument("--n", type=int, default=400, help="queries per latency case (default 400)")
    p.add_argument("--n-ik", type=int, default=100, help="queries of the IK case (default 100)")
    p.add_argument("--clients", type=int, default=8, help="concurrent clients (default 8)")
    p.add_argument("--seconds", type=float, default=3.0, help="throughput window (default 3)")
    p.add_argument("--rounds", type=int, default=5, help="rounds of raw echo vs server (default 5)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    rows, phases, notes = run_service_bench(
        data_dir=args.data_dir,
        kind=args.kind,
        planar=args.planar,
        n=args.n,
        n_ik=args.n_ik,
        clients=args.clients,
        seconds=args.seconds,
        rounds=args.rounds,
        log=print,
    )
    print(format_table(rows, notes, phases))
    return 0


@dataclass(frozen=True)
class BenchRow:
    """One line of the table.

    Attributes:
        case: What was asked (skill, IK or not, T).
        path: `in-process` or `zenoh` (with the number of clients).
        p50_ms: Median latency [ms].
        p99_ms: 99th percentile latency [ms].
        rate: Answers per second.
        errors: Error replies by code (e.g. `unreachable` when IK cannot follow the
            model's trajectory, `no_valid_trajectory` when a verified search found none:
            answers of the service, not failures of it).
        rounds: For a row of several rounds, each round's p50 [ms]; `p50_ms` and `p99_ms`
            are then the medians of the rounds'.
    """

    case: str
    path: str
    p50_ms: float
    p99_ms: float
    rate: float
    errors: Mapping[str, int] = field(default_factory=dict)
    rounds: tuple[float, ...] = ()


# The phases of one round trip, in the order a query goes through them (`_phased`).
PHASES = ("request", "send", "wait", "compute", "decode", "whole")


@dataclass(frozen=True)
class PhaseRow:
    """Where the round trips of one path went.

    Attributes:
        path: What was asked, and of whom.
        p50_us: Per phase of `PHASES`, the p50 over the queries [µs]: `request` builds
            and packs the request, `send` is Zenoh's `get` until it returns, `wait` until
            the reply arrives, `compute` the service's own part of that wait (the reply's
            `compute_ms`), `decode` the reply's bytes to a `GenerateReply`, `whole` their
            sum; a phase the path does not have is absent.
        beyond_us: p50 of each query's `wait − compute` [µs]: the wait without the
            service's compute.
    """

    path: str
    p50_us: Mapping[str, float]
    beyond_us: float


def _phased(
    querier: Any,
    encoding: Any,
    payload_of: Callable[[int], bytes],
    decode: Callable[[Any], float | None],
    n: int,
) -> tuple[dict[str, float], float]:
    """Time `n` queries phase by phase: the p50 of each phase and of `wait − compute` [µs].

    `decode` turns the first reply into its answer and returns the service's compute
    [ms] (`None` for the echo, which has none).
    """
    stamps: dict[str, list[float]] = {name: [] for name in PHASES}
    beyond: list[float] = []
    clock = time.perf_counter
    for i in range(n):
        t0 = clock()
        payload = payload_of(i)
        t1 = clock()
        replies = querier.get(payload=payload, encoding=encoding)
        t2 = clock()
        reply = next(iter(replies), None)
        t3 = clock()
        if reply is None:
            raise WireError("no_server", "no answer to a timed query")
        compute_ms = decode(reply)
        t4 = clock()
        stamps["request"].append((t1 - t0) * 1e6)
        stamps["send"].append((t2 - t1) * 1e6)
        stamps["wait"].append((t3 - t2) * 1e6)
        stamps["decode"].append((t4 - t3) * 1e6)
        stamps["whole"].append((t4 - t0) * 1e6)
        if compute_ms is not None:
            stamps["compute"].append(compute_ms * 1e3)
            beyond.append((t3 - t2) * 1e6 - compute_ms * 1e3)
    p50 = {name: float(np.median(v)) for name, v in stamps.items() if v}
    return p50, float(np.median(beyond)) if beyond else p50["wait"]


def _reply_bytes(answer: Any) -> bytes:
    """A Zenoh reply's payload, or the server's error raised."""
    if answer.ok is None:
        raise WireError.from_payload(answer.err.payload.to_bytes())
    return answer.ok.payload.to_bytes()


def _row(case: str, path: str, latencies: list[float], elapsed: float, errors: Counter) -> BenchRow:
    """Latencies [s] → a row with p50/p99 [ms] and the rate over `elapsed` [s].

    Latencies and the rate count successful answers only; `_timed` makes sequential
    calls, so for one client the rate is about 1 / mean latency.
    """
    lat = np.asarray(latencies) * 1e3
    p50, p99 = np.percentile(lat, [50, 99]) if len(lat) else (np.nan, np.nan)
    return BenchRow(case, path, float(p50), float(p99), len(lat) / elapsed, dict(errors))


def _timed(call: Callable[[int], Any], n: int) -> tuple[list[float], float, int]:
    latencies: list[float] = []
    errors: Counter = Counter()
    start = time.perf_counter()
    for i in range(n):
        t = time.perf_counter()
        try:
            call(i)
            latencies.append(time.perf_counter() - t)
        except WireError as exc:
            errors[exc.code.value] += 1
    return latencies, time.perf_counter() - start, errors


def _rounds_row(case: str, path: str, rounds: list[tuple[list[float], float, Counter]]) -> BenchRow:
    """Rounds of `_timed` → a row of the rounds' median p50 and p99, each round's p50."""
    per_round = [_row(case, path, *r) for r in rounds]
    answers = sum(len(lat) for lat, _, _ in rounds)
    return BenchRow(
        case,
        path,
        float(np.median([r.p50_ms for r in per_round])),
        float(np.median([r.p99_ms for r in per_round])),
        answers / sum(elapsed for _, elapsed, _ in rounds),
        dict(sum((e for _, _, e in rounds), Counter())),
        tuple(r.p50_ms for r in per_round),
    )


def _echo_main(endpoint: str, stop: Any, reply_bytes: int) -> None:
    """A raw Zenoh echo: `bench/echo` answers `reply_bytes` bytes from its callback."""
    import zenoh

    from ..network.config import session_config, wait_until_set

    reply = bytes(reply_bytes)

    def on_query(query: zenoh.Query) -> None:
        try:
            with query:
                query.reply(query.key_expr, reply)
        except Exception:  # a client gone meanwhile: nothing to answer
            pass

    with zenoh.open(session_config(listen=[endpoint])) as session:
        echo = session.declare_queryable("bench/echo", on_query, complete=True)
        wait_until_set(stop)
        echo.undeclare()


def _server_main(options: Any, stop: Any) -> None:
    from ..network.server import serve

    serve(options, stop)


def _prepare(
    data_dir: str | None, kind: str, names: list[str], work: Path, log: Callable[[str], None]
) -> tuple[Any, list[str]]:
    """A library in `work` holding a current version of every skill, and notes on them."""
    from ..skills.library import SkillLibrary
    from ..skills.spec import load_skills

    shipped = load_skills()
    specs = {name: shipped[name] for name in names}
    library = SkillLibrary(specs, work)
    stored = SkillLibrary(specs, data_dir) if data_dir else None
    notes = []
    for name in names:
        if stored is not None and name not in stored.untrained():
            mv = stored.current(name)
            library.add_version(name, mv.model, dict(mv.meta))
            notes.append(f"{name}: {mv.model.kind} v{mv.version} from {data_dir}")
            continue
        log(f"training {name} ({kind}) for the bench ...")
        spec = shipped[name].trained_as(kind)
        mv = library.add_version(name, train_skill(spec, training_demos(spec)[0]))
        notes.append(f"{name}: {kind} trained for the bench")
    return library, notes


def run_service_bench(
    *,
    data_dir: str | None = None,
    kind: str = "tpgmm",
    planar: str = "docker",
    n: int = 400,
    n_ik: int = 100,
    clients: int = 8,
    seconds: float = 3.0,
    rounds: int = 5,
    log: Callable[[str], None] = lambda _: None,
) -> tuple[list[BenchRow], list[PhaseRow], list[str]]:
    """Measure; returns the table rows, where the round trips went, and notes on the models.

    Args:
        data_dir: Use the versions stored here when there are any.
        kind: Model kind to train for skills without a stored version.
        planar: The planar skill of the no-IK cases.
        n: Queries per no-IK latency case.
        n_ik: Queries of the IK latency cases.
        clients: Concurrent clients of the throughput case.
        seconds: Length of the throughput window [s].
        rounds: Rounds of the raw echo against the planar mean through the server.
        log: Progress messages.
    """
    import zenoh

    from ..core.queries import sample_queries
    from ..network.client import SkillClient
    from ..network.config import session_config
    from ..network.server import ServeOptions, ServerConfig
    from ..network.service import SkillService
    from ..tasks import profile

    if min(n, n_ik, clients, rounds) < 1 or seconds <= 0:
        raise ConfigError("--n, --n-ik, --clients and --rounds must be positive, --seconds > 0")
    names = [planar, "profile_transfer"]
    with tempfile.TemporaryDirectory(prefix="salat-bench-") as tmp:
        library, notes = _prepare(data_dir, kind, names, Path(tmp), log)
        spec = library.spec(planar)
        if spec.dim != 2:
            raise ConfigError(f"--planar {planar!r} is not a planar skill")
        planar_params = [spec.task.split_row(r) for r in sample_queries(planar, "train", 64, 0)]
        planar_params = [{k: v[0] for k, v in p.items()} for p in planar_params]
        prof_params = [{"source": r[:3], "goal": r[3:]} for r in profile.train_queries()]
        case_planar = f"{planar} (T={spec.n_steps}, no IK)"
        case_verified = f"{planar} (T={spec.n_steps}, verified, no IK)"
        case_ik = "profile_transfer + Panda IK (T=100)"

        service = SkillService(library)
        service.robots.get("panda")
        rows: list[BenchRow] = []

        def local_planar(i: int) -> Any:
            return service.generate(planar, GenerateRequest(planar_params[i % 64], mode="mean"))

        def local_verified(i: int) -> Any:
            req = GenerateRequest(planar_params[i % 64], mode="verified")
            return service.generate(planar, req)

        def local_ik(i: int) -> Any:
            req = GenerateRequest(prof_params[i % 8], robot="panda", n_steps=100, mode="mean")
            return service.generate("profile_transfer", req)

        log("in-process ...")
        _timed(local_planar, 20), _timed(local_ik, 2)  # warm-up: lazy imports, caches
        _timed(local_verified, 4)
        rows.append(_row(case_planar, "in-process", *_timed(local_planar, n)))
        rows.append(_row(case_verified, "in-process", *_timed(local_verified, n)))
        rows.append(_row(case_ik, "in-process", *_timed(local_ik, n_ik)))

        endpoint = f"tcp/127.0.0.1:{free_port()}"
        options = ServeOptions(
            data_dir=tmp,
            listen=(endpoint,),
            train=False,
            progress=False,
            server=ServerConfig(queue_size=1024),
        )
        # The echo's request and reply: the planar mean's, as they travel.
        request = pack(GenerateRequest(planar_params[0], mode="mean").to_message())
        reply_bytes = len(pack(local_planar(0).to_message()))
        echo_endpoint = f"tcp/127.0.0.1:{free_port()}"
        ctx = multiprocessing.get_context("spawn")
        stop = ctx.Event()
        proc = ctx.Process(target=_server_main, args=(options, stop), daemon=True)
        proc.start()
        echo = ctx.Process(target=_echo_main, args=(echo_endpoint, stop, reply_bytes), daemon=True)
        echo.start()
        try:
            client = SkillClient.when_ready(
                wait=60, alive=proc.is_alive, connect=[endpoint], timeout=30
            )
            with client:

                def remote_planar(i: int) -> Any:
                    return client.generate(planar, planar_params[i % 64], mode="mean")

                def remote_verified(i: int) -> Any:
                    return client.generate(planar, planar_params[i % 64], mode="verified")

                def remote_ik(i: int) -> Any:
                    return client.generate(
                        "profile_transfer",
                        prof_params[i % 8],
                        robot="panda",
                        n_steps=100,
                        mode="mean",
                    )

                log("through Zenoh ...")
                _timed(remote_planar, 20), _timed(remote_ik, 2), _timed(remote_verified, 4)
                rows.append(_row(case_planar, "zenoh, 1 client", *_timed(remote_planar, n)))
                rows.append(_row(case_verified, "zenoh, 1 client", *_timed(remote_verified, n)))
                rows.append(_row(case_ik, "zenoh, 1 client", *_timed(remote_ik, n_ik)))
                case_echo = f"raw Zenoh echo ({len(request)} B in, {reply_bytes} B out)"
                config = session_config(mode="client", connect=[echo_endpoint])
                with zenoh.open(config) as session:
                    querier = session.declare_querier("bench/echo", timeout=30)

                    def raw_echo(_i: int) -> Any:
                        for answer in querier.get(payload=request):
                            return answer.ok.payload.to_bytes()
                        raise WireError("no_server", "the echo did not answer")

                    # The server without the client's encoding and decoding: the request
                    # packed once, the reply's bytes not decoded.
                    encoding = zenoh.Encoding(ENCODING)
                    to_server = client.session.declare_querier(
                        client.keys.generate(planar), timeout=30
                    )

                    def raw_server(_i: int) -> Any:
                        for answer in to_server.get(payload=request, encoding=encoding):
                            return _reply_bytes(answer)
                        raise WireError("no_server", "the server did not answer")

                    def echo_payload(_i: int) -> bytes:
                        return request

                    def planar_payload(i: int) -> bytes:
                        return pack(
                            GenerateRequest(planar_params[i % 64], mode="mean").to_message()
                        )

                    def echo_reply(answer: Any) -> None:
                        answer.ok.payload.to_bytes()

                    def planar_reply(answer: Any) -> float:
                        message = unpack(_reply_bytes(answer), max_bytes=1 << 31)
                        return GenerateReply.from_message(message).compute_ms

                    log(f"raw Zenoh echo against the server, {rounds} rounds ...")
                    _timed(raw_echo, 20), _timed(raw_server, 20)
                    echoes, bytes_only, served = [], [], []
                    for _ in range(rounds):
                        echoes.append(_timed(raw_echo, n))
                        bytes_only.append(_timed(raw_server, n))
                        served.append(_timed(remote_planar, n))
                    log("the phases of a round trip ...")
                    phases = [
                        PhaseRow(
                            case_echo, *_phased(querier, encoding, echo_payload, echo_reply, n)
                        ),
                        PhaseRow(
                            f"{case_planar}, mean through the server",
                            *_phased(to_server, encoding, planar_payload, planar_reply, n),
                        ),
                    ]
                    querier.undeclare()
                    to_server.undeclare()
                case_bytes = f"{planar} (T={spec.n_steps}, no IK), bytes only"
                path_rounds = f"zenoh, 1 client, median of {rounds} rounds"
                rows.append(_rounds_row(case_echo, path_rounds, echoes))
                rows.append(_rounds_row(case_bytes, path_rounds, bytes_only))
                rows.append(_rounds_row(case_planar, path_rounds, served))
            log(f"{clients} concurrent clients for {seconds:g} s ...")
            rows.append(_concurrent(endpoint, planar, planar_params, case_planar, clients, seconds))
        finally:
            stop.set()
            for p in (proc, echo):
                p.join(10)
                if p.is_alive():
                    p.kill()
    return rows, phases, notes


def _concurrent(
    endpoint: str, skill: str, params: list[dict], case: str, clients: int, seconds: float
) -> BenchRow:
    from ..network.client import SkillClient

    sessions = [SkillClient(connect=[endpoint], timeout=30) for _ in range(clients)]
    latencies: list[list[float]] = [[] for _ in sessions]
    errors = [Counter() for _ in range(clients)]
    barrier = threading.Barrier(clients + 1)
    deadline = [0.0]

    def loop(k: int) -> None:
        barrier.wait()
        i = k
        while time.perf_counter() < deadline[0]:
            t = time.perf_counter()
            try:
                sessions[k].generate(skill, params[i % len(params)], mode="mean")
                latencies[k].append(time.perf_counter() - t)
            except WireError as exc:
                errors[k][exc.code.value] += 1
            i += clients

    threads = [threading.Thread(target=loop, args=(k,)) for k in range(clients)]
    try:
        for t in threads:
            t.start()
        deadline[0] = time.perf_counter() + seconds
        start = time.perf_counter()
        barrier.wait()
        for t in threads:
            t.join()
        elapsed = time.perf_counter() - start
    finally:
        for c in sessions:
            c.close()
    flat = [x for lat in latencies for x in lat]
    return _row(case, f"zenoh, {clients} clients", flat, elapsed, sum(errors, Counter()))


def format_table(rows: list[BenchRow], notes: list[str], phases: Sequence[PhaseRow] = ()) -> str:
    """The markdown table, the added Zenoh latency, where round trips went, and the notes."""
    lines = [
        "| case | path | p50 [ms] | p99 [ms] | answers/s | error replies |",
        "| --- | --- | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        lines.append(
            f"| {r.case} | {r.path} | {r.p50_ms:.3f} | {r.p99_ms:.3f} | {r.rate:.0f} | "
            f"{', '.join(f'{n} {c}' for c, n in sorted(r.errors.items())) or 0} |"
        )
    local = {r.case: r.p50_ms for r in rows if r.path == "in-process"}
    lines.append("")
    for r in rows:
        if r.path == "zenoh, 1 client" and r.case in local:
            lines.append(f"Zenoh adds {r.p50_ms - local[r.case]:.3f} ms to the p50 of {r.case}.")
    echo = next((r for r in rows if r.case.startswith("raw Zenoh echo")), None)
    for r in rows:
        if echo is not None and r.rounds and r is not echo:
            lines.append(
                f"Through the server, {r.case} is {r.p50_ms - echo.p50_ms:.3f} ms above the raw "
                f"echo at the p50 ({r.path}; p50 of each round: "
                + ", ".join(f"{x:.3f}" for x in r.rounds)
                + " ms; echo's: "
                + ", ".join(f"{x:.3f}" for x in echo.rounds)
                + " ms)."
            )
    lines += _format_phases(phases)
    lines += [f"Models: {note}." for note in notes]
    return "\n".join(lines)


def _format_phases(phases: Sequence[PhaseRow]) -> list[str]:
    """The table of `PhaseRow`s, and what the server and the client add to the echo's."""
    if not phases:
        return []
    lines = [
        "",
        "Where a round trip goes (p50 of each phase [µs]):",
        "",
        "| path | " + " | ".join(PHASES) + " | wait − compute |",
        "| --- |" + " ---: |" * (len(PHASES) + 1),
    ]
    for p in phases:
        cells = [f"{p.p50_us[k]:.1f}" if k in p.p50_us else "–" for k in PHASES]
        lines.append(f"| {p.path} | " + " | ".join(cells) + f" | {p.beyond_us:.1f} |")
    echo, *served = phases
    for p in served:
        own = sum(p.p50_us[k] for k in ("request", "send", "decode"))
        echo_own = sum(echo.p50_us.get(k, 0.0) for k in ("request", "send", "decode"))
        lines.append(
            f"\n{p.path}: the server's side of the wait beyond the service's compute is "
            f"{p.beyond_us - echo.p50_us['wait']:.1f} µs more than the echo's wait; the "
            f"client's own steps take {own:.1f} µs against the echo's {echo_own:.1f} µs."
        )
    return lines
