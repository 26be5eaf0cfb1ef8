"""Where a training runs: the process group (torchrun), the device, the CPU threads, the precision,
the optimizer's kernels and whether the step is compiled.

Launched by ``torchrun --nproc_per_node N`` (WORLD_SIZE > 1 in the environment) a training runs with
DistributedDataParallel: gloo on the CPU, nccl on CUDA; rank 0 writes the files.
"""

from __future__ import annotations

import os
import shutil
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Iterator

import torch

from ..errors import ConfigError


@dataclass
class Dist:
    """The process group: rank, world size, local rank, device."""

    rank: int
    world: int
    local_rank: int
    device: torch.device
    created_group: bool = False

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        """Wait for every rank (nothing to wait for in a single process)."""
        if self.world > 1:
            torch.distributed.barrier()


def setup_distributed(device_cfg: str) -> Dist:
    """Read torchrun's environment (RANK, WORLD_SIZE, LOCAL_RANK) and pick the device; initialise
    the process group when WORLD_SIZE > 1 (nccl on CUDA, gloo on the CPU)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device_cfg == "auto":
        device = torch.device(f"cuda:{local}" if torch.cuda.is_available() else "cpu")
    elif device_cfg == "cuda":
        device = torch.device(f"cuda:{local}")
    else:
        device = torch.device(device_cfg)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"train.device is {device_cfg!r} but CUDA is not available")
        torch.cuda.set_device(device)
    created = False
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
        created = True
    return Dist(rank, world, local, device, created)


@contextmanager
def distributed(train) -> Iterator[Dist]:
    """The process group of a training with the ``train`` config section (``config.ScheduleConfig``):
    device; CPU threads (``train.threads``, or under torchrun on the CPU the cores shared by the
    ranks); deterministic kernels; the group is closed again on exit when this call opened it (on a
    normal exit after a barrier, so that no rank tears it down while another still uses it)."""
    dist = setup_distributed(train.device)
    try:
        if train.threads > 0:
            torch.set_num_threads(train.threads)
        elif dist.world > 1 and dist.device.type == "cpu":
            torch.set_num_threads(max(1, (os.cpu_count() or 1) // dist.world))
        if train.deterministic:
            torch.backends.cudnn.deterministic = True
            torch.backends.cudnn.benchmark = False
        yield dist
        if dist.created_group:  # no rank tears the group down while another still uses it
            torch.distributed.barrier()
    finally:
        if dist.created_group:
            torch.distributed.destroy_process_group()


def resolve_precision(precision: str, device: torch.device) -> str:
    """fp32 or bf16: ``auto`` is bf16 on a GPU that supports it and on a CPU with native bf16
    (AVX512-BF16 or AMX), where oneDNN's bf16 convolutions are about 1.5x faster than fp32."""
    if precision != "auto":
        return precision
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    native = any(getattr(torch.cpu, f, lambda: False)() for f in ("_is_avx512_bf16_supported", "_is_amx_tile_supported"))
    return "bf16" if native else "fp32"


def fused_optimizer(device: torch.device) -> dict:
    """Keyword arguments that give torch's Adam / AdamW its fused kernel where it has one (CPU and
    CUDA, float32 parameters): one pass over all parameters instead of a loop of small ops per tensor."""
    return {"fused": True} if device.type in ("cpu", "cuda") else {}


def resolve_compile(value, device: torch.device, world: int) -> tuple[bool, str]:
    """(whether the training step is compiled with ``torch.compile``, why not when it is not) for
    ``train.compile``: true, false or auto. auto compiles on CUDA only: on this project's 2-core
    CPU the compiled step measured from 8 % slower to 17 % faster than the eager one, by preset and
    phase, after 15-50 s of compiling that count against ``--minutes`` (docs/results/bench_train.json,
    "accounting"; about 86 s for a pose network's two phases on an empty inductor cache, and 1.14x
    side by side over 2,000 steps: docs/train.md). true on a CPU needs a C++ compiler (inductor:
    ``CXX`` or g++); under torchrun the step stays eager."""
    if value is False or (value == "auto" and device.type != "cuda"):
        return False, ""
    if world > 1:
        return False, "the compiled step is single-process only (torchrun runs it eager)"
    cxx = os.environ.get("CXX") or "g++"  # inductor's compiler on the CPU
    if device.type == "cpu" and shutil.which(cxx) is None:
        return False, f"torch.compile on the CPU needs a C++ compiler ({cxx}), and there is none"
    return True, ""
