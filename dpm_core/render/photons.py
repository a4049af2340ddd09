"""Photon tracing: light-specular (L S+ D ...) photon paths.

Each emitted path chooses a light with probability proportional to its total
power (RGB sum), a uniform point on the quad and a cosine-weighted direction
about its normal; its flux starts at ``Phi = power_l / p_l`` (so the expected
initial flux is the total light power and ``sum over N paths = N * total``).
Specular bounces multiply the throughput by the mirror reflectance, by 1 for a
Fresnel reflection (chosen with probability F) or by the transmittance for a
refraction; a segment inside an absorbing dielectric by ``exp(-sigma t)``;
diffuse bounces (cosine sampled about the geometric normal) by the albedo.
Every weight is <= 1. Russian roulette from the ``rr_depth``-th bounce on:
survival probability ``min(1, max channel of the throughput)``.

Stored: only paths that reach their first diffuse hit through at least one
specular bounce. Such a path stores a photon at its first diffuse hit and at
every later diffuse hit, up to ``max_stored``; a path whose first hit is
diffuse stores nothing and ends there. Photon record (world frame): hit
position; ``wi``, the unit direction back toward where the photon came from;
``flux``, RGB W arriving at the hit, per emitted path; ``normal``, the
geometric normal facing the arriving side.

Determinism: path ``k`` uses only the random numbers of ``(seed, k)``; photons
go to the fixed slots ``k * max_stored + j`` and are compacted in path order
by an exclusive prefix sum of the per-path counts. The result is identical
for the same seed and device, however the paths are split into launches.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Iterator

import numpy as np
import warp as wp

from ..photons import PhotonSet
from .bumpmap import bump_weight
from .materials import beer_lambert, interface_event, medium_after, mirror_direction
from .records import MAT_DIFFUSE, MAT_MIRROR, Hit, SceneData
from .sampling import rand_uniform, sample_cosine_hemisphere, seed_key
from .scene import DeviceScene
from .surface import scene_shading_normal, shading_normal, spawn_origin, surface_functions

wp.set_module_options({"enable_backward": False})  # nothing is differentiated: half the generated code

MAX_PATH_INDEX = 2 ** 32  # path indices are uint32
PHOTON_SLOTS = 2 ** 31  # int32 photon slots of one launch: paths x max_stored must stay below

# random-number dimensions: 5 for emission, then 4 per bounce
_DIMS_EMIT = wp.constant(5)
_DIMS_BOUNCE = wp.constant(4)


@wp.func
def emit(scene: SceneData, key: wp.uint32, path: wp.uint32):
    """Start light path ``path``: light ~ power, point ~ area, direction ~ cos.
    Returns (origin, direction, Phi)."""
    u = rand_uniform(key, path, 0)
    l = int(0)
    while l < scene.n_lights - 1 and u >= scene.light_cdf[l]:
        l += 1
    light = scene.lights[l]
    p = light.corner + rand_uniform(key, path, 1) * light.edge_u + rand_uniform(key, path, 2) * light.edge_v
    d = sample_cosine_hemisphere(light.normal, rand_uniform(key, path, 3), rand_uniform(key, path, 4))
    return p + scene.eps * light.normal, d, light.Phi


@wp.struct
class PathState:
    """One light path in flight: ray ``o + t d``, flux ``Phi`` at emission, throughput ``beta``
    relative to it, and ``k``, the path's index in the launch (``>= n_paths``: the slot is done);
    ``medium``: the absorbing dielectric the ray travels in (material index), -1 for none."""

    o: wp.vec3
    d: wp.vec3
    Phi: wp.vec3
    beta: wp.vec3
    k: int
    depth: int
    specular: int
    n_stored: int
    medium: int


@wp.func
def start_path(scene: SceneData, key: wp.uint32, path_base: wp.uint32, k: int, n_paths: int):
    st = PathState()
    st.k = k
    st.beta = wp.vec3(1.0, 1.0, 1.0)
    st.depth = 0
    st.specular = 0
    st.n_stored = 0
    st.medium = -1
    if k < n_paths:
        o, d, Phi = emit(scene, key, path_base + wp.uint32(k))
        st.o = o
        st.d = d
        st.Phi = Phi
    return st


@functools.cache
def advance_function(bump_map: bool = False) -> wp.Function:
    """:func:`advance` compiled with (``bump_map=True``) or without bitmap bump maps."""

    @wp.func
    def advance(scene: SceneData, key: wp.uint32, path_base: wp.uint32, n_paths: int, stride: int,
                max_depth: int, max_stored: int, rr_depth: int, st: PathState, hit: Hit,
                slot_position: wp.array(dtype=wp.vec3), slot_wi: wp.array(dtype=wp.vec3),
                slot_flux: wp.array(dtype=wp.vec3), slot_normal: wp.array(dtype=wp.vec3),
                count: wp.array(dtype=wp.int32)):
        """One bounce of path ``st`` at ``hit`` (``intersect_surface`` of its ray): store a photon
        at a diffuse hit after a specular bounce, sample the next direction, roulette. When the path
        ends, its photon count goes to ``count[k]`` and the slot starts path ``k + stride``."""
        end = False
        k = st.k
        path = path_base + wp.uint32(k)
        d = st.d
        wi = d
        beta = st.beta
        medium = st.medium
        if hit.prim < 0:
            end = True
        else:
            prim = scene.prims[hit.prim]
            mat = scene.materials[prim.material]
            dim = _DIMS_EMIT + _DIMS_BOUNCE * st.depth
            if medium >= 0:  # Beer-Lambert over the segment just travelled (never taken without absorption)
                beta = beer_lambert(beta, scene.materials[medium].sigma, hit.t)
            ns = hit.ns
            if mat.kind != MAT_DIFFUSE:
                if wp.static(bump_map):
                    ns = scene_shading_normal(scene, hit, d)  # procedural and bitmap bump maps
                else:
                    ns = shading_normal(prim, hit)  # one call site: bump noise only at specular hits
            if mat.kind == MAT_DIFFUSE:
                if st.specular == 0:
                    end = True
                else:
                    ng = hit.ng
                    if wp.dot(ng, d) > 0.0:
                        ng = -ng
                    slot = k * max_stored + st.n_stored
                    slot_position[slot] = hit.p
                    slot_wi[slot] = -d
                    slot_flux[slot] = wp.cw_mul(st.Phi, beta)
                    slot_normal[slot] = ng
                    st.n_stored = st.n_stored + 1
                    if st.n_stored >= max_stored:
                        end = True
                    wi = sample_cosine_hemisphere(ng, rand_uniform(key, path, dim), rand_uniform(key, path, dim + 1))
                    beta = wp.cw_mul(beta, mat.color)
            elif mat.kind == MAT_MIRROR:
                wi = mirror_direction(d, hit.ng, ns)
                beta = wp.cw_mul(beta, mat.color)
                st.specular = 1
            else:  # MAT_DIELECTRIC
                F, wr, wt = interface_event(d, hit.ng, ns, mat.ior, mat.ext_ior, prim.thin)
                if rand_uniform(key, path, dim + 2) < F:
                    wi = wr
                else:
                    wi = wt
                    beta = wp.cw_mul(beta, mat.color)
                medium = medium_after(medium, prim.material, mat.absorbing, prim.thin, d, wi, hit.ng)
                st.specular = 1
            if wp.static(bump_map):
                if mat.kind != MAT_DIFFUSE and scene.prim_bump_map[hit.prim] >= 0:
                    beta = beta * bump_weight(hit.ns, ns, wi)  # Mitsuba's bumpmap sample weight
            if not end:
                b_max = wp.max(beta[0], wp.max(beta[1], beta[2]))
                if b_max <= 0.0:
                    end = True  # e.g. a black diffuse surface: nothing left to carry
                elif st.depth + 1 >= rr_depth:
                    q = wp.min(1.0, b_max)
                    if rand_uniform(key, path, dim + 3) >= q:
                        end = True
                    else:
                        beta = beta / q
                if st.depth + 1 >= max_depth:
                    end = True
                if not end:
                    st.o = spawn_origin(scene, hit.p, hit.ng, wi)
                    st.d = wi
                    st.beta = beta
                    st.medium = medium
                    st.depth = st.depth + 1
        if end:
            count[k] = st.n_stored
            st = start_path(scene, key, path_base, k + stride, n_paths)
        return st

    return advance


advance = advance_function(False)


@functools.cache
def trace_photons_kernel(torus: bool, max_registers: int = 0, bump_map: bool = False) -> wp.Kernel:
    """The megakernel for scenes with (``torus=True``) or without tori and with or without
    bitmap bump maps (``bump_map``: UV parameterisations and texture lookups), with at most
    ``max_registers`` registers per thread on CUDA (0: as many as the compiler wants). The
    torus's float64 solver takes registers from every thread of the kernel it is compiled into
    (:func:`.surface.surface_functions`); a cap trades spills to local memory for resident warps
    (:func:`launch_config`). Each variant is a Warp module of its own, compiled once."""
    intersect_surface = surface_functions(torus).intersect_surface
    advance = advance_function(bump_map)

    @wp.kernel(enable_backward=False, module="unique")
    def trace_photons_kernel(scene: SceneData, seed: wp.uint32, path_base: wp.uint32, n_paths: int,
                             stride: int, max_depth: int, max_stored: int, rr_depth: int,
                             slot_position: wp.array(dtype=wp.vec3), slot_wi: wp.array(dtype=wp.vec3),
                             slot_flux: wp.array(dtype=wp.vec3), slot_normal: wp.array(dtype=wp.vec3),
                             count: wp.array(dtype=wp.int32)):
        # Path regeneration: thread t traces paths t, t + T, t + 2T, ... (T = launch size), one
        # bounce per loop iteration, and starts its next path as soon as the current one ends.
        # Most paths end at their first hit (a diffuse first hit stores nothing), so a
        # one-path-per-thread kernel would leave most lanes of a warp idle while a few follow
        # long specular chains. Results depend only on (seed, path index): identical for any T.
        key = seed_key(seed)
        st = start_path(scene, key, path_base, wp.tid(), n_paths)
        while st.k < n_paths:
            hit = intersect_surface(scene, st.o, st.d)  # bump normal only where used, in advance
            st = advance(scene, key, path_base, n_paths, stride, max_depth, max_stored, rr_depth, st, hit,
                         slot_position, slot_wi, slot_flux, slot_normal, count)

    if max_registers:
        wp.set_module_options({"cuda_max_registers": int(max_registers)}, module=trace_photons_kernel.module)
    return trace_photons_kernel


@wp.kernel
def scan_total_kernel(count: wp.array(dtype=wp.int32), offset: wp.array(dtype=wp.int32), n: int,
                      total: wp.array(dtype=wp.int32)):
    total[0] = offset[n - 1] + count[n - 1]


@wp.kernel
def compact_photons_kernel(count: wp.array(dtype=wp.int32), offset: wp.array(dtype=wp.int32), max_stored: int,
                           slot_position: wp.array(dtype=wp.vec3), slot_wi: wp.array(dtype=wp.vec3),
                           slot_flux: wp.array(dtype=wp.vec3), slot_normal: wp.array(dtype=wp.vec3),
                           position: wp.array(dtype=wp.vec3), wi: wp.array(dtype=wp.vec3),
                           flux: wp.array(dtype=wp.vec3), normal: wp.array(dtype=wp.vec3)):
    tid = wp.tid()
    base = offset[tid]
    for k in range(count[tid]):
        s = tid * max_stored + k
        position[base + k] = slot_position[s]
        wi[base + k] = slot_wi[s]
        flux[base + k] = slot_flux[s]
        normal[base + k] = slot_normal[s]


class PhotonBuffers:
    """Reusable device memory for :func:`trace_photons_device`: the per-path slots
    (``4 * 12 * max_stored`` bytes per path) and the compact output. Grows on demand;
    pass the same object to every call of a long run to avoid reallocating."""

    def __init__(self, device: str):
        self.device = device
        self.slot: list = []
        self.count = self.offset = None
        self.total = wp.empty(1, dtype=wp.int32, device=device)
        self.out: list = []
        self._paths = self._slots = self._out = 0

    def slots(self, n_paths: int, max_stored: int) -> list:
        """Slot arrays (position, wi, flux, normal) for ``n_paths * max_stored`` photons."""
        dev = self.device
        if n_paths * max_stored > self._slots:
            self._slots = n_paths * max_stored
            self.slot = [wp.empty(self._slots, dtype=wp.vec3, device=dev) for _ in range(4)]
        if n_paths > self._paths:
            self._paths = n_paths
            self.count = wp.empty(n_paths, dtype=wp.int32, device=dev)
            self.offset = wp.empty(n_paths, dtype=wp.int32, device=dev)
        return self.slot

    def output(self, n: int) -> list:
        """Compact output arrays, views of length ``n``."""
        if n > self._out or not self.out:
            self._out = max(n, int(self._out * 1.5), 1)
            self.out = [wp.empty(self._out, dtype=wp.vec3, device=self.device) for _ in range(4)]
        return [a[:n] for a in self.out]


@dataclass
class DevicePhotons:
    """Compact photons in device memory (``wp.array`` of ``vec3``, length ``n_photons``),
    same fields and conventions as :class:`~dpm_core.photons.PhotonSet`. When traced into
    caller-owned :class:`PhotonBuffers`, the arrays are views that the next call overwrites."""

    position: wp.array
    wi: wp.array
    flux: wp.array
    normal: wp.array
    n_photons: int
    n_emitted: int
    seed: int
    path_offset: int

    def to_host(self, scene_hash: str = "", meta: dict | None = None) -> PhotonSet:
        a = [x.numpy().reshape(-1, 3).astype(np.float32) for x in (self.position, self.wi, self.flux, self.normal)]
        return PhotonSet(*a, n_emitted=self.n_emitted, seed=self.seed, scene_hash=scene_hash, meta=dict(meta or {}))


@dataclass(frozen=True)
class TraceTuning:
    """How the photon megakernel is launched; no field changes the photons (a path's result
    depends only on (seed, path index)), only the speed. The defaults are what every stage uses;
    the other values exist for benchmarks (``benchmarks/trace.py --threads/--block-dim/
    --max-registers``) and for the tests that show the photons do not depend on them.

    * ``threads``: launch size, i.e. threads that trace paths in turn (path regeneration); at
      most ``n_paths`` are used. ``None``: :func:`launch_config`'s per-scene size (enough to
      fill a GPU; one thread per path on the CPU).
    * ``block_dim``: CUDA threads per block (1..1024; ignored on the CPU).
    * ``max_registers``: CUDA register cap per thread of the megakernel, 0 for none or 16..255
      (values beyond what the kernel needs change nothing; below it, spills to local memory).
      ``None``: :func:`launch_config`'s per-scene cap. Ignored on the CPU (no recompile).
    """

    threads: int | None = None
    block_dim: int = 256
    max_registers: int | None = None

    def __post_init__(self) -> None:
        integer = lambda x: isinstance(x, (int, np.integer)) and not isinstance(x, bool)  # noqa: E731
        if self.threads is not None and (not integer(self.threads) or self.threads < 1):
            raise ValueError(f"TraceTuning.threads: must be None or an int >= 1, got {self.threads!r}")
        if not integer(self.block_dim) or not 1 <= self.block_dim <= 1024:
            raise ValueError(f"TraceTuning.block_dim: must be an int in 1..1024, got {self.block_dim!r}")
        cap = self.max_registers
        if cap is not None and (not integer(cap) or (cap != 0 and not 16 <= cap <= 255)):
            raise ValueError(f"TraceTuning.max_registers: must be None, 0 (no cap) or 16..255, got {cap!r}")


def launch_config(dscene: DeviceScene) -> tuple[int, int]:
    """The megakernel's default CUDA register cap (0: none) and launch size for a scene.
    The triangle BVH's traversal and the torus's root finder wait on memory and long float64
    chains and want many warps, so scenes with a mesh or a torus get a cap of 80 registers
    (spilling) and 768 threads (24 warps) per SM; analytic scenes without tori, whose time is
    arithmetic, keep their registers and 512 threads (16 warps) per SM (the caps and launch
    sizes tried, and the gain over the previous configuration: measured in docs/benchmarks.md).
    With path regeneration each thread traces many paths in turn, so a launch is sized to what
    can be resident at once, not to one thread per path. On the CPU Warp runs a launch
    serially: no cap, and one thread per path is as good as any."""
    if not str(dscene.device).startswith("cuda"):
        return 0, 1 << 30
    cap, per_sm = (80, 768) if dscene.has_torus or dscene.n_triangles > 0 else (0, 512)
    return cap, int(wp.get_device(dscene.device).sm_count) * per_sm


def _check(n_paths: int, path_offset: int, max_depth: int, max_stored: int, rr_depth: int) -> None:
    if n_paths < 0:
        raise ValueError(f"n_paths: must be >= 0, got {n_paths}")
    if path_offset < 0 or path_offset + n_paths > MAX_PATH_INDEX:
        raise ValueError(f"path_offset + n_paths: must be <= 2^32 (uint32 path index), got "
                         f"{path_offset} + {n_paths}")
    if max_depth < 1 or max_stored < 1 or rr_depth < 1:
        raise ValueError(f"max_depth, max_stored, rr_depth: must be >= 1, got {max_depth}, {max_stored}, {rr_depth}")
    if n_paths * max_stored >= PHOTON_SLOTS:
        raise ValueError(f"n_paths * max_stored: must be < 2^31 per launch, got {n_paths} * {max_stored}; "
                         "trace in chunks (iter_photon_chunks)")


def trace_photons_device(dscene: DeviceScene, n_paths: int, seed: int, *, path_offset: int = 0,
                         max_depth: int = 16, max_stored: int = 5, rr_depth: int = 3,
                         buffers: PhotonBuffers | None = None,
                         tuning: TraceTuning = TraceTuning()) -> DevicePhotons:
    """Trace paths ``path_offset .. path_offset + n_paths - 1`` of the run ``seed`` in one
    launch and leave the compact photons on the device (only the photon count, 4 bytes,
    comes back to the host). ``max_depth`` bounds the surfaces a path visits; roulette
    starts at bounce ``rr_depth``. A long run (e.g. ground truth: many passes of M paths)
    calls this with ``path_offset = pass * M`` and one :class:`PhotonBuffers`.
    ``tuning``: launch size, CUDA block size and register cap (:class:`TraceTuning`; the
    default is :func:`launch_config`'s per-scene choice); any value gives the same photons."""
    _check(n_paths, path_offset, max_depth, max_stored, rr_depth)
    if not 0 <= seed < 2**32:   # masking would make seed 2^32 repeat seed 0's photons
        raise ValueError(f"seed: must be in [0, 2^32) (the tracer's uint32 key), got {seed}")
    if not isinstance(tuning, TraceTuning):
        raise TypeError(f"tuning: must be a TraceTuning, got {type(tuning).__name__}")
    dev = dscene.device
    buffers = buffers if buffers is not None else PhotonBuffers(dev)
    if n_paths == 0:
        out = buffers.output(0)
        return DevicePhotons(*out, n_photons=0, n_emitted=0, seed=seed, path_offset=path_offset)
    slot = buffers.slots(n_paths, max_stored)
    count, offset = buffers.count[:n_paths], buffers.offset[:n_paths]
    key = wp.uint32(int(seed))
    cap, default_threads = launch_config(dscene)
    if tuning.max_registers is not None and dev.startswith("cuda"):  # no cap on the CPU: no recompile
        cap = int(tuning.max_registers)
    T = max(1, min(n_paths, int(tuning.threads or default_threads)))
    kernel = trace_photons_kernel(dscene.has_torus, cap, dscene.has_bump_map)
    wp.launch(kernel, dim=T, device=dev, block_dim=int(tuning.block_dim),
              inputs=[dscene.data, key, wp.uint32(path_offset), int(n_paths), T, int(max_depth), int(max_stored),
                      int(rr_depth), *slot, count])
    wp.utils.array_scan(count, offset, inclusive=False)
    wp.launch(scan_total_kernel, dim=1, device=dev, inputs=[count, offset, n_paths, buffers.total])
    n = int(buffers.total.numpy()[0])
    out = buffers.output(n)
    wp.launch(compact_photons_kernel, dim=n_paths, device=dev,
              inputs=[count, offset, int(max_stored), *slot, *out])
    return DevicePhotons(*out, n_photons=n, n_emitted=n_paths, seed=seed, path_offset=path_offset)


def iter_photon_chunks(dscene: DeviceScene, n_paths: int, seed: int, chunk_paths: int = 2 ** 20, *,
                       path_offset: int = 0, max_depth: int = 16, max_stored: int = 5,
                       rr_depth: int = 3) -> Iterator[PhotonSet]:
    """Yield host :class:`PhotonSet` chunks of at most ``chunk_paths`` emitted paths each
    (``n_emitted`` = the chunk's paths); path indices continue across chunks, so the
    concatenation equals one unchunked trace."""
    _check(n_paths, path_offset, max_depth, max_stored, rr_depth)
    if chunk_paths < 1:
        raise ValueError(f"chunk_paths: must be >= 1, got {chunk_paths}")
    buffers = PhotonBuffers(dscene.device)
    meta = {"max_depth": max_depth, "max_stored": max_stored, "rr_depth": rr_depth, "device": dscene.device}
    for start in range(0, n_paths, chunk_paths):
        m = min(chunk_paths, n_paths - start)
        dp = trace_photons_device(dscene, m, seed, path_offset=path_offset + start, max_depth=max_depth,
                                  max_stored=max_stored, rr_depth=rr_depth, buffers=buffers)
        yield dp.to_host(dscene.scene_hash, {**meta, "path_offset": path_offset + start})


def trace_photons(dscene: DeviceScene, n_paths: int, seed: int, *, max_depth: int = 16, max_stored: int = 5,
                  rr_depth: int = 3, chunk_paths: int = 2 ** 20, path_offset: int = 0) -> PhotonSet:
    """Trace ``n_paths`` light paths and return the stored photons on the host
    (``n_emitted = n_paths``). See the module docstring for what is stored."""
    chunks = list(iter_photon_chunks(dscene, n_paths, seed, chunk_paths, path_offset=path_offset,
                                     max_depth=max_depth, max_stored=max_stored, rr_depth=rr_depth))
    ps = PhotonSet.concatenate(chunks) if chunks else PhotonSet.empty(0)
    ps.seed, ps.scene_hash = seed, dscene.scene_hash
    ps.meta = {"max_depth": max_depth, "max_stored": max_stored, "rr_depth": rr_depth,
               "device": dscene.device, "path_offset": path_offset}
    return ps
