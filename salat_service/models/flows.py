"""Recurrent RealNVP: one invertible flow per frame, from local trajectories to latents.

Each frame k has its own bijection `z = f_k(y)` on whole trajectories `(T, D)`. A coupling
block splits the coordinates of every point into `y1` (the first `D // 2`) and `y2`:

    z1 = y1 · exp(s1(y2)) + t1(y2)
    z2 = y2 · exp(s2(z1)) + t2(z1)

where each `(s, t)` pair comes from one bidirectional GRU network over the whole sequence,
so the scale and shift at step t see the whole trajectory. The inverse is exact:
`y2 = (z2 − t2(z1)) · exp(−s2(z1))`, then `y1 = (z1 − t1(y2)) · exp(−s1(y2))`.
Blocks after the first roll the coordinates by one, so that each coordinate is
conditioned on by turns. A fixed per-frame affine standardisation (fitted on the
demonstrations) comes first, so that the latent space has the prior's unit scale.

The K frames' networks are independent (own weights) but run as one block-diagonal GRU
recurrence: at these sizes a recurrence costs its per-step overhead, not its arithmetic,
so one recurrence for all frames is faster than K of them (DESIGN.md, training speed).
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.func import functional_call

from ..errors import ConfigError

__all__ = ["GroupedBiGRU", "RecurrentRealNVP"]


class GroupedBiGRU(nn.Module):
    """G independent bidirectional GRU networks with a linear head, run as one recurrence.

    Group g maps its sequence `(T, in_features)` to `(T, out_features)`: a bidirectional
    GRU of `hidden` units per direction, the two directions concatenated, then a linear
    layer. The groups share nothing but the call: their weights are assembled into
    block-diagonal matrices of one `nn.GRU` of `G · hidden` units.

    Args:
        groups: G, number of independent networks.
        in_features: Input width of each network.
        hidden: GRU units per direction of each network.
        out_features: Output width of each network.
        head_scale: Standard deviation of the head's initial weights; small, so that a new
            flow starts close to the identity.
    """

    def __init__(
        self, groups: int, in_features: int, hidden: int, out_features: int, head_scale: float
    ) -> None:
        super().__init__()
        self.groups, self.in_features, self.hidden = groups, in_features, hidden
        bound = 1.0 / math.sqrt(hidden)

        def uniform(*shape: int) -> nn.Parameter:
            return nn.Parameter(torch.empty(shape).uniform_(-bound, bound))

        # Axis 0: direction (forward, reverse); axis 2: gate (reset, update, new), the
        # order `nn.GRU` uses.
        self.weight_ih = uniform(2, groups, 3, hidden, in_features)
        self.weight_hh = uniform(2, groups, 3, hidden, hidden)
        self.bias_ih = uniform(2, groups, 3, hidden)
        self.bias_hh = uniform(2, groups, 3, hidden)
        self.head_weight = nn.Parameter(torch.randn(groups, 2 * hidden, out_features) * head_scale)
        self.head_bias = nn.Parameter(torch.zeros(groups, out_features))
        # A carrier for the assembled weights; its own parameters are never used or saved.
        object.__setattr__(
            self,
            "_gru",
            nn.GRU(groups * in_features, groups * hidden, batch_first=True, bidirectional=True),
        )

    def _block_diagonal(self, w: torch.Tensor) -> torch.Tensor:
        """`(G, 3, H, I)` per-group gate weights → `(3·G·H, G·I)` as `nn.GRU` lays them out."""
        g, _, h, i = w.shape
        eye = torch.eye(g, dtype=w.dtype)
        return torch.einsum("gchi,gk->cghki", w, eye).reshape(3 * g * h, g * i)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Run every group's network.

        Args:
            x: `(B, T, G, in_features)` inputs, group g's sequence in `x[:, :, g]`.

        Returns:
            `(B, T, G, out_features)` outputs.
        """
        b, t, g, _ = x.shape
        params = {}
        for d, suffix in enumerate(("", "_reverse")):
            params[f"weight_ih_l0{suffix}"] = self._block_diagonal(self.weight_ih[d])
            params[f"weight_hh_l0{suffix}"] = self._block_diagonal(self.weight_hh[d])
            params[f"bias_ih_l0{suffix}"] = self.bias_ih[d].transpose(0, 1).reshape(-1)
            params[f"bias_hh_l0{suffix}"] = self.bias_hh[d].transpose(0, 1).reshape(-1)
        self._gru.to(x.dtype)
        out, _ = functional_call(self._gru, params, (x.reshape(b, t, g * self.in_features),))
        # (B, T, 2·G·H): forward units of all groups, then reverse units of all groups.
        out = out.reshape(b, t, 2, g, self.hidden).permute(0, 1, 3, 2, 4).reshape(b, t, g, -1)
        return torch.einsum("btgh,gho->btgo", out, self.head_weight) + self.head_bias


class _Coupling(nn.Module):
    """One two-step affine coupling block for G frames (see the module docstring)."""

    def __init__(
        self,
        groups: int,
        dim: int,
        hidden: int,
        roll: int,
        head_scale: float,
        scale_bound: float | None,
    ) -> None:
        super().__init__()
        self.dim, self.roll, self.d1, self.bound = dim, roll, dim // 2, scale_bound
        d2 = dim - self.d1
        self.net1 = GroupedBiGRU(groups, d2, hidden, 2 * self.d1, head_scale)
        self.net2 = GroupedBiGRU(groups, self.d1, hidden, 2 * d2, head_scale)

    def _split(self, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        y = torch.roll(y, -self.roll, dims=-1)
        return y[..., : self.d1], y[..., self.d1 :]

    def _scale_shift(self, net: GroupedBiGRU, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        s, t = net(x).chunk(2, dim=-1)
        if self.bound is not None:
            s = self.bound * torch.tanh(s / self.bound)
        return s, t

    def _join(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return torch.roll(torch.cat([a, b], dim=-1), self.roll, dims=-1)

    def forward(self, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """`(B, T, G, D)` → `z (B, T, G, D)`, `log|det J| (B, G)`."""
        y1, y2 = self._split(y)
        s1, t1 = self._scale_shift(self.net1, y2)
        z1 = y1 * torch.exp(s1) + t1
        s2, t2 = self._scale_shift(self.net2, z1)
        z2 = y2 * torch.exp(s2) + t2
        return self._join(z1, z2), s1.sum(dim=(1, 3)) + s2.sum(dim=(1, 3))

    def inverse(self, z: torch.Tensor) -> torch.Tensor:
        """`(B, T, G, D)` latents → points."""
        z1, z2 = self._split(z)
        s2, t2 = self._scale_shift(self.net2, z1)
        y2 = (z2 - t2) * torch.exp(-s2)
        s1, t1 = self._scale_shift(self.net1, y2)
        y1 = (z1 - t1) * torch.exp(-s1)
        return self._join(y1, y2)


class RecurrentRealNVP(nn.Module):
    """K recurrent RealNVP flows, one per frame, evaluated together.

    Args:
        n_frames: K, number of frames (independent flows).
        dim: D, point dimension (2 or 3).
        hidden: GRU units per direction of each s/t network.
        n_blocks: Coupling blocks per flow.
        head_scale: Initial weight scale of the s/t heads (0 would start at the identity
            but give the GRUs no gradient at the first step).
        n_steps: T, to standardise each time step on its own; `None` standardises each
            coordinate over all steps.
        scale_bound: If set, each log-scale s is squashed into `(−bound, bound)` by
            `bound · tanh(s / bound)`, so that no step is stretched or squeezed by more
            than `exp(bound)`; `None` leaves it free. The shifts stay free: bounding
            them too kept the flows from separating the demonstrations' modes (the
            ways around the obstacle), and docker-obstacle success fell to 0.
    """

    def __init__(
        self,
        n_frames: int,
        dim: int,
        hidden: int = 20,
        n_blocks: int = 1,
        head_scale: float = 0.01,
        n_steps: int | None = None,
        scale_bound: float | None = None,
    ) -> None:
        super().__init__()
        if dim < 2:
            raise ConfigError(f"a coupling flow needs D >= 2, got {dim}")
        self.n_frames, self.dim = n_frames, dim
        self.blocks = nn.ModuleList(
            _Coupling(n_frames, dim, hidden, i % dim, head_scale, scale_bound)
            for i in range(n_blocks)
        )
        steps = 1 if n_steps is None else n_steps
        self.register_buffer("shift", torch.zeros(n_frames, steps, dim))
        self.register_buffer("scale", torch.ones(n_frames, steps, dim))

    def set_standardisation(self, local: torch.Tensor) -> None:
        """Fit the fixed affine standardisation on demonstrations.

        Args:
            local: `(N, K, T, D)` local demonstrations [unit].
        """
        dims = (0,) if self.shift.shape[1] > 1 else (0, 2)
        self.shift.copy_(local.mean(dim=dims, keepdim=True)[0])
        self.scale.copy_(local.std(dim=dims, keepdim=True)[0].clamp_min(1e-6))

    def forward(self, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Map local trajectories to latents.

        Args:
            y: `(N, K, T, D)` local trajectories [unit].

        Returns:
            `z: (N, K, T, D)` latents and `log|det ∂z/∂y|: (N, K)`, summed over T and D.
        """
        h = ((y - self.shift) / self.scale).transpose(1, 2)
        logdet = -torch.log(self.scale).sum(dim=(1, 2)) * (y.shape[2] // self.scale.shape[1])
        logdet = logdet.expand(len(y), -1)
        for block in self.blocks:
            h, ld = block(h)
            logdet = logdet + ld
        return h.transpose(1, 2), logdet

    def inverse(self, z: torch.Tensor) -> torch.Tensor:
        """Map latents back to local trajectories.

        Args:
            z: `(N, K, T, D)` latents.

        Returns:
            `(N, K, T, D)` local trajectories [unit].
        """
        h = z.transpose(1, 2)
        for block in reversed(self.blocks):
            h = block.inverse(h)
        return h.transpose(1, 2) * self.scale + self.shift
