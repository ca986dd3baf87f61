"""Training of the 1-Lipschitz network with the hKR loss (paper section 3.1).

One visible loop: Muon (:mod:`lipsdf.worker.muon`, batched) on the square SLL weight matrices, AdamW on biases, q
and the output layer; the hinge weight lambda steps through
``config.lambdas`` over equal shares of the epochs.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from lipsdf.service.core.fit_config import FitConfig
from .muon import BatchedMuon
from .network import LipschitzSDF


def lambda_phase(config: FitConfig, epoch: int) -> int:
    """Index into ``config.lambdas`` of the hinge weight used in ``epoch`` (equal shares of the epochs)."""
    return min(epoch * len(config.lambdas) // config.epochs, len(config.lambdas) - 1)


def hkr_loss(values: torch.Tensor, labels: torch.Tensor, margin: float, hinge_weight: float) -> torch.Tensor:
    """Hinge-Kantorovich-Rubinstein loss: mean of ``-y f + lambda * relu(m - y f)``.

    ``labels`` are -1 inside and +1 outside, so minimising it pushes f
    negative inside, positive outside, and at least ``margin`` away from zero.
    """
    signed = labels * values
    return (-signed + hinge_weight * torch.relu(margin - signed)).mean()


def resolve_device(name: str) -> torch.device:
    """'auto' -> cuda when available, else cpu. Raise ValueError if cuda is asked for and absent."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' requested but CUDA is not available")
    return torch.device(name)


def surface_loss(values: torch.Tensor, hinge_weight: float, weight: float) -> torch.Tensor:
    """``weight * lambda * mean |f|`` on surface samples: pulls f's zero set onto the mesh.

    Scaled with the hinge weight so that it keeps the same share of the loss
    in every lambda phase (the hinge is what moves the zero set).
    """
    return (weight * hinge_weight) * values.abs().mean()


def surface_slope_loss(ahead: torch.Tensor, behind: torch.Tensor, offset: float, hinge_weight: float,
                       weight: float) -> torch.Tensor:
    """``weight * lambda * mean relu(eps - (f(x + eps n) - f(x - eps n)) / 2)``, n the outward normal.

    A 1-Lipschitz f rises at most 2 eps over the 2 eps across the surface; the
    shortfall is the distance f's slope below 1 there costs its zero set, in
    the surface term's units (a flatter f leaves the detail field more to
    correct and makes ``|F| / |grad F|`` larger than ``|F|``).
    """
    return (weight * hinge_weight) * torch.relu(offset - 0.5 * (ahead - behind)).mean()


def make_optimizers(model: LipschitzSDF, config: FitConfig) -> list[torch.optim.Optimizer]:
    """Muon (batched over the ten equal-shaped matrices) for the SLL weights, AdamW for everything else."""
    matrices = [layer.weight for layer in model.layers]
    others = [p for name, p in model.named_parameters() if not any(p is m for m in matrices)]
    adam = torch.optim.AdamW(others, lr=config.adam_lr, weight_decay=0.0, fused=True)
    return [BatchedMuon(matrices, lr=config.muon_lr), adam]


def lr_factor(progress: float, decay: float) -> float:
    """Learning-rate multiplier at ``progress`` (0..1 of the steps): constant, then
    linear decay over the last ``decay`` share.

    The decay lets the final epochs settle the zero level set instead of
    jittering around it at full step size.
    """
    if decay <= 0.0 or progress < 1.0 - decay:
        return 1.0
    return max(0.02, (1.0 - progress) / decay)


@dataclass
class TrainHistory:
    epoch_loss: list[float] = field(default_factory=list)
    epoch_seconds: list[float] = field(default_factory=list)
    steps: int = 0


def train_network(
    points: np.ndarray,
    labels: np.ndarray,
    config: FitConfig,
    *,
    device: torch.device,
    surface: np.ndarray | None = None,
    surface_normals: np.ndarray | None = None,
    on_epoch: Callable[[int, float], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    pause_point: Callable[[], None] | None = None,
) -> tuple[LipschitzSDF, TrainHistory]:
    """Train f on labelled points.

    Parameters
    ----------
    points : (m, 3) float32
      Normalised sample positions.
    labels : (m,) float32
      -1 inside, +1 outside.
    surface : (s, 3) float32, optional
      Normalised points on the mesh where it separates inside from outside; with
      ``config.surface_weight`` > 0, every step of the last
      ``config.surface_phases`` lambda phases adds :func:`surface_loss` on
      ``config.batch_size // 4`` of them.
    surface_normals : (s, 3) float32, optional
      Outward unit normals at ``surface``; with ``config.surface_slope_weight``
      > 0 the same steps add :func:`surface_slope_loss` at the same points.
    on_epoch : callable, optional
      Called as ``on_epoch(epoch_index, mean_loss)`` after every epoch.
    should_stop : callable, optional
      Polled every epoch; training stops early (cancellation) when it returns True.
    pause_point : callable, optional
      Called before every step; it may block (the fit waiting for its host's queries).
    """
    torch.manual_seed(config.seed)
    model = LipschitzSDF(config.layers, config.width, config.groupsort).to(device)
    optimizers = make_optimizers(model, config)
    base_lrs = [[group["lr"] for group in opt.param_groups] for opt in optimizers]
    inputs = torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32)).to(device)
    targets = torch.from_numpy(np.ascontiguousarray(labels, dtype=np.float32)).to(device)
    count = inputs.shape[0]
    use_surface = surface is not None and len(surface) > 0 and config.surface_weight > 0.0
    surface_points = (torch.from_numpy(np.ascontiguousarray(surface, dtype=np.float32)).to(device)
                      if use_surface else None)
    surface_batch = max(1, config.batch_size // 4)
    use_slope = use_surface and surface_normals is not None and config.surface_slope_weight > 0.0
    surface_offsets = (torch.from_numpy(np.ascontiguousarray(surface_normals * config.surface_slope_offset,
                                                             dtype=np.float32)).to(device)
                       if use_slope else None)
    steps_per_epoch = math.ceil(count / config.batch_size)
    total_steps = steps_per_epoch * config.epochs
    shuffler = torch.Generator(device="cpu").manual_seed(config.seed)
    autocast = (
        torch.autocast(device_type=device.type, dtype=torch.bfloat16)
        if config.bf16
        else contextlib.nullcontext()
    )
    history = TrainHistory()
    for epoch in range(config.epochs):
        started = time.perf_counter()
        phase = lambda_phase(config, epoch)
        hinge_weight = config.lambdas[phase]
        # the last phases (largest lambda, decaying learning rate) are where the zero set settles
        surface_now = use_surface and phase >= len(config.lambdas) - config.surface_phases
        order = torch.randperm(count, generator=shuffler).to(device)
        epoch_loss = torch.zeros((), device=device)
        for step in range(steps_per_epoch):
            if pause_point is not None:
                pause_point()
            factor = lr_factor(history.steps / total_steps, config.lr_decay)
            for opt, lrs in zip(optimizers, base_lrs):
                for group, lr in zip(opt.param_groups, lrs):
                    group["lr"] = lr * factor
            batch = order[step * config.batch_size : (step + 1) * config.batch_size]
            rows = inputs[batch]
            if surface_now:
                # one forward pass for both terms: cheaper than a second, small one
                picks = torch.randint(len(surface_points), (surface_batch,), generator=shuffler).to(device)
                on_surface = surface_points[picks]
                rows = torch.cat([rows, on_surface] + ([on_surface + surface_offsets[picks],
                                                        on_surface - surface_offsets[picks]] if use_slope else []))
            with autocast:
                values = model(rows).float()
            batch_rows = len(batch)
            loss = hkr_loss(values[:batch_rows], targets[batch], config.margin, hinge_weight)
            if surface_now:
                surface_values = values[batch_rows:].reshape(-1, len(picks))
                loss = loss + surface_loss(surface_values[0], hinge_weight, config.surface_weight)
                if use_slope:
                    loss = loss + surface_slope_loss(surface_values[1], surface_values[2], config.surface_slope_offset,
                                                     hinge_weight, config.surface_slope_weight)
            for opt in optimizers:
                opt.zero_grad(set_to_none=True)
            loss.backward()
            for opt in optimizers:
                opt.step()
            epoch_loss += loss.detach()
            history.steps += 1
        history.epoch_loss.append(float(epoch_loss) / steps_per_epoch)
        history.epoch_seconds.append(time.perf_counter() - started)
        if on_epoch is not None:
            on_epoch(epoch, history.epoch_loss[-1])
        if should_stop is not None and should_stop():
            break
    model.eval()
    return model.cpu(), history


def evaluate_network(model: LipschitzSDF, points: np.ndarray, *, chunk: int = 65536) -> tuple[np.ndarray, np.ndarray]:
    """f and grad f at points with the explicit gradient sweep.

    Parameters
    ----------
    points : (n, 3) float
      Normalised coordinates.

    Returns
    -------
    values : (n,) float64
    gradients : (n, 3) float64
    """
    points = np.asarray(points, dtype=np.float32)
    values = np.empty(len(points))
    gradients = np.empty((len(points), 3))
    for start in range(0, len(points), chunk):
        value, grad = model.value_and_gradient(torch.from_numpy(points[start : start + chunk]))
        values[start : start + chunk] = value.numpy()
        gradients[start : start + chunk] = grad.numpy()
    return values, gradients
