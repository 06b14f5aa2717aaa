"""Where the learner runs: ``--device auto|cpu|cuda``.

The learner (agent network, mixer or critic, the fused recurrence, the targets and the optimiser)
lives on one device; the collectors always run on the CPU cores, with weights exported as NumPy
copies, and checkpoints and resumable states are written from CPU copies, so a run trained on a
GPU produces the same files a CPU run does and the CAV nodes load them unchanged.
"""

from __future__ import annotations

import torch

DEVICES = ("auto", "cpu", "cuda")
"""``auto``: ``cuda`` where :func:`torch.cuda.is_available`, else ``cpu``."""


def resolve_device(name: str) -> torch.device:
    """The device of ``--device name`` (``ValueError`` for an unknown name, or ``cuda`` on a
    machine where PyTorch sees no CUDA device)."""
    if name not in DEVICES:
        raise ValueError(f"--device {name!r} must be one of {DEVICES}")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError(
            "--device cuda: PyTorch sees no CUDA device here (torch.cuda.is_available() is "
            f"False; torch {torch.__version__}, built for CUDA {torch.version.cuda}); use "
            "--device cpu or auto"
        )
    return torch.device(name)


def device_name(device: torch.device) -> str:
    """``cpu``, or ``cuda (<GPU name>)``: what a run's config and the benchmark report."""
    if device.type == "cuda":
        return f"cuda ({torch.cuda.get_device_name(device)})"
    return device.type


def synchronise(device: torch.device) -> None:
    """Wait for the device's queued work (timings of CUDA code need it; a no-op on the CPU)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
