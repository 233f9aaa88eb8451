"""Training throughput: units/s and model FLOPs utilisation (MFU), as nanoGPT reports them.

MFU is the model's FLOPs per second over the device's peak. The FLOPs of a
training step are counted, not estimated: the matmuls of one forward and
backward of :class:`~worldagen_rl.objectives.WorldAgenLoss` on a dummy
window, on the ``meta`` device (:func:`train_flops_per_unit`, the same count
as :mod:`worldagen_rl.models.info`'s forward FLOPs per unit, with the
backward; a frozen image encoder costs no backward). The peak
(:func:`peak_flops`) is the recipe's ``train.peak_flops`` if set, else the
card's published dense bf16 rate (:data:`GPU_PEAK_BF16`; an unknown card has
none and MFU is left out), else on the CPU a matmul probe measured once.
"""

from __future__ import annotations

import re
import time
from functools import lru_cache

import torch

__all__ = ["GPU_PEAK_BF16", "Throughput", "cpu_matmul_peak", "gpu_peak_flops", "peak_flops", "train_flops_per_unit"]

#: published dense (no sparsity) bf16 tensor-core peaks, FLOP/s, matched against
#: ``torch.cuda.get_device_name`` in this order (first match wins)
GPU_PEAK_BF16 = (
    (r"H100.*PCIe", "H100 PCIe", 756e12),
    (r"H100", "H100 SXM", 989.4e12),
    (r"H200", "H200", 989.4e12),
    (r"A100", "A100", 312e12),
    (r"\bL4\b", "L4", 121e12),
    (r"RTX 4090", "RTX 4090", 165.2e12),
)


def gpu_peak_flops(name: str) -> tuple[str, float] | None:
    """``(card, dense bf16 FLOP/s)`` for a CUDA device name, or ``None`` for a card not in the table.

    Examples:
        >>> gpu_peak_flops("NVIDIA H100 80GB HBM3")
        ('H100 SXM', 989400000000000.0)
        >>> gpu_peak_flops("NVIDIA H100 PCIe")[0], gpu_peak_flops("NVIDIA L40S")
        ('H100 PCIe', None)
    """
    for pattern, card, peak in GPU_PEAK_BF16:
        if re.search(pattern, name, flags=re.IGNORECASE):
            return card, peak
    return None


@lru_cache(maxsize=4)
def cpu_matmul_peak(dtype: torch.dtype = torch.float32, size: int = 512, seconds: float = 0.2) -> float:
    """FLOP/s of a ``size x size`` matmul on this CPU at torch's thread count: measured once per process.

    Examples:
        >>> cpu_matmul_peak(seconds=0.01) > 0
        True
    """
    g = torch.Generator().manual_seed(0)  # never the global generator: a run's data and weights must not see the probe
    a, b = (torch.randn(size, size, generator=g).to(dtype) for _ in range(2))
    a @ b  # warm-up
    reps, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds or reps < 2:
        a @ b
        reps += 1
    return 2 * size**3 * reps / elapsed


def peak_flops(device: torch.device | str, *, bf16: bool = False, override: float | None = None) -> tuple[float | None, str]:
    """The peak FLOP/s MFU is measured against, and where it came from.

    Args:
        device: the training device.

    Keyword Args:
        bf16: the step runs under bf16 autocast (the CPU probe then multiplies bf16).
        override: ``train.peak_flops`` from the recipe: used as it is.

    Returns:
        ``(peak or None, source)``; ``None`` for a CUDA card not in :data:`GPU_PEAK_BF16`.

    Examples:
        >>> peak_flops("cpu", override=1e12)
        (1000000000000.0, 'train.peak_flops')
    """
    if override is not None:
        return float(override), "train.peak_flops"
    device = torch.device(device)
    if device.type == "cuda":
        name = torch.cuda.get_device_name(device)
        found = gpu_peak_flops(name)
        if found is None:
            return None, f"{name}: not in the table of published peaks; set train.peak_flops"
        return found[1], f"{found[0]} dense bf16 peak"
    dtype = torch.bfloat16 if bf16 else torch.float32
    return cpu_matmul_peak(dtype), f"CPU {str(dtype).replace('torch.', '')} matmul probe"


def train_flops_per_unit(config) -> float:
    """Matmul FLOPs of one training step's forward and backward, per trajectory unit.

    Counted on the ``meta`` device at batch 1 (nothing is allocated).

    Examples:
        >>> from worldagen_rl.models import tiny
        >>> train_flops_per_unit(tiny()) > 1e6
        True
    """
    from torch.utils.flop_counter import FlopCounterMode

    from worldagen_rl.models.info import _build_meta
    from worldagen_rl.objectives import WorldAgenLoss

    with torch.random.fork_rng(devices=[]):  # the global generator as it was: counting must not move a run's seed
        model = _build_meta(config)
        loss = WorldAgenLoss(model)
        td = model.dummy_input(batch=1).to("meta")
        counter = FlopCounterMode(display=False)
        with counter:
            out = loss(td)
            sum(out[k] for k in out.keys() if k.startswith("loss_")).backward()
    return counter.get_total_flops() / config.units


class Throughput:
    """Units/s and MFU of a training run from the units it has seen and the time it took.

    Args:
        flops_per_unit: training FLOPs per unit (:func:`train_flops_per_unit`).
        peak: the peak FLOP/s (:func:`peak_flops`); ``None``: no MFU.

    Examples:
        >>> meter = Throughput(flops_per_unit=1e9, peak=1e12)
        >>> meter(units=300, seconds=1.5)
        {'units_per_s': 200.0, 'mfu': 0.2}
        >>> Throughput(1e9, None)(300, 1.5)
        {'units_per_s': 200.0}
    """

    def __init__(self, flops_per_unit: float, peak: float | None):
        self.flops_per_unit = float(flops_per_unit)
        self.peak = peak

    def __call__(self, units: float, seconds: float) -> dict:
        rate = units / seconds if seconds > 0 else 0.0
        out = {"units_per_s": rate}
        if self.peak:
            out["mfu"] = rate * self.flops_per_unit / self.peak
        return out
