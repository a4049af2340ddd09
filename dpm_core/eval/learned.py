"""Trained networks as evaluation methods: a ``model.safetensors`` (stage ``train``, or the
committed ``data/models/``) becomes a learned method of :mod:`dpm_core.eval.methods`, fed by the
preprocessing its training shards were made with (:func:`~dpm_core.eval.methods.network_features`,
i.e. ``dpm_core.nn.features``) and run on the shading points' device.

A kernel-predicting network (DPM, DPM-L, DPM-any-K) returns one weight per photon and the
estimate is paper Eqn. 2 (``learned_estimate``); the direct baseline returns the tone-mapped
radiance, turned back into irradiance with the shading point's albedo.
"""

from __future__ import annotations

import hashlib
import logging
import math
from pathlib import Path

import numpy as np

from dpm_core.eval.methods import register_learned

log = logging.getLogger(__name__)
CHUNK_ENTRIES = 1 << 22   # photon rows (points x K) per forward pass of a network on a GPU
# On a CPU, as many rows as keep the widest layer's activations at ~8 MB (cache-sized): 32768 rows
# for DPM, 8192 for DPM-L. On the 2-core dev CPU 3-5x faster than 2^22 rows (DPM-L K=500, 4096
# points: 3.5 s against 16.7 s; benchmarks/train.py --infer-only, docs/benchmarks.md).
CPU_LAYER_BYTES = 8 << 20


def chunk_entries(cfg, device) -> int:
    """Photon rows per forward pass of the eager network ``cfg`` on ``device``."""
    import torch

    if torch.device(device).type != "cpu":
        return CHUNK_ENTRIES
    return max(1, CPU_LAYER_BYTES // (4 * max(cfg.extractor + cfg.predictor)))


def point_slices(Q: int, K: int, rows: int) -> list[slice]:
    """Ranges of the Q points, each of at most ``rows`` photon rows (points x K); Q = 0 gives one
    empty range."""
    step = max(1, rows // max(K, 1))
    return [slice(i, min(i + step, Q)) for i in range(0, max(Q, 1), step)]


def _sha(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


FUSED_KERNELS = ("triton", "mma")   # register_model(kernel=...), evaluate.fused_kernel


def register_model(path: str | Path, ks: tuple[int, ...] = (50,), device: str = "cpu",
                   name: str | None = None, fused: bool = False, kernel: str = "triton") -> list[str]:
    """Register the network in ``path`` under ``name`` (default: its folder's name, e.g.
    ``dpm_k50``). A network trained for one K is registered at that K (from its header); a
    one-network-for-every-K model once per K of ``ks`` (``<name>@k<K>``). Returns the names.

    ``fused=True`` runs the network through a fused kernel instead of layer by layer: ``kernel``
    "triton" (``dpm_core.nn.fused``) or "mma" (``dpm_core.nn.fused_mma``, tensor cores, for
    networks of <= 64 channels a layer; wider ones take the Triton kernel). Off by default:
    each is checked per card (``tools/gpu/fused_check.py [--backend mma]``)."""
    import torch

    from dpm_core.nn import fused as fused_kernel
    from dpm_core.nn.checkpoint import load_model
    from dpm_core.nn.loss import inverse_mulaw
    from dpm_core.nn.models import direct_log_scale

    path = Path(path)
    eager, header = load_model(path, device=device)
    if kernel not in FUSED_KERNELS:
        raise ValueError(f"kernel: expected one of {list(FUSED_KERNELS)}, got {kernel!r}")
    kind = None
    if fused:
        from dpm_core.nn import fused_mma

        fits = max(*eager.cfg.extractor, *eager.cfg.predictor) <= fused_mma.MAX_WIDTH
        kind = "mma" if kernel == "mma" and fits and fused_mma.supported(device) else "triton"
    net = {"model": (fused_mma.MmaNetwork(eager) if kind == "mma" else fused_kernel.FusedNetwork(eager))
           if fused else eager}
    cfg, tag = eager.cfg, _sha(path) + ({"triton": "-fused", "mma": "-fused-mma"}[kind] if fused else "")
    name = name or path.parent.name
    trained_k = header.get("k")
    rows = chunk_entries(cfg, device)

    def chunks(Q: int, K: int):
        """Point ranges of at most ``rows`` photon rows: a 512x512 image at K = 500 through DPM-L
        at once would need ~24 GB of activations (the fused kernel keeps none: one range)."""
        return point_slices(Q, K, rows if net["model"] is eager else max(Q, 1) * max(K, 1))

    def model(*args):
        """The fused network, or the eager one where Triton cannot build the kernel for this card
        (e.g. too little shared memory for DPM-L's tile): said once, then eager from there on."""
        if net["model"] is not eager:
            try:
                return net["model"](*args)
            except Exception as e:  # noqa: BLE001 - only Triton's own errors fall back
                if not type(e).__module__.startswith("triton"):
                    raise
                log.warning("%s: the fused kernel failed on %s (%s: %s); eager from here on", name, device,
                            type(e).__name__, str(e).splitlines()[0][:200])
                net["model"] = eager
                return torch.cat([eager(*(a[c] if torch.is_tensor(a) and a.dim() else a for a in args))
                                  for c in chunks(*args[1].shape)])
        return eager(*args)

    @torch.no_grad()
    def weights(features, mask, *, radius, n_emitted, n_photons, k):
        n = torch.full((features.shape[0],), float(n_photons), device=features.device)
        return torch.cat([model(features[c], mask[c], n[c], k) for c in chunks(*mask.shape)])

    @torch.no_grad()
    def irradiance(features, mask, *, radius, n_emitted, n_photons, k, albedo):
        dev = features.device
        a = torch.as_tensor(np.asarray(albedo, np.float32), device=dev)
        N = torch.full((features.shape[0],), float(n_emitted), dtype=torch.float64, device=dev)
        n = torch.full((features.shape[0],), float(n_photons), device=dev)
        scale = direct_log_scale(a, radius, N)
        t = torch.cat([model(features[c], mask[c], n[c], scale[c], k).float() for c in chunks(*mask.shape)])
        L = inverse_mulaw(t, cfg.mu)                                  # W m^-2 sr^-1
        return math.pi * L / a.clamp_min(1e-12)                       # E = pi L / albedo

    predict, direct = (irradiance, True) if cfg.arch == "direct" else (weights, False)
    if cfg.any_k or trained_k is None or isinstance(trained_k, list):
        names = [f"{name}@k{k}" for k in ks]
        for n_, k in zip(names, ks):
            register_learned(n_, predict, int(k), tag=tag, direct=direct)
        return names
    register_learned(name, predict, int(trained_k), tag=tag, direct=direct)
    return [name]
