"""A registry of radiance estimators for the evaluation, each timed in three parts.

A method turns one photon budget (``n_paths`` emitted light paths of run ``seed``) into caustic
radiance at the shading points, ``[Q, 3]`` float64 W m^-2 sr^-1, and reports its wall time split
into **tracing** (photon tracing), **search** (neighbour search) and **estimation** (kernel sums,
networks, radiance). All work stays on the device; each part ends with a device synchronisation.

* ``pm_<kernel>_k<K>``: one photon map of the whole budget, the K nearest same-side photons,
  the uniform / cone / Epanechnikov kernel (kNN bandwidth). Methods of one budget share the map
  and the kNN of a K: each reports the shared costs as its own, since it would pay them alone.
* ``ppm``, ``sppm``, ``appm``: the budget's light paths (the PM map's: same seed, same paths) split
  into ``passes`` passes of fresh photons (at least 1, at most ``max_passes``, about
  ``pass_paths`` paths each: the radius shrinks with passes, not with paths per pass). The
  budget is traced **once**: pass i's photons are the slice of the PM map that paths
  ``offset_i .. offset_i + m_i`` stored (photons are compacted in path order, so the slice is
  the photon set a separate trace of those paths gives, byte for byte), and every progressive
  method reports that shared tracing time as its own, as PM's kernels do. Their gather fuses
  search and estimate and is timed as **search**; estimation is the final radiance. ``sppm``
  gathers at the G-buffer's fixed points each pass (the renderer has no jittered camera pass
  yet): ``sppm_pass`` with the state's own points *is* ``ppm_pass`` (the same kernel on the same
  inputs, bit for bit), so when both are evaluated SPPM takes PPM's result and times instead of
  computing them twice (``info["same_as"] = "ppm"``).
* learned methods (DPM networks) through :func:`register_learned`: kNN as for PM, features per
  the training contract, ``predict_weights(features, mask, **info) -> weights [Q, K]``, and the
  estimator ``E = 1/(N pi r^2) sum_i w_i Phi_i`` (:func:`dpm_core.density.learned_estimate`);
  or, ``direct=True``, the callable's irradiance as is (the paper's direct baseline). Their
  **estimation** time includes building the features (host numpy by default: pass the device
  ``features`` builder of ``dpm_core.nn.features`` once it exists, or DPM pays transfers).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import warp as wp

from dpm_core.density import (appm_pass, gather_neighbours, initial_radius, kernel_estimate, knn,
                              learned_estimate, ppm_pass, progressive_init, radiance, sppm_pass)
from dpm_core.render import DevicePhotons, PhotonBuffers, trace_photons_device

KERNELS = ("uniform", "cone", "epanechnikov")
PROGRESSIVE = ("ppm", "sppm", "appm")


@dataclass(frozen=True)
class Settings:
    """Method parameters shared by every budget (units: paths, pixel footprints)."""

    ks: tuple[int, ...] = (50,)
    pass_paths: int = 100_000      # target emitted paths per progressive pass
    max_passes: int = 256
    radius_px: float = 4.0         # PPM/SPPM/APPM initial radius, pixel footprints
    alpha: float = 2.0 / 3.0
    chunk_paths: int = 1 << 22     # paths per tracing launch (a budget may span many)
    trace_kw: dict = field(default_factory=dict)   # max_depth, max_stored, rr_depth


@dataclass
class Points:
    """The shading points ([Q, 3] float32 world position m, unit normal, albedo x throughput)."""

    position: np.ndarray
    normal: np.ndarray
    albedo: np.ndarray
    camera: object
    device: str

    def __post_init__(self) -> None:
        self.wp_position = wp.array(np.ascontiguousarray(self.position, np.float32), dtype=wp.vec3, device=self.device)
        self.wp_normal = wp.array(np.ascontiguousarray(self.normal, np.float32), dtype=wp.vec3, device=self.device)


@dataclass
class Result:
    """One method's estimate at one budget: radiance [Q, 3] (W m^-2 sr^-1), the stored photons it
    used, and the time split (seconds)."""

    radiance: np.ndarray
    photons: int
    paths: int
    t_trace: float
    t_search: float
    t_estimate: float
    info: dict = field(default_factory=dict)

    @property
    def t_total(self) -> float:
        return self.t_trace + self.t_search + self.t_estimate


def _sync(device: str) -> float:
    wp.synchronize_device(device)
    return time.perf_counter()


@wp.kernel
def _take_int(src: wp.array(dtype=wp.int32), index: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.int32)):
    i = wp.tid()
    out[i] = src[index[i]]


def trace_map(dscene, n_paths: int, seed: int, chunk_paths: int, path_offset: int = 0,
              buffers: PhotonBuffers | None = None, **trace_kw) -> DevicePhotons:
    """All photons of paths ``path_offset ..`` + ``n_paths`` of run ``seed``, in device memory,
    traced in launches of at most ``chunk_paths`` (the concatenation equals one launch). With
    caller-owned ``buffers`` (reused pass after pass), a one-launch map is a view into them that
    the next call overwrites."""
    return _trace(dscene, n_paths, seed, chunk_paths, path_offset, buffers, None, trace_kw)[0]


def trace_split(dscene, sizes: list[int], seed: int, chunk_paths: int, **trace_kw) -> tuple[DevicePhotons, list[int]]:
    """The map of ``sum(sizes)`` paths (as :func:`trace_map`, one trace) and the photon index at
    which each part's paths begin, plus the total: ``starts`` of length ``len(sizes) + 1``.
    Photons are compacted in path order, so ``map[starts[i]:starts[i + 1]]`` is exactly the
    photon set that tracing part i's paths on their own gives (tested)."""
    bounds = np.concatenate([[0], np.cumsum(np.asarray(sizes, np.int64))])
    return _trace(dscene, int(bounds[-1]), seed, chunk_paths, 0, None, bounds, trace_kw)


def _trace(dscene, n_paths, seed, chunk_paths, path_offset, buffers, bounds, trace_kw):
    dev = dscene.device
    buffers = buffers if buffers is not None else PhotonBuffers(dev)
    bounds = np.zeros(0, np.int64) if bounds is None else np.asarray(bounds, np.int64)
    parts, starts, base = [], np.zeros(bounds.size, np.int64), 0
    for start in range(0, n_paths, chunk_paths):
        m = min(chunk_paths, n_paths - start)
        dp = trace_photons_device(dscene, m, seed, path_offset=path_offset + start, buffers=buffers, **trace_kw)
        inside = (bounds >= start) & (bounds < start + m)
        if inside.any():   # the launch's exclusive scan of per-path counts holds the photon offsets
            idx = wp.array((bounds[inside] - start).astype(np.int32), dtype=wp.int32, device=dev)
            got = wp.empty(idx.shape[0], dtype=wp.int32, device=dev)
            wp.launch(_take_int, dim=idx.shape[0], device=dev, inputs=[buffers.offset, idx, got])
            starts[inside] = base + got.numpy()
        base += dp.n_photons
        arrays = [dp.position, dp.wi, dp.flux, dp.normal]
        parts.append(arrays if n_paths <= chunk_paths else [wp.clone(a) for a in arrays])
    starts[bounds >= n_paths] = base
    return _assemble(parts, dev, n_paths, seed, path_offset), [int(x) for x in starts]


def _assemble(parts: list, dev, n_paths: int, seed: int, path_offset: int) -> DevicePhotons:
    if not parts:
        parts = [[wp.empty(0, dtype=wp.vec3, device=dev) for _ in range(4)]]
    if len(parts) == 1:
        return DevicePhotons(*parts[0], n_photons=parts[0][0].shape[0], n_emitted=n_paths, seed=seed,
                             path_offset=path_offset)
    n = sum(p[0].shape[0] for p in parts)
    out = [wp.empty(n, dtype=wp.vec3, device=dev) for _ in range(4)]
    off = 0
    for p in parts:
        for dst, src in zip(out, p):
            if src.shape[0]:
                wp.copy(dst, src, dest_offset=off, src_offset=0, count=src.shape[0])
        off += p[0].shape[0]
    return DevicePhotons(*out, n_photons=n, n_emitted=n_paths, seed=seed, path_offset=path_offset)


class Budget:
    """One photon budget at one scene's shading points: traces the shared photon map (once, with
    the progressive passes' photon ranges), the shared kNN of each K and the progressive methods
    of ``progressive`` (together, pass by pass) on first use, and remembers their times.

    ``wall`` is what the budget really spent, each piece once (seconds): ``trace`` (the map),
    ``search`` (kNN of each K, progressive gathers), ``estimate`` (every method's estimation,
    added by the methods): the evaluate stage's per-phase split. A method's own ``Result`` times
    count the shared pieces as its own instead (what it would pay alone)."""

    def __init__(self, dscene, points: Points, n_paths: int, seed: int, settings: Settings,
                 progressive: tuple[str, ...] = PROGRESSIVE):
        self.dscene, self.points, self.settings = dscene, points, settings
        self.n_paths, self.seed = int(n_paths), int(seed)
        self.progressive_kinds = tuple(k for k in PROGRESSIVE if k in progressive)
        self.wall = {"trace": 0.0, "search": 0.0, "estimate": 0.0}
        self._map: tuple[DevicePhotons, float] | None = None
        self._starts: list[int] = []
        self._knn: dict[int, tuple] = {}
        self._features: dict[tuple, tuple] = {}
        self._prog: dict[str, "Result"] = {}

    def photon_map(self) -> tuple[DevicePhotons, float]:
        if self._map is None:
            t0 = _sync(self.points.device)
            pm, self._starts = trace_split(self.dscene, self.passes(), self.seed, self.settings.chunk_paths,
                                           **self.settings.trace_kw)
            self._map = (pm, _sync(self.points.device) - t0)
            self.wall["trace"] += self._map[1]
        return self._map

    def neighbours(self, k: int):
        """(KnnResult, neighbour flux [Q, K, 3], search seconds) for this budget's map."""
        if k not in self._knn:
            pm, _ = self.photon_map()
            p = self.points
            t0 = _sync(p.device)
            nb = knn(p.wp_position, p.wp_normal, pm.position, pm.normal, k)
            flux = gather_neighbours(nb.index, pm.flux)
            self._knn[k] = (nb, flux, _sync(p.device) - t0)
            self.wall["search"] += self._knn[k][2]
        return self._knn[k]

    def features(self, k: int, make: Callable):
        """(network input ``make(points, map, neighbours)``, its seconds) for this budget's K
        neighbours: made once and shared by every learned method with the same K and ``make``
        (each charges the seconds to its own estimation time; ``wall`` counts them once)."""
        key = (k, make)
        if key not in self._features:
            pm, _ = self.photon_map()
            nb, _, _ = self.neighbours(k)
            t0 = _sync(self.points.device)
            out = make(self.points, pm, nb)
            self._features[key] = (out, _sync(self.points.device) - t0)
            self.wall["estimate"] += self._features[key][1]
        return self._features[key]

    def passes(self) -> list[int]:
        """Emitted paths of each progressive pass (sums to the budget)."""
        s = self.settings
        n = max(1, min(s.max_passes, math.ceil(self.n_paths / s.pass_paths), self.n_paths))
        q, r = divmod(self.n_paths, n)
        return [q + (i < r) for i in range(n)]

    def progressive(self, kind: str) -> "Result":
        """The result of progressive method ``kind``; the first call runs every kind of
        ``progressive_kinds`` (and ``kind``) over the same passes of the shared map."""
        if kind not in self._prog:
            self._run_progressive(tuple(k for k in PROGRESSIVE if k in self.progressive_kinds or k == kind))
        return self._prog[kind]

    def _run_progressive(self, kinds: tuple[str, ...]) -> None:
        p, s = self.points, self.settings
        pm, t_trace = self.photon_map()
        starts, sizes = self._starts, self.passes()
        # sppm at the state's fixed points is ppm (module doc): computed once when both are asked for
        run = [k for k in kinds if not (k == "sppm" and "ppm" in kinds)]
        r0 = initial_radius(p.camera, p.position, s.radius_px)
        states = {k: progressive_init(p.position, p.normal, r0, alpha=s.alpha, device=p.device) for k in run}
        gather = dict.fromkeys(run, 0.0)
        for i, m in enumerate(sizes):
            a, b = starts[i], starts[i + 1]
            pos, flux, nrm = pm.position[a:b], pm.flux[a:b], pm.normal[a:b]
            for k in run:
                t0 = _sync(p.device)
                if k == "appm":
                    appm_pass(states[k], pos, flux, nrm, n_emitted=m)
                elif k == "sppm":
                    sppm_pass(states[k], p.wp_position, p.wp_normal, pos, flux, nrm, n_emitted=m)
                else:
                    ppm_pass(states[k], pos, flux, nrm, n_emitted=m)
                gather[k] += _sync(p.device) - t0
        for k in run:
            t0 = _sync(p.device)
            L = radiance(states[k], p.albedo)
            t_est = _sync(p.device) - t0
            self.wall["search"] += gather[k]
            self.wall["estimate"] += t_est
            self._prog[k] = Result(L, pm.n_photons, self.n_paths, t_trace, gather[k], t_est, {"passes": len(sizes)})
        if "sppm" in kinds and "sppm" not in run:
            r = self._prog["ppm"]
            self._prog["sppm"] = Result(r.radiance, r.photons, r.paths, r.t_trace, r.t_search, r.t_estimate,
                                        {**r.info, "same_as": "ppm"})


@dataclass(frozen=True)
class Method:
    name: str
    family: str                       # pm | progressive | learned
    run: Callable[[Budget], Result]
    params: dict = field(default_factory=dict)


def _pm(kernel: str, k: int) -> Callable[[Budget], Result]:
    def run(b: Budget) -> Result:
        pm, t_trace = b.photon_map()
        nb, flux, t_search = b.neighbours(k)
        t0 = _sync(b.points.device)
        E = kernel_estimate(flux, nb.dist2, b.n_paths, kernel=kernel)
        L = np.asarray(b.points.albedo, np.float64) / math.pi * E.numpy()
        t_est = _sync(b.points.device) - t0
        b.wall["estimate"] += t_est
        return Result(L, pm.n_photons, b.n_paths, t_trace, t_search, t_est, {"k": k})
    return run


def _progressive(kind: str) -> Callable[[Budget], Result]:
    return lambda b: b.progressive(kind)


def classical_methods(settings: Settings) -> dict[str, Method]:
    out = {}
    for k in settings.ks:
        for kern in KERNELS:
            out[f"pm_{kern}_k{k}"] = Method(f"pm_{kern}_k{k}", "pm", _pm(kern, k), {"kernel": kern, "k": k})
    for kind in PROGRESSIVE:
        out[kind] = Method(kind, "progressive", _progressive(kind))
    return out


# ------------------------------------------------------------------------- learned methods

_LEARNED: dict[str, tuple[Callable, int, Callable | None, str, bool]] = {}


def register_learned(name: str, predict_weights: Callable, k: int, features: Callable | None = None,
                     tag: str = "", direct: bool = False) -> None:
    """Register a learned estimator under ``name``: ``predict_weights(features, mask, *, radius,
    n_emitted, n_photons, k) -> [Q, K]`` kernel weights (numpy or torch), given ``features``
    [Q, K, 9] float32 and ``mask`` [Q, K] bool (numpy). ``features(points, photon_map, knn)``
    builds the features; default :func:`network_features` (``dpm_core.nn.features``, as in training),
    made once per budget and K for every learned method that uses the same ``features``.
    ``tag`` (e.g. the checkpoint's sha256) is recorded with the method, so an evaluation whose
    weights changed is not skipped as up to date. ``direct=True``: the callable returns the
    irradiance itself, [Q, 3] W/m^2 (the paper's direct-prediction baseline), not kernel weights."""
    if not name or name in KERNELS or name in PROGRESSIVE or name.startswith("pm_"):
        raise ValueError(f"register_learned: name {name!r} is empty or taken by a classical method")
    if int(k) < 1:
        raise ValueError(f"register_learned: k must be >= 1, got {k}")
    _LEARNED[name] = (predict_weights, int(k), features, str(tag), bool(direct))


def unregister_learned(name: str) -> None:
    _LEARNED.pop(name, None)


def _host(a) -> np.ndarray:
    return a.detach().cpu().numpy() if hasattr(a, "detach") else np.asarray(a)


def _learned(predict: Callable, k: int, features: Callable | None, direct: bool) -> Callable[[Budget], Result]:
    def run(b: Budget) -> Result:
        pm, t_trace = b.photon_map()
        nb, flux, t_search = b.neighbours(k)
        (feats, mask, r), t_feat = b.features(k, features or network_features)
        t0 = _sync(b.points.device)
        kw = dict(radius=r, n_emitted=float(b.n_paths), n_photons=float(pm.n_photons), k=k)
        if direct:   # the callable returns the irradiance itself (it needs the albedo for its scale)
            E = _host(predict(feats, mask, albedo=b.points.albedo, **kw)).astype(np.float64).reshape(-1, 3)
        else:
            w = predict(feats, mask, **kw)
            if hasattr(w, "detach"):   # torch weights stay on their device: Eqn. 2 in float64 there
                import torch

                w = torch.where(torch.as_tensor(mask, device=w.device), w.float(), 0.0)
                E = _host(learned_estimate(w, wp.to_torch(flux), wp.to_torch(nb.dist2), b.n_paths))
            else:
                w = np.where(_host(mask), np.asarray(w, np.float32), 0.0).astype(np.float32)
                E = learned_estimate(w, flux.numpy(), nb.dist2.numpy(), b.n_paths)
        L = np.asarray(b.points.albedo, np.float64) / math.pi * np.asarray(E, np.float64)
        t_net = _sync(b.points.device) - t0
        b.wall["estimate"] += t_net
        return Result(L, pm.n_photons, b.n_paths, t_trace, t_search, t_feat + t_net, {"k": k})
    return run


def network_features(points: Points, pm: DevicePhotons, nb, seed: int = 0):
    """``(features [Q, K, 9], mask [Q, K], radius [Q])`` torch tensors on the points' device, made by
    :func:`dpm_core.nn.features.photon_features`: the preprocessing the training shards were made
    with (the tangent frames rotated by seeded random angles, as in the shard stage)."""
    import torch

    from dpm_core.nn.features import neighbourhood_radius, photon_features

    to = lambda a: wp.to_torch(a)  # noqa: E731  (zero-copy on the device of the Warp array)
    index, d2, count = to(nb.index).long(), to(nb.dist2), to(nb.count).long()
    Q, K = index.shape
    dev = index.device
    safe = index.clamp_min(0)
    pos, wi, flux = (to(a).reshape(-1, 3)[safe] for a in (pm.position, pm.wi, pm.flux))
    x, n = to(points.wp_position), to(points.wp_normal)
    radius = neighbourhood_radius(d2.sqrt(), count, K)
    angle = torch.from_numpy(np.random.default_rng(seed).uniform(0.0, 2 * math.pi, Q).astype(np.float32)).to(dev)
    feats = photon_features(x, n, pos, wi, flux, count, radius, angle,
                            torch.full((Q,), float(pm.n_emitted), dtype=torch.float64, device=dev))
    mask = torch.arange(K, device=dev)[None, :] < count[:, None]
    return feats, mask, radius


def available(settings: Settings) -> dict[str, Method]:
    out = classical_methods(settings)
    for name, (predict, k, feats, tag, direct) in _LEARNED.items():
        out[name] = Method(name, "learned", _learned(predict, k, feats, direct), {"k": k, "tag": tag, "direct": direct})
    return out


def select(names, settings: Settings) -> list[Method]:
    """The methods named (``pm_uniform`` means that kernel at every K of ``settings.ks``), in the
    order given; an unknown name is a ValueError listing the known ones."""
    have = available(settings)
    out: list[Method] = []
    for name in names:
        hits = [have[name]] if name in have else [m for n, m in have.items() if n.startswith(f"{name}_k")]
        if not hits:
            raise ValueError(f"unknown method {name!r} (known: {sorted(have)} and pm_<kernel> for every K)")
        out += [m for m in hits if m not in out]
    return out


# ------------------------------------------------------------------------- budgets, running


def progressive_of(methods: list[Method]) -> tuple[str, ...]:
    """The progressive kinds among ``methods`` (a budget runs them together)."""
    return tuple(m.name for m in methods if m.family == "progressive")


def warm_up(dscene, points: Points, methods: list[Method], settings: Settings, paths: int = 2048,
            max_points: int = 256) -> None:
    """Run every method once on a tiny budget, untimed: Warp compiles its kernels on first use
    (seconds), which must not land in any method's measured time. Compilation does not depend
    on the number of shading points, the work does (a 512x512 image through DPM-L at K = 500 is
    the cost of a real budget), so it runs on a prefix of them: :func:`warm_up_points`."""
    b = Budget(dscene, warm_up_points(points, max_points), paths, 0x7EA, settings, progressive_of(methods))
    for m in methods:
        m.run(b)


def warm_up_points(points: Points, max_points: int = 256) -> Points:
    """The first ~``max_points`` shading points (all of them if there are fewer). The count keeps
    the full count's residue mod 16: Triton specialises integer arguments divisible by 16, so the
    fused kernel compiled here is the one the timed run launches."""
    q = len(points.position)
    n = max_points + q % 16
    if q <= n:
        return points
    return Points(points.position[:n], points.normal[:n], points.albedo[:n], points.camera, points.device)


def calibrate(dscene, n_paths: int, seed: int, settings: Settings, min_seconds: float = 0.0,
              max_paths: int = 1 << 30) -> tuple[float, float, int]:
    """``(paths per second, stored photons per path, paths traced)`` of this scene on this device
    (after :func:`warm_up`): converts time and photon budgets to paths. Starts with ``n_paths``
    and quadruples until one timed trace lasts ``min_seconds`` (launch overhead would otherwise
    dominate on a GPU, where 1M paths take ~0.3 ms) or reaches ``max_paths``."""
    n = max(1, int(n_paths))
    while True:
        t0 = _sync(dscene.device)
        pm = trace_map(dscene, n, seed, settings.chunk_paths, **settings.trace_kw)
        dt = max(_sync(dscene.device) - t0, 1e-9)
        if dt >= min_seconds or n >= max_paths:
            return n / dt, pm.n_photons / n, n
        n = int(min(max_paths, 4 * n))


def budget_paths(kind: str, value: float, paths_per_s: float, photons_per_path: float, max_paths: int) -> int:
    """Emitted paths of a budget: ``time`` (seconds of tracing at the calibrated rate) or
    ``photons`` (stored photons at the calibrated photons per path), in ``[1, max_paths]`` (the
    caller compares with ``max_paths`` to tell a clipped budget)."""
    if kind == "time":
        n = value * paths_per_s
    elif kind == "photons":
        n = value / photons_per_path if photons_per_path > 0 else max_paths
    else:
        raise ValueError(f"budget kind: expected 'time' or 'photons', got {kind!r}")
    return int(min(max(1, math.ceil(n)), max_paths))


def scatter(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """[Q, 3] values at the shading points -> [H, W, 3] float32 image, 0 elsewhere."""
    img = np.zeros(mask.shape + (3,), np.float32)
    img[mask] = values
    return img
