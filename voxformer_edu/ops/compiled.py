"""The compiled path of Eq. 3 (`attention_core`'s core "compiled"): the deformable attention core
as a C++ CPU kernel, `csrc/deformable_core.cpp`. `attention_core.deformable_attention_core_reference`
writes the op out; the kernel computes the same sums up to float rounding.

One loop over the points of every (sample, head) reads the 2^dims cells around each point
directly; the backward pass works one (sample, head) block per thread, so it is deterministic
at any thread count. torch builds the kernel on first use with its C++ extension tools (a C++
compiler and ninja; about a minute, cached in ~/.cache/torch_extensions, or
$TORCH_EXTENSIONS_DIR, under a name holding the source's hash: checkouts of different sources
keep their own builds and never rebuild each other's). Where it cannot be built, a warning says
why, once, and the fast path (`ops.fast`) runs instead; so do tensors the kernel does not take
(not on the CPU, or not all float32 or all float64).
"""

from __future__ import annotations

import hashlib
import warnings
from pathlib import Path

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from voxformer_edu.ops import fast

__all__ = ["compiled_kernel", "deformable_core"]

SOURCE = Path(__file__).resolve().parent / "csrc" / "deformable_core.cpp"
_BUILT: dict = {}  # the compiled module once built (or None where it could not be)


def compiled_kernel():
    """The compiled module of `csrc/deformable_core.cpp`, built on first use; None (with a
    warning, once) where it cannot be built, e.g. without a C++ compiler."""
    if "module" not in _BUILT:
        try:
            from torch.utils import cpp_extension

            name = f"voxformer_edu_deformable_core_{hashlib.sha256(SOURCE.read_bytes()).hexdigest()[:12]}"
            _BUILT["module"] = cpp_extension.load(name, [str(SOURCE)], extra_cflags=["-O3"], verbose=False)
        except Exception as exc:  # no compiler, no ninja, a failed build: the fast path runs
            _BUILT["module"] = None
            reason = str(exc).strip().splitlines()[-1][:200] if str(exc).strip() else ""
            warnings.warn(f"attention_core 'compiled': the kernel could not be built ({type(exc).__name__}: "
                          f"{reason}); running the 'fast' core instead", stacklevel=3)
    return _BUILT["module"]


class _CompiledCore(torch.autograd.Function):
    """`deformable_core` through the compiled module, forward and backward."""

    @staticmethod
    def forward(ctx, module, value: Tensor, shapes: Tensor, starts: Tensor, locations: Tensor, weights: Tensor) -> Tensor:
        value, locations, weights = value.contiguous(), locations.contiguous(), weights.contiguous()
        ctx.module = module
        ctx.save_for_backward(value, shapes, starts, locations, weights)
        N, _, M, D = value.shape
        return module.forward(value, shapes, starts, locations, weights).view(N, -1, M * D)  # (N, Lq, M·D)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor):
        value, shapes, starts, locations, weights = ctx.saved_tensors
        N, _, M, D = value.shape
        grad = grad_out.reshape(N, -1, M, D)  # (N, Lq, M, D)
        grad_value, grad_locations, grad_weights = ctx.module.backward(grad, value, shapes, starts, locations, weights)
        return None, grad_value, None, None, grad_locations, grad_weights


def deformable_core(value: Tensor, shapes: tuple[tuple[int, ...], ...], locations: Tensor, weights: Tensor) -> Tensor:
    """Eq. 3 through the compiled kernel where it runs, else `ops.fast.deformable_core`.

    Arguments and result as for `ops.fast.deformable_core`.
    """
    takes = value.device.type == "cpu" and value.dtype in (torch.float32, torch.float64) \
        and locations.dtype == value.dtype == weights.dtype
    module = compiled_kernel() if takes else None
    if module is None:
        return fast.deformable_core(value, shapes, locations, weights)
    sizes = torch.tensor(shapes, dtype=torch.int64)  # (L, dims)
    starts = torch.cumsum(sizes.prod(1), 0) - sizes.prod(1)  # (L,) first row of each map in value
    return _CompiledCore.apply(module, value, sizes, starts, locations, weights)
