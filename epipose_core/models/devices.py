"""Checking a torch device name before anything is loaded onto it.

Without this a missing GPU shows up much later and in disguise: ``torch.load(map_location=
'cuda')`` on a machine without CUDA fails inside the unpickler, which reads as a corrupt
checkpoint.
"""

from __future__ import annotations

import re

__all__ = ["DEVICE_CHOICES", "check_device", "multiplies_bfloat16"]

DEVICE_CHOICES = ("cpu", "cuda", "cuda:N", "mps")
_DEVICE = re.compile(r"(cpu|cuda|cuda:(\d+)|mps)")


def check_device(device: str, require_available: bool = True) -> str:
    """``device`` when this machine has it; otherwise ValueError saying what is missing.

    Args:
        device: 'cpu', 'cuda', 'cuda:N' or 'mps'.
        require_available: False checks the name only (and does not import torch).

    Raises:
        ValueError: for another name, or a device that torch cannot use here (no CUDA, fewer
            GPUs than the index asks for, no MPS).
    """
    match = _DEVICE.fullmatch(str(device))
    if match is None:
        raise ValueError(f"device '{device}' is not one of {list(DEVICE_CHOICES)}")
    if device == "cpu" or not require_available:
        return device
    import torch  # only a GPU device needs torch here

    if device == "mps":
        if not torch.backends.mps.is_available():
            raise ValueError("device 'mps' asked for, but MPS is not available on this machine")
        return device
    if not torch.cuda.is_available():
        built = torch.version.cuda
        why = f"torch {torch.__version__} was built for CUDA {built} but finds no GPU"
        if built is None:
            why = f"torch {torch.__version__} was built without CUDA"
        raise ValueError(f"device '{device}' asked for, but CUDA is not available: {why}; use cpu")
    index = int(match.group(2) or 0)
    count = torch.cuda.device_count()
    if index >= count:
        raise ValueError(
            f"device '{device}' asked for, but this machine has {count} CUDA device(s) "
            f"(cuda:0 to cuda:{count - 1})"
        )
    return device


def multiplies_bfloat16(device) -> bool:
    """Whether the torch ``device`` is a CPU that multiplies bfloat16 natively, so faster than
    float32: AVX512-BF16 (AMD Zen 4 and later, Intel Cooper Lake and later); elsewhere bfloat16
    is emulated and slower. Any other device: False, since its speed-up was measured on a CPU
    only (on a GPU the lifter's small matrices do not wait on precision)."""
    import torch

    if torch.device(device).type != "cpu":
        return False
    supported = getattr(torch.cpu, "_is_avx512_bf16_supported", None)  # no public API yet
    return bool(supported is not None and supported())
