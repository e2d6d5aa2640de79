"""Gaussian helpers of the task-parameterised mixture models: EM, GMR, product of Gaussians.

A task-parameterised GMM (TP-GMM) has C components, each with one Gaussian per frame
over the frame's data `(t, y_k)`; its responsibilities are shared by all frames, so a
component's likelihood of a data point is the product of its K per-frame Gaussians.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

__all__ = ["TPGMMParams", "fit_tp_gmm", "frame_product", "gaussian_product", "gmr"]

_LOG_2PI = float(np.log(2.0 * np.pi))

# (priors (C,), means (C, K, d), covariances (C, K, d, d))
TPGMMParams = tuple[np.ndarray, np.ndarray, np.ndarray]


def _log_pdf_sum(data: np.ndarray, means: np.ndarray, covariances: np.ndarray) -> np.ndarray:
    """Per-component log-likelihood of every point, summed over frames.

    Args:
        data: `(K, P, d)` points per frame.
        means: `(C, K, d)`.
        covariances: `(C, K, d, d)`, positive definite.

    Returns:
        `(C, P)` `Σ_k log N(x_kp | μ_ck, Σ_ck)`.
    """
    chol = np.linalg.cholesky(covariances)
    chol_inv = np.linalg.inv(chol)
    diff = data[None] - means[:, :, None, :]  # (C, K, P, d)
    z = diff @ np.swapaxes(chol_inv, -1, -2)
    maha = (z * z).sum(-1)
    log_det = 2.0 * np.log(np.diagonal(chol, axis1=-2, axis2=-1)).sum(-1)  # (C, K)
    d = data.shape[-1]
    return (-0.5 * (maha + log_det[..., None] + d * _LOG_2PI)).sum(axis=1)


def _logsumexp(x: np.ndarray, axis: int) -> np.ndarray:
    top = x.max(axis=axis, keepdims=True)
    return np.squeeze(top, axis) + np.log(np.exp(x - top).sum(axis=axis))


def _time_sliced_init(data: np.ndarray, n_components: int, reg_diag: np.ndarray) -> TPGMMParams:
    """Calinon's initialisation: component c covers the c-th equal slice of time.

    The time of every point is `data[0, :, 0]` (all frames share it), in [0, 1].
    """
    t = data[0, :, 0]
    slot = np.minimum((t * n_components).astype(int), n_components - 1)
    onehot = (slot[None, :] == np.arange(n_components)[:, None]).astype(float)  # (C, P)
    return _m_step(data, onehot, reg_diag)


def _m_step(data: np.ndarray, resp: np.ndarray, reg_diag: np.ndarray) -> TPGMMParams:
    """Weighted means and covariances per component and frame; `resp (C, P)`."""
    n_c = resp.sum(axis=1)
    # An emptied component keeps a finite, regularised Gaussian instead of dividing by 0.
    w = resp / np.maximum(n_c, 1e-12)[:, None]
    means = np.einsum("cp,kpd->ckd", w, data)
    diff = data[None] - means[:, :, None, :]  # (C, K, P, d)
    covariances = np.swapaxes(diff * w[:, None, :, None], -1, -2) @ diff
    covariances += reg_diag[None, :, :, None] * np.eye(data.shape[-1])
    return n_c / n_c.sum(), means, covariances


def fit_tp_gmm(
    data: np.ndarray,
    n_components: int,
    reg_diag: np.ndarray,
    *,
    max_iter: int,
    tol: float,
    on_iteration: Callable[[int, float], None] | None = None,
) -> TPGMMParams:
    """EM for a TP-GMM with shared responsibilities, from a time-sliced start.

    Args:
        data: `(K, P, d)` the P data points in each of K frames; column 0 is time in [0, 1].
        n_components: C.
        reg_diag: `(K, d)` added to the diagonal of every covariance, per frame and dimension.
        max_iter: Most EM iterations.
        tol: Stop when the mean log-likelihood per point improves by less than this.
        on_iteration: Called with (iteration, mean log-likelihood per point).

    Returns:
        `(priors (C,), means (C, K, d), covariances (C, K, d, d))`.
    """
    params = _time_sliced_init(data, n_components, reg_diag)
    previous = -np.inf
    for it in range(1, max_iter + 1):
        priors, means, covariances = params
        log_joint = np.log(np.maximum(priors, 1e-300))[:, None] + _log_pdf_sum(
            data, means, covariances
        )
        log_norm = _logsumexp(log_joint, axis=0)  # (P,)
        mean_ll = float(log_norm.mean())
        if on_iteration is not None:
            on_iteration(it, mean_ll)
        if mean_ll - previous < tol or it == max_iter:
            break
        previous = mean_ll
        params = _m_step(data, np.exp(log_joint - log_norm[None]), reg_diag)
    return params


def gmr(params: TPGMMParams, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian mixture regression of each frame's output on time.

    Args:
        params: A TP-GMM over `(t, y)` with y of dimension D (d = 1 + D).
        t: `(T,)` query times in [0, 1].

    Returns:
        `means (K, T, D)` and `covariances (K, T, D, D)` of `y | t` per frame, the
        covariance by the law of total covariance over the components.
    """
    priors, means, covs = params
    mu_t, s_tt = means[..., 0], covs[..., 0, 0]  # (C, K)
    mu_y, s_yt, s_yy = means[..., 1:], covs[..., 1:, 0], covs[..., 1:, 1:]
    dt = t[None, :, None] - mu_t.T[:, None, :]  # (K, T, C)
    var = s_tt.T[:, None, :]
    log_h = np.log(np.maximum(priors, 1e-300)) - 0.5 * (dt**2 / var + np.log(var) + _LOG_2PI)
    h = np.exp(log_h - _logsumexp(log_h, axis=-1)[..., None])  # (K, T, C)
    gain = np.swapaxes(s_yt / s_tt[..., None], 0, 1)  # (K, C, D)
    cond = np.swapaxes(mu_y, 0, 1)[:, None] + gain[:, None] * dt[..., None]  # (K, T, C, D)
    schur = s_yy - np.einsum("cki,ckj->ckij", s_yt, s_yt) / s_tt[..., None, None]
    mean = np.einsum("ktc,ktcd->ktd", h, cond)
    second = np.einsum("ktc,kcij->ktij", h, np.swapaxes(schur, 0, 1)) + np.einsum(
        "ktc,ktci,ktcj->ktij", h, cond, cond
    )
    cov = second - np.einsum("kti,ktj->ktij", mean, mean)
    return mean, 0.5 * (cov + np.swapaxes(cov, -1, -2))


def gaussian_product(
    means: np.ndarray, precisions: np.ndarray, weights: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Product of K Gaussians, each optionally raised to a weight (its covariance / weight).

    Args:
        means: `(..., K, D)`.
        precisions: `(..., K, D, D)` inverse covariances.
        weights: `(..., K)` non-negative, at least one positive; `None` means all 1.

    Returns:
        `mean (..., D)` and `covariance (..., D, D)` of the normalised product
        `∝ Π_k N(μ_k, Σ_k / w_k)`.
    """
    if weights is not None:
        precisions = precisions * weights[..., None, None]
    info = (precisions @ means[..., None]).sum(axis=-3)  # (..., D, 1)
    covariance = np.linalg.inv(precisions.sum(axis=-3))
    return (covariance @ info)[..., 0], covariance


def frame_product(
    local_means: np.ndarray,
    local_precisions: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    weights: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Map each frame's local Gaussians into M queries' frames and multiply them per step.

    Args:
        local_means: `(K, T, D)` per-frame local means [unit].
        local_precisions: `(K, T, D, D)` their inverse covariances.
        A: `(M, K, D, D)` the queries' frame rotations.
        b: `(M, K, D)` the queries' frame origins [unit].
        weights: `(T, K)` weights dividing the covariances (see `gaussian_product`).

    Returns:
        `(M, T, D)` the product's means and `(M, K, T, D)` each frame's global mean [unit].
    """
    means = local_means @ np.swapaxes(A, -1, -2) + b[:, :, None, :]  # (M, K, T, D)
    # A Λ Aᵀ is the precision of A Σ Aᵀ, as A is a rotation: no inverse per query.
    A_ = A[:, :, None]
    precisions = A_ @ local_precisions @ np.swapaxes(A_, -1, -2)  # (M, K, T, D, D)
    mean, _ = gaussian_product(
        means.transpose(0, 2, 1, 3), precisions.transpose(0, 2, 1, 3, 4), weights
    )
    return mean, means
