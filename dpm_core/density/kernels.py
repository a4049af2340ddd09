"""Classical kernel density estimates of irradiance from the K nearest photons, and the DPM
learned-estimator form (paper Eqn. 2).

Irradiance at a shading point x (W/m^2) from neighbours i with flux Phi_i (W per emitted path,
see dpm_core/photons.py) at squared distance d_i^2 (m^2)::

    E(x) = 1/N * sum_i k_r(d_i) * Phi_i,        N = n_emitted (light paths, not photons)

Kernels k_r, each normalised so that its integral over the disk of radius r is 1 (2D, on the
tangent plane; photons are on surfaces), with u = d / r and k_r = 0 for d > r:

=================  ========================================  ============================
kernel             k_r(d)                                    second moment int |y|^2 k_r
=================  ========================================  ============================
``uniform``        1 / (pi r^2)                              r^2 / 2
``cone`` (k=1)     3 / (pi r^2) * (1 - u)                    3 r^2 / 10
``cone`` (Jensen   (1 - u/k) / ((1 - 2/(3k)) pi r^2), k >= 1  (see ``second_moment``)
k >= 1)
``epanechnikov``   2 / (pi r^2) * (1 - u^2)                  r^2 / 3
=================  ========================================  ============================

(the cone constant: int_0^r (1 - d/(k r)) 2 pi d dd = pi r^2 (1 - 2/(3k)); Epanechnikov:
int_0^r (1 - d^2/r^2) 2 pi d dd = pi r^2 / 2). The second moment gives the leading bias,
E[E_hat] - E = 1/4 * int|y|^2 k_r * Laplacian(E) + O(r^4), used by the tests.

Bandwidth: r = distance to the farthest found neighbour (the K-th, or the last one when fewer
were found), or a fixed ``radius`` (scalar or [Q]). Note that with a kNN bandwidth the K-th
photon lies on the boundary and gets zero weight from cone (k=1) and Epanechnikov.

Conventions at the edges:

* no neighbours (count 0, all dist2 = inf) -> E = 0; the caller tells "no data" from count.
* r = 0 (all neighbours exactly at x) or r < ``min_radius`` -> r is clamped up to
  ``min_radius`` (default 1e-6 m, far below any real photon spacing), i.e. the photons are
  spread over a disk of that radius: a finite, large, well-defined estimate instead of inf/NaN
  (which would poison a training batch). A photon with d <= r always counts.
* missing slots (index -1, dist2 inf) are skipped, whatever their flux.

Sums are accumulated in float64 with Neumaier compensation (flux spanning 40 orders of
magnitude in one neighbourhood sums to float64 precision); results are float64 [Q,3].
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from dpm_core.density._arrays import device_of, is_torch, kind_of, to_kind, to_wp

wp.set_module_options({"enable_backward": False})  # nothing is differentiated: half the generated code

KERNELS = {"uniform": 0, "cone": 1, "epanechnikov": 2}
LEARNED = 3

DEFAULT_MIN_RADIUS = 1.0e-6  # metres
PI64 = wp.constant(wp.float64(math.pi))  # wp.pi is float32: 3e-8 off


def normalisation(kernel: str, r: float, cone_k: float = 1.0) -> float:
    """The constant c_r with k_r(d) = c_r * profile(d/r): uniform 1/(pi r^2), cone
    1/((1 - 2/(3k)) pi r^2), Epanechnikov 2/(pi r^2)."""
    area = math.pi * r * r
    if kernel == "uniform":
        return 1.0 / area
    if kernel == "cone":
        return 1.0 / ((1.0 - 2.0 / (3.0 * cone_k)) * area)
    if kernel == "epanechnikov":
        return 2.0 / area
    raise ValueError(f"kernel: expected one of {sorted(KERNELS)}, got {kernel!r}")


def kernel_value(kernel: str, d, r: float, cone_k: float = 1.0):
    """k_r(d) in 1/m^2 for distances d (numpy, float64); zero outside the disk."""
    d = np.asarray(d, np.float64)
    u = d / r
    profile = {"uniform": np.ones_like(u), "cone": 1.0 - u / cone_k, "epanechnikov": 1.0 - u * u}[kernel]
    return np.where(d <= r, normalisation(kernel, r, cone_k) * profile, 0.0)


def second_moment(kernel: str, r: float, cone_k: float = 1.0) -> float:
    """int over the disk of |y|^2 k_r(|y|) dy, in m^2 (leading-order bias = 1/4 of this * Laplacian)."""
    if kernel == "uniform":
        return r * r / 2.0
    if kernel == "cone":
        # int_0^r d^2 (1 - d/(k r)) 2 pi d dd = 2 pi r^4 (1/4 - 1/(5k))
        return 2.0 * math.pi * r**4 * (0.25 - 0.2 / cone_k) * normalisation("cone", r, cone_k)
    if kernel == "epanechnikov":
        return r * r / 3.0
    raise ValueError(f"kernel: expected one of {sorted(KERNELS)}, got {kernel!r}")


# ---------------------------------------------------------------------------------- kernels


@wp.func
def kernel_weight(kernel: int, d2: wp.float64, r2: wp.float64, cone_k: wp.float64):
    """k_r(d) * pi r^2 (dimensionless); the caller divides by pi r^2 once."""
    one = wp.float64(1.0)
    if d2 > r2:
        return wp.float64(0.0)
    if kernel == 0:
        return one
    if kernel == 1:
        u = wp.sqrt(d2 / r2)
        return (one - u / cone_k) / (one - wp.float64(2.0) / (wp.float64(3.0) * cone_k))
    return wp.float64(2.0) * (one - d2 / r2)


@wp.func
def neumaier_add(s: wp.vec3d, c: wp.vec3d, x: wp.vec3d):
    """Compensated sum step: returns (s + x, updated compensation)."""
    t = s + x
    for a in range(3):
        if wp.abs(s[a]) >= wp.abs(x[a]):
            c[a] = c[a] + ((s[a] - t[a]) + x[a])
        else:
            c[a] = c[a] + ((x[a] - t[a]) + s[a])
    return t, c


@wp.kernel
def estimate_kernel(
    flux: wp.array2d(dtype=wp.vec3),
    dist2: wp.array2d(dtype=float),
    weight: wp.array2d(dtype=float),
    fixed_r2: wp.array(dtype=wp.float64),
    kernel: int,
    cone_k: wp.float64,
    min_r2: wp.float64,
    inv_n_emitted: wp.float64,
    E: wp.array(dtype=wp.vec3d),
):
    q = wp.tid()
    K = dist2.shape[1]
    r2 = fixed_r2[q]
    if r2 < wp.float64(0.0):  # kNN bandwidth: the farthest found neighbour
        r2 = wp.float64(-1.0)
        for j in range(K):
            d = wp.float64(dist2[q, j])
            if d < wp.float64(wp.inf) and d > r2:
                r2 = d
    s = wp.vec3d()
    c = wp.vec3d()
    if r2 >= wp.float64(0.0):
        r2 = wp.max(r2, min_r2)
        for j in range(K):
            d = wp.float64(dist2[q, j])
            if d < wp.float64(wp.inf):
                w = wp.float64(0.0)
                if kernel == 3:
                    w = wp.float64(weight[q, j])
                else:
                    w = kernel_weight(kernel, d, r2, cone_k)
                phi = flux[q, j]
                s, c = neumaier_add(s, c, w * wp.vec3d(wp.float64(phi[0]), wp.float64(phi[1]),
                                                       wp.float64(phi[2])))
        s = (s + c) * (inv_n_emitted / (PI64 * r2))
    E[q] = s


# ---------------------------------------------------------------------------------- host


def kernel_estimate(flux, dist2, n_emitted: int, *, kernel: str = "uniform", radius=None,
                    min_radius: float = DEFAULT_MIN_RADIUS, cone_k: float = 1.0,
                    device: str = "auto"):
    """Irradiance E [Q,3] float64 (W/m^2) from neighbour flux [Q,K,3] (W per emitted path) and
    squared distances [Q,K] (m^2, inf = missing), with ``kernel`` uniform|cone|epanechnikov.

    ``radius`` None = kNN bandwidth, else a fixed bandwidth in metres (scalar or [Q]).
    Returns the array kind of ``flux``.
    """
    if kernel not in KERNELS:
        raise ValueError(f"kernel: expected one of {sorted(KERNELS)}, got {kernel!r}")
    if kernel == "cone" and cone_k < 1.0:
        raise ValueError(f"cone_k: Jensen's cone filter needs k >= 1, got {cone_k}")
    return _estimate(flux, dist2, None, n_emitted, KERNELS[kernel], radius, min_radius, cone_k, device)


def uniform_estimate(flux, dist2, n_emitted: int, **kw):
    """E = 1/(N pi r^2) sum_{d_i <= r} Phi_i. See ``kernel_estimate``."""
    return kernel_estimate(flux, dist2, n_emitted, kernel="uniform", **kw)


def cone_estimate(flux, dist2, n_emitted: int, **kw):
    """Cone filter (Jensen), k_r = (1 - d/(k r)) / ((1 - 2/(3k)) pi r^2). See ``kernel_estimate``."""
    return kernel_estimate(flux, dist2, n_emitted, kernel="cone", **kw)


def epanechnikov_estimate(flux, dist2, n_emitted: int, **kw):
    """k_r = 2/(pi r^2) (1 - d^2/r^2). See ``kernel_estimate``."""
    return kernel_estimate(flux, dist2, n_emitted, kernel="epanechnikov", **kw)


def learned_estimate(weights, flux, dist2, n_emitted: int, *, radius=None,
                     min_radius: float = DEFAULT_MIN_RADIUS, device: str = "auto"):
    """DPM estimator (paper Eqn. 2): E = 1/(N pi r^2) * sum_i w_i Phi_i, in W/m^2, float64 [Q,3].

    ``weights`` [Q,K] are per-photon kernel weights F(i), e.g. predicted by a learned model
    (dimensionless; a uniform kernel is w_i = 1), r the distance to the farthest found neighbour
    (or ``radius``), missing slots (dist2 = inf) are skipped. Torch tensors in -> a differentiable torch computation (float64
    sum, gradients flow to ``weights``); numpy / wp.array -> the Warp kernel.
    """
    if is_torch(weights):
        return _learned_torch(weights, flux, dist2, n_emitted, radius, min_radius)
    return _estimate(flux, dist2, weights, n_emitted, LEARNED, radius, min_radius, 1.0, device,
                     kind=kind_of(weights))


def _learned_torch(weights, flux, dist2, n_emitted, radius, min_radius):
    import torch

    d2 = torch.as_tensor(dist2, device=weights.device).double()
    found = torch.isfinite(d2)
    if radius is None:
        r2 = torch.where(found, d2, torch.full_like(d2, -1.0)).amax(dim=1)
    else:
        r2 = torch.as_tensor(radius, dtype=torch.float64, device=weights.device) ** 2
        r2 = r2.expand(d2.shape[0]).clone()
    empty = r2 < 0
    r2 = r2.clamp_min(min_radius**2)
    Phi = torch.as_tensor(flux, device=weights.device).double()
    w = torch.where(found, weights.double(), torch.zeros_like(d2))
    s = (w.unsqueeze(-1) * torch.where(found.unsqueeze(-1), Phi, torch.zeros_like(Phi))).sum(1)
    E = s / (float(n_emitted) * math.pi * r2).unsqueeze(-1)
    return torch.where(empty.unsqueeze(-1), torch.zeros_like(E), E)


def _estimate(flux, dist2, weights, n_emitted, kernel_id, radius, min_radius, cone_k, device,
              kind=None):
    kind = kind or kind_of(flux)
    device = device_of(device, flux)
    Phi = to_wp(flux, wp.vec3, device, (3,))
    if Phi.ndim != 2:
        raise ValueError(f"flux: expected shape [Q, K, 3], got {tuple(Phi.shape)} (+3)")
    Q, K = Phi.shape
    d2 = to_wp(dist2, wp.float32, device)
    if tuple(d2.shape) != (Q, K):
        raise ValueError(f"dist2: expected shape ({Q}, {K}) to match flux, got {tuple(d2.shape)}")
    w = to_wp(weights, wp.float32, device) if weights is not None else wp.zeros((1, 1), dtype=wp.float32, device=device)
    if weights is not None and tuple(w.shape) != (Q, K):
        raise ValueError(f"weights: expected shape ({Q}, {K}) to match flux, got {tuple(w.shape)}")
    if radius is None:
        r2 = wp.full(Q, -1.0, dtype=wp.float64, device=device)
    elif np.ndim(radius) == 0 and not isinstance(radius, wp.array) and not is_torch(radius):
        if not radius >= 0:
            raise ValueError(f"radius: expected a bandwidth >= 0 in metres, got {radius}")
        r2 = wp.full(Q, float(radius) ** 2, dtype=wp.float64, device=device)
    else:
        r = to_wp(radius, wp.float64, device).numpy() if not isinstance(radius, np.ndarray) else radius
        r2 = wp.array(np.broadcast_to(np.asarray(r, np.float64) ** 2, (Q,)).copy(), dtype=wp.float64, device=device)
    if not 0 < n_emitted < math.inf:   # NaN fails too
        raise ValueError(f"n_emitted: expected the number of emitted light paths (> 0), got {n_emitted}")
    E = wp.empty(Q, dtype=wp.vec3d, device=device)
    if Q:
        wp.launch(estimate_kernel, dim=Q, device=device,
                  inputs=[Phi, d2, w, r2, int(kernel_id), wp.float64(cone_k),
                          wp.float64(min_radius * min_radius), wp.float64(1.0 / float(n_emitted))],
                  outputs=[E])
    return to_kind(E, kind)
