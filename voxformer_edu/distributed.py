"""Processes: one, or a torchrun job of many (DistributedDataParallel).

torchrun starts one process per GPU and sets RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR
and MASTER_PORT; `setup_world` sees them, joins the process group (NCCL when CUDA is
available, else gloo) and says where this process computes. The rest are the few
collective steps the trainer and the evaluation need: sums and means over the ranks, a
barrier, rank 0's buffers to every rank, a check that the replicas agree, and every
rank's random-number state for checkpoints that resume exactly. In a single process
every one of them is a no-op.

Repeatable CPU math (`warm_up_mkl`). ATen computes float sqrt, exp, log, tanh, ... of
contiguous tensors with MKL's vector math (VML), each intra-op thread on its chunk.
oneMKL 2024.2, the version in torch's wheels, picks each VML function's kernel on its
first call, and when that first call runs on several threads at once, one thread can
run a low-accuracy kernel for its whole chunk. In training
that first concurrent call is AdamW's sqrt in the first step (a parameter of more than
2,048 values is split between two threads): where the race struck, a fresh run at 2
threads ended with other weights than its twin (about one run in four on the machine
that found it), and at one thread never. `setup_world` and every model loaded from a
checkpoint first call each such function once on a few values, in one thread; every
later call then takes the accurate kernel. That removes this cause; it does not make
multi-threaded runs repeat bit for bit on a loaded machine (two 2-thread runs side by side
have still been seen to differ), so bit for bit is promised at one thread only.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as tdist

__all__ = [
    "World", "launched", "default_device", "warm_up_mkl", "setup_world", "sum_over_ranks", "mean_over_ranks",
    "check_replicas", "barrier", "broadcast_buffers", "rng_state", "gather_rng", "restore_rng",
]


@dataclass
class World:
    """Where this process stands among the processes of a run (rank 0 of 1 without torchrun)."""

    rank: int = 0  # this process's rank, 0..size-1
    size: int = 1  # number of processes (world size)
    device: torch.device = torch.device("cpu")  # where this process computes
    owns_group: bool = False  # this module started the process group (and ends it)

    @property
    def main(self) -> bool:
        """Rank 0: the process that prints and writes checkpoints."""
        return self.rank == 0


def launched() -> bool:
    """True inside a torchrun job (or any launch that sets the env:// variables)."""
    return all(k in os.environ for k in ("RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT"))


def default_device(device: str | None) -> torch.device:
    """`device`, or CUDA when available, else the CPU.

    Raises:
        ValueError: `device` is no torch device, or one this machine does not have (CUDA
            in a CPU-only torch, a GPU index beyond the last); the message names it.
    """
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"device {device!r}: not a torch device (expected cpu, cuda or cuda:N)") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            why = "this torch is built without CUDA" if torch.version.cuda is None else "no GPU is visible"
            raise ValueError(f"device {device!r}: CUDA is not available ({why}); use --device cpu")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(f"device {device!r}: this machine has {torch.cuda.device_count()} GPU(s), "
                             f"cuda:0..cuda:{torch.cuda.device_count() - 1}")
    elif dev.type != "cpu":
        backend = getattr(torch.backends, dev.type, None)
        if backend is None or not getattr(backend, "is_available", lambda: False)():
            raise ValueError(f"device {device!r}: not available here (expected cpu, cuda or cuda:N)")
    return dev


# The float unary ops ATen hands to MKL's VML (aten/src/ATen/cpu/vml.h)
_VML_OPS = ("sqrt", "exp", "expm1", "log", "log1p", "log2", "log10", "sin", "cos", "tan", "tanh", "asin", "acos",
            "atan", "erf", "erfc", "erfinv", "trunc")
_warmed_up = False


def warm_up_mkl() -> None:
    """Call each of MKL's vector-math functions once, in this thread, on a few values of
    float32 and float64, so that no first call ever runs on several threads at once
    (see the module docstring). Once per process; it takes about 10 ms."""
    global _warmed_up
    if _warmed_up:
        return
    for dtype in (torch.float32, torch.float64):
        x = torch.full((64,), 0.5, dtype=dtype)  # < 2,048 values: one thread
        for name in _VML_OPS:
            getattr(torch, name)(x)
    _warmed_up = True


def setup_world(device: str | None = None) -> World:
    """Join the torchrun job this process belongs to, if any.

    Args:
        device: "cpu", "cuda" or "cuda:N" for a single process; None: CUDA when available.
            Under torchrun each process takes GPU LOCAL_RANK when CUDA is available
            (NCCL) and the CPU otherwise, or when `device` is "cpu" (gloo).

    Returns:
        `World` of this process.
    """
    if not launched() and not tdist.is_initialized():
        return World(device=default_device(device))
    if device is not None and device != "cpu":
        default_device(device)  # a device this machine has (each rank then takes LOCAL_RANK's GPU)
    use_cuda = torch.cuda.is_available() and device != "cpu"
    owns = not tdist.is_initialized()
    if owns:
        tdist.init_process_group("nccl" if use_cuda else "gloo")  # env://, as torchrun sets it
    if use_cuda:
        dev = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(dev)
    else:
        dev = torch.device("cpu")
    return World(tdist.get_rank(), tdist.get_world_size(), dev, owns)


def sum_over_ranks(array: np.ndarray, world: World) -> np.ndarray:
    """Elementwise sum of a numpy array over every process (itself in a single process)."""
    if world.size == 1:
        return array
    tensor = torch.from_numpy(np.ascontiguousarray(array)).to(world.device)
    tdist.all_reduce(tensor)
    return tensor.cpu().numpy()


def mean_over_ranks(tensor: torch.Tensor, world: World) -> torch.Tensor:
    """Mean of a tensor over every process."""
    tensor = tensor.detach().clone()
    if world.size > 1:
        tdist.all_reduce(tensor)
        tensor /= world.size
    return tensor


def check_replicas(model: torch.nn.Module, world: World) -> None:
    """Raise when the processes' parameters differ (gradients not synchronised): every rank
    compares a float64 sum and sum of squares of each parameter with rank 0's."""
    if world.size == 1:
        return
    params = [p.detach().double() for p in model.parameters()]
    mine = torch.stack([torch.stack([p.sum(), (p * p).sum()]) for p in params])  # (n_params, 2)
    every = [torch.empty_like(mine) for _ in range(world.size)]
    tdist.all_gather(every, mine)
    for rank, theirs in enumerate(every[1:], start=1):
        if not torch.equal(theirs, every[0]):
            name = [n for (n, _), a, b in zip(model.named_parameters(), theirs, every[0]) if not torch.equal(a, b)][0]
            raise RuntimeError(f"DistributedDataParallel: rank {rank}'s parameter {name!r} differs from rank 0's")


def barrier(world: World) -> None:
    """Wait for every process (after rank 0 writes a file the others may read)."""
    if world.size > 1:
        tdist.barrier()


def broadcast_buffers(model: torch.nn.Module, world: World) -> None:
    """Rank 0's buffers (BatchNorm's running statistics) to every rank, as
    DistributedDataParallel does before each forward: validation needs them too."""
    if world.size > 1:
        for buffer in model.buffers():
            tdist.broadcast(buffer, 0)


def rng_state(world: World) -> dict:
    """This process's random-number state (CPU and, on a GPU, CUDA)."""
    cuda = torch.cuda.get_rng_state(world.device) if world.device.type == "cuda" else None
    return {"cpu": torch.get_rng_state(), "cuda": cuda}


def gather_rng(world: World) -> list[dict]:
    """Every rank's random-number state, in rank order."""
    if world.size == 1:
        return [rng_state(world)]
    states = [None] * world.size
    tdist.all_gather_object(states, rng_state(world))
    return [{k: None if v is None else v.cpu() for k, v in s.items()} for s in states]


def restore_rng(saved: list[dict], world: World, seed: int, step: int) -> None:
    """Restore this rank's saved random-number state; with another number of processes
    than the checkpoint's, draw from a fresh seed instead (and say so)."""
    if len(saved) == world.size:
        torch.set_rng_state(saved[world.rank]["cpu"])
        if saved[world.rank]["cuda"] is not None and world.device.type == "cuda":
            torch.cuda.set_rng_state(saved[world.rank]["cuda"], world.device)
        return
    torch.manual_seed(seed + 1_000_003 * (step + 1) + world.rank)
    if world.main:
        print(f"resume: checkpoint of {len(saved)} process(es), now {world.size}: "
              "the sample order continues exactly, the dropout draws do not")
