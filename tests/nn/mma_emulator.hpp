// A CPU stand-in for the warp-level PTX that dpm_core/nn/fused_mma.cu uses, so that its body runs
// unchanged in a unit test (tests/nn/test_fused_mma.py): each lane of a warp is a thread, and the
// collectives (mma.sync, shuffles, ballots) meet at a barrier. Semantics from the PTX ISA:
//   mma.sync.aligned.m16n8k16.row.col.f32.f16.f16.f32, fragments ("Matrix Fragments for
//   mma.m16n8k16", g = lane / 4, t = lane % 4):
//     A: a0 (row g, k 2t..2t+1), a1 (row g+8, k 2t..), a2 (row g, k 2t+8..), a3 (row g+8, k 2t+8..)
//     B: b0 (k 2t..2t+1, col g), b1 (k 2t+8..2t+9, col g)
//     C/D: c0, c1 (row g, cols 2t, 2t+1), c2, c3 (row g+8, cols 2t, 2t+1)
//   f16x2 packing: the first source operand of cvt goes to the upper half; halves round to nearest
//   even; .relu clamps negatives to 0.
// The products are summed in float32 in k order (the tensor cores' order of summation differs:
// results agree to float32 rounding, far inside the float16 tolerance tested).
#pragma once

#include <barrier>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <thread>
#include <vector>

struct uint2 { unsigned x, y; };
struct uint4 { unsigned x, y, z, w; };
struct float2 { float x, y; };
struct float4 { float x, y, z, w; };
inline uint2 make_uint2(unsigned x, unsigned y) { return {x, y}; }
inline float2 make_float2(float x, float y) { return {x, y}; }
inline float4 make_float4(float x, float y, float z, float w) { return {x, y, z, w}; }

template <class T> struct arr { T* data; };   // what the body reads of a Warp array

namespace dpm_emu {

struct Warp {
    std::barrier<> bar{32};
    unsigned a[32][4], b[32][2], u[32];
    bool v[32];
};
inline thread_local Warp* warp = nullptr;
inline thread_local int lane = 0;

inline void sync() { warp->bar.arrive_and_wait(); }

inline float h2f(unsigned bits16) {
    _Float16 h;
    const uint16_t b = (uint16_t)bits16;
    std::memcpy(&h, &b, 2);
    return (float)h;
}
inline unsigned f2h(float x) {
    const _Float16 h = (_Float16)x;   // round to nearest even
    uint16_t b;
    std::memcpy(&b, &h, 2);
    return b;
}
inline unsigned pack(float lo, float hi, bool relu) {
    if (relu) {
        lo = lo > 0.f ? lo : 0.f;
        hi = hi > 0.f ? hi : 0.f;
    }
    return f2h(lo) | (f2h(hi) << 16);
}
inline void unpack2(unsigned v, float& lo, float& hi) {
    lo = h2f(v & 0xFFFFu);
    hi = h2f(v >> 16);
}
inline unsigned hmax2(unsigned a, unsigned b) {
    float a0, a1, b0, b1;
    unpack2(a, a0, a1);
    unpack2(b, b0, b1);
    return pack(std::fmax(a0, b0), std::fmax(a1, b1), false);
}
inline unsigned hadd2(unsigned a, unsigned b) {   // exact in float, then rounded: as add.rn.f16x2
    float a0, a1, b0, b1;
    unpack2(a, a0, a1);
    unpack2(b, b0, b1);
    return pack(a0 + b0, a1 + b1, false);
}
inline unsigned ballot(bool v) {
    warp->v[lane] = v;
    sync();
    unsigned r = 0;
    for (int i = 0; i < 32; ++i) r |= (unsigned)warp->v[i] << i;
    sync();
    return r;
}
template <class T> T shfl_xor(T v, int o) {   // a 4-byte value from lane ^ o
    static_assert(sizeof(T) == 4);
    std::memcpy(&warp->u[lane], &v, 4);
    sync();
    T r;
    std::memcpy(&r, &warp->u[lane ^ o], 4);
    sync();
    return r;
}
// element (row, k) of A and (k, n) of B from the lanes' fragments
inline float A(int row, int k) {
    const int l = 4 * (row % 8) + (k % 8) / 2, reg = (row >= 8 ? 1 : 0) + (k >= 8 ? 2 : 0);
    const unsigned v = warp->a[l][reg];
    return h2f((k & 1) ? v >> 16 : v & 0xFFFFu);
}
inline float Bm(int k, int n) {
    const int l = 4 * n + (k % 8) / 2, reg = k >= 8 ? 1 : 0;
    const unsigned v = warp->b[l][reg];
    return h2f((k & 1) ? v >> 16 : v & 0xFFFFu);
}
// d = a b + c for this lane's 4 accumulators (d may be c)
inline void mma(float (&d)[4], const unsigned (&a)[4], uint2 w, const float (&c)[4]) {
    const float cc[4] = {c[0], c[1], c[2], c[3]};
    for (int i = 0; i < 4; ++i) warp->a[lane][i] = a[i];
    warp->b[lane][0] = w.x;
    warp->b[lane][1] = w.y;
    sync();
    const int g = lane >> 2, t = lane & 3;
    for (int i = 0; i < 4; ++i) {
        const int row = g + 8 * (i / 2), col = 2 * t + (i % 2);
        float acc = cc[i];
        for (int k = 0; k < 16; ++k) acc += A(row, k) * Bm(k, col);
        d[i] = acc;
    }
    sync();
}
[[noreturn]] inline void fail(const char* what) {
    std::fprintf(stderr, "mma emulator: %s\n", what);
    std::abort();
}

// fn(tid) for every thread of B points, one warp of 32 threads a point at a time
template <class F> void run_warps(long long B, F fn) {
    for (long long p = 0; p < B; ++p) {
        Warp w;
        std::vector<std::thread> lanes;
        for (int l = 0; l < 32; ++l)
            lanes.emplace_back([&, l] {
                warp = &w;
                lane = l;
                fn((int)(p * 32 + l));
            });
        for (auto& th : lanes) th.join();
    }
}

}  // namespace dpm_emu
