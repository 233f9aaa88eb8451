"""Training throughput: units/s and model FLOPs utilisation (MFU), as nanoGPT reports them.

MFU is the model's FLOPs per second over the device's peak. The FLOPs of a
training step are counted, not estimated: the matmuls of one forward and
backward of :class:`~worldagen_rl.objectives.WorldAgenLoss` on a dummy
window, on the ``meta`` device (:func:`train_flops_per_unit`, the same count
as :mod:`worldagen_rl.models.info`'s forward FLOPs per unit, with the
backward; a frozen image encoder costs no backward). The peak
(:func:`peak_flops`) is the recipe's ``train.peak_flops`` if set, else the
card's published dense bf16 rate (:data:`GPU_PEAK_BF16`; an unknown card has
none and MFU is left out), else on the CPU a matmul probe on the training's
threads and dtype, the best of several (:func:`cpu_matmul_peak`). A run
faster than its peak raises the peak to its own rate (:class:`Throughput`), so
MFU is never above 100%.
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


def cpu_matmul_peak(dtype: torch.dtype = torch.float32, size: int = 512, seconds: float = 0.2,
                    trials: int = 5) -> float:
    """FLOP/s of a ``size x size`` matmul on this CPU, as training runs: torch's thread count now, ``dtype``.

    The best of ``trials`` timings of ``seconds / trials`` each: a probe slowed
    by a moment of load elsewhere on the machine is outvoted by the others.
    Measured once per process for each dtype, size and thread count (a run
    that sets ``train.threads`` is measured on its own threads, not on those
    of an earlier call).

    Examples:
        >>> cpu_matmul_peak(seconds=0.01) > 0
        True
    """
    return _matmul_peak(dtype, size, seconds, trials, torch.get_num_threads())


@lru_cache(maxsize=16)
def _matmul_peak(dtype: torch.dtype, size: int, seconds: float, trials: int, threads: int) -> float:
    g = torch.Generator().manual_seed(0)  # never the global generator: a run's data and weights must not see the probe
    a, b = (torch.randn(size, size, generator=g).to(dtype) for _ in range(2))
    a @ b  # warm-up
    best = 0.0
    for _ in range(max(1, trials)):
        reps, start = 0, time.perf_counter()
        while (elapsed := time.perf_counter() - start) < seconds / max(1, trials) or reps < 2:
            a @ b
            reps += 1
        best = max(best, 2 * size**3 * reps / elapsed)
    return best


cpu_matmul_peak.cache_clear = _matmul_peak.cache_clear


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

    MFU never exceeds 1: a run that computes faster than the peak proves the
    peak too low (a CPU probe slowed by load the training did not meet), so
    the peak is raised to the rate observed, and stays there for the run.

    Args:
        flops_per_unit: training FLOPs per unit (:func:`train_flops_per_unit`).
        peak: the peak FLOP/s (:func:`peak_flops`); ``None``: no MFU.

    Attributes:
        raised: whether the peak was raised to an observed rate.

    Examples:
        >>> meter = Throughput(flops_per_unit=1e9, peak=1e12)
        >>> meter(units=300, seconds=1.5)
        {'units_per_s': 200.0, 'mfu': 0.2}
        >>> Throughput(1e9, None)(300, 1.5)
        {'units_per_s': 200.0}
        >>> slow = Throughput(flops_per_unit=1e9, peak=1e11)  # the run computes 2e11 FLOP/s
        >>> slow(units=300, seconds=1.5)["mfu"], slow.peak, slow.raised
        (1.0, 200000000000.0, True)
    """

    def __init__(self, flops_per_unit: float, peak: float | None):
        self.flops_per_unit = float(flops_per_unit)
        self.peak = peak
        self.raised = False

    def __call__(self, units: float, seconds: float) -> dict:
        rate = units / seconds if seconds > 0 else 0.0
        out = {"units_per_s": rate}
        if self.peak:
            achieved = rate * self.flops_per_unit
            if achieved > self.peak:
                self.peak, self.raised = achieved, True
            out["mfu"] = achieved / self.peak
        return out
