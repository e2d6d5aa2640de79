"""Time alignment of demonstrations by dynamic time warping over all their frames.

People do not move in step: one demonstration enters the tunnel at step 44, another at 50.
Averaged step by step, such phases blur (the mean path cuts the corridor's corner). Aligning
the demonstrations in time first gives each step one phase of the task. The alignment
compares demonstrations in every frame's local coordinates at once, so it needs no global
reference, and only reparametrises time: each aligned demonstration passes through the same
points as before, in the same order.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError

__all__ = ["align_in_time", "warp_in_time"]


def _dtw_costs(cost: np.ndarray) -> np.ndarray:
    """Cumulative DTW costs of a batch of cost matrices.

    The row recursion `D[i, j] = C[i, j] + min(D[i-1, j-1], D[i-1, j], D[i, j-1])` unrolls
    along j to `S[j] + min_{k ≤ j} (m[k] − S[k−1])` with `S` the row's cumulative cost and
    `m[k] = min(D[i-1, k-1], D[i-1, k])`, a running minimum numpy computes in one pass.

    Args:
        cost: `(N, T, R)` costs of matching step i of a sequence to step j of a reference.

    Returns:
        `(N, T + 1, R + 1)` cumulative costs, padded with a first row and column of
        infinities (and 0 at `[0, 0]`).
    """
    n, t, r = cost.shape
    acc = np.full((n, t + 1, r + 1), np.inf)
    acc[:, 0, 0] = 0.0
    for i in range(1, t + 1):
        above = acc[:, i - 1]
        m = np.minimum(above[:, :-1], above[:, 1:])
        s = np.cumsum(cost[:, i - 1], axis=1)
        before = np.concatenate([np.zeros((n, 1)), s[:, :-1]], axis=1)
        acc[:, i, 1:] = s + np.minimum.accumulate(m - before, axis=1)
    return acc


def _matched_steps(acc: np.ndarray) -> np.ndarray:
    """For each reference step, the mean sequence step matched to it on the optimal path.

    Args:
        acc: `(T + 1, R + 1)` cumulative costs of one pair (`_dtw_costs`).

    Returns:
        `(R,)` fractional sequence steps.
    """
    i, j = acc.shape[0] - 1, acc.shape[1] - 1
    total = np.zeros(j)
    count = np.zeros(j)
    while i > 0 and j > 0:
        total[j - 1] += i - 1
        count[j - 1] += 1
        step = np.argmin([acc[i - 1, j - 1], acc[i - 1, j], acc[i, j - 1]])
        i, j = (i - 1, j - 1) if step == 0 else (i - 1, j) if step == 1 else (i, j - 1)
    return total / count


def _smooth_warp(steps: np.ndarray, window: int) -> np.ndarray:
    """A moving average of a warp, made non-decreasing and pinned to both ends."""
    n = len(steps)
    if window > 1:
        # Odd reflection about each end keeps a straight warp (no alignment) straight.
        padded = np.pad(steps, window // 2, mode="reflect", reflect_type="odd")
        steps = np.convolve(padded, np.ones(window) / window, mode="valid")[:n]
    steps = np.maximum.accumulate(np.clip(steps, 0.0, n - 1.0))
    steps[0], steps[-1] = 0.0, n - 1.0
    return steps


def warp_in_time(x: np.ndarray, warps: np.ndarray) -> np.ndarray:
    """Resample each sequence at fractional steps.

    Args:
        x: `(N, ..., T, D)` sequences [unit].
        warps: `(N, T)` non-decreasing fractional steps in `[0, T − 1]`.

    Returns:
        `(N, ..., T, D)` the sequences at those steps, linearly interpolated [unit].
    """
    lo = np.clip(np.floor(warps).astype(int), 0, x.shape[-2] - 2)
    w = (warps - lo)[..., None]
    out = np.empty_like(x)
    for n in range(len(x)):
        seq = x[n]
        out[n] = seq[..., lo[n], :] * (1 - w[n]) + seq[..., lo[n] + 1, :] * w[n]
    return out


def align_in_time(local: np.ndarray, *, iterations: int = 2, window: int = 5) -> np.ndarray:
    """Time warps that align demonstrations to a common reference in all their frames.

    The reference starts as the medoid demonstration and becomes the mean of the aligned
    demonstrations after each iteration. Each frame coordinate is divided by its spread
    over the demonstrations, so that no frame dominates the matching by its units.

    Args:
        local: `(N, K, T, D)` demonstrations in each frame [unit].
        iterations: Alignment passes against the updated reference.
        window: Steps of the moving average that smooths each warp (DTW paths are
            staircases; a step repeated or skipped would show as a jerk).

    Returns:
        `(N, T)` warps: demonstration n's aligned step t is its step `warps[n, t]`
        (`warp_in_time`).

    Raises:
        InputError: Fewer than two steps, or non-finite demonstrations.
    """
    n, k, t, d = local.shape
    if t < 2 or not np.isfinite(local).all():
        raise InputError("time alignment needs finite demonstrations of at least 2 steps")
    seqs = local.transpose(0, 2, 1, 3).reshape(n, t, k * d)
    seqs = seqs / np.maximum(seqs.reshape(-1, k * d).std(axis=0), 1e-12)
    flat = seqs.reshape(n, -1)
    # Squared distances through the Gram matrix: (N, N), not an (N, N, T, F) difference.
    sq = (flat**2).sum(axis=1)
    reference = seqs[np.argmin((sq[:, None] + sq[None] - 2 * flat @ flat.T).sum(axis=1))]
    warps = np.tile(np.arange(t, dtype=float), (n, 1))
    for _ in range(iterations):
        cost = ((seqs[:, :, None, :] - reference[None, None]) ** 2).sum(axis=-1)
        acc = _dtw_costs(cost)
        warps = np.stack([_smooth_warp(_matched_steps(a), window) for a in acc])
        reference = warp_in_time(seqs, warps).mean(axis=0)
    return warps
