"""kNN with one CUDA warp (32 lanes) per shading point: the CUDA default for K <= ``max_warp_k()``.

The thread-per-query search (``knn_thread``) keeps each query's candidates in a row of a [Q, cap]
buffer in global memory: on a GPU a thread appends its candidates with scattered 4-byte stores and
sorts them alone. Here the 32 lanes of a warp share one query instead (timings against the thread
variant: docs/benchmarks.md):

* **Collect.** The ring/cell walk is the thread kernel's (the helpers of ``search``: same
  pilot radius, same growing rings, same cell culling, warp-uniform because every lane computes
  it from the same inputs), but consecutive non-culled cells' photon ranges are merged (cells are
  stored in key order, so a row of cells is one range) and each range is read 32 photons at a
  time, one per lane: coalesced 16-byte loads, then a ``__ballot_sync`` of the lanes whose photon
  passes (``d`` in the ring, ``d < top``, same side) and a prefix count place them in the warp's
  buffer in **shared memory**.
* **Select.** When the buffer would overflow, and at the end if more than K were collected, the
  K-th smallest squared distance is found by a bitwise binary search on the float bits (31 passes
  of warp-wide counts: non-negative floats order like their bits) and the buffer compacted in
  place to the K smallest (ties at the K-th value cut in buffer order); from then on only closer
  photons are appended (``top``), exactly like the thread kernel's quickselect.
* **Sort.** A bitonic network over the next power of two >= K slots in shared memory, then the
  lanes store the row with coalesced writes.

The warp-level parts are CUDA C snippets (``wp.func_native``) that exist only on CUDA; the CPU
(and every unit test there) uses the thread kernel, and ``tests/density/test_knn.py`` runs the
same exactness checks on this variant when a GPU is present. Shared memory per warp is
``8 * cap + 16`` bytes, cap = the next power of two >= max(2K, K + 32); one kernel is compiled
per cap.
"""

# No `from __future__ import annotations`: wp.func_native reads the stubs' return annotations as types.
import warp as wp

from dpm_core.density.cellgrid import CellGrid, cell_index, cell_range_hi, cell_range_lo
from dpm_core.density.search import (box_supers, next_ring, pilot_radius, ring_skips_cell, ring_skips_super,
                                     search_limit, super_at, super_cells_hi, super_cells_lo)

wp.set_module_options({"enable_backward": False})  # nothing is differentiated: half the generated code

# Static shared memory of one block, holding its warps' buffers: 5 buffers of cap 1024 (K <= 496)
# exactly; 5 such blocks fit in an H100 SM's 228 KB.
SHARED_BYTES = 5 * (8 * 1024 + 16)
MAX_WARPS_PER_BLOCK = 8


def warp_capacity(k: int) -> int:
    """Shared buffer slots per query: a power of two >= 2K (a selection frees >= K slots) and
    >= K + 32 (a full ballot of 32 always fits after one)."""
    need = max(2 * k, k + 32)
    return 1 << (need - 1).bit_length()


def max_warp_k() -> int:
    """Largest K the warp kernel takes (one warp's buffer must fit the block's shared memory)."""
    cap = 1 << ((SHARED_BYTES - 16) // 8).bit_length()
    while 8 * cap + 16 > SHARED_BYTES:
        cap //= 2
    return cap // 2


def warps_per_block(cap: int) -> int:
    return max(1, min(MAX_WARPS_PER_BLOCK, SHARED_BYTES // (8 * cap + 16)))


# --------------------------------------------------------------------- CUDA C building blocks
# Buffer layout (one per warp, shared memory): float d[cap]; int i[cap]; float top; int m.

_PROLOGUE = """
#if defined(__CUDA_ARCH__)
    const unsigned FULL = 0xffffffffu;
    const unsigned lane = threadIdx.x & 31u;
    const unsigned below = (1u << lane) - 1u;
    char* base = (char*)buf;
    float* sd = (float*)base;
    int* si = (int*)(base + 4 * cap);
    float* top_p = (float*)(base + 8 * cap);
    int* m_p = (int*)(base + 8 * cap + 4);
"""

_EPILOGUE = """
#else
    return 0;
#endif
"""

# Warp-wide sum of the unsigned ``c`` (all 32 lanes hold the result).
_WARP_SUM = """
#if __CUDA_ARCH__ >= 800
        c = __reduce_add_sync(FULL, c);
#else
        for (int o = 16; o > 0; o >>= 1) c += __shfl_xor_sync(FULL, c, o);
#endif
"""

# Keep the k smallest of sd/si[0:m] in [0:k) (any order), m = k, top = the k-th smallest value.
# Needs m >= k. Bitwise binary search: the largest T with count(key < T) < k is the k-th value.
_SELECT = """
    {
        const unsigned* su = (const unsigned*)sd;
        unsigned T = 0u;
        for (int bit = 30; bit >= 0; --bit) {
            const unsigned cand = T | (1u << bit);
            unsigned c = 0u;
            for (int t = (int)lane; t < m; t += 32) c += (su[t] < cand) ? 1u : 0u;
""" + _WARP_SUM + """
            if (c < (unsigned)k) T = cand;
        }
        unsigned c = 0u;
        for (int t = (int)lane; t < m; t += 32) c += (su[t] < T) ? 1u : 0u;
""" + _WARP_SUM + """
        const int need_eq = k - (int)c;  // >= 1 slots for keys equal to T
        int w = 0, eq_seen = 0;
        for (int b0 = 0; b0 < m; b0 += 32) {
            const int t = b0 + (int)lane;
            const bool in = t < m;
            const unsigned key = in ? su[t] : 0xffffffffu;
            const int id = in ? si[t] : -1;
            const bool lt = in && key < T;
            const bool eq = in && key == T;
            const unsigned meq = __ballot_sync(FULL, eq);
            const bool keep = lt || (eq && eq_seen + __popc(meq & below) < need_eq);
            const unsigned mk = __ballot_sync(FULL, keep);
            __syncwarp();  // every lane has read [b0, b0 + 32) before any write below b0 + 32
            if (keep) {
                const int s = w + __popc(mk & below);
                sd[s] = __uint_as_float(key);
                si[s] = id;
            }
            w += __popc(mk);
            eq_seen += __popc(meq);
            __syncwarp();
        }
        top = __uint_as_float(T);
        m = k;
    }
"""

_BUFFER = """
#if defined(__CUDA_ARCH__)
    __shared__ __align__(16) char smem[%d];
    char* b = smem + (threadIdx.x >> 5) * (8 * cap + 16);
    if ((threadIdx.x & 31u) == 0u) {
        *(float*)(b + 8 * cap) = __int_as_float(0x7f800000);
        *(int*)(b + 8 * cap + 4) = 0;
    }
    __syncwarp();
    return (wp::uint64)b;
#else
    return 0;
#endif
""" % SHARED_BYTES

_COLLECT = _PROLOGUE + """
    int m = *m_p;
    float top = *top_p;
    const float4* P = (const float4*)position.data;
    const float* N = (const float*)normal.data;
    for (int b0 = start; b0 < end; b0 += 32) {
        const int j = b0 + (int)lane;
        float d = 0.0f;
        bool ok = false;
        if (j < end) {
            const float4 p = P[j];
            const wp::vec3 off = wp::vec3(p.x, p.y, p.z) - x;
            d = wp::length_sq(off);
            ok = d >= lo2 && d < hi2 && d < top;
            if (ok) {
                const wp::vec3 ni(N[3 * j], N[3 * j + 1], N[3 * j + 2]);
                ok = wp::dot(ni, n_q) > 0.0f && fabsf(wp::dot(off, n_q)) <= plane;
            }
        }
        unsigned mask = __ballot_sync(FULL, ok);
        if (mask == 0u) continue;
        if (m + __popc(mask) > cap) {
""" + _SELECT + """
            ok = ok && d < top;
            mask = __ballot_sync(FULL, ok);
        }
        if (ok) {
            const int s = m + __popc(mask & below);
            sd[s] = d;
            si[s] = ids.data[j];
        }
        m += __popc(mask);
    }
    __syncwarp();
    if (lane == 0u) { *m_p = m; *top_p = top; }
    __syncwarp();
    return m;
""" + _EPILOGUE

_FINISH = _PROLOGUE + """
    int m = *m_p;
    float top = *top_p;
    if (m > k) {
""" + _SELECT + """
    }
    const int n = m;
    int S = 32;
    while (S < n) S <<= 1;
    for (int t = n + (int)lane; t < S; t += 32) { sd[t] = __int_as_float(0x7f800000); si[t] = -1; }
    __syncwarp();
    for (int size = 2; size <= S; size <<= 1) {
        for (int stride = size >> 1; stride > 0; stride >>= 1) {
            for (int t = (int)lane; t < (S >> 1); t += 32) {
                const int a = 2 * t - (t & (stride - 1));
                const int b = a + stride;
                const float da = sd[a], db = sd[b];
                if ((da > db) == ((a & size) == 0)) {
                    sd[a] = db; sd[b] = da;
                    const int ia = si[a]; si[a] = si[b]; si[b] = ia;
                }
            }
            __syncwarp();
        }
    }
    int* out_i = (int*)((char*)index.data + (size_t)q * index.strides[0]);
    float* out_d = (float*)((char*)dist2.data + (size_t)q * dist2.strides[0]);
    for (int t = (int)lane; t < k; t += 32) {
        out_i[t] = t < n ? si[t] : -1;
        out_d[t] = t < n ? sd[t] : __int_as_float(0x7f800000);
    }
    if (lane == 0u) count.data[q] = n;
    __syncwarp();
    return n;
""" + _EPILOGUE


@wp.func_native(_BUFFER)
def warp_buffer(cap: int) -> wp.uint64:
    """This warp's shared buffer of ``cap`` slots, emptied (m = 0, top = inf)."""
    ...


@wp.func_native(_PROLOGUE + "    return *m_p;" + _EPILOGUE)
def warp_count(buf: wp.uint64, cap: int) -> int:
    """Candidates in the buffer."""
    ...


@wp.func_native(_PROLOGUE + "    return *top_p;" + _EPILOGUE)
def warp_top(buf: wp.uint64, cap: int) -> float:
    """The K-th distance once a selection has happened, else inf: farther photons are not kept."""
    ...


@wp.func_native(_COLLECT)
def warp_collect(buf: wp.uint64, cap: int, k: int, start: int, end: int, position: wp.array(dtype=wp.vec4),
                 normal: wp.array(dtype=wp.vec3), ids: wp.array(dtype=int), x: wp.vec3, n_q: wp.vec3,
                 lo2: float, hi2: float, plane: float) -> int:
    """Append the photons [start, end) with lo2 <= d < hi2, d < top, on the query's side."""
    ...


@wp.func_native(_FINISH)
def warp_finish(buf: wp.uint64, cap: int, k: int, q: int, index: wp.array2d(dtype=int),
                dist2: wp.array2d(dtype=float), count: wp.array(dtype=int)) -> int:
    """Keep the k nearest, sort them, store row q of index/dist2 and count[q]."""
    ...


@wp.kernel(enable_backward=False)
def knn_warp_kernel(g: CellGrid, query_position: wp.array(dtype=wp.vec3),
                    query_normal: wp.array(dtype=wp.vec3), k: int, cap: int, max_radius: float,
                    plane_tolerance: float, box_lo: wp.vec3, box_hi: wp.vec3, margin: float,
                    index: wp.array2d(dtype=int), dist2: wp.array2d(dtype=float),
                    count: wp.array(dtype=int)):
    """Launch with dim = 32 Q, block_dim = 32 * warps_per_block(cap): warp q // 32 serves query q."""
    q = wp.tid() // 32
    buf = warp_buffer(cap)
    x = query_position[q]
    n_q = wp.normalize(query_normal[q])
    # Every lane evaluates the walk below from the same values: the control flow is warp-uniform,
    # as the ballots inside warp_collect need.
    if wp.isfinite(x) and wp.length_sq(n_q) > 0.0:
        r_stop = search_limit(x, box_lo, box_hi, max_radius)
        r = wp.min(pilot_radius(g, x, k, box_lo, box_hi, margin), r_stop)
        lo2 = float(-1.0)
        while True:
            hi2 = r * r
            c0 = cell_range_lo(g, x, r)
            c1 = cell_range_hi(g, x, r)
            run_s = int(0)
            run_e = int(0)
            n = box_supers(c0, c1)
            for t in range(n[0] * n[1] * n[2]):   # the box's super-cells, flat
                sc = super_at(c0, n, t)
                if ring_skips_super(g, x, sc[0], sc[1], sc[2], lo2, wp.min(hi2, warp_top(buf, cap))):
                    continue
                a0 = super_cells_lo(c0, sc)
                a1 = super_cells_hi(c1, sc)
                for a in range(a0[0], a1[0] + 1):
                    for b in range(a0[1], a1[1] + 1):
                        top = warp_top(buf, cap)
                        for c in range(a0[2], a1[2] + 1):
                            if ring_skips_cell(g, x, a, b, c, lo2, wp.min(hi2, top)):
                                continue
                            cell = cell_index(g, a, b, c)
                            s = g.cell_start[cell]
                            e = g.cell_end[cell]
                            if e > s:
                                # cells are stored in key order: extend the run while contiguous
                                if s != run_e:
                                    if run_e > run_s:
                                        warp_collect(buf, cap, k, run_s, run_e, g.position, g.normal, g.ids,
                                                     x, n_q, lo2, hi2, plane_tolerance)
                                    run_s = s
                                run_e = e
            if run_e > run_s:
                warp_collect(buf, cap, k, run_s, run_e, g.position, g.normal, g.ids, x, n_q, lo2, hi2,
                             plane_tolerance)
            m = warp_count(buf, cap)
            if m >= k or r >= r_stop:
                break
            lo2 = hi2
            r = next_ring(r, k, m, r_stop)
    warp_finish(buf, cap, k, q, index, dist2, count)


def knn_warp(cells: CellGrid, query_position: wp.array, query_normal: wp.array, k: int, max_radius: float,
             plane_tolerance: float, lo, hi, margin: float, index: wp.array, dist2: wp.array,
             count: wp.array) -> None:
    """Launch the warp-per-query search (CUDA, k <= ``max_warp_k()``) into the [Q, k]
    ``index``/``dist2`` and [Q] ``count``; arguments as ``knn_thread.knn_thread``."""
    cap = warp_capacity(k)
    wp.launch(knn_warp_kernel, dim=32 * query_position.shape[0], device=query_position.device,
              block_dim=32 * warps_per_block(cap),
              inputs=[cells, query_position, query_normal, int(k), cap, float(max_radius),
                      float(plane_tolerance), wp.vec3(*lo), wp.vec3(*hi), float(margin)],
              outputs=[index, dist2, count])
