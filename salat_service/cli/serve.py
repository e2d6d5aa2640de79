"""`salat serve`: the skill server over Zenoh, with teleop ingest and retraining."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading

from ..network.config import DEFAULT_ENDPOINT, MODES
from ..network.server import ServeOptions, ServerConfig, serve
from ..skills.retrain import DEFAULT_JOBS
from ..skills.spec import TRAINING_PRIORITIES

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `salat serve`."""
    p = subparsers.add_parser(
        "serve",
        help="serve the skill library over Zenoh (trains skills that have no model yet)",
        description=(
            f"Start a Zenoh peer (default: listening on {DEFAULT_ENDPOINT}, multicast "
            "scouting off), train any skill without a model in the background (those answer "
            "not_trained with progress meanwhile) and answer skill queries until SIGINT/SIGTERM. "
            "The same process takes teleop streams into <data-dir>/demos.sqlite, retrains "
            "skills by their [training] policy or on request (in a spawned process at lower "
            "CPU priority, --train-priority; a candidate is swapped in only if no worse on "
            "held-out demonstrations) and answers define, train, rollback and demos requests."
        ),
    )
    p.add_argument("--data-dir", help="data folder (default $SALAT_HOME or ./.salat)")
    p.add_argument(
        "--store",
        metavar="URL",
        help="where demonstrations, sessions, run-time skill definitions and model versions "
        "live: postgresql://user@host:port/database for a database that replicas share "
        "(Zenoh replication then off; credentials from ~/.pgpass or $PGPASSFILE), or "
        "sqlite:PATH (default $SALAT_STORE, else <data-dir>/demos.sqlite with the versions "
        "in the data folder)",
    )
    p.add_argument("--skills-dir", help="folder of <name>/skill.toml (default: shipped skills/)")
    p.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help=f"endpoint to listen on (repeatable; default {DEFAULT_ENDPOINT})",
    )
    p.add_argument(
        "--connect", action="append", default=[], metavar="ENDPOINT", help="endpoint to connect to"
    )
    p.add_argument("--config", help="a Zenoh JSON5 config file (the options above override it)")
    p.add_argument("--mode", choices=MODES, help="Zenoh mode (default: the config's, else peer)")
    p.add_argument("--namespace", default="salat", help="key namespace (default salat)")
    p.add_argument("--server-id", help="id of the liveliness token (default random)")
    p.add_argument("--workers", type=int, default=2, help="worker threads (default 2)")
    p.add_argument(
        "--queue-size", type=int, default=64, help="waiting queries before overloaded (64)"
    )
    p.add_argument(
        "--client-share",
        type=float,
        default=0.5,
        help="share of the workers that heavy queries (a robot, modes verified and best) may "
        "hold at once, at least one worker: what one client can hold (default 0.5)",
    )
    p.add_argument(
        "--no-train",
        action="store_true",
        help="do not train skills that have no model at start (retraining by policy and on "
        "request still runs)",
    )
    p.add_argument(
        "--train-priority",
        choices=TRAINING_PRIORITIES,
        help="CPU priority of every skill's training process: idle (nice +10 and SCHED_IDLE, "
        "no share of a busy host), low (nice +5) or normal (the server's); default each "
        "skill's [training] priority (low unless set)",
    )
    p.add_argument(
        "--train-jobs",
        type=int,
        default=DEFAULT_JOBS,
        help=f"training runs at once, each of another skill (default {DEFAULT_JOBS})",
    )
    p.add_argument("--no-progress", action="store_true", help="no training progress bar")
    p.add_argument(
        "--replicate",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="share model versions with the other servers on the same keys: announce new "
        "current versions, import theirs, catch up at start (default: on when --trusted-key "
        "is given; without trusted keys it is unauthenticated and says so)",
    )
    p.add_argument(
        "--signing-key",
        metavar="PEM",
        help="this replica's Ed25519 trainer key: signs the versions it makes current "
        "(deploy/make-keys.sh)",
    )
    p.add_argument(
        "--trusted-key",
        action="append",
        default=[],
        metavar="PEM",
        help="a trainer's Ed25519 public key whose signed versions are imported (repeatable)",
    )
    p.add_argument("--log-level", default="INFO", help="logging level (default INFO)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    options = ServeOptions(
        data_dir=args.data_dir,
        store=args.store,
        skills_dir=args.skills_dir,
        listen=tuple(args.listen),
        connect=tuple(args.connect),
        config_file=args.config,
        mode=args.mode,
        train=not args.no_train,
        progress=not args.no_progress,
        replicate=args.replicate,
        signing_key=args.signing_key,
        trusted_keys=tuple(args.trusted_key),
        train_priority=args.train_priority,
        train_jobs=args.train_jobs,
        server=ServerConfig(
            namespace=args.namespace,
            server_id=args.server_id,
            workers=args.workers,
            queue_size=args.queue_size,
            client_share=args.client_share,
        ),
    )
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    serve(options, stop)
    # Everything is closed, training processes are terminated and every file is written
    # (model versions atomically) by now. Leave without interpreter teardown: with torch
    # loaded it takes 0.3 s idle and seconds on a loaded machine.
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)
