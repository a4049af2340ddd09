"""Device selection shared by Warp kernels and torch models."""

from __future__ import annotations


def resolve_device(name: str = "auto") -> str:
    """Map ``auto|cpu|cuda|cuda:N`` to a concrete device string.

    ``auto`` picks ``cuda`` when Warp sees a CUDA device, else ``cpu``. Asking for
    ``cuda`` on a machine without one is an error, not a silent fallback: a run
    that was meant for the GPU should not quietly take days on the CPU.
    """
    import warp as wp

    wp.init()
    name = str(name)
    if name == "auto":
        return "cuda" if wp.get_cuda_device_count() > 0 else "cpu"
    if name == "cpu":
        return "cpu"
    if name.startswith("cuda"):
        if wp.get_cuda_device_count() == 0:
            raise ValueError(f"device: '{name}' requested but no CUDA device is visible")
        return name
    raise ValueError(f"device: expected auto, cpu or cuda[:N], got {name!r}")
