"""The 1-Lipschitz network f: SDP-based Lipschitz layers (SLL).

Each SLL layer (Araujo et al. 2023, used by Coiffier & Bethune 2024) maps
``z -> z - 2 W^T (t * relu(W z + b))`` with ``t_i = 1 / sum_j |(W W^T)_ij| q_j / q_i``,
which is 1-Lipschitz for any W, b and q > 0. Its Jacobian
``J = I - 2 W^T diag(t * 1[Wz + b > 0]) W`` is symmetric, so the gradient of
the output is an explicit backward sweep of the same matrices; that sweep is
what :mod:`lipsdf.worker.export` writes into ONNX, and :meth:`LipschitzSDF.value_and_gradient`
computes the same thing in torch.

Input points (n, 3) are zero-padded to the width H, passed through L layers
(optionally with GroupSort2 between them, also 1-Lipschitz) and reduced by a
unit-norm linear layer, so |grad f| <= 1 everywhere.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F


FLOAT16_MAX = float(np.finfo(np.float16).max)


class SLLLayer(nn.Module):
    """One SDP-based Lipschitz residual layer of width ``width``."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(width, width))
        self.bias = nn.Parameter(torch.empty(width))
        self.log_q = nn.Parameter(torch.zeros(width))
        nn.init.xavier_normal_(self.weight)
        bound = 1.0 / np.sqrt(width)
        nn.init.uniform_(self.bias, -bound, bound)

    def normaliser(self) -> torch.Tensor:
        """t (H,): the per-unit scale that makes the layer 1-Lipschitz."""
        q = torch.exp(self.log_q)
        gram = (self.weight @ self.weight.T).abs()
        row_sums = (gram * q[None, :]).sum(dim=1) / q
        return 1.0 / row_sums.clamp_min(1e-12)

    def forward(self, z: torch.Tensor, t: torch.Tensor | None = None) -> torch.Tensor:
        t = self.normaliser() if t is None else t
        hidden = F.relu(F.linear(z, self.weight, self.bias)) * t
        # z - 2 hidden W in one kernel: 12% of a forward-backward pass at batch 1024
        return torch.addmm(z, hidden, self.weight, alpha=-2.0)


def groupsort2(z: torch.Tensor) -> torch.Tensor:
    """Sort consecutive pairs of channels: (a, b) -> (min, max). 1-Lipschitz."""
    pairs = z.unflatten(-1, (-1, 2))
    return torch.cat([pairs.amin(-1, keepdim=True), pairs.amax(-1, keepdim=True)], dim=-1).flatten(-2)


class LipschitzSDF(nn.Module):
    """f : R^3 -> R, 1-Lipschitz by construction.

    Parameters
    ----------
    layers : int
      Number of SLL layers.
    width : int
      Hidden width H (even when ``groupsort``); inputs are zero-padded to H.
    groupsort : bool
      Put GroupSort2 between consecutive layers.
    """

    def __init__(self, layers: int = 10, width: int = 128, groupsort: bool = False) -> None:
        super().__init__()
        if width < 3 or (groupsort and width % 2):
            raise ValueError("width must be >= 3 (and even with groupsort)")
        self.width = width
        self.groupsort = groupsort
        self.layers = nn.ModuleList(SLLLayer(width) for _ in range(layers))
        self.head = nn.Parameter(torch.randn(width) / np.sqrt(width))
        self.head_bias = nn.Parameter(torch.zeros(()))

    def unit_head(self) -> torch.Tensor:
        return self.head / self.head.norm().clamp_min(1e-12)

    def _pad(self, points: torch.Tensor) -> torch.Tensor:
        return F.pad(points, (0, self.width - points.shape[-1]))

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """points : (n, 3) float -> values (n,)."""
        z = self._pad(points)
        for index, layer in enumerate(self.layers):
            if index and self.groupsort:
                z = groupsort2(z)
            z = layer(z)
        return z @ self.unit_head() + self.head_bias

    @torch.no_grad()
    def value_and_gradient(self, points: torch.Tensor, *, return_kink_margin: bool = False):
        """Explicit forward value and backward sweep, the graph written to ONNX.

        Parameters
        ----------
        points : (n, 3) float
        return_kink_margin : bool
          Also return, per point, the smallest |pre-activation| over all units:
          f is piecewise linear and its gradient jumps where one of them is 0,
          so two correct implementations may disagree on the gradient of points
          within rounding of such a kink.

        Returns
        -------
        values : (n,) float
        gradients : (n, 3) float
        margins : (n,) float, only with ``return_kink_margin``
        """
        z = self._pad(points)
        margin = torch.full((z.shape[0],), torch.inf, dtype=z.dtype, device=z.device)
        saved = []
        for index, layer in enumerate(self.layers):
            sort_mask = None
            if index and self.groupsort:
                pairs = z.unflatten(-1, (-1, 2))
                sort_mask = pairs[..., 0] <= pairs[..., 1]
                z = groupsort2(z)
            t = layer.normaliser()
            pre = F.linear(z, layer.weight, layer.bias)
            saved.append((layer, t, pre > 0, sort_mask))
            margin = torch.minimum(margin, pre.abs().amin(dim=1))
            if sort_mask is not None:
                margin = torch.minimum(margin, (pairs[..., 0] - pairs[..., 1]).abs().amin(dim=1))
            z = z - 2.0 * (F.relu(pre) * t) @ layer.weight
        head = self.unit_head()
        values = z @ head + self.head_bias
        grad = head.expand_as(z).clone()
        for layer, t, active, sort_mask in reversed(saved):
            grad = grad - 2.0 * ((grad @ layer.weight.T) * t * active) @ layer.weight
            if sort_mask is not None:
                pairs = grad.unflatten(-1, (-1, 2))
                low, high = pairs[..., 0], pairs[..., 1]
                first = torch.where(sort_mask, low, high)
                second = torch.where(sort_mask, high, low)
                grad = torch.stack([first, second], dim=-1).flatten(-2)
        if return_kink_margin:
            return values, grad[:, :3], margin
        return values, grad[:, :3]

    @torch.no_grad()
    def round_weights_to_float16(self) -> None:
        """Round every layer's W to its nearest float16 value, in place, so the bundle can store it in half the bytes.

        The normalisers t are computed from W itself, so the rounded network is
        still 1-Lipschitz; it is a slightly different function (|f| moves by
        about 2e-5 normalised on average, 1.4e-4 at most on the bunny's
        network), which is why a fit rounds before it exports and fits the
        detail field on the rounded network.

        Raises ValueError, leaving every weight as it was, if one lies beyond
        float16's range (65504).
        """
        if any(not bool((layer.weight.abs() <= FLOAT16_MAX).all()) for layer in self.layers):
            raise ValueError("a weight lies beyond float16's range")
        for layer in self.layers:
            layer.weight.copy_(layer.weight.to(torch.float16).to(layer.weight.dtype))

    def export_arrays(self) -> dict:
        """Weights with the normalisers baked in, as float32 numpy arrays."""
        with torch.no_grad():
            return {
                "weights": [layer.weight.detach().cpu().numpy().astype(np.float32) for layer in self.layers],
                "biases": [layer.bias.detach().cpu().numpy().astype(np.float32) for layer in self.layers],
                "normalisers": [layer.normaliser().detach().cpu().numpy().astype(np.float32) for layer in self.layers],
                "head": self.unit_head().detach().cpu().numpy().astype(np.float32),
                "head_bias": float(self.head_bias.detach().cpu()),
                "groupsort": self.groupsort,
                "width": self.width,
            }
