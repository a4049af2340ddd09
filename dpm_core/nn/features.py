"""Network input of DPM: the 9 channels per photon, computed once here for the shard stage,
training and inference alike (so the three cannot drift apart).

Per shading point q with unit normal n, bandwidth r (metres) and frame angle theta, and per
neighbour photon i (position x_i in metres, incoming direction wi_i unit, RGB flux Phi_i in W per
emitted path, from a set of N emitted paths), channels, all in [-1, 1]:

* 0..2 ``(x_i - x_q)`` in the local frame ``(t, b, n)`` divided by r (a photon within r lies in
  the unit ball);
* 3..5 ``wi_i`` in the same frame;
* 6..8 ``2 t(u) - 1`` per RGB channel with ``t(u) = (log(u + a) - log a) / (log(u + a) - log a + 1)``,
  ``a = FLUX_A = 0.01`` and ``u = Phi_i / (N pi r^2)`` in W/m^2: the photon's share of the
  uniform-kernel irradiance estimate. Dividing by ``N pi r^2`` (not just using Phi) is what makes
  the channel invariant to a uniform scene scale (x -> s x, Phi -> s^2 Phi keeps the irradiance)
  and, in expectation, to the photon count; ``sum_i u_i`` over the valid photons is exactly the
  uniform-kernel estimate E (W/m^2).

The tangent ``t`` is the branchless orthonormal basis of Duff et al. 2017 (a function of n only)
rotated about n by theta (seeded per point: the paper's random frame rotation); ``b = n x t``.
Rows ``j >= valid`` are padding and are exactly 0, whatever the inputs hold there.

Everything is torch, batched over points (no Python loop over points), on the inputs' device.
"""

from __future__ import annotations

import math

import numpy as np
import torch

FLUX_A = 0.01          # the constant a of t(u); stored in every shard's metadata
N_CHANNELS = 9
CHANNELS = ("pos_t", "pos_b", "pos_n", "wi_t", "wi_b", "wi_n", "flux_r", "flux_g", "flux_b")
MIN_RADIUS = 1.0e-6    # metres; a bandwidth below this is clamped (as dpm_core.density does)


def _flux_transform_(u: torch.Tensor, a: float = FLUX_A) -> torch.Tensor:
    """:func:`flux_transform` in place on a float tensor holding u (its memory is reused: the
    loader's hot path). ``2 t - 1`` is written ``1 - 2 / (l + 1)`` with ``l = log1p(u / a)``:
    the same value, and u = inf gives 1 without an inf / inf."""
    return u.clamp_min_(0.0).div_(a).log1p_().add_(1.0).reciprocal_().mul_(-2.0).add_(1.0)


def flux_transform(u: torch.Tensor, a: float = FLUX_A) -> torch.Tensor:
    """``2 t(u) - 1`` in [-1, 1) for u >= 0 (negative u is clamped to 0, +inf maps to 1).

    ``log(u + a) - log a`` is computed as ``log1p(u / a)`` in float32 at least, so u from 1e-45 to
    3e38 stays finite and monotone.
    """
    u = u.to(torch.float64 if u.dtype == torch.float64 else torch.float32, copy=True)
    return _flux_transform_(u, a)


def flux_inverse(y: torch.Tensor, a: float = FLUX_A) -> torch.Tensor:
    """Inverse of :func:`flux_transform`: u = a * expm1(t / (1 - t)), t = (y + 1) / 2."""
    t = (y.double() + 1.0) / 2.0
    return a * torch.expm1(t / (1.0 - t))


def orthonormal_basis(n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Tangents (t0, b0) [Q,3] of unit normals n [Q,3] (Duff et al. 2017, branchless, continuous
    except across n_z = 0 sign flips): (t0, b0, n) is right-handed."""
    x, y, z = n.unbind(-1)
    sign = torch.where(z >= 0, torch.ones_like(z), -torch.ones_like(z))
    a = -1.0 / (sign + z)
    b = x * y * a
    t0 = torch.stack([1.0 + sign * x * x * a, sign * b, -sign * x], -1)
    b0 = torch.stack([b, sign + y * y * a, -y], -1)
    return t0, b0


def local_frame(normal: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rows (t, b, n) [Q,3,3] of the shading frame: the basis of ``normal`` (normalised) with the
    tangents rotated by ``angle`` [Q] (radians) about it. ``frame @ v`` takes a world vector to
    local coordinates."""
    n = torch.nn.functional.normalize(normal.float(), dim=-1)
    t0, b0 = orthonormal_basis(n)
    c, s = torch.cos(angle.float())[:, None], torch.sin(angle.float())[:, None]
    t = c * t0 + s * b0
    b = torch.linalg.cross(n, t, dim=-1)
    return torch.stack([t, b, n], dim=-2)


def valid_mask(valid: torch.Tensor, k: int) -> torch.Tensor:
    """[Q,K] bool: True for the first ``valid[q]`` of the K rows."""
    return torch.arange(k, device=valid.device)[None, :] < valid.long()[:, None]


def flux_channels(flux: torch.Tensor, n_emitted: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
    """Channels 6..8 [Q,K,3] from raw flux [Q,K,3] (W per path), N [Q] and r [Q] (m)."""
    r = radius.double().clamp_min(MIN_RADIUS)
    # the per-point scale in float64 (N pi r^2 spans 1e-12..1e12), the [Q,K,3] product in float32:
    # Phi / (N pi r^2) stays within float32 for Phi in 1e-20..1e20 (tested) and halves the cost
    scale = (1.0 / (n_emitted.double() * math.pi * r * r)).float()
    return _flux_transform_(flux.float() * scale[:, None, None])   # the product is a fresh tensor


def photon_features(shading_position: torch.Tensor, shading_normal: torch.Tensor,
                    photon_position: torch.Tensor, photon_wi: torch.Tensor, photon_flux: torch.Tensor,
                    valid: torch.Tensor, radius: torch.Tensor, angle: torch.Tensor,
                    n_emitted: torch.Tensor) -> torch.Tensor:
    """The 9 channels [Q,K,9] float32 (module doc) of the K neighbour photons of Q points.

    Args: shading_position, shading_normal [Q,3] (world, m; unit normal); photon_position,
    photon_wi, photon_flux [Q,K,3] (world m, unit, W per emitted path); valid [Q] int (the first
    ``valid`` rows are real photons); radius [Q] m (distance to the K-th photon, or the search
    radius when fewer were found); angle [Q] radians; n_emitted [Q] (or scalar) emitted paths.
    """
    Q, K = photon_position.shape[:2]
    mask = valid_mask(valid, K)[..., None]
    frame = local_frame(shading_normal, angle)                         # [Q,3,3]
    r = radius.float().clamp_min(MIN_RADIUS)[:, None, None]
    rel = photon_position.float() - shading_position.float()[:, None, :]
    # where() rather than multiply by the mask, so NaN/inf garbage in padding rows cannot leak
    rel = torch.where(mask, rel, torch.zeros_like(rel))
    pos = torch.einsum("qij,qkj->qki", frame, rel) / r
    wi = torch.einsum("qij,qkj->qki", frame, torch.where(mask, photon_wi.float(), torch.zeros_like(rel)))
    n = torch.as_tensor(n_emitted, device=photon_position.device).double().expand(Q)
    flux = flux_channels(torch.where(mask, photon_flux.float(), torch.zeros_like(rel)), n, radius)
    out = torch.cat([pos, wi, flux], -1).clamp(-1.0, 1.0)             # rounding may reach 1 + 1e-7
    return torch.where(mask, out, torch.zeros_like(out))


def neighbourhood_radius(dist: torch.Tensor, valid: torch.Tensor, k: int,
                         search_radius: float = math.inf) -> torch.Tensor:
    """r [Q] (m) from sorted distances [Q,>=k] (m): the k-th distance where ``valid >= k``, else
    the search radius, or the farthest found photon when the search was unbounded (at least
    MIN_RADIUS: no photon at all gives MIN_RADIUS, a harmless value with every row padding)."""
    kth = dist[:, k - 1].float()
    if math.isfinite(search_radius):
        fewer = torch.full_like(kth, float(search_radius))
    else:
        last = (valid.long().clamp(1, dist.shape[1]) - 1)[:, None]
        fewer = torch.where(valid[:, None] > 0, dist.gather(1, last), torch.zeros_like(last, dtype=dist.dtype))
        fewer = fewer[:, 0].float()
    r = torch.where(valid >= k, kth, fewer)
    return torch.nan_to_num(r, nan=MIN_RADIUS, posinf=MIN_RADIUS).clamp_min(MIN_RADIUS)


def retake_k(features: torch.Tensor, flux: torch.Tensor, dist: torch.Tensor, valid: torch.Tensor,
             radius: torch.Tensor, n_emitted: torch.Tensor, k: int,
             search_radius: float = math.inf) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Re-take the nearest ``k <= K_max`` of stored neighbourhoods, as if searched with K = k.

    Inputs are the stored rows: ``features`` [B,Kmax,>=6] (any float dtype, any strides; only
    channels 0..5 are read) made with r = ``radius`` [B] (r at K_max), raw ``flux`` [B,Kmax,3],
    sorted distances ``dist`` [B,Kmax] (m), ``valid`` [B], ``n_emitted`` [B]. New r_k = distance
    of the k-th photon (fewer valid: the stored radius, which is then the search radius or
    farthest photon as at K_max); positions are rescaled by r_Kmax / r_k, directions kept, flux
    channels computed from the raw float32 flux with r_k (as :func:`flux_channels`). Returns
    (features [B,k,9] float32, flux [B,k,3] float32, mask [B,k] bool, radius [B] float32), rows
    past ``valid`` exactly 0.

    In-place ops on contiguous temporaries (the DataLoader workers' hot path).
    """
    B, K_max = features.shape[:2]
    if not 1 <= k <= K_max:
        raise ValueError(f"retake_k: k must be in [1, K_max={K_max}], got {k}")
    valid = valid.long()
    r_k = torch.where(valid >= k, dist[:, k - 1].float(), radius.float()).clamp_min(MIN_RADIUS)
    pad = ~valid_mask(valid.clamp_max(k), k)[..., None]
    scale = (radius.float().clamp_min(MIN_RADIUS) / r_k)[:, None, None]
    # contiguous copies first (in-place ops and float16 -> float32 on strided views do not
    # vectorise: 5x slower); positions scaled by r_Kmax / r_k, directions by 1
    s6 = torch.ones((B, 1, 6), dtype=torch.float32, device=features.device)
    s6[:, :, 0:3] = scale
    pw = features[:, :k, 0:6].contiguous().to(torch.float32, copy=True).mul_(s6).clamp_(-1.0, 1.0)
    # full neighbourhoods (the common case) skip both masked fills on the CPU; on an accelerator
    # the test would be a host sync per batch, and the fills cost less than it
    any_pad = bool(pad.any()) if features.device.type == "cpu" else True
    fl = flux[:, :k].to(torch.float32, copy=True)
    if any_pad:
        fl.masked_fill_(pad, 0.0)
    # u = Phi / (N pi r_k^2): the per-point scale in float64 (N pi r^2 spans 1e-12..1e12), as flux_channels
    u_scale = (1.0 / (n_emitted.double() * math.pi * r_k.double() * r_k.double())).float()[:, None, None]
    out = torch.cat([pw, _flux_transform_(fl * u_scale)], -1)
    if any_pad:
        out.masked_fill_(pad, 0.0)
    return out, fl, ~pad[..., 0], r_k


# ------------------------------------------------------------------------ shard construction


def sample_points(valid: np.ndarray, caustic: np.ndarray, n: int, caustic_fraction: float,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Draw ``n`` pixels (flat indices, with replacement) among the ``valid`` ones [H*W] bool:
    ``round(caustic_fraction * n)`` uniformly among ``caustic`` & valid pixels (non-zero ground
    truth), the rest uniformly among all valid ones. Returns (index [n] int64, weight [n]
    float32): weight = (1 / |V|) / q(x), q the mixture density of the draw, divided by its mean,
    so a weighted mean over the sample estimates the uniform mean over the valid pixels
    without bias. No caustic pixel: all draws uniform (weights 1)."""
    V = np.flatnonzero(valid)
    C = np.flatnonzero(valid & caustic)
    if len(V) == 0 or n <= 0:
        return np.zeros(0, np.int64), np.zeros(0, np.float32)
    n_c = int(round(caustic_fraction * n)) if len(C) else 0
    idx = np.concatenate([C[rng.integers(0, len(C), n_c)] if n_c else np.zeros(0, np.int64),
                          V[rng.integers(0, len(V), n - n_c)]])
    q = (n - n_c) / n / len(V) + np.where(caustic[idx], n_c / n / max(len(C), 1), 0.0)
    w = (1.0 / len(V)) / q
    return idx.astype(np.int64), (w / w.mean()).astype(np.float32)


def pack_records(dist: torch.Tensor, flux: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
    """Neighbour records (dpm_core.io.shards.NEIGHBOUR_RECORD) as uint8 [Q,K,28] on the inputs'
    device: distance [Q,K] float32 (m), flux [Q,K,3] float32, features [Q,K,>=6] (channels 0..5
    stored as float16). Byte views of little-endian tensors (CPU and CUDA both are)."""
    b = lambda a, dt: a.to(dt).contiguous().view(torch.uint8)  # noqa: E731
    return torch.cat([b(dist[..., None], torch.float32), b(flux, torch.float32),
                      b(features[..., :6], torch.float16)], -1)


def record_fields(records: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The inverse of :func:`pack_records`: (distance [Q,K] float32, flux [Q,K,3] float32,
    features [Q,K,6] float16) as zero-copy strided views of records uint8 [Q,K,28] (any device;
    the last dimension contiguous). :func:`retake_k` takes them as they are."""
    if records.dtype != torch.uint8 or records.dim() != 3 or records.shape[-1] != 28 or records.stride(-1) != 1:
        raise ValueError(f"record_fields: expected contiguous uint8 records [Q,K,28], got {records.dtype} "
                         f"{tuple(records.shape)}")
    return (records[..., 0:4].view(torch.float32)[..., 0], records[..., 4:16].view(torch.float32),
            records[..., 16:28].view(torch.float16))


def _chunk_rows(k_max: int) -> int:
    """Queries per chunk: ~2^24 neighbour entries, so the [chunk, K, 3] float32 temporaries of
    photon_features stay near 200 MB each whatever Q is."""
    return max(1, (1 << 24) // max(k_max, 1))


def neighbourhood_chunks(position, normal, photons, k_max: int, angle, *, search_radius: float = math.inf,
                         device: str = "cpu", chunk_rows: int | None = None):
    """kNN + preprocessing for Q shading points against one photon set, on ``device``, streamed to
    the host: yields ``(lo, hi, columns)`` for query rows [lo, hi) in order, ``columns`` as
    :func:`neighbourhood_rows` returns them for those rows.

    The kNN runs once for all Q (photons uploaded once, one gather of a [P,6] table for wi and
    flux); features and records are computed per chunk of ``chunk_rows`` queries (default ~2^22
    neighbour entries: ~117 MB of records) and copied into fresh pinned host buffers on CUDA
    (asynchronously; a chunk is yielded once its copy is done, while the next one computes), so
    the host side (Parquet writer threads) overlaps the device and the copy runs at pinned speed
    instead of a multi-GB pageable copy at the end. The yielded arrays are the consumer's to keep.
    """
    from dpm_core.density import knn
    from dpm_core.io.shards import block_name, neighbour_blocks

    dev = torch.device(device)
    t = lambda a: torch.from_numpy(np.array(a, np.float32)).to(dev)  # noqa: E731  (copy: EXR arrays are read-only)
    x, n, ang = t(position), t(normal), t(angle)
    Q = x.shape[0]
    blocks = neighbour_blocks(k_max)
    if len(photons) == 0 or Q == 0:
        index = torch.full((Q, k_max), -1, dtype=torch.int32, device=dev)
        d2, count = torch.full((Q, k_max), math.inf, device=dev), torch.zeros(Q, dtype=torch.int32, device=dev)
        ppos = torch.zeros((1, 3), device=dev)
        table = torch.zeros((1, 6), device=dev)
    else:
        ppos = t(photons.position)
        index, d2, count = knn(x, n, ppos, t(photons.normal), k_max, max_radius=search_radius, device=device)
        table = torch.cat([t(photons.wi), t(photons.flux)], 1)       # [P,6]: one gather for both
    count = count.long()
    dist = d2.float().sqrt()                                           # inf stays inf
    radius = neighbourhood_radius(dist, count, k_max, search_radius)
    n_emitted = torch.full((Q,), float(photons.n_emitted), dtype=torch.float64, device=dev)
    valid_h, radius_h = count.int().cpu().numpy(), radius.cpu().numpy()   # [Q] each: small
    step = int(chunk_rows) if chunk_rows else max(1, (1 << 22) // max(k_max, 1))
    step = min(step, _chunk_rows(k_max))                               # the temporaries' bound
    pinned = dev.type == "cuda"
    pending = None
    for a in range(0, Q, step):
        e = min(Q, a + step)
        safe = index[a:e].long().clamp_min(0)
        pick = table[safe]                                             # [C,K,6]
        mask = valid_mask(count[a:e], k_max)[..., None]
        flux = torch.where(mask, pick[..., 3:], torch.zeros((), device=dev))
        feats = photon_features(x[a:e], n[a:e], ppos[safe], pick[..., :3], flux, count[a:e], radius[a:e],
                                ang[a:e], n_emitted[a:e])
        rec = pack_records(dist[a:e], flux, feats)                     # [C,K,28] uint8
        if not pinned:                                                 # host memory already: one copy per block
            yield a, e, {"valid": valid_h[a:e], "radius": radius_h[a:e],
                         **{block_name(lo, hi): rec[:, lo:hi].reshape(e - a, -1).numpy() for lo, hi in blocks}}
            continue
        host = {}
        for lo, hi in blocks:
            blk = rec[:, lo:hi].reshape(e - a, -1)                     # contiguous on the device
            host[block_name(lo, hi)] = torch.empty(blk.shape, dtype=torch.uint8, pin_memory=True)
            host[block_name(lo, hi)].copy_(blk, non_blocking=True)
        done = torch.cuda.Event()
        done.record()
        if pending is not None:                                        # the previous chunk, copied meanwhile
            yield _finish(*pending)
        pending = (a, e, host, done, valid_h, radius_h)
    if pending is not None:
        yield _finish(*pending)


def _finish(a, e, host, done, valid_h, radius_h):
    done.synchronize()
    return a, e, {"valid": valid_h[a:e], "radius": radius_h[a:e], **{c: v.numpy() for c, v in host.items()}}


def neighbourhood_rows(position, normal, photons, k_max: int, angle, *, search_radius: float = math.inf,
                       device: str = "cpu") -> dict:
    """kNN + preprocessing for Q shading points against one photon set, on ``device``.

    ``position``, ``normal`` [Q,3] (world m, unit) and ``angle`` [Q] numpy; ``photons`` a
    dpm_core.photons.PhotonSet. Returns numpy columns of the shard schema (dpm_core.io.shards):
    ``valid`` [Q] int32, ``radius`` [Q] float32 (m), and the neighbour block columns
    ``nbr_<lo>_<hi>`` uint8 [Q, 28 (hi - lo)] (records of distance (m, inf = pad), raw flux
    (0 = pad) and channels 0..5 as float16; ``dpm_core.io.shards.neighbour_records`` unpacks).
    All of it in host memory at once: the shard stage streams :func:`neighbourhood_chunks` instead.
    """
    parts = [c for _, _, c in neighbourhood_chunks(position, normal, photons, k_max, angle,
                                                   search_radius=search_radius, device=device)]
    if len(parts) == 1:
        return parts[0]
    if not parts:   # Q = 0
        from dpm_core.io.shards import block_name, neighbour_blocks
        return {"valid": np.zeros(0, np.int32), "radius": np.zeros(0, np.float32),
                **{block_name(lo, hi): np.zeros((0, (hi - lo) * 28), np.uint8) for lo, hi in neighbour_blocks(k_max)}}
    return {c: np.concatenate([p[c] for p in parts]) for c in parts[0]}
