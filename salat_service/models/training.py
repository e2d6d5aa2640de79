"""Training the torch networks of the SALiT and SALaT models.

A training run is deterministic for a given seed and thread count: it runs inside a
`torch_session`, and each of its stages (flows, attention, joint) is one call of `train`,
full-batch Adam with a cosine learning-rate decay and early stopping on the loss. The
runs of one model (`restarts`) start from the seeds of `restart_seed`, and their progress
events are told apart by `tagged_progress`. A network's weights travel as named numpy
arrays (`module_arrays`, `load_module_arrays`): into model files, and into the snapshots
that keep the best run.
"""

from __future__ import annotations

import copy
import ctypes
import functools
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager

import numpy as np
import torch

from ..errors import InputError
from .base import Progress, ProgressCallback

__all__ = [
    "keep_freed_memory",
    "load_module_arrays",
    "module_arrays",
    "restart_seed",
    "run_axes",
    "stack_buffers",
    "stack_runs",
    "tagged_progress",
    "torch_dtype",
    "torch_session",
    "train",
    "unstack_runs",
]


def torch_dtype(name: str) -> torch.dtype:
    """The torch dtype of a config's `dtype` name (`salat_config.DTYPES`)."""
    return getattr(torch, name)


# mallopt's parameters (glibc's malloc.h) and the largest mmap threshold it accepts on a
# 64-bit machine (half its 64 MiB heap size).
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_MMAP_THRESHOLD_MAX = 32 * 2**20
_TRIM_THRESHOLD = 2**30


@functools.cache
def keep_freed_memory() -> bool:
    """Let this process reuse the memory of freed tensors below 32 MiB (glibc), for good.

    An epoch allocates and frees the same buffers of a few MiB again and again (the
    recurrences' gates and gradients). By default glibc returns such blocks to the kernel
    when they are freed, so every epoch page-faults them in again, zeroed by the kernel:
    about 8 000 minor faults per docker-obstacle flow epoch, which took 0.080 s with them
    and 0.051 s without (`stage_timing`; docs/benchmarks.md, "Training speed"). With these
    settings the blocks stay on the heap and are reused, and the heap is not trimmed below
    1 GiB of free memory: the process keeps its peak heap. Numbers are computed exactly as
    before (torch aligns its buffers itself).

    Returns:
        Whether the C library took the settings: False where it is not glibc.
    """
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # not glibc (e.g. musl): its defaults stay
        return False
    took = mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_MAX) == 1
    return mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD) == 1 and took


@contextmanager
def torch_session(threads: int, seed: int) -> Iterator[None]:
    """Seed torch's generator and set its thread count, restoring both afterwards.

    A training process keeps freed memory for reuse from then on (`keep_freed_memory`).
    """
    keep_freed_memory()
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            yield
    finally:
        torch.set_num_threads(old)


def train(
    parameters: list[torch.nn.Parameter],
    loss_fn: Callable[[], torch.Tensor],
    *,
    epochs: int,
    lr: float,
    patience: int,
    tol: float,
    stage: str,
    progress: ProgressCallback,
    run_axes: list[int] | None = None,
    narrow: Callable[[list[int]], None] | None = None,
) -> np.ndarray:
    """Full-batch Adam with cosine decay and early stopping, for R runs at once.

    The runs' weights lie side by side in `parameters` (`stack_runs`): run r's part of
    a parameter is chunk r of R equal chunks along its axis in `run_axes`. Each run
    stops on its own loss: once it stops, its weights are put back as they were at that
    epoch when the stage ends, and its loss no longer reaches the gradient, so each run
    ends as it would have trained alone. The stage ends when every run has stopped.

    With `narrow`, a stopped run also leaves the batch, so that the epochs after cost
    only the runs still training: the weights (and Adam's moments) keep only their
    parts, and `narrow(runs)` is called with the runs now in the batch, in order, so
    that `loss_fn` computes their losses only (its buffers and inputs narrowed alike).
    When the stage ends the weights hold every run again and `narrow(range(R))` is
    called. The float rounding of a batched product can depend on the batch's size, so
    this moves the models by rounding, not by what they learn.

    Args:
        parameters: The weights to train.
        loss_fn: The loss of each run on all the training data, `(R,)` (a scalar for one
            run), recomputed every epoch; runs must not share weights.
        epochs: Most epochs; the learning rate decays from `lr` to 1 % of it over them.
        lr: Initial learning rate.
        patience: Stop a run after this many epochs without a relative improvement of
            `tol`.
        tol: Relative loss improvement that counts as progress.
        stage: The stage's name in progress events and errors, e.g. `"flow"`.
        progress: Called every `max(1, epochs // 100)` epochs and at the last one, with
            the mean loss of the runs still training.
        run_axes: The runs' axis of each parameter; `None` for one run.
        narrow: Called with the runs left in the batch when runs stop (see above).

    Returns:
        `(R,)` each run's loss at its last epoch.

    Raises:
        InputError: A training run's loss became NaN or infinite.
    """
    pairs = list(zip(parameters, run_axes or [0] * len(parameters), strict=True))
    opt = _Adam(parameters)
    every = max(1, epochs // 100)
    best: list[float] = []
    since: list[int] = []
    kept: dict[int, list[torch.Tensor]] = {}  # stopped run → its weights at that epoch
    final: list[float] = []
    batch: list[int] = []  # the runs whose parts the weights hold, in order
    mask: torch.Tensor | None = None
    for step, rate in enumerate(_cosine_rates(lr, epochs), start=1):
        opt.zero_grad()
        losses = loss_fn().reshape(-1)
        values = losses.tolist()
        if step == 1:
            n = len(values)
            best, since, final = [math.inf] * n, [0] * n, [math.nan] * n
            batch, mask = list(range(n)), torch.ones(n, dtype=losses.dtype)
        loss_of = dict(zip(batch, values, strict=True))
        active = [r for r in batch if r not in kept]
        for r in active:
            if not math.isfinite(loss_of[r]):
                raise InputError(
                    f"{stage} training diverged at epoch {step} (loss {loss_of[r]}); "
                    "check the demonstrations or lower the learning rate"
                )
        (losses * mask).sum().backward()
        opt.step(rate)
        stopped = []
        for r in active:
            final[r] = loss_of[r]
            if step == 1 or loss_of[r] < best[r] - tol * max(1.0, abs(best[r])):
                best[r], since[r] = loss_of[r], 0
            else:
                since[r] += 1
            if since[r] >= patience:
                stopped.append(r)
        done = len(stopped) == len(active) or step == epochs
        for r in [] if done else stopped:  # the last runs to stop end the stage as they are
            kept[r] = [_run_part(p, axis, batch.index(r), len(batch)).clone() for p, axis in pairs]
            mask[batch.index(r)] = 0.0
        if step % every == 0 or done:
            progress(Progress(stage, step, epochs, float(np.mean([loss_of[r] for r in active]))))
        if done:
            break
        if narrow is not None and stopped:
            # The last graph holds the weights' gradient accumulators, which know their
            # old shapes: drop it before the weights change shape.
            del losses
            keep = [r for r in batch if r not in kept]
            _narrow_weights(pairs, opt, batch, keep)
            batch, mask = keep, torch.ones(len(keep), dtype=mask.dtype)
            narrow(list(batch))
    _put_back(pairs, kept, batch, len(final))
    if narrow is not None and len(batch) < len(final):
        narrow(list(range(len(final))))
    return np.array(final)


def _narrow_weights(
    pairs: list[tuple[torch.nn.Parameter, int]], opt: _Adam, batch: list[int], keep: list[int]
) -> None:
    """Keep only the parts of `keep`'s runs in the weights and Adam's moments."""

    def only(t: torch.Tensor, axis: int) -> torch.Tensor:
        return torch.cat([_run_part(t, axis, batch.index(r), len(batch)) for r in keep], axis)

    for i, (p, axis) in enumerate(pairs):
        p.data = only(p, axis)
        opt.exp_avg[i] = only(opt.exp_avg[i], axis)
        opt.exp_avg_sq[i] = only(opt.exp_avg_sq[i], axis)


def _put_back(
    pairs: list[tuple[torch.nn.Parameter, int]],
    kept: dict[int, list[torch.Tensor]],
    batch: list[int],
    runs: int,
) -> None:
    """Every run's weights side by side again: the stopped runs' as they stopped."""
    for i, (p, axis) in enumerate(pairs):
        p.data = torch.cat(
            [
                kept[r][i] if r in kept else _run_part(p, axis, batch.index(r), len(batch))
                for r in range(runs)
            ],
            dim=axis,
        )


class _Adam:
    """`torch.optim.Adam` with its defaults, the same arithmetic in the same order.

    Betas (0.9, 0.999), eps 1e-8, no weight decay, as torch's single-tensor path computes
    them on the CPU: the same models, bit for bit (`tests/models/test_training.py`). Its
    own, because `torch.optim.Optimizer` imports `torch._dynamo` on construction, which
    takes seconds in every training process (docs/benchmarks.md, "Training speed").

    Args:
        parameters: The weights to update.
    """

    _BETA1, _BETA2, _EPS = 0.9, 0.999, 1e-8

    def __init__(self, parameters: list[torch.nn.Parameter]) -> None:
        self.parameters = parameters
        self.exp_avg = [torch.zeros_like(p) for p in parameters]
        self.exp_avg_sq = [torch.zeros_like(p) for p in parameters]
        self.steps = [0] * len(parameters)  # updates of each, as torch counts them

    def zero_grad(self) -> None:
        """Drop the gradients (as `set_to_none=True`): the next backward pass writes anew."""
        for p in self.parameters:
            p.grad = None

    @torch.no_grad()
    def step(self, lr: float) -> None:
        """One update with learning rate `lr` from the gradients in `.grad`.

        A weight without a gradient is left as it is, its step not counted, as in torch.
        """
        for i, (p, m, v) in enumerate(
            zip(self.parameters, self.exp_avg, self.exp_avg_sq, strict=True)
        ):
            grad = p.grad
            if grad is None:
                continue
            self.steps[i] += 1
            # torch counts steps in a float tensor and reads them back as a Python float.
            step = float(self.steps[i])
            step_size = lr / (1 - self._BETA1**step)
            correction2_sqrt = (1 - self._BETA2**step) ** 0.5
            m.lerp_(grad, 1 - self._BETA1)
            v.mul_(self._BETA2).addcmul_(grad, grad, value=1 - self._BETA2)
            denom = (v.sqrt() / correction2_sqrt).add_(self._EPS)
            p.addcdiv_(m, denom, value=-step_size)


def _cosine_rates(lr: float, epochs: int) -> Iterator[float]:
    """The learning rate of each epoch: cosine decay from `lr` to 1 % of it.

    `torch.optim.lr_scheduler.CosineAnnealingLR(T_max=epochs, eta_min=0.01 * lr)`'s
    recursive form, the same floats: each rate from the one before.
    """
    eta_min = 0.01 * lr
    for epoch in range(1, epochs + 1):
        yield lr
        lr = (1 + math.cos(math.pi * epoch / epochs)) / (
            1 + math.cos(math.pi * (epoch - 1) / epochs)
        ) * (lr - eta_min) + eta_min


def _run_part(p: torch.Tensor, axis: int, run: int, runs: int) -> torch.Tensor:
    """Run `run`'s part of a parameter of `runs` runs (a view)."""
    return p.detach().chunk(runs, dim=axis)[run]


def stack_runs(
    modules: Sequence[torch.nn.Module], group_axes: Mapping[str, int]
) -> torch.nn.Module:
    """The networks of several training runs as one module, their groups side by side.

    Args:
        modules: R modules of one class and shape whose weights and buffers are grouped
            (independent networks, e.g. one per frame, along an axis).
        group_axes: The group axis of each weight and buffer, by its attribute name.

    Returns:
        A copy of `modules[0]` whose every weight and buffer is the concatenation of the
        R modules' along its group axis, run-major; its groups compute what the R
        modules' do (`unstack_runs` puts the trained weights back).
    """
    stacked = copy.deepcopy(modules[0])
    for name, _ in list(stacked.named_parameters()):
        whole = torch.cat([m.get_parameter(name) for m in modules], dim=group_axes[_leaf(name)])
        _owner(stacked, name).register_parameter(_leaf(name), torch.nn.Parameter(whole.detach()))
    stack_buffers(stacked, modules, group_axes)
    return stacked


def stack_buffers(
    stacked: torch.nn.Module, modules: Sequence[torch.nn.Module], group_axes: Mapping[str, int]
) -> None:
    """Set the buffers of a `stack_runs` module to those of `modules`, side by side."""
    for name, _ in list(stacked.named_buffers()):
        whole = torch.cat([m.get_buffer(name) for m in modules], dim=group_axes[_leaf(name)])
        _owner(stacked, name).register_buffer(_leaf(name), whole)


def unstack_runs(
    stacked: torch.nn.Module, modules: Sequence[torch.nn.Module], group_axes: Mapping[str, int]
) -> None:
    """Copy the weights of a `stack_runs` module back into its R `modules`."""
    with torch.no_grad():
        for name, value in stacked.named_parameters():
            parts = value.chunk(len(modules), dim=group_axes[_leaf(name)])
            for module, part in zip(modules, parts, strict=True):
                module.get_parameter(name).copy_(part)


def run_axes(module: torch.nn.Module, group_axes: Mapping[str, int]) -> list[int]:
    """The group axis of each of `module.parameters()`, for `train`."""
    return [group_axes[_leaf(name)] for name, _ in module.named_parameters()]


def _leaf(name: str) -> str:
    return name.rpartition(".")[2]


def _owner(module: torch.nn.Module, name: str) -> torch.nn.Module:
    return module.get_submodule(name.rpartition(".")[0])


def restart_seed(seed: int, restart: int) -> int:
    """The torch seed of training run `restart`: `seed` itself for the first run.

    Later runs draw from `SeedSequence([seed, restart])`, so that the runs of one seed
    never repeat those of another (seeds 0 and 1 with 3 restarts share no run).
    """
    if restart == 0:
        return seed
    return int(np.random.SeedSequence([seed, restart]).generate_state(1)[0])


def tagged_progress(progress: ProgressCallback, tag: str) -> ProgressCallback:
    """`progress` with `tag` appended to every event's stage."""
    return lambda e: progress(Progress(e.stage + tag, e.step, e.total, e.loss))


def module_arrays(prefix: str, module: torch.nn.Module) -> dict[str, np.ndarray]:
    """A module's weights as numpy arrays named `prefix.<parameter>`."""
    return {f"{prefix}.{k}": v.detach().numpy() for k, v in module.state_dict().items()}


def load_module_arrays(prefix: str, module: torch.nn.Module, arrays: dict[str, np.ndarray]) -> None:
    """Load `prefix.*` arrays into `module`; a missing or extra array raises `KeyError`."""
    own = {k[len(prefix) + 1 :]: v for k, v in arrays.items() if k.startswith(prefix + ".")}
    try:
        module.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in own.items()})
    except RuntimeError as exc:  # torch reports shape or key mismatches this way
        raise KeyError(str(exc)) from exc
