"""One device switch for the whole bundle: ``--device cpu|cuda`` selects both the simulator's
Taichi arch and torch's device.

Every command that simulates or runs a model (train, transfer, attention, evaluate, gallery, sweep,
the benchmarks) takes ``--device`` through :func:`add_device_argument` and checks it with
:func:`check_device` before any work. ``cpu`` is the tested path (bit-for-bit what the runs did
before this switch existed); ``cuda`` puts the Taichi engine on ``ti.cuda`` and the models,
rollout buffers and minibatches on ``cuda`` (the CUDA path has not been run: no GPU was lent to
this project so far).
"""
from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

DEVICES: tuple[str, ...] = ("cpu", "cuda")


def check_device(device: str, require_available: bool = True) -> str:
    """Validate ``device`` ("cpu" or "cuda"); returns it.

    ``require_available``: for "cuda", also check that torch sees a CUDA device (a sweep that
    submits to a cluster checks only the name: the login node may have no GPU, the job checks
    again). Raises ValueError with what to do otherwise."""
    if device not in DEVICES:
        raise ValueError(f"unknown device {device!r}; choose one of {', '.join(DEVICES)}")
    if device == "cuda" and require_available:
        import torch

        if not torch.cuda.is_available():
            build = torch.version.cuda or "none (CPU-only torch build)"
            raise ValueError(f"--device cuda was asked for but torch sees no CUDA device (torch {torch.__version__}, "
                             f"CUDA {build}); install a CUDA build of torch on a GPU machine or use --device cpu")
    return device


def sim_arch(device: str) -> str:
    """The Taichi arch of ``device`` (the simulator's ``arch`` argument): "cpu" or "cuda"."""
    return check_device(device, require_available=False)


def torch_device(device: str) -> torch.device:
    """The torch device of ``device``."""
    import torch

    return torch.device(check_device(device, require_available=False))


def add_device_argument(parser: argparse.ArgumentParser) -> None:
    """``--device cpu|cuda`` (``--arch`` is accepted as its old spelling)."""
    parser.add_argument("--device", "--arch", dest="device", default="cpu", choices=list(DEVICES),
                        help="cpu (default) or cuda: the simulator's Taichi arch and torch's device together")
