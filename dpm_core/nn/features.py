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


def flux_transform(u: torch.Tensor, a: float = FLUX_A) -> torch.Tensor:
    """``2 t(u) - 1`` in [-1, 1) for u >= 0 (negative u is clamped to 0, +inf maps to 1).

    ``log(u + a) - log a`` is computed as ``log1p(u / a)`` in float32 at least, so u from 1e-45 to
    3e38 stays finite and monotone.
    """
    u = u.float().clamp_min(0.0) if u.dtype != torch.float64 else u.clamp_min(0.0)
    l = torch.log1p(u / a)
    t = torch.nan_to_num(l / (l + 1.0), nan=1.0)       # u = inf: inf / inf -> 1
    return 2.0 * t - 1.0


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
    return flux_transform(flux.float() * scale[:, None, None])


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

    Inputs are the stored rows: ``features`` [B,Kmax,9] (any float dtype) made with r = ``radius``
    [B] (r at K_max), raw ``flux`` [B,Kmax,3], sorted distances ``dist`` [B,Kmax] (m), ``valid``
    [B], ``n_emitted`` [B]. New r_k = distance of the k-th photon (fewer valid: the stored radius,
    which is then the search radius or farthest photon as at K_max); positions are rescaled by
    r_Kmax / r_k, directions kept, flux channels recomputed from the raw flux with r_k (exact,
    float32 flux rather than the stored float16 channels). Returns (features [B,k,9] float32,
    flux [B,k,3] float32, mask [B,k] bool, radius [B] float32).
    """
    K_max = features.shape[1]
    if not 1 <= k <= K_max:
        raise ValueError(f"retake_k: k must be in [1, K_max={K_max}], got {k}")
    valid_k = valid.long().clamp_max(k)
    r_k = torch.where(valid.long() >= k, dist[:, k - 1].float(), radius.float()).clamp_min(MIN_RADIUS)
    mask = valid_mask(valid_k, k)
    m3 = mask[..., None]
    scale = (radius.float().clamp_min(MIN_RADIUS) / r_k)[:, None, None]
    pos = features[:, :k, 0:3].float() * scale
    wi = features[:, :k, 3:6].float()
    fl = torch.where(m3, flux[:, :k].float(), torch.zeros((), device=flux.device))
    out = torch.cat([pos, wi, flux_channels(fl, n_emitted, r_k)], -1).clamp(-1.0, 1.0)
    return torch.where(m3, out, torch.zeros_like(out)), fl, mask, r_k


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


def neighbourhood_rows(position, normal, photons, k_max: int, angle, *, search_radius: float = math.inf,
                       device: str = "cpu") -> dict:
    """kNN + preprocessing for Q shading points against one photon set, on ``device``.

    ``position``, ``normal`` [Q,3] (world m, unit) and ``angle`` [Q] numpy; ``photons`` a
    dpm_core.photons.PhotonSet. Returns numpy columns of the shard schema: ``distance`` [Q,K]
    float32 (m, inf = pad), ``valid`` [Q] int32, ``radius`` [Q] float32 (m),
    ``features`` [Q,K,9] float16, ``flux`` [Q,K,3] float32 (0 = pad).
    """
    from dpm_core.density import knn

    dev = torch.device(device)
    t = lambda a: torch.from_numpy(np.array(a, np.float32)).to(dev)  # noqa: E731  (copy: EXR arrays are read-only)
    x, n = t(position), t(normal)
    Q = x.shape[0]
    if len(photons) == 0 or Q == 0:
        d2 = torch.full((Q, k_max), math.inf, device=dev)
        index, count = torch.full((Q, k_max), -1, dtype=torch.int32, device=dev), torch.zeros(Q, dtype=torch.int32, device=dev)
    else:
        index, d2, count = knn(x, n, t(photons.position), t(photons.normal), k_max,
                               max_radius=search_radius, device=device)
    index, count = index.long(), count.long()
    dist = d2.float().sqrt()                                           # inf stays inf
    radius = neighbourhood_radius(dist, count, k_max, search_radius)
    safe = index.clamp_min(0)
    pick = lambda a: t(a)[safe] if len(photons) else torch.zeros(Q, k_max, 3, device=dev)  # noqa: E731
    pos, wi, flux = pick(photons.position), pick(photons.wi), pick(photons.flux)
    mask = valid_mask(count, k_max)[..., None]
    flux = torch.where(mask, flux, torch.zeros((), device=dev))
    feats = photon_features(x, n, pos, wi, flux, count, radius, t(angle),
                            torch.full((Q,), float(photons.n_emitted), dtype=torch.float64, device=dev))
    return {"distance": dist.cpu().numpy(), "valid": count.int().cpu().numpy(), "radius": radius.cpu().numpy(),
            "features": feats.half().cpu().numpy(), "flux": flux.cpu().numpy()}
