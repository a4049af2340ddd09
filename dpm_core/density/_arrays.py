"""Array plumbing shared by the density modules: numpy / torch / wp.array in, same kind out.

The rule every public function in ``dpm_core.density`` follows: the kind of array it returns
matches the kind of its first array argument (numpy -> numpy, torch -> torch, wp.array ->
wp.array on the requested device). Computation happens in Warp on ``device``.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from dpm_core.device import keep_device_memory, resolve_device


def is_torch(x) -> bool:
    return type(x).__module__.startswith("torch")


def kind_of(x) -> str:
    if isinstance(x, wp.array):
        return "warp"
    if is_torch(x):
        return "torch"
    return "numpy"


def same_rows(func: str, **arrays) -> int:
    """The common number of rows (first dimension) of ``arrays`` of any kind; a ValueError naming
    them otherwise. Every kernel indexes its arrays by one thread index: a shorter array would be
    read past its end (garbage on the CPU, a fault or garbage on the GPU), never reported."""
    rows = {name: int(a.shape[0]) if getattr(a, "ndim", 1) else 0 for name, a in arrays.items()}
    if len(set(rows.values())) > 1:
        raise ValueError(f"{func}: {', '.join(rows)}: expected the same number of rows, got "
                         + ", ".join(map(str, rows.values())))
    return next(iter(rows.values()))


def device_of(device: str, like=None) -> str:
    """``auto`` resolves to the device a wp.array/torch input already lives on, if any."""
    if device == "auto" and like is not None:
        if isinstance(like, wp.array):
            keep_device_memory(str(like.device))
            return str(like.device)
        if is_torch(like):
            if not like.is_cuda:
                return "cpu"
            idx = like.device.index
            return resolve_device("cuda" if idx is None else f"cuda:{idx}")
    return resolve_device(device)


def to_wp(x, dtype, device: str, shape_tail: tuple = ()) -> wp.array:
    """View/copy ``x`` as a wp.array of ``dtype`` on ``device``.

    ``shape_tail`` is the trailing numpy shape folded into a vector dtype (e.g. (3,) for vec3).
    """
    if isinstance(x, wp.array):
        if x.dtype == dtype and str(x.device) == str(wp.get_device(device)):
            return x
        x = x.numpy()
    elif is_torch(x):
        x = x.detach()
        np_dtype = _np_scalar(dtype)
        t = x.to(dtype=_torch_dtype(np_dtype)).contiguous()
        if (t.is_cuda and str(device).startswith("cuda")) or (not t.is_cuda and device == "cpu"):
            return wp.from_torch(t, dtype=dtype)
        x = t.cpu().numpy()
    a = np.ascontiguousarray(x, dtype=_np_scalar(dtype))
    if shape_tail and a.shape[-len(shape_tail):] != shape_tail:
        raise ValueError(f"expected trailing shape {shape_tail}, got array of shape {a.shape}")
    return wp.array(a, dtype=dtype, device=device)


def _np_scalar(dtype):
    scalar = getattr(dtype, "_wp_scalar_type_", dtype)
    return np.dtype(wp.dtype_to_numpy(scalar))


def _torch_dtype(np_dtype):
    import torch

    return {np.dtype("float32"): torch.float32, np.dtype("float64"): torch.float64,
            np.dtype("int32"): torch.int32}[np.dtype(np_dtype)]


def to_kind(a: wp.array, kind: str):
    """Return ``a`` as the array kind the caller passed in."""
    if kind == "warp":
        return a
    if kind == "torch":
        return wp.to_torch(a)
    return a.numpy()
