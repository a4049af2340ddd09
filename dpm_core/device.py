"""Device selection shared by Warp kernels and torch models."""

from __future__ import annotations

# Fraction of a CUDA device's memory that its stream-ordered pool keeps after a synchronisation.
# Warp leaves the pool's release threshold at 0, so every sync hands freed memory back to the
# driver and the next call maps it again: a 512x512, K=500 kNN spent ~4 ms of its ~40 ms
# allocating its 3 GB of buffers on an H100. A caching pool (as torch's allocator does) keeps it.
MEMPOOL_KEEP_FRACTION = 0.5
_configured: set = set()


def keep_device_memory(device: str) -> None:
    """Let ``device``'s memory pool keep freed memory (once per device; no-op on the CPU or
    where memory pools are unsupported)."""
    import warp as wp

    if device in _configured:
        return
    _configured.add(device)
    dev = wp.get_device(device)
    if dev.is_cuda and dev.is_mempool_supported and wp.get_mempool_release_threshold(dev) == 0:
        wp.set_mempool_release_threshold(dev, MEMPOOL_KEEP_FRACTION)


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
        name = "cuda" if wp.get_cuda_device_count() > 0 else "cpu"
    if name == "cpu":
        return "cpu"
    if name.startswith("cuda"):
        if wp.get_cuda_device_count() == 0:
            raise ValueError(f"device: '{name}' requested but no CUDA device is visible")
        keep_device_memory(name)
        return name
    raise ValueError(f"device: expected auto, cpu or cuda[:N], got {name!r}")
