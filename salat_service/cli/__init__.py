"""The `salat` command line: one thin module per verb, each a wrapper over library functions.

Every module `salat_service/cli/<verb>.py` defines `register(subparsers)`, which adds its
parser and sets `func(args) -> int`. Modules named `bench_<what>.py` register under
`salat bench <what>`. Modules are discovered, so adding a verb touches no other file;
`python -m salat_service.cli` runs the same entry point as `salat`.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from collections.abc import Sequence

from ..errors import SalatError

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    """The full `salat` parser with every discovered verb."""
    from .. import __version__

    parser = argparse.ArgumentParser(prog="salat", description="SALaT robot skill server")
    parser.add_argument("--version", action="version", version=f"salat-service {__version__}")
    verbs = parser.add_subparsers(dest="verb", metavar="VERB", required=True)
    bench = verbs.add_parser("bench", help="benchmarks (docker success rates, service latency)")
    benches = bench.add_subparsers(dest="bench", metavar="WHAT", required=True)
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if info.name.startswith("_"):  # __main__ and private helpers are not verbs
            continue
        module = importlib.import_module(f"{__name__}.{info.name}")
        target = benches if info.name.startswith("bench_") else verbs
        module.register(target)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `salat` console script."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except SalatError as exc:
        print(f"salat: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
