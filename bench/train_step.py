"""Training-step cost: torch.optim.Muon (baseline) against lipsdf.worker.muon.BatchedMuon, same process.

    python bench/train_step.py [--threads 2] [--steps 200]

Times one optimiser step on its own and a whole training step (forward,
hKR loss, backward, both optimisers) of the default 10 x 128 network at
batch 1024, and prints a markdown table with the ratios.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lipsdf.service.core.fit_config import preset  # noqa: E402
from lipsdf.worker.muon import BatchedMuon, orthogonalisation_dtype  # noqa: E402
from lipsdf.worker.network import LipschitzSDF  # noqa: E402
from lipsdf.worker.train import hkr_loss  # noqa: E402


def optimisers(model: LipschitzSDF, muon_class, lr: float, adam_lr: float, dtype=None):
    matrices = [layer.weight for layer in model.layers]
    others = [p for p in model.parameters() if not any(p is m for m in matrices)]
    if muon_class is torch.optim.Muon:
        muon = torch.optim.Muon(matrices, lr=lr, weight_decay=0.0)
    else:
        muon = muon_class(matrices, lr=lr, dtype=dtype)
    return muon, torch.optim.AdamW(others, lr=adam_lr, weight_decay=0.0, fused=True)


def time_steps(muon_class, steps: int, batch: int, dtype=None) -> tuple[float, float]:
    """Milliseconds per optimiser step (Muon alone) and per whole training step."""
    config = preset("default")
    torch.manual_seed(0)
    model = LipschitzSDF(config.layers, config.width)
    muon, adam = optimisers(model, muon_class, config.muon_lr, config.adam_lr, dtype)
    points = torch.rand(batch, 3) * 2 - 1
    labels = torch.sign(torch.randn(batch))

    def train_step():
        loss = hkr_loss(model(points), labels, config.margin, 10.0)
        muon.zero_grad(set_to_none=True)
        adam.zero_grad(set_to_none=True)
        loss.backward()
        muon.step()
        adam.step()

    for _ in range(20):
        train_step()
    started = time.perf_counter()
    for _ in range(steps):
        train_step()
    whole = (time.perf_counter() - started) / steps * 1e3
    started = time.perf_counter()
    for _ in range(steps):
        muon.step()
    alone = (time.perf_counter() - started) / steps * 1e3
    return alone, whole


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--batch", type=int, default=1024)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if not hasattr(torch.optim, "Muon"):
        raise SystemExit("torch.optim.Muon (torch >= 2.9) is the baseline")
    baseline = time_steps(torch.optim.Muon, args.steps, args.batch)
    rows = {dtype: time_steps(BatchedMuon, args.steps, args.batch, dtype) for dtype in (torch.bfloat16, torch.float32)}
    chosen = orthogonalisation_dtype("cpu")
    print(f"torch {torch.__version__}, {args.threads} threads, batch {args.batch}, 10 x 128 SLL, {args.steps} steps; "
          f"CPU capability {torch.backends.cpu.get_cpu_capability()}, BatchedMuon's choice here: {chosen}\n")
    print("| optimiser for the SLL matrices | Newton-Schulz in | Muon step ms | training step ms | "
          "training step vs baseline |")
    print("|---|---|---|---|---|")
    print(f"| torch.optim.Muon (baseline) | bf16 | {baseline[0]:.2f} | {baseline[1]:.2f} | 1.00x |")
    for dtype, (alone, whole) in rows.items():
        print(f"| lipsdf.worker.muon.BatchedMuon | {str(dtype).removeprefix('torch.')} | {alone:.2f} | {whole:.2f} | "
              f"{baseline[1] / whole:.2f}x |")


if __name__ == "__main__":
    main()
