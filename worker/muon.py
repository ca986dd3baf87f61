"""Muon for a stack of same-shaped matrices, orthogonalised in one batched pass.

``torch.optim.Muon`` orthogonalises each matrix on its own: for the ten
128 x 128 SLL matrices that is 150 small bf16 matmuls per step, whose
dispatch cost dominates on a CPU (6.2 ms of a 29 ms training step measured on
2 cores). This optimiser applies the same update (momentum with Nesterov,
the same quintic Newton-Schulz iteration in bf16, the same learning-rate
adjustment, no weight decay) to all matrices at once with batched matmuls.
bench/train_step.py measures both; tests/test_worker_network.py checks that
its updates match torch's.

The iteration runs in bf16 where bf16 matmuls are much faster (CUDA; CPUs with
AMX tiles) and in float32, the more accurate, elsewhere: on a CPU without bf16
instructions (AMD EPYC with AVX2, measured) a bf16 128 x 128 matmul is 45x
slower than float32 and made the Muon step 200 ms instead of 2 (the whole
training 8x slower); with AVX512-BF16 but no AMX (AMD EPYC, session 13) the two
are even (Muon step 0.74 ms in bf16, 0.63 in float32; training step 7.2 and
7.6 ms; bench/train_step.py). The choice follows the hardware
(:func:`orthogonalisation_dtype`), not a timing: an earlier version timed both
once per process, and where the two are even a busy core flipped the choice,
and with it the fitted model, from one run to the next.
"""

from __future__ import annotations

import math

import torch

# torch.optim.Muon's defaults (Keller Jordan's coefficients).
NS_COEFFICIENTS = (3.4445, -4.7750, 2.0315)
NS_STEPS = 5
EPS = 1e-7


def cpu_has_amx() -> bool:
    """Whether this CPU has AMX tiles (bf16 matrix products in hardware), as torch reports it."""
    return bool(getattr(torch.cpu, "_is_amx_tile_supported", lambda: False)())


def orthogonalisation_dtype(device: torch.device | str) -> torch.dtype:
    """bf16 on CUDA and on CPUs with AMX, else float32: the same choice on every run of one machine."""
    kind = torch.device(device).type
    if kind == "cuda" or (kind == "cpu" and cpu_has_amx()):
        return torch.bfloat16
    return torch.float32


def orthogonalise(stacked: torch.Tensor, steps: int = NS_STEPS, eps: float = EPS,
                  dtype: torch.dtype = torch.bfloat16) -> torch.Tensor:
    """Approximate U V^T of each matrix in ``stacked`` ((k, a, b) float), in ``dtype`` (torch's Muon: bf16)."""
    a, b, c = NS_COEFFICIENTS
    x = stacked.to(dtype)
    tall = x.shape[1] > x.shape[2]
    if tall:
        x = x.transpose(1, 2)
    x = x / x.flatten(1).norm(dim=1).clamp(min=eps)[:, None, None]
    for _ in range(steps):
        gram = x @ x.transpose(1, 2)
        update = torch.baddbmm(gram, gram, gram, beta=b, alpha=c)
        x = torch.baddbmm(x, update, x, beta=a)
    return x.transpose(1, 2) if tall else x


class BatchedMuon(torch.optim.Optimizer):
    """Muon over parameters that all have the same 2-D shape.

    Parameters
    ----------
    params : iterable of (a, b) tensors
    lr : float
    momentum : float
    nesterov : bool
    dtype : torch.dtype, optional
      Of the Newton-Schulz iteration; default: :func:`orthogonalisation_dtype` of the parameters' device.
    """

    def __init__(self, params, lr: float = 1e-3, momentum: float = 0.95, nesterov: bool = True,
                 dtype: torch.dtype | None = None) -> None:
        super().__init__(params, {"lr": lr, "momentum": momentum, "nesterov": nesterov})
        shapes = {tuple(p.shape) for group in self.param_groups for p in group["params"]}
        if len(shapes) != 1 or len(next(iter(shapes))) != 2:
            raise ValueError(f"BatchedMuon needs 2-D parameters of one shape, got {sorted(shapes)}")
        device = self.param_groups[0]["params"][0].device
        self.dtype = orthogonalisation_dtype(device) if dtype is None else dtype

    @torch.no_grad()
    def step(self, closure=None):
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for group in self.param_groups:
            params = [p for p in group["params"] if p.grad is not None]
            if not params:
                continue
            if "momentum_buffer" not in self.state[params[0]]:
                buffers = torch.zeros((len(params), *params[0].shape), dtype=params[0].dtype,
                                      device=params[0].device)
                for index, p in enumerate(params):
                    self.state[p]["momentum_buffer"] = buffers[index]
                self.state[params[0]]["stack"] = buffers
            buffers = self.state[params[0]]["stack"]
            grads = torch.stack([p.grad for p in params])
            momentum = group["momentum"]
            buffers.mul_(momentum).add_(grads)
            direction = grads.add(buffers, alpha=momentum) if group["nesterov"] else buffers
            ortho = orthogonalise(direction, dtype=self.dtype)
            rows, cols = params[0].shape
            lr = group["lr"] * math.sqrt(max(1.0, rows / cols))
            for index, p in enumerate(params):
                p.add_(ortho[index].to(p.dtype), alpha=-lr)
        return loss
