"""Compactly supported radial kernels of the detail field.

A kernel is a function ``phi(r)`` of the scaled radius ``r = |x - c| / sigma``,
zero for ``r >= 1``. Both kernels here are positive definite in R^3 (Wendland
1995), so the interpolation matrix ``A_ij = phi(|x_i - x_j| / sigma)`` is SPD
for any set of distinct centres and conjugate gradients applies.

- ``quadratic``: ``(1 - r)^2``, the paper's kernel. Continuous, with a cone
  (kink) at the centre.
- ``wendland-c2``: ``(1 - r)^4 (4 r + 1)``, twice differentiable everywhere.
"""

from __future__ import annotations

import numpy as np

KERNELS = ("quadratic", "wendland-c2")
# What a fit may ask for: a kernel, or "auto" (Wendland C2 while sigma is a few
# centre spacings, quadratic beyond; chosen once sigma is known, stored as the
# kernel it resolved to).
FIT_KERNELS = KERNELS + ("auto",)

# max_r |phi'(r)| for r in [0, 1]; used by the Lipschitz bound of the detail
# field: |grad d(x)| <= MAX_ABS_DPHI / sigma * sum_i |w_i| over centres near x.
MAX_ABS_DPHI = {
    "quadratic": 2.0,  # at r = 0
    # phi'(r) = -20 r (1 - r)^3, extremal at r = 1/4: 20 * 0.25 * 0.75^3.
    "wendland-c2": 20.0 * 0.25 * 0.75**3,
}


def check_kernel(kernel: str) -> str:
    """Return ``kernel`` if it names a supported kernel, else raise ValueError."""
    if kernel not in KERNELS:
        raise ValueError(f"unknown kernel {kernel!r}; expected one of {', '.join(KERNELS)}")
    return kernel


def phi(r: np.ndarray, kernel: str) -> np.ndarray:
    """Kernel value for scaled radii.

    Parameters
    ----------
    r : (...) float
      Scaled radii ``|x - c| / sigma``, non-negative.
    kernel : str
      One of ``KERNELS``.

    Returns
    -------
    values : (...) float
      ``phi(r)``, exactly zero for ``r >= 1``.
    """
    r = np.asarray(r)
    s = np.clip(1.0 - r, 0.0, None)
    if kernel == "quadratic":
        return s * s
    if kernel == "wendland-c2":
        s2 = s * s
        return s2 * s2 * (4.0 * r + 1.0)
    raise ValueError(f"unknown kernel {kernel!r}")


def dphi_over_r(r: np.ndarray, kernel: str) -> np.ndarray:
    """``phi'(r) / r``, the factor that turns ``(x - c) / sigma^2`` into the gradient.

    ``grad_x phi(|x - c| / sigma) = phi'(r) / r * (x - c) / sigma^2``.
    For the quadratic kernel the gradient is undefined at the centre (a cone);
    there we return 0 (the subgradient of smallest norm), which keeps the
    gradient finite.

    Parameters
    ----------
    r : (...) float
      Scaled radii, non-negative.
    kernel : str
      One of ``KERNELS``.

    Returns
    -------
    factor : (...) float
      Zero for ``r >= 1``.
    """
    r = np.asarray(r)
    s = np.clip(1.0 - r, 0.0, None)
    if kernel == "quadratic":
        with np.errstate(divide="ignore", invalid="ignore"):
            out = np.where(r > 0.0, -2.0 * s / np.where(r > 0.0, r, 1.0), 0.0)
        return out
    if kernel == "wendland-c2":
        return -20.0 * s * s * s
    raise ValueError(f"unknown kernel {kernel!r}")
