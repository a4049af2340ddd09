// One warp per shading point: the whole DPM network on tensor cores (mma.sync m16n8k16, float16
// operands, float32 accumulation), every activation in registers. The body of a Warp native
// function (dpm_core/nn/fused_mma.py pastes the constants below in front of it and compiles it
// with Warp's NVRTC for the card: sm_80 or newer).
//
// Constants (compile time):  H1 H2 C P1 P2  the widths (multiples of 16; C of the extractor's
//   last layer), MT  m-tiles (16 photon rows each) per chunk, CHR = 16 MT rows a chunk (a multiple
//   of 32; fused_mma.py launches 32),
//   NCH  chunks a point when KEEP (the features of all of them are kept, in shared memory),
//   WPB warps a block, KEEP, PREDICT (0: pool only and write the context, the direct baseline), STORE_W, SUM,
//   O1 O2 O3 OPF OPC OP2 OP3  offsets of each layer's packed B fragments in `wts` (uint2 units),
//   B1 B2 B3 BP1 BP2 BP3 WS  offsets in `bs` (floats): the biases, and WS the weights of the 2
//   scalar inputs (2 vectors of P1), each vector of n stored as 2n floats in accumulator order
//   (``pack_bias``); BP3 is one float.
// Arguments: feat [B*K*9] float32, mask [B*K] int8, flux [B*K*3] float32, s [B*2] float32,
//   wts int32 (pairs = uint2 B fragments), bs float32, w_out [B*K], e_out [B*3], ctx_out [B*2C],
//   B, K, tid (the thread: 32 per point).
//
// Fragment layouts (PTX ISA, "Matrix Fragments for mma.m16n8k16"), g = lane / 4, t = lane % 4:
//   A 16x16 (4 x f16x2):  {row g, cols 2t..2t+1}, {row g+8, cols 2t..}, {row g, cols 2t+8..},
//                         {row g+8, cols 2t+8..}
//   B 16x8  (2 x f16x2):  {k 2t..2t+1, col g}, {k 2t+8..2t+9, col g}   (packed on the host, the
//                         fragments of n-tiles 2p and 2p+1 side by side: one 16-byte load a lane)
//   C/D 16x8 (4 x f32):   {row g, col 2t}, {row g, col 2t+1}, {row g+8, col 2t}, {row g+8, col 2t+1}
// so the D tiles of output columns 16p..16p+15 (n-tiles 2p, 2p+1), packed to f16x2, are the A
// fragment of the next layer's k-step p: no data moves between layers.
// The primitives: PTX on the card; with DPM_MMA_EMULATE (tests/nn/mma_emulator.cpp) the same
// names on the CPU, each lane a thread, so the body below runs unchanged in a unit test.
// (Warp's headers define a function-like macro float(x): no "float (" anywhere below.)
#if defined(__CUDA_ARCH__) && (__CUDA_ARCH__ >= 800)
#define DPM_MMA_ON 1
#define DPM_SHARED __shared__
    typedef float acc4[4];
    typedef unsigned frag4[4];
    // d += a * b on the tensor cores
    auto mma = [](acc4& d, const frag4& a, const uint2 w) {
        asm("mma.sync.aligned.m16n8k16.row.col.f32.f16.f16.f32 {%0,%1,%2,%3}, {%4,%5,%6,%7}, {%8,%9}, {%0,%1,%2,%3};"
            : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3])
            : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "r"(w.x), "r"(w.y));
    };
    // d = a * b + c: the first k-step, the bias as the accumulator's input (no moves)
    auto mma_bias = [](acc4& d, const frag4& a, const uint2 w, const float4 c) {
        asm("mma.sync.aligned.m16n8k16.row.col.f32.f16.f16.f32 {%0,%1,%2,%3}, {%4,%5,%6,%7}, {%8,%9}, {%10,%11,%12,%13};"
            : "=f"(d[0]), "=f"(d[1]), "=f"(d[2]), "=f"(d[3])
            : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "r"(w.x), "r"(w.y), "f"(c.x), "f"(c.y), "f"(c.z), "f"(c.w));
    };
    // two floats to f16x2 (lo in the low half), with and without ReLU: one instruction each
    auto relu2 = [](float lo, float hi) {
        unsigned r;
        asm("cvt.rn.relu.f16x2.f32 %0, %1, %2;" : "=r"(r) : "f"(hi), "f"(lo));
        return r;
    };
    auto half2 = [](float lo, float hi) {
        unsigned r;
        asm("cvt.rn.f16x2.f32 %0, %1, %2;" : "=r"(r) : "f"(hi), "f"(lo));
        return r;
    };
    // f16x2 arithmetic on packed pairs, and a pair back to two floats
    auto hmax2 = [](unsigned a, unsigned b) { unsigned r; asm("max.f16x2 %0, %1, %2;" : "=r"(r) : "r"(a), "r"(b)); return r; };
    auto hadd2 = [](unsigned a, unsigned b) { unsigned r; asm("add.rn.f16x2 %0, %1, %2;" : "=r"(r) : "r"(a), "r"(b)); return r; };
    auto unpack2 = [](unsigned v, float& lo, float& hi) {
        asm("{ .reg .f16 l, h; mov.b32 {l, h}, %2; cvt.f32.f16 %0, l; cvt.f32.f16 %1, h; }" : "=f"(lo), "=f"(hi) : "r"(v));
    };
    // an opaque copy of a pointer (the compiler cannot hoist loads through it out of a loop)
    auto launder = [](const uint2*& p, const uint4*& q) { asm volatile("mov.b64 %0, %0;" : "+l"(p)); asm volatile("mov.b64 %0, %0;" : "+l"(q)); };
    auto ld2 = [](const uint2* p) { return __ldg(p); };
    auto ld4 = [](const uint4* p) { return __ldg(p); };
    auto ldf4 = [](const float4* p) { return __ldg(p); };
    auto ballot = [](bool v) { return __ballot_sync(0xffffffffu, v); };
    auto shflf = [](float v, int o) { return __shfl_xor_sync(0xffffffffu, v, o); };
    auto shflu = [](unsigned v, int o) { return __shfl_xor_sync(0xffffffffu, v, o); };
    // lane-private shared memory, 16 bytes, volatile (the compiler must not forward the store)
    auto st_shared = [](uint4* q, const frag4& f) {
        asm volatile("st.shared.v4.u32 [%0], {%1,%2,%3,%4};" :: "r"((unsigned)__cvta_generic_to_shared(q)),
                     "r"(f[0]), "r"(f[1]), "r"(f[2]), "r"(f[3]) : "memory");
    };
    auto ld_shared = [](const uint4* q, frag4& f) {
        asm volatile("ld.shared.v4.u32 {%0,%1,%2,%3}, [%4];" : "=r"(f[0]), "=r"(f[1]), "=r"(f[2]), "=r"(f[3])
                     : "r"((unsigned)__cvta_generic_to_shared(q)) : "memory");
    };
    auto popc64 = [](unsigned long long v) { return __popcll(v); };
    auto softplus = [](float v) {   // as torch's (threshold 20), with the exponential of a non-positive argument
        const float w = fmaxf(v, 0.f) + __logf(1.f + __expf(-fabsf(v)));
        return v > 20.f ? v : w;
    };
    const unsigned warp_in_block = threadIdx.x >> 5, block_threads = blockDim.x;
    auto fail = []() { __trap(); };
#elif defined(DPM_MMA_EMULATE)
#define DPM_MMA_ON 1
#define DPM_SHARED static thread_local
    typedef float acc4[4];
    typedef unsigned frag4[4];
    auto mma = [](acc4& d, const frag4& a, const uint2 w) { dpm_emu::mma(d, a, w, d); };
    auto mma_bias = [](acc4& d, const frag4& a, const uint2 w, const float4 c) {
        const float cc[4] = {c.x, c.y, c.z, c.w};
        dpm_emu::mma(d, a, w, cc);
    };
    auto relu2 = [](float lo, float hi) { return dpm_emu::pack(lo, hi, true); };
    auto half2 = [](float lo, float hi) { return dpm_emu::pack(lo, hi, false); };
    auto hmax2 = [](unsigned a, unsigned b) { return dpm_emu::hmax2(a, b); };
    auto hadd2 = [](unsigned a, unsigned b) { return dpm_emu::hadd2(a, b); };
    auto unpack2 = [](unsigned v, float& lo, float& hi) { dpm_emu::unpack2(v, lo, hi); };
    auto launder = [](const uint2*&, const uint4*&) {};
    auto ld2 = [](const uint2* p) { return *p; };
    auto ld4 = [](const uint4* p) { return *p; };
    auto ldf4 = [](const float4* p) { return *p; };
    auto ballot = [](bool v) { return dpm_emu::ballot(v); };
    auto shflf = [](float v, int o) { return dpm_emu::shfl_xor(v, o); };
    auto shflu = [](unsigned v, int o) { return dpm_emu::shfl_xor(v, o); };
    auto st_shared = [](uint4* q, const frag4& f) { *q = uint4{f[0], f[1], f[2], f[3]}; };
    auto ld_shared = [](const uint4* q, frag4& f) { f[0] = q->x; f[1] = q->y; f[2] = q->z; f[3] = q->w; };
    auto popc64 = [](unsigned long long v) { return __builtin_popcountll(v); };
    auto softplus = [](float v) {
        const float w = fmaxf(v, 0.f) + logf(1.f + expf(-fabsf(v)));
        return v > 20.f ? v : w;
    };
    const unsigned warp_in_block = 0, block_threads = 32 * WPB;
    auto fail = []() { dpm_emu::fail("launched with another block size"); };
#endif
#ifdef DPM_MMA_ON
    const int lane = tid & 31, g = lane >> 2, t = lane & 3;
    const long long b = (long long)(tid >> 5);
    if (b >= (long long)B) return;   // the whole warp: 32 threads a point
    const uint2* W = reinterpret_cast<const uint2*>(wts.data);
    const float* bias = bs.data;
    const float* X = feat.data + b * K * 9;
    const signed char* MK = reinterpret_cast<const signed char*>(mask.data) + b * K;

    // B fragments of the packed weights, lane-offset: plain loads (immediate offsets, free to be
    // scheduled) from a base that each chunk launders through an opaque move, so the compiler
    // reloads them (from L1) chunk by chunk instead of hoisting all 23 KB of them into registers
    const uint2* Wl = W + lane;
    const uint4* W4l = reinterpret_cast<const uint4*>(W) + lane;
    auto ldw = [&](int i) { return ld2(Wl + i); };   // one fragment: uint2 offset i (+ lane)
    // the fragments of n-tiles 2p, 2p+1 of a layer at uint2 offset off (even): pair i (+ lane)
    auto ldw2 = [&](int off, int i) { return ld4(W4l + off / 2 + i * 32); };
    // n-tile j's bias in accumulator order (cols 2t, 2t+1, 2t, 2t+1; packed so by the host): one
    // 16-byte load straight into the C operand's 4 registers
    auto bias4 = [&](int off, int j) { return ldf4(reinterpret_cast<const float4*>(bias + off) + 4 * j + t); };

// out = relu(in W + bias) for CHR rows: in [MT][KI/16][4] A fragments, out [MT][NO/16][4]. The
// output columns go 16 at a time (two n-tiles), so only 8 MT accumulators are live; BIAS(j) is
// n-tile j's bias fragment (float4).
#define DPM_DENSE(in, out, KI, NO, WOFF, BIAS)                                                     \
    _Pragma("unroll") for (int jp = 0; jp < (NO) / 16; ++jp) {                                     \
        float acc[MT][2][4];                                                                       \
        _Pragma("unroll") for (int kk = 0; kk < (KI) / 16; ++kk) {                                 \
            const uint4 wq = ldw2(WOFF, kk * ((NO) / 16) + jp);                                    \
            _Pragma("unroll") for (int h = 0; h < 2; ++h) {                                        \
                const uint2 w = h ? make_uint2(wq.z, wq.w) : make_uint2(wq.x, wq.y);               \
                const float4 bb = BIAS(2 * jp + h);                                                \
                _Pragma("unroll") for (int m = 0; m < MT; ++m) {                                   \
                    if (kk == 0) mma_bias(acc[m][h], in[m][kk], w, bb);                            \
                    else mma(acc[m][h], in[m][kk], w);                                             \
                }                                                                                  \
            }                                                                                      \
        }                                                                                          \
        _Pragma("unroll") for (int m = 0; m < MT; ++m) {                                           \
            out[m][jp][0] = relu2(acc[m][0][0], acc[m][0][1]);                                     \
            out[m][jp][1] = relu2(acc[m][0][2], acc[m][0][3]);                                     \
            out[m][jp][2] = relu2(acc[m][1][0], acc[m][1][1]);                                     \
            out[m][jp][3] = relu2(acc[m][1][2], acc[m][1][3]);                                     \
        }                                                                                          \
    }
#define DPM_B1(j) bias4(B1, j)
#define DPM_B2(j) bias4(B2, j)
#define DPM_B3(j) bias4(B3, j)
#define DPM_BP2(j) bias4(BP2, j)
#define DPM_PB(j) pb[j]
    // the valid rows of chunk c as bits (row r of the chunk: bit r), one mask byte per lane and
    // 32 rows; rows past K are invalid
    auto valid_bits = [&](int c) {
        unsigned long long bits = 0ull;
        _Pragma("unroll") for (int i = 0; i < CHR / 32; ++i) {
            const int row = c * CHR + 32 * i + lane;
            const bool v = row < K && MK[row] != 0;
            bits |= (unsigned long long)ballot(v) << (32 * i);
        }
        return bits;
    };
    // the 9 input channels of chunk c as A fragments (16 columns, 9..15 zero; invalid rows zero,
    // never read: a NaN in a padded row cannot leak)
    auto load_x = [&](int c, unsigned long long vbits, unsigned (&x)[MT][1][4]) {
        _Pragma("unroll") for (int m = 0; m < MT; ++m) {
            _Pragma("unroll") for (int h = 0; h < 2; ++h) {
                const int r = 16 * m + g + 8 * h;
                const bool v = (vbits >> r) & 1ull;
                const float* p = X + (long long)(c * CHR + r) * 9;
                const float lo = v ? p[2 * t] : 0.f, hi = v ? p[2 * t + 1] : 0.f;
                const float c8 = (v && t == 0) ? p[8] : 0.f;
                x[m][0][h] = half2(lo, hi);
                x[m][0][2 + h] = half2(c8, 0.f);
            }
        }
    };

    // the running pooled features, per n-tile j of the C columns (this lane's columns 8j + 2t,
    // 8j + 2t + 1): the max as an f16x2 pair (of the float16 features the predictor reads; f >= 0
    // after the ReLU, so 0 is the max's neutral element), the sum as two floats
    unsigned mxh[C / 8];
    float sm[C / 8][2];
    _Pragma("unroll") for (int j = 0; j < C / 8; ++j) { mxh[j] = 0u; sm[j][0] = sm[j][1] = 0.f; }
    int count = 0;

    // the extractor on chunk c: f [MT][C/16][4] (A fragments; invalid rows zeroed), pooled into
    // mxh, sm: the lane's 2 MT rows of each column pair reduced as f16x2 (their sum is of 4 or 8
    // float16 values), then added to the float sums
    auto extract = [&](int c, unsigned long long vbits, unsigned (&f)[MT][C / 16][4], bool pool) {
        unsigned x[MT][1][4], h1[MT][H1 / 16][4], h2[MT][H2 / 16][4];
        load_x(c, vbits, x);
        DPM_DENSE(x, h1, 16, H1, O1, DPM_B1)
        DPM_DENSE(h1, h2, H1, H2, O2, DPM_B2)
        DPM_DENSE(h2, f, H2, C, O3, DPM_B3)
        if (!pool) return;
        _Pragma("unroll") for (int m = 0; m < MT; ++m) {
            const unsigned k0 = ((vbits >> (16 * m + g)) & 1ull) ? 0xffffffffu : 0u;
            const unsigned k1 = ((vbits >> (16 * m + g + 8)) & 1ull) ? 0xffffffffu : 0u;
            _Pragma("unroll") for (int p = 0; p < C / 16; ++p) {
                f[m][p][0] &= k0; f[m][p][1] &= k1; f[m][p][2] &= k0; f[m][p][3] &= k1;
            }
        }
        _Pragma("unroll") for (int j = 0; j < C / 8; ++j) {   // n-tile j: regs 2 (j % 2) + {0, 1} of k-step j / 2
            const int p = j / 2, r = 2 * (j % 2);
            unsigned hm = hmax2(f[0][p][r], f[0][p][r + 1]), hs = hadd2(f[0][p][r], f[0][p][r + 1]);
            _Pragma("unroll") for (int m = 1; m < MT; ++m) {
                hm = hmax2(hm, hmax2(f[m][p][r], f[m][p][r + 1]));
                hs = hadd2(hs, hadd2(f[m][p][r], f[m][p][r + 1]));
            }
            mxh[j] = hmax2(mxh[j], hm);
            float lo, hi;
            unpack2(hs, lo, hi);
            sm[j][0] += lo; sm[j][1] += hi;
        }
    };

    // Pass 1: the extractor chunk by chunk, pooled. With KEEP its features are parked in shared
    // memory (lane-private: each lane stores and reloads its own fragments, 16 bytes at a time,
    // lanes consecutive), so pass 2 need not recompute them; without, pass 2 recomputes them.
    // The chunk loops are not unrolled: one chunk's code, and one chunk's registers, at a time.
    const int nch = (K + CHR - 1) / CHR;
    constexpr int FQ = MT * (C / 16);   // uint4 a lane a chunk
    DPM_SHARED uint4 fsm[KEEP ? WPB * NCH * FQ * 32 : 1];   // WPB warps a block
    if (KEEP && block_threads != 32 * WPB) fail();          // launched as compiled (fused_mma.py)
    uint4* fmine = fsm + (KEEP ? warp_in_block * NCH * FQ * 32 + lane : 0);
    auto park = [&](int c, const unsigned (&f)[MT][C / 16][4]) {
        _Pragma("unroll") for (int m = 0; m < MT; ++m) _Pragma("unroll") for (int p = 0; p < C / 16; ++p) {
            st_shared(fmine + (c * FQ + m * (C / 16) + p) * 32, f[m][p]);
        }
    };
    auto unpark = [&](int c, unsigned (&f)[MT][C / 16][4]) {
        _Pragma("unroll") for (int m = 0; m < MT; ++m) _Pragma("unroll") for (int p = 0; p < C / 16; ++p) {
            ld_shared(fmine + (c * FQ + m * (C / 16) + p) * 32, f[m][p]);
        }
    };
    _Pragma("unroll 1") for (int c = 0; c < nch; ++c) {
        launder(Wl, W4l);
        const unsigned long long vbits = valid_bits(c);
        count += popc64(vbits);
        unsigned f[MT][C / 16][4];
        extract(c, vbits, f, true);
        if (KEEP) park(c, f);
    }
    // the pooled context: reduce over the 8 row groups g (lanes xor 4, 8, 16); then every lane
    // holds columns 8j + 2t, 8j + 2t + 1 of the point's max and sum
    _Pragma("unroll") for (int j = 0; j < C / 8; ++j) {
        _Pragma("unroll") for (int o = 4; o < 32; o <<= 1) {
            mxh[j] = hmax2(mxh[j], shflu(mxh[j], o));
            sm[j][0] += shflf(sm[j][0], o);
            sm[j][1] += shflf(sm[j][1], o);
        }
    }
    const float inv = 1.f / (float)(count > 0 ? count : 1);

    if (!PREDICT) {   // the direct baseline: write [max | mean] ([B, 2C]); its head runs in torch
        if (g == 0) {
            float* o = ctx_out.data + b * (2 * C);
            _Pragma("unroll") for (int j = 0; j < C / 8; ++j) {
                float lo, hi;
                unpack2(mxh[j], lo, hi);
                *reinterpret_cast<float2*>(o + 8 * j + 2 * t) = make_float2(lo, hi);
                *reinterpret_cast<float2*>(o + C + 8 * j + 2 * t) = make_float2(sm[j][0] * inv, sm[j][1] * inv);
            }
        }
    } else {
        // the per-point part of the predictor's first layer, pb = [max, mean] Wpc + s Ws + bp1,
        // as one product whose 16 rows are all this point (the context in every row of A): its
        // D rows are identical, and row g's columns are the bias fragment of every m-tile below
        const float s0 = s.data[2 * b], s1 = s.data[2 * b + 1];
        float4 pb[P1 / 8];
        {
            unsigned ctx[1][2 * C / 16][4];
            _Pragma("unroll") for (int p = 0; p < C / 16; ++p) {
                ctx[0][p][0] = ctx[0][p][1] = mxh[2 * p];
                ctx[0][p][2] = ctx[0][p][3] = mxh[2 * p + 1];
                ctx[0][C / 16 + p][0] = ctx[0][C / 16 + p][1] = half2(sm[2 * p][0] * inv, sm[2 * p][1] * inv);
                ctx[0][C / 16 + p][2] = ctx[0][C / 16 + p][3] = half2(sm[2 * p + 1][0] * inv, sm[2 * p + 1][1] * inv);
            }
            _Pragma("unroll") for (int jp = 0; jp < P1 / 16; ++jp) {
                float acc[2][4];
                _Pragma("unroll") for (int kk = 0; kk < 2 * C / 16; ++kk) {
                    const uint4 wq = ldw2(OPC, kk * (P1 / 16) + jp);
                    _Pragma("unroll") for (int h = 0; h < 2; ++h) {
                        const uint2 w = h ? make_uint2(wq.z, wq.w) : make_uint2(wq.x, wq.y);
                        if (kk == 0) {
                            const int j = 2 * jp + h;
                            const float4 b1 = bias4(BP1, j), w0 = bias4(WS, j), w1 = bias4(WS + 2 * P1, j);
                            mma_bias(acc[h], ctx[0][0], w, make_float4(b1.x + s0 * w0.x + s1 * w1.x, b1.y + s0 * w0.y + s1 * w1.y,
                                                                       b1.z + s0 * w0.z + s1 * w1.z, b1.w + s0 * w0.w + s1 * w1.w));
                        } else {
                            mma(acc[h], ctx[0][kk], w);
                        }
                    }
                }
                _Pragma("unroll") for (int h = 0; h < 2; ++h)   // rows g and g + 8 alike
                    pb[2 * jp + h] = make_float4(acc[h][0], acc[h][1], acc[h][2], acc[h][3]);
            }
        }
        const float bp3 = bias[BP3];
        float e0 = 0.f, e1 = 0.f, e2 = 0.f;   // sum_i w_i Phi_i over this lane's rows
        // the kernel predictor on one chunk's features
        auto predict = [&](int c, unsigned long long vbits, const unsigned (&f)[MT][C / 16][4]) {
            unsigned h1[MT][P1 / 16][4], h2[MT][P2 / 16][4];
            DPM_DENSE(f, h1, C, P1, OPF, DPM_PB)
            DPM_DENSE(h1, h2, P1, P2, OP2, DPM_BP2)
            // the last layer (P2 -> 1) as an n-tile whose 8 columns all hold p3: every lane gets
            // o of rows 16m + g (acc[0]) and 16m + g + 8 (acc[2])
            float o[MT][2];
            _Pragma("unroll") for (int m = 0; m < MT; ++m) {
                float acc[4] = {bp3, bp3, bp3, bp3};
                _Pragma("unroll") for (int kk = 0; kk < P2 / 16; ++kk) mma(acc, h2[m][kk], ldw(OP3 + kk * 32));
                o[m][0] = acc[0];
                o[m][1] = acc[2];
            }
            // lane (g, t) finishes chunk rows 16m + g + 8h with 2m + h = t (mod 2 MT / ...):
            // the 2 MT rows a lane holds, spread over its 4 t-lanes
            _Pragma("unroll") for (int q = 0; q < (2 * MT) / 4; ++q) {
                const int sel = 4 * q + t;           // which of the lane's 2 MT rows: m = sel / 2, h = sel % 2
                float v = o[0][0];
                _Pragma("unroll") for (int i = 1; i < 2 * MT; ++i) v = (sel == i) ? o[i / 2][i % 2] : v;
                const int r = 16 * (sel >> 1) + g + 8 * (sel & 1);
                const int row = c * CHR + r;
                const bool ok = (vbits >> r) & 1ull;
                const float w = ok ? softplus(v) : 0.f;
                if (STORE_W && row < K) w_out.data[b * K + row] = w;
                if (SUM && ok) {
                    const float* ph = flux.data + (b * K + row) * 3;
                    e0 += w * ph[0]; e1 += w * ph[1]; e2 += w * ph[2];
                }
            }
        };
        _Pragma("unroll 1") for (int c = 0; c < nch; ++c) {   // pass 2: the kernel weights, chunk by chunk
            launder(Wl, W4l);
            const unsigned long long vbits = valid_bits(c);
            unsigned f[MT][C / 16][4];
            if (KEEP) {
                unpark(c, f);
            } else {
                extract(c, vbits, f, false);
            }
            predict(c, vbits, f);
        }
        if (SUM) {
            _Pragma("unroll") for (int o = 1; o < 32; o <<= 1) {
                e0 += shflf(e0, o);
                e1 += shflf(e1, o);
                e2 += shflf(e2, o);
            }
            if (lane == 0) {
                e_out.data[3 * b] = e0; e_out.data[3 * b + 1] = e1; e_out.data[3 * b + 2] = e2;
            }
        }
    }
#undef DPM_DENSE
#undef DPM_B1
#undef DPM_B2
#undef DPM_B3
#undef DPM_BP2
#undef DPM_PB
#undef DPM_SHARED
#undef DPM_MMA_ON
#endif
