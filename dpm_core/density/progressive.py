"""Progressive photon mapping estimators: PPM, SPPM, APPM (world frame, metres, float64 state).

Per shading point q the state holds the radius R (m), the accumulated photon count N
(dimensionless, fractional) and the flux sum tau (W per emitted path, RGB); after any number of
passes with N_e emitted paths in total the estimates are::

    E(x) = tau / (N_e * pi * R^2)          irradiance, W/m^2
    L(x) = albedo / pi * E(x)              outgoing radiance of a diffuse point, W/m^2/sr

One pass: a fresh photon map (this pass's photons, with its ``n_emitted`` paths) is sorted into
the cell grid of ``dpm_core.density.cellgrid``; each shading point gathers the photons within
its own R that pass the
side-of-surface test of ``dpm_core.density.knn`` (photon normal . n_q > 0, optional plane
tolerance), giving M (count) and Phi_M (their flux sum, float64, *only photons with d < R*);
then, in the same Warp kernel, the update:

* **PPM** (Hachisuka, Ogaki, Jensen 2008, "Progressive photon mapping")::

      N' = N + alpha M,   R' = R sqrt((N + alpha M) / (N + M)),   tau' = (tau + Phi_M) R'^2 / R^2

  with alpha = 2/3 by default. A pass with M = 0 leaves the point unchanged.
* **SPPM** (Hachisuka & Jensen 2009, "Stochastic progressive photon mapping"): the same
  statistics, but the statistics belong to a *pixel*, not to a fixed hit point: each pass
  re-traces the camera paths, so the pixel's shading point moves (jitter within the pixel,
  depth of field, glossy paths) and the gather for pixel q is centred on *this pass's* hit
  point, optionally weighted by this pass's camera-path throughput. What ``sppm_pass`` adds over
  ``ppm_pass`` is exactly that: per-pass ``shading_position``/``shading_normal`` [Q] and an
  optional per-pass ``weight`` [Q,3] multiplying Phi_M. In this pipeline shading points are one
  fixed diffuse hit per pixel, and then SPPM with the same points every pass *is* PPM (a test
  checks they agree bit for bit). The photon map is rebuilt every pass in both.
* **APPM** (Kaplanyan & Dachsbacher 2013, "Adaptive progressive photon mapping", ACM TOG 32(2)):
  tau is accumulated with the same rescaling, so tau / R^2 = sum_j Phi_Mj / r_j^2 is the
  average of the per-pass uniform-kernel estimates at their own radii (Knaus & Zwicker's view of
  PPM, on which K&D build), but R is chosen per point to minimise the asymptotic MSE of the
  uniform-kernel estimate, bias^2 + variance = (r^2 Lap(E) / 8)^2 + psi / (N_e pi r^2)::

      R'^6 = 32 psi / (pi N_e Lap(E)^2)       i.e.  R' ~ (Var / (N_e Lap^2))^(1/6) ~ i^(-1/6)

  (K&D's optimal-bandwidth law; the constants here are derived for our uniform kernel). psi and
  Lap(E) are estimated from the photons of all passes so far, emitted-path weighted:
  psi = Var(E_hat_j) n_j pi r_j^2 is estimated per pass by the Poisson formula
  sum_i lum(Phi_i)^2 / (n_j pi r_j^2) (our shading points are fixed, so there is no camera-path
  variance for K&D's per-pixel variance to capture), and Lap(E) by the Laplacian of the biweight
  kernel, Lap k_h(d) = -24 / (pi h^4) (1 - 2 d^2/h^2), at the fixed bandwidth h = R0: a
  second-derivative estimate has variance ~ 1/(N h^6), so at the shrinking density radius it is
  noise (we measured the radius then being driven by noise, not by the curvature); at R0 its
  smoothing bias is O(R0^2 Lap^2 E) and it only steers the radius, not the estimate. Both use
  luminance. The Laplacian is clamped away from zero, |Lap| >= ``lap_floor`` * E / R0^2 (a flat
  or empty neighbourhood then asks for a large radius instead of dividing by ~0), R' is clamped
  to [``min_radius_fraction`` * R0, R0], and the first ``warmup`` passes use the PPM rule while
  the statistics build up. N follows the PPM rule throughout (bookkeeping only).

Host round trips: none per pass, except the grid's cell width, which tracks the median R and
is re-read every ``refresh_every`` passes (one [Q] float64 copy). State lives in wp.arrays on the
state's device; ``to_dict``/``from_dict`` serialise it as numpy arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from dpm_core.density._arrays import device_of, same_rows, to_wp
from dpm_core.density.cellgrid import (CellGrid, build_cell_grid, cell_index, cell_min_dist2, cell_range_hi,
                                       cell_range_lo, grid_layout, max_grid_cells, photon_bbox)
from dpm_core.density.search import same_side

wp.set_module_options({"enable_backward": False})  # nothing is differentiated: half the generated code

PI64 = wp.constant(wp.float64(math.pi))  # wp.pi is float32: 3e-8 off
LUMINANCE = wp.constant(wp.vec3d(0.2126, 0.7152, 0.0722))


@dataclass
class ProgressiveState:
    """Per-shading-point progressive state; arrays are wp.arrays of length Q on ``device``.

    position, normal: vec3 (world, m; unit normal) -- the points gathered around (PPM, APPM) or
        the pixel's reference point (SPPM, overridden per pass).
    radius R: float64 m. count N: float64. tau: vec3d, W (per emitted path).
    radius0: float64 m, the initial radius (APPM clamps to it).
    psi, lap: float64 APPM statistics (sum_j S2_j/(pi r_j^2) in W^2/m^2, sum_j of Laplacian-kernel
        flux sums in W/m^4), zero for PPM/SPPM.
    passes, n_emitted: passes done and light paths emitted so far.
    """

    position: wp.array
    normal: wp.array
    radius: wp.array
    count: wp.array
    tau: wp.array
    radius0: wp.array
    psi: wp.array
    lap: wp.array
    alpha: float = 2.0 / 3.0
    plane_tolerance: float = math.inf
    passes: int = 0
    n_emitted: int = 0
    cell_width: float = 0.0
    device: str = "cpu"
    _grid: object = field(default=None, repr=False, compare=False)  # (dims, cell width) of the grid
    # The grid's box ([2,3] lo/hi, m), fixed at the first pass and saved with the state, so a
    # resumed run builds the same grids (same gather order, same float64 sums) as an unbroken one.
    grid_box: object = field(default=None, repr=False, compare=False)
    _ones: object = field(default=None, repr=False, compare=False)

    ARRAYS = ("position", "normal", "radius", "count", "tau", "radius0", "psi", "lap")
    SCALARS = ("alpha", "plane_tolerance", "passes", "n_emitted", "cell_width")

    def __len__(self) -> int:
        return self.radius.shape[0]

    def numpy(self) -> dict:
        """Host copies of the arrays (float64 except position/normal float32)."""
        return {name: getattr(self, name).numpy() for name in self.ARRAYS}

    def to_dict(self) -> dict:
        """Everything needed to resume, as numpy arrays (scalars as 0-d arrays)."""
        d = self.numpy()
        d.update({name: np.asarray(getattr(self, name)) for name in self.SCALARS})
        d["grid_box"] = np.asarray(self.grid_box if self.grid_box is not None else np.full((2, 3), np.nan))
        return d

    @staticmethod
    def from_dict(d: dict, device: str = "auto") -> "ProgressiveState":
        device = device_of(device)
        vec = {"position": wp.vec3, "normal": wp.vec3, "tau": wp.vec3d}
        arrays = {n: wp.array(np.asarray(d[n]), dtype=vec.get(n, wp.float64), device=device)
                  for n in ProgressiveState.ARRAYS}
        s = ProgressiveState(**arrays, alpha=float(d["alpha"]), plane_tolerance=float(d["plane_tolerance"]),
                             passes=int(d["passes"]), n_emitted=int(d["n_emitted"]),
                             cell_width=float(d["cell_width"]), device=device)
        box = np.asarray(d.get("grid_box", np.full((2, 3), np.nan)), np.float64)
        s.grid_box = box if np.isfinite(box).all() else None
        return s


def progressive_init(position, normal, radius, *, alpha: float = 2.0 / 3.0,
                     plane_tolerance: float = math.inf, device: str = "auto") -> ProgressiveState:
    """Fresh state for Q shading points ([Q,3] position/normal, world m) with initial radius R0
    (metres, scalar or [Q]). A zero normal disables a point (it never gathers anything)."""
    if not 0.0 < alpha <= 1.0:
        raise ValueError(f"alpha: expected 0 < alpha <= 1, got {alpha}")
    device = device_of(device, position)
    pos = to_wp(position, wp.vec3, device, (3,))
    nrm = to_wp(normal, wp.vec3, device, (3,))
    Q = same_rows("progressive_init", position=pos, normal=nrm)
    r0 = np.asarray(radius, np.float64)
    if r0.ndim and r0.shape != (Q,):
        raise ValueError(f"progressive_init: radius: expected a scalar or [{Q}] radii, got shape {r0.shape}")
    r0 = np.broadcast_to(r0, (Q,)).copy()
    if Q and not (np.all(np.isfinite(r0)) and np.all(r0 > 0)):
        raise ValueError("radius: expected initial radii > 0 in metres")
    f64 = lambda a: wp.array(a, dtype=wp.float64, device=device)  # noqa: E731
    return ProgressiveState(
        position=pos, normal=nrm, radius=f64(r0), count=f64(np.zeros(Q)),
        tau=wp.zeros(Q, dtype=wp.vec3d, device=device), radius0=f64(r0), psi=f64(np.zeros(Q)),
        lap=f64(np.zeros(Q)), alpha=float(alpha), plane_tolerance=float(plane_tolerance),
        cell_width=float(np.median(r0)) if Q else 1.0, device=device)


# ---------------------------------------------------------------------------------- kernels


@wp.func
def gather_disk(g: CellGrid, photon_flux: wp.array(dtype=wp.vec3), x: wp.vec3, n_q: wp.vec3, R: wp.float64,
                RL: wp.float64, plane_tolerance: float):
    """Sums over the same-side photons around x (float64; cells wholly beyond both radii skipped;
    photons in cell order, ``photon_flux`` in the caller's order): within R the count M, the flux
    Phi_M and the sum of squared flux luminances (APPM's variance); within RL the biweight
    Laplacian sum sum_i lum_i (1 - 2 d_i^2 / RL^2) (APPM). PPM passes RL = R and uses M, Phi_M."""
    m = wp.float64(0.0)
    phi = wp.vec3d()
    s2 = wp.float64(0.0)
    sl = wp.float64(0.0)
    R2 = R * R
    RL2 = RL * RL
    r = float(wp.max(R, RL))
    c0 = cell_range_lo(g, x, r)
    c1 = cell_range_hi(g, x, r)
    for a in range(c0[0], c1[0] + 1):
        for b in range(c0[1], c1[1] + 1):
            for c in range(c0[2], c1[2] + 1):
                if cell_min_dist2(g, x, a, b, c) > r * r * 1.00001:
                    continue
                cell = cell_index(g, a, b, c)
                for j in range(g.cell_start[cell], g.cell_end[cell]):
                    p4 = g.position[j]
                    x_i = wp.vec3(p4[0], p4[1], p4[2])
                    d2 = wp.float64(wp.length_sq(x_i - x))
                    if d2 < wp.max(R2, RL2):
                        if same_side(x, n_q, x_i, g.normal[j], plane_tolerance):
                            f = photon_flux[g.ids[j]]
                            f64 = wp.vec3d(wp.float64(f[0]), wp.float64(f[1]), wp.float64(f[2]))
                            y = wp.dot(f64, LUMINANCE)
                            if d2 < R2:
                                m += wp.float64(1.0)
                                phi += f64
                                s2 += y * y
                            if d2 < RL2:
                                sl += y * (wp.float64(1.0) - wp.float64(2.0) * d2 / RL2)
    return m, phi, s2, sl


@wp.func
def ppm_update(q: int, m: wp.float64, phi: wp.vec3d, alpha: wp.float64, radius: wp.array(dtype=wp.float64),
               count: wp.array(dtype=wp.float64), tau: wp.array(dtype=wp.vec3d)):
    """Hachisuka 2008 update of point q with this pass's M and Phi_M."""
    if m > wp.float64(0.0):
        N = count[q]
        N_new = N + alpha * m
        ratio = N_new / (N + m)  # = R'^2 / R^2
        radius[q] = radius[q] * wp.sqrt(ratio)
        count[q] = N_new
        tau[q] = (tau[q] + phi) * ratio


@wp.kernel
def ppm_pass_kernel(
    g: CellGrid,
    photon_flux: wp.array(dtype=wp.vec3),
    shading_position: wp.array(dtype=wp.vec3),
    shading_normal: wp.array(dtype=wp.vec3),
    weight: wp.array(dtype=wp.vec3),
    alpha: wp.float64,
    plane_tolerance: float,
    radius: wp.array(dtype=wp.float64),
    count: wp.array(dtype=wp.float64),
    tau: wp.array(dtype=wp.vec3d),
):
    q = wp.tid()
    R = radius[q]
    m, phi, s2, sl = gather_disk(g, photon_flux, shading_position[q], wp.normalize(shading_normal[q]), R, R,
                                 plane_tolerance)
    w = weight[q]
    phi = wp.cw_mul(phi, wp.vec3d(wp.float64(w[0]), wp.float64(w[1]), wp.float64(w[2])))
    ppm_update(q, m, phi, alpha, radius, count, tau)


@wp.kernel
def ppm_accumulate_kernel(M: wp.array(dtype=wp.float64), Phi_M: wp.array(dtype=wp.vec3d),
                          alpha: wp.float64, radius: wp.array(dtype=wp.float64),
                          count: wp.array(dtype=wp.float64), tau: wp.array(dtype=wp.vec3d)):
    q = wp.tid()
    ppm_update(q, M[q], Phi_M[q], alpha, radius, count, tau)


@wp.kernel
def appm_pass_kernel(
    g: CellGrid,
    photon_flux: wp.array(dtype=wp.vec3),
    shading_position: wp.array(dtype=wp.vec3),
    shading_normal: wp.array(dtype=wp.vec3),
    alpha: wp.float64,
    plane_tolerance: float,
    adapt: int,
    n_emitted_total: wp.float64,
    lap_floor: wp.float64,
    min_radius_fraction: wp.float64,
    radius0: wp.array(dtype=wp.float64),
    radius: wp.array(dtype=wp.float64),
    count: wp.array(dtype=wp.float64),
    tau: wp.array(dtype=wp.vec3d),
    psi: wp.array(dtype=wp.float64),
    lap: wp.array(dtype=wp.float64),
):
    q = wp.tid()
    x = shading_position[q]
    n_q = wp.normalize(shading_normal[q])
    R = radius[q]
    R2 = R * R
    R0 = radius0[q]
    RL2 = R0 * R0  # the Laplacian's bandwidth: see the module doc
    m, phi, s2, sl = gather_disk(g, photon_flux, x, n_q, R, R0, plane_tolerance)
    pi = PI64
    psi_new = psi[q] + s2 / (pi * R2)
    lap_new = lap[q] - wp.float64(24.0) / (pi * RL2 * RL2) * sl
    psi[q] = psi_new
    lap[q] = lap_new
    N = count[q]
    ratio = wp.float64(1.0)  # R'^2 / R^2
    if m > wp.float64(0.0):
        ratio = (N + alpha * m) / (N + m)
        count[q] = N + alpha * m
    if adapt != 0 and psi_new > wp.float64(0.0):
        E = wp.dot(tau[q] + phi, LUMINANCE) / (n_emitted_total * pi * R2)
        lap_mean = lap_new / n_emitted_total
        lap_min = lap_floor * E / (R0 * R0)
        L2 = wp.max(lap_mean * lap_mean, lap_min * lap_min)
        if L2 > wp.float64(0.0):
            r6 = wp.float64(32.0) * (psi_new / n_emitted_total) / (pi * n_emitted_total * L2)
            r = wp.clamp(wp.pow(r6, wp.float64(1.0) / wp.float64(6.0)), min_radius_fraction * R0, R0)
            ratio = r * r / R2
    radius[q] = R * wp.sqrt(ratio)
    tau[q] = (tau[q] + phi) * ratio


# ---------------------------------------------------------------------------------- host


def ppm_pass(state: ProgressiveState, photon_position, photon_flux, photon_normal,
             n_emitted: int | None = None, refresh_every: int = 16) -> ProgressiveState:
    """One PPM pass over this pass's photons ([P,3] position m, flux W per emitted path, normal),
    which were produced by ``n_emitted`` light paths. Updates ``state`` in place and returns it."""
    return _pass(state, None, None, None, photon_position, photon_flux, photon_normal, n_emitted,
                 refresh_every, mode="ppm")


def sppm_pass(state: ProgressiveState, shading_position, shading_normal, photon_position,
              photon_flux, photon_normal, n_emitted: int | None = None, weight=None,
              refresh_every: int = 16) -> ProgressiveState:
    """One SPPM pass: pixel q gathers around this pass's hit point ``shading_position[q]``
    (normal ``shading_normal[q]``) with the pixel's radius; ``weight`` [Q,3] (default 1) is this
    pass's camera-path throughput relative to the albedo later given to ``radiance``."""
    return _pass(state, shading_position, shading_normal, weight, photon_position, photon_flux,
                 photon_normal, n_emitted, refresh_every, mode="ppm")


def appm_pass(state: ProgressiveState, photon_position, photon_flux, photon_normal,
              n_emitted: int, *, warmup: int = 4, lap_floor: float = 1.0e-3,
              min_radius_fraction: float = 1.0e-3, refresh_every: int = 16) -> ProgressiveState:
    """One APPM pass (see module doc). ``n_emitted`` (this pass's light paths) is required: the
    adaptive radius depends on the emitted total."""
    if n_emitted is None or n_emitted <= 0:
        raise ValueError(f"appm_pass: n_emitted must be the pass's emitted paths (> 0), got {n_emitted}")
    return _pass(state, None, None, None, photon_position, photon_flux, photon_normal, n_emitted,
                 refresh_every, mode="appm",
                 appm=(warmup, lap_floor, min_radius_fraction))


def ppm_accumulate(state: ProgressiveState, M, Phi_M, n_emitted: int | None = None) -> ProgressiveState:
    """Apply the PPM update with given per-point statistics M [Q] and Phi_M [Q,3] (W), e.g. from a
    gather split across devices; the same @wp.func as ``ppm_pass``."""
    d = state.device
    wp.launch(ppm_accumulate_kernel, dim=len(state), device=d,
              inputs=[to_wp(M, wp.float64, d), to_wp(Phi_M, wp.vec3d, d, (3,)), wp.float64(state.alpha)],
              outputs=[state.radius, state.count, state.tau])
    state.passes += 1
    state.n_emitted += int(n_emitted or 0)
    return state


def irradiance(state: ProgressiveState, n_emitted_total: int | None = None) -> np.ndarray:
    """E = tau / (N_e pi R^2), W/m^2, float64 [Q,3] on the host."""
    n = int(n_emitted_total if n_emitted_total is not None else state.n_emitted)
    if n <= 0:
        raise ValueError(f"n_emitted_total: expected the emitted light paths (> 0), got {n}")
    R = state.radius.numpy()
    return state.tau.numpy() / (n * math.pi * R * R)[:, None]


def radiance(state: ProgressiveState, albedo, n_emitted_total: int | None = None) -> np.ndarray:
    """L = albedo / pi * tau / (N_e pi R^2), W/m^2/sr, float64 [Q,3] on the host.

    ``albedo``: scalar, [3] or [Q,3]; ``n_emitted_total`` defaults to the paths the passes were
    told about."""
    return np.asarray(albedo, np.float64) / math.pi * irradiance(state, n_emitted_total)


def _pass(state, shading_position, shading_normal, weight, photon_position, photon_flux,
          photon_normal, n_emitted, refresh_every, mode, appm=None):
    d = state.device
    Q = len(state)
    pp = to_wp(photon_position, wp.vec3, d, (3,))
    pf = to_wp(photon_flux, wp.vec3, d, (3,))
    pn = to_wp(photon_normal, wp.vec3, d, (3,))
    func = "appm_pass" if mode == "appm" else ("sppm_pass" if shading_position is not None else "ppm_pass")
    same_rows(func, photon_position=pp, photon_flux=pf, photon_normal=pn)
    sp = state.position if shading_position is None else to_wp(shading_position, wp.vec3, d, (3,))
    sn = state.normal if shading_normal is None else to_wp(shading_normal, wp.vec3, d, (3,))
    if sp.shape[0] != Q or sn.shape[0] != Q:
        raise ValueError(f"shading_position/normal: expected {Q} points to match the state")
    if weight is None:
        if state._ones is None or state._ones.shape[0] != Q:
            state._ones = wp.full(Q, wp.vec3(1.0, 1.0, 1.0), dtype=wp.vec3, device=d)
        weight = state._ones
    else:
        weight = to_wp(weight, wp.vec3, d, (3,))
        if weight.shape[0] != Q:
            raise ValueError(f"{func}: weight: expected {Q} rows to match the state, got {weight.shape[0]}")
    state.n_emitted += int(n_emitted or 0)
    state.passes += 1
    if Q == 0:
        return state
    if refresh_every and state.passes % refresh_every == 0:
        _refresh_grid(state)
    if state._grid is None:
        state._grid = _make_grid(state, pp)
    if pp.shape[0] == 0:  # nothing to gather: the pass still counts (N_e grew)
        return state
    dims, width = state._grid
    cells = build_cell_grid(pp, pn, state.grid_box[0], state.grid_box[1], width, dims)
    if mode == "ppm":
        wp.launch(ppm_pass_kernel, dim=Q, device=d,
                  inputs=[cells, pf, sp, sn, weight, wp.float64(state.alpha),
                          float(min(state.plane_tolerance, 3.0e38))],
                  outputs=[state.radius, state.count, state.tau])
    else:
        warmup, lap_floor, min_frac = appm
        wp.launch(appm_pass_kernel, dim=Q, device=d,
                  inputs=[cells, pf, sp, sn, wp.float64(state.alpha),
                          float(min(state.plane_tolerance, 3.0e38)), int(state.passes > warmup),
                          wp.float64(state.n_emitted), wp.float64(lap_floor), wp.float64(min_frac),
                          state.radius0],
                  outputs=[state.radius, state.count, state.tau, state.psi, state.lap])
    return state


def _make_grid(state, photon_position):
    """(dims, cell width) of a grid over the shading points and this pass's photons, fixed then
    (``grid_box``; later passes' photons outside it fall into its open edge cells)."""
    if state.grid_box is None:
        pos = state.position.numpy()
        ok = np.isfinite(pos).all(1)
        lo = pos[ok].min(0) if ok.any() else np.zeros(3)
        hi = pos[ok].max(0) if ok.any() else np.zeros(3)
        if photon_position.shape[0] > 0:
            plo, phi = photon_bbox(photon_position)
            lo, hi = np.minimum(lo, plo), np.maximum(hi, phi)
        state.grid_box = np.stack([lo, hi]).astype(np.float64)
    lo, hi = state.grid_box
    return grid_layout(lo, hi, state.cell_width, max_grid_cells(state.device))


def _refresh_grid(state):
    """Track the median radius with the cell width (radii shrink over passes)."""
    w = float(np.median(state.radius.numpy()))
    if w > 0 and np.isfinite(w) and abs(math.log(w / state.cell_width)) > math.log(1.25):
        state.cell_width = w
        state._grid = None
