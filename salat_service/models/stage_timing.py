"""Seconds per epoch of SALaT's training stages, on demonstrations of a given shape.

    python -m salat_service.models.stage_timing --frames 3 --demos 50 --steps 30

fits a SALaT model on random-walk demonstrations of that shape with a fixed number of
epochs per stage (no early stopping) and prints, per stage, the wall-clock and CPU
seconds per epoch (CPU: this process's, which a busy machine inflates less than the wall
clock) and the minor page faults per epoch (memory the kernel handed the process anew).
An epoch's cost depends on the shapes and settings, not on the data. The module
uses only the public model API, so that the same file times an older checkout:
`PYTHONPATH=<checkout> python salat_service/models/stage_timing.py`.
"""

from __future__ import annotations

import argparse
import resource
import time
from collections.abc import Sequence

import numpy as np

from salat_service.models import Progress, make_model

__all__ = ["stage_seconds"]


def stage_seconds(
    n_frames: int, n_demos: int, n_steps: int, epochs: int, settings: dict
) -> dict[str, tuple[int, float, float, float]]:
    """Epochs, wall / CPU seconds and minor page faults per epoch of each stage of a fit.

    Args:
        n_frames: K.
        n_demos: N.
        n_steps: T.
        epochs: Epochs of every stage (flow, attention, joint), none stopped early.
        settings: Further SALaT settings (e.g. `restarts`, `threads`).

    Returns:
        Stage name → (epochs timed, wall seconds, CPU seconds and minor page faults per
        epoch), from the stage's first progress event to its last.
    """
    rng = np.random.default_rng(0)
    x = np.cumsum(rng.normal(size=(n_demos, n_steps, 2)), axis=1)
    A = np.tile(np.eye(2), (n_demos, n_frames, 1, 1))
    b = rng.normal(size=(n_demos, n_frames, 2))
    marks: dict[str, list[tuple[int, float, float, int]]] = {}

    def mark(event: Progress) -> None:
        faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        marks.setdefault(event.stage, []).append(
            (event.step, time.perf_counter(), time.process_time(), faults)
        )

    every = {"flow_epochs": epochs, "attention_epochs": epochs, "joint_epochs": epochs}
    model = make_model("salat", **every, patience=epochs + 1, **settings)
    model.fit(x, A, b, progress=mark)
    out = {}
    for stage, events in marks.items():
        (s0, *first), (s1, *last) = events[0], events[-1]
        if s1 > s0:
            per_epoch = ((end - start) / (s1 - s0) for start, end in zip(first, last, strict=True))
            out[stage] = (s1 - s0, *per_epoch)
    return out


def main(argv: Sequence[str] | None = None) -> None:
    """Print the seconds per epoch of each stage (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=3, help="K (default 3)")
    parser.add_argument("--demos", type=int, default=50, help="N (default 50)")
    parser.add_argument("--steps", type=int, default=30, help="T (default 30)")
    parser.add_argument("--epochs", type=int, default=200, help="epochs per stage (200)")
    parser.add_argument("--restarts", type=int, default=3, help="training runs (default 3)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = parser.parse_args(argv)
    settings = {"restarts": args.restarts, "threads": args.threads}
    timed = stage_seconds(args.frames, args.demos, args.steps, args.epochs, settings)
    print(f"K={args.frames} N={args.demos} T={args.steps} restarts={args.restarts}")
    for stage, (n, wall, cpu, faults) in timed.items():
        print(
            f"{stage:20s} {n:5d} epochs  {wall:.4f} s/epoch wall  {cpu:.4f} s/epoch CPU  "
            f"{faults:7.0f} page faults/epoch"
        )


if __name__ == "__main__":
    main()
