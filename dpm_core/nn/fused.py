"""Fused inference of the DPM networks: one Triton kernel per network evaluation.

The eager model (``dpm_core.nn.models``) runs six linear layers as six matrix products over all
``B x K`` photon rows, so every hidden activation (``B x K x 64`` floats, 3.4 GB for a 512x512
image at K = 50) goes through device memory several times: DPM K = 50 took 27 ms eager on an H100
where the arithmetic needs ~0.3 ms. Here one program takes ``BQ`` shading points x ``CH`` photon
rows at a time and keeps every activation in registers and shared memory: it reads the 9 input
channels (and the flux, for Eqn. 2) once and writes one weight per photon.

Per tile (``M = BQ * CH`` rows; every width padded with zero weights to a power of two >= 16)::

    x  [M, 16]  features (9 channels, zero-padded; invalid rows read as 0, as the model's where())
    f  = relu(relu(relu(x W1 + b1) W2 + b2) W3 + b3)                  [M, C]   the extractor
    mx, mean over each point's valid rows (f >= 0: 0 is the max's neutral fill)  [QP, C] each
    h  = relu(f Wf + [mx Wm + mean Wa + s Ws + b])                    the predictor's first layer
                                                                      without the concat; [..] once
                                                                      per point, as QP-row products
    w  = softplus(relu(h P2 + c2) p3 + c3),   0 on invalid rows       [M]
    sum_i w_i Phi_i per point                                         [QP, 3]  (Eqn. 2's sum)

Point-level tensors have QP >= max(16, BQ) rows (64 with 4 warps; the rows past BQ are zero and never stored), so
the context's part of the predictor's first layer is one tensor-core product per point instead
of two per photon row and chunk: 2 of its 3 products, ~27 % of DPM's multiply-adds at K = 50,
and (offline sm_90 compile, ``tools/gpu/fused_aot.py``) DPM K = 50 went from 255 registers with
spills to 144 without, K = 500 from 255 with spills to 198.

Every tensor is 1-D or 2-D: a point's rows are picked out of the tile by ``row // CH == j``
(``_by_point``, ``_to_rows``; BQ selections, unrolled) instead of reshaping [M, C] into
[BQ, CH, C]. The first version reshaped; it ran right on the GPU with full neighbourhoods and
faulted or differed with padded ones (below), in code whose addresses do not depend on the data,
and Triton's 3-D layouts of tensor-core results are its least-tested path (reshape/reduce layout
bugs: triton-lang/triton#4116, #5616). The rewrite did not fix it (below).

``num_stages=1``: Triton's software pipelining of the chunk loops multi-buffers every load in
them in shared memory, the weights too, though they are the same in every chunk. Compiled for
sm_90 (Triton 3.6.0), DPM-L at K = 500 needed 1.44 MB with the default 3 stages and 204 KB with
one (the card has 227 KB), DPM at K = 500 109 KB and 22 KB; single-chunk tiles are unaffected
(DPM-L K <= 64: 132 KB). Its cost in time is unmeasured.

When K > CH the point's rows are taken in chunks: a first pass pools the context, a second
recomputes the extractor chunk by chunk (cheaper than writing the features out and reading them
back). The direct baseline uses the first pass only (its head works on the pooled context, per
point, in torch).

Precision: the matrix products run on tensor cores with ``precision`` operands ("fp16", default;
"bf16"; "tf32"; "ieee" = exact float32, slow) and float32 accumulation; biases, pooling,
softplus and the flux sum are float32. The tolerance against the float32 eager model is measured
in ``tests/nn/test_fused.py`` and ``benchmarks/train.py`` (docs/benchmarks.md).

Runs on CUDA devices with Triton installed, and on the CPU under Triton's interpreter
(``TRITON_INTERPRET=1``, how the tests run it; slow, for correctness only). ``supported(device)``
says whether it can run; callers fall back to the eager model otherwise.

**Status: checked on the GPU, off by default.** In the interpreter it matches the eager model in
every case of ``tests/nn/test_fused.py``. On an H100 and an H200 (Triton 3.6.0, 2026-12-17) the
4-warp tiles (DPM, the direct baseline) faulted (illegal address) or gave NaN with float16
products when Triton lowered them to Hopper warp-group products (``wgmma``), and matched with
those off (Ampere ``mma``; ``compile_env``): DPM K = 50 2e-4 of the peak, K = 500 9e-4, the
direct baseline 4e-4; DPM-L's 8-warp tiles match with ``wgmma`` (5e-4). DPM at K = 50 then takes
5.4 ms for 512x512 points on the H200 against 13.8 ms eager (docs/benchmarks.md, "Fused inference
kernel"). The evaluation uses it when asked (``evaluate.fused=true``; ``tools/gpu/eval.sh`` turns
it on where ``tools/gpu/fused_ok.sh`` passes on the card). ``single_pass=False`` recomputes the
extractor in a second pass even when one chunk holds all K rows.
"""

from __future__ import annotations

import contextlib
import math
import os

import torch

from dpm_core.nn.models import N_FEATURES, DPM, Direct, scalar_inputs

PRECISIONS = ("fp16", "bf16", "tf32", "ieee")

try:  # Triton ships with CUDA builds of torch; CPU installs may lack it
    import triton
    import triton.language as tl
except ImportError:  # pragma: no cover - exercised where Triton is absent
    triton = None


def supported(device) -> bool:
    """True where the fused kernel can run on ``device``: CUDA with Triton, or the CPU under
    Triton's interpreter (``TRITON_INTERPRET=1`` set before Triton was imported)."""
    if triton is None:
        return False
    dev = torch.device(device)
    if dev.type == "cuda":
        return torch.cuda.is_available()
    return dev.type == "cpu" and os.environ.get("TRITON_INTERPRET") == "1"


def _pow2(n: int) -> int:
    return max(16, 1 << (int(n) - 1).bit_length())


def compile_env(num_warps: int) -> dict:
    """The environment a tile of ``num_warps`` warps compiles under: Triton's Hopper warp-group
    products (MMA v3, ``wgmma``) off for 4-warp tiles (DPM, the direct baseline), which then take
    Ampere ``mma``. With ``wgmma`` those kernels faulted or gave NaN on an H100 and an H200
    (Triton 3.6.0) and matched with it off; DPM-L's 8-warp tiles matched with it, and without it
    need more shared memory than the card has (232 KB against 227; docs/benchmarks.md, "Fused
    inference kernel"). Triton reads the variable while it compiles and keys its disk cache on it."""
    return {"DISABLE_MMA_V3": "1"} if num_warps == 4 else {}


def compiling(num_warps: int):
    """The block a tile of ``num_warps`` warps launches (or compiles, ``tools/gpu/fused_aot.py``)
    in: ``compile_env`` set, the caller's environment back after it."""
    return _environ(compile_env(num_warps))


@contextlib.contextmanager
def _environ(env: dict):
    """``os.environ`` updated by ``env`` inside the block, restored after it."""
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


if triton is not None:

    @triton.jit
    def _dense(x, w_ptr, b_ptr, IN: tl.constexpr, OUT: tl.constexpr, DT: tl.constexpr,
               PREC: tl.constexpr, RELU: tl.constexpr):
        """relu?(x @ W + b): x [M, IN] float32, W [IN, OUT] of DT row-major, b [OUT] float32."""
        ri = tl.arange(0, IN)
        ro = tl.arange(0, OUT)
        w = tl.load(w_ptr + ri[:, None] * OUT + ro[None, :])
        if PREC == "ieee" or PREC == "tf32":
            y = tl.dot(x, w, input_precision=PREC)
        else:
            y = tl.dot(x.to(DT), w)
        y = y + tl.load(b_ptr + ro)[None, :]
        if RELU:
            y = tl.maximum(y, 0.0)
        return y

    @triton.jit
    def _rows(mask_ptr, pid, c, B, K, BQ: tl.constexpr, CH: tl.constexpr):
        """The tile's photon rows of chunk ``c``, flat (row r = point r // CH, photon c*CH + r % CH):
        (row index [M] int64, clamped to a real row; valid [M] float 1/0; inside [M] bool: a real
        (point, photon) slot). Built in one dimension and every address clamped into the arrays,
        so no load can reach outside them whatever its mask."""
        r = tl.arange(0, BQ * CH)
        q = pid * BQ + r // CH
        i = c * CH + r % CH
        inside = (q < B) & (i < K)
        row = tl.where(inside, q.to(tl.int64) * K + i, 0)
        m = tl.load(mask_ptr + row, mask=inside, other=0) != 0
        return row, (inside & m).to(tl.float32), inside

    @triton.jit
    def _extract(feat_ptr, row, valid, w1, b1, w2, b2, w3, b3,
                 H1: tl.constexpr, H2: tl.constexpr, C: tl.constexpr, DT: tl.constexpr, PREC: tl.constexpr):
        """The per-photon feature f [M, C] (0 on invalid rows)."""
        d = tl.arange(0, 16)
        ok = valid > 0.5
        x = tl.load(feat_ptr + row[:, None] * 9 + tl.minimum(d, 8)[None, :], mask=ok[:, None] & (d[None, :] < 9),
                    other=0.0)
        h = _dense(x, w1, b1, 16, H1, DT, PREC, True)
        h = _dense(h, w2, b2, H1, H2, DT, PREC, True)
        f = _dense(h, w3, b3, H2, C, DT, PREC, True)
        return f * valid[:, None]

    @triton.jit
    def _by_point(x, pt, BQ: tl.constexpr, QP: tl.constexpr, N: tl.constexpr, MAX: tl.constexpr):
        """[M, N] per photon row -> [QP, N] per point of the tile (rows >= BQ zero): the max (x >= 0,
        so 0 is the neutral fill) or the sum of the rows with ``pt == j``. Selections and 2-D
        reductions only: no reshape into [BQ, CH, N] (module doc)."""
        jj = tl.arange(0, QP)
        out = tl.zeros((QP, N), tl.float32)
        for j in tl.static_range(BQ):
            xj = tl.where((pt == j)[:, None], x, 0.0)
            if MAX:
                red = tl.max(xj, axis=0)
            else:
                red = tl.sum(xj, axis=0)
            out = tl.where((jj == j)[:, None], red[None, :], out)
        return out

    @triton.jit
    def _to_rows(v, pt, BQ: tl.constexpr, QP: tl.constexpr, M: tl.constexpr, N: tl.constexpr):
        """[QP, N] per point -> [M, N] per photon row (row r gets point ``pt[r]``'s values)."""
        jj = tl.arange(0, QP)
        out = tl.zeros((M, N), tl.float32)
        for j in tl.static_range(BQ):
            vj = tl.sum(tl.where((jj == j)[:, None], v, 0.0), axis=0)
            out = tl.where((pt == j)[:, None], vj[None, :], out)
        return out

    @triton.jit
    def _predict(f, pb, pt, row, valid, inside, flux_ptr, w_out, wpf, wp2, bp2, wp3, bp3, zero_b,
                 BQ: tl.constexpr, QP: tl.constexpr, CH: tl.constexpr, C: tl.constexpr, P1: tl.constexpr,
                 P2: tl.constexpr, DT: tl.constexpr, PREC: tl.constexpr, STORE_W: tl.constexpr,
                 SUM: tl.constexpr):
        """Kernel weights of one chunk (stored if STORE_W) and its sum_i w_i Phi_i [QP, 4] (if SUM).
        ``pb`` [QP, P1]: the per-point part of the predictor's first layer (context, scalars, bias)."""
        M: tl.constexpr = BQ * CH
        h = _dense(f, wpf, zero_b, C, P1, DT, PREC, False)
        h = tl.maximum(h + _to_rows(pb, pt, BQ, QP, M, P1), 0.0)
        h = _dense(h, wp2, bp2, P1, P2, DT, PREC, True)
        o = tl.sum(h * tl.load(wp3 + tl.arange(0, P2))[None, :], axis=1) + tl.load(bp3)
        # softplus as torch's (threshold 20), written with exp of a non-positive argument
        w = tl.maximum(o, 0.0) + tl.log(1.0 + tl.exp(-tl.abs(o)))
        w = tl.where(o > 20.0, o, w) * valid
        if STORE_W:
            tl.store(w_out + row, w, mask=inside)
        c4 = tl.arange(0, 4)
        if SUM:
            ok = valid > 0.5
            phi = tl.load(flux_ptr + row[:, None] * 3 + tl.minimum(c4, 2)[None, :],
                          mask=ok[:, None] & (c4[None, :] < 3), other=0.0)
            return _by_point(w[:, None] * phi, pt, BQ, QP, 4, False)
        return tl.zeros((QP, 4), tl.float32)

    @triton.jit
    def _pool(f, valid, pt, mx, sm, count, BQ: tl.constexpr, QP: tl.constexpr, C: tl.constexpr):
        """The running (max, sum, count) per point [QP, C], [QP, C], [QP, 1] with one chunk added."""
        mx = tl.maximum(mx, _by_point(f, pt, BQ, QP, C, True))
        sm += _by_point(f, pt, BQ, QP, C, False)
        count += _by_point(valid[:, None], pt, BQ, QP, 1, False)
        return mx, sm, count

    @triton.jit
    def _dpm_kernel(feat_ptr, mask_ptr, flux_ptr, s_ptr,
                    w1, b1, w2, b2, w3, b3, wpf, wpm, wpa, wps, bp1, wp2, bp2, wp3, bp3, zero_b,
                    w_out, e_out, ctx_out, B, K,
                    NCH: tl.constexpr, BQ: tl.constexpr, QP: tl.constexpr, CH: tl.constexpr, H1: tl.constexpr,
                    H2: tl.constexpr, C: tl.constexpr, P1: tl.constexpr, P2: tl.constexpr, DT: tl.constexpr,
                    PREC: tl.constexpr, SINGLE: tl.constexpr, PREDICT: tl.constexpr,
                    STORE_W: tl.constexpr, SUM: tl.constexpr):
        pid = tl.program_id(0)
        jj = tl.arange(0, QP)                     # the tile's points, padded to QP >= 16 rows
        qin = (jj < BQ) & (pid * BQ + jj < B)
        q = tl.where(qin, pid * BQ + jj, 0).to(tl.int64)   # clamped into the arrays
        pt = tl.arange(0, BQ * CH) // CH          # each photon row's point within the tile
        cc = tl.arange(0, C)
        mx = tl.zeros((QP, C), tl.float32)
        sm = tl.zeros((QP, C), tl.float32)
        count = tl.zeros((QP, 1), tl.float32)
        if SINGLE:
            row, valid, inside = _rows(mask_ptr, pid, 0, B, K, BQ, CH)
            f = _extract(feat_ptr, row, valid, w1, b1, w2, b2, w3, b3, H1, H2, C, DT, PREC)
            mx, sm, count = _pool(f, valid, pt, mx, sm, count, BQ, QP, C)
        else:
            for c in range(0, NCH):
                row, valid, inside = _rows(mask_ptr, pid, c, B, K, BQ, CH)
                f = _extract(feat_ptr, row, valid, w1, b1, w2, b2, w3, b3, H1, H2, C, DT, PREC)
                mx, sm, count = _pool(f, valid, pt, mx, sm, count, BQ, QP, C)
        mean = sm / tl.maximum(count, 1.0)
        if PREDICT:
            # the per-point part of the predictor's first layer, once per point (not per photon
            # row, nor per chunk): context [mx, mean] as one QP-row product each, the scalars, the bias
            pp = tl.arange(0, P1)
            pb = (_dense(mx, wpm, zero_b, C, P1, DT, PREC, False) + _dense(mean, wpa, zero_b, C, P1, DT, PREC, False)
                  + tl.load(s_ptr + q * 2, mask=qin, other=0.0)[:, None] * tl.load(wps + pp)[None, :]
                  + tl.load(s_ptr + q * 2 + 1, mask=qin, other=0.0)[:, None] * tl.load(wps + P1 + pp)[None, :]
                  + tl.load(bp1 + pp)[None, :])
            if SINGLE:
                acc = _predict(f, pb, pt, row, valid, inside, flux_ptr, w_out, wpf, wp2, bp2, wp3, bp3, zero_b,
                               BQ, QP, CH, C, P1, P2, DT, PREC, STORE_W, SUM)
            else:
                acc = tl.zeros((QP, 4), tl.float32)
                for c in range(0, NCH):
                    row, valid, inside = _rows(mask_ptr, pid, c, B, K, BQ, CH)
                    f = _extract(feat_ptr, row, valid, w1, b1, w2, b2, w3, b3, H1, H2, C, DT, PREC)
                    acc += _predict(f, pb, pt, row, valid, inside, flux_ptr, w_out, wpf, wp2, bp2, wp3, bp3,
                                    zero_b, BQ, QP, CH, C, P1, P2, DT, PREC, STORE_W, SUM)
            c4 = tl.arange(0, 4)
            if SUM:
                tl.store(e_out + q[:, None] * 3 + c4[None, :], acc, mask=qin[:, None] & (c4[None, :] < 3))
        else:
            tl.store(ctx_out + q[:, None] * (2 * C) + cc[None, :], mx, mask=qin[:, None])
            tl.store(ctx_out + q[:, None] * (2 * C) + C + cc[None, :], mean, mask=qin[:, None])


def _pad(w: torch.Tensor, rows: int, cols: int, dtype) -> torch.Tensor:
    out = torch.zeros(rows, cols, dtype=torch.float32, device=w.device)
    out[: w.shape[0], : w.shape[1]] = w.float()
    return out.to(dtype).contiguous()


def _padv(b: torch.Tensor, n: int) -> torch.Tensor:
    out = torch.zeros(n, dtype=torch.float32, device=b.device)
    out[: b.shape[0]] = b.float()
    return out


def default_tile(k: int, width: int) -> tuple[int, int, int]:
    """(points per program BQ, photon rows per chunk CH, warps) for K photons and a widest layer
    of ``width`` (padded): ~128 rows a tile for DPM-sized layers, 64 for DPM-L's. Chosen on an
    H100 (docs/benchmarks.md, ``benchmarks/train.py --tiles``)."""
    rows = 128 if width <= 64 else 64
    ch = min(_pow2(k), rows)
    return max(1, rows // ch), ch, 4 if width <= 64 else 8


class KernelNetwork:
    """What the fused kernels share: a trained ``DPM`` or ``Direct`` called like the model.

    ``net(features, mask, n_photons, k)`` -> w [B, K] for a DPM (as ``DPM.forward``),
    ``(features, mask, n_photons, log_scale, k)`` -> tone-mapped radiance [B, 3] for the direct
    baseline (as ``Direct.forward``); ``kernel_sum`` also returns Eqn. 2's sum, ``context`` the
    pooled context. A subclass packs the weights (copied at construction: a model trained further
    needs a new one), sets ``C`` (the padded feature width) and implements ``_launch``.
    """

    C: int

    def __init__(self, model: torch.nn.Module):
        self.model, self.cfg = model, model.cfg
        self.direct = isinstance(model, Direct)

    def _launch(self, features, mask, flux, s, predict: bool, store_w: bool):
        """One kernel launch: (w [B, K] | None, sum [B, 3] | None, context [B, 2C] | None)."""
        raise NotImplementedError

    @staticmethod
    def check_features(features, B: int, K: int) -> None:
        if tuple(features.shape) != (B, K, N_FEATURES):
            raise ValueError(f"features: expected shape {(B, K, N_FEATURES)}, got {tuple(features.shape)}")

    def _scalars(self, n_photons, B: int, k: int, device) -> torch.Tensor:
        """[B, 2] the network's scalar inputs (the second 0 unless any_k)."""
        n = torch.as_tensor(n_photons, device=device).reshape(-1).expand(B)
        s = scalar_inputs(n, k, self.cfg.any_k, torch.empty(0, device=device))
        return torch.nn.functional.pad(s, (0, 2 - s.shape[1]))

    @torch.no_grad()
    def kernel_sum(self, features, mask, flux, n_photons, k: int | None = None, store_w: bool = True):
        """(w [B, K] or None, sum_i w_i Phi_i [B, 3]) of a DPM, float32. The irradiance is the sum
        times 1/(N pi r^2) (``dpm_core.nn.models.pm_scale``)."""
        if self.direct:
            raise TypeError("kernel_sum: the direct baseline predicts no kernel weights")
        B, K = mask.shape
        s = self._scalars(n_photons, B, K if k is None else k, features.device)
        w, e, _ = self._launch(features, mask, flux, s, True, store_w)
        return w, e

    @torch.no_grad()
    def context(self, features, mask) -> torch.Tensor:
        """The pooled context [B, 2c] (masked max, then masked mean, of the per-photon features)."""
        ctx = self._launch(features, mask, None, None, False, False)[2]
        c = self.cfg.extractor[-1]
        return torch.cat([ctx[:, :c], ctx[:, self.C:self.C + c]], -1) if c != self.C else ctx

    @torch.no_grad()
    def __call__(self, features, mask, n_photons, *rest):
        B, K = mask.shape
        if self.direct:
            if not rest:
                raise TypeError("the direct baseline is called as (features, mask, n_photons, log_scale[, k])")
            log_scale, k = (tuple(rest) + (None,))[:2]
            ctx = self.context(features, mask)
            n = torch.as_tensor(n_photons, device=ctx.device).reshape(-1).expand(B)
            return self.model.from_context(ctx, n, log_scale, K if k is None else k)
        k = rest[0] if rest else None
        s = self._scalars(n_photons, B, K if k is None else k, features.device)
        return self._launch(features, mask, None, s, True, True)[0]


class FusedNetwork(KernelNetwork):
    """A trained ``DPM`` or ``Direct`` packed for the fused Triton kernel; called like the model
    (``KernelNetwork``). ``tile`` = (points per program, rows per chunk, warps) overrides ``default_tile``;
    ``point_rows`` the rows of the point-level tensors (QP, a power of two >= the points per
    program): by default 64 for 4-warp tiles, the configuration checked and timed on the GPU
    (16 matched there too, its time unmeasured; docs/benchmarks.md), and max(16, points per
    program) for 8-warp ones (DPM-L).
    """

    def __init__(self, model: torch.nn.Module, precision: str = "fp16", tile: tuple | None = None,
                 single_pass: bool = True, point_rows: int | None = None):
        if triton is None:
            raise RuntimeError("dpm_core.nn.fused needs Triton (it ships with CUDA builds of torch)")
        if precision not in PRECISIONS:
            raise ValueError(f"precision: expected one of {list(PRECISIONS)}, got {precision!r}")
        if not isinstance(model, (DPM, Direct)):
            raise TypeError(f"FusedNetwork: expected a DPM or Direct model, got {type(model).__name__}")
        super().__init__(model)
        self.precision, self.tile = precision, tile
        self.single_pass = bool(single_pass)
        self.point_rows = point_rows
        self.mask_dtype = torch.int8   # of the mask the kernel reads (any dtype: it tests != 0)
        dt = {"fp16": torch.float16, "bf16": torch.bfloat16}.get(precision, torch.float32)
        ext = [m for m in model.context.extractor if isinstance(m, torch.nn.Linear)]
        self.H1, self.H2, self.C = dims = [_pow2(lin.out_features) for lin in ext]
        self.ext = []
        for lin, i, o in zip(ext, [16, self.H1, self.H2], dims):
            self.ext += [_pad(lin.weight.detach().T, i, o, dt), _padv(lin.bias.detach(), o)]
        c, dev = ext[-1].out_features, ext[0].weight.device
        if self.direct:   # the kernel pools only; the head runs in torch on the context
            self.P1 = self.P2 = 16
            self.pred = [torch.zeros(16 * 16, dtype=torch.float32, device=dev)] * 9
        else:
            p1, p2, p3 = [m for m in model.predictor if isinstance(m, torch.nn.Linear)]
            self.P1, self.P2 = _pow2(p1.out_features), _pow2(p2.out_features)
            W = p1.weight.detach().T   # [c + 2c + n_scalars, p1]: rows f | max | mean | s
            ws = torch.zeros(2, self.P1, device=dev)
            ws[: self.cfg.n_scalars, : p1.out_features] = W[3 * c:].float()
            self.pred = [_pad(W[:c], self.C, self.P1, dt), _pad(W[c:2 * c], self.C, self.P1, dt),
                         _pad(W[2 * c:3 * c], self.C, self.P1, dt), ws.contiguous(),
                         _padv(p1.bias.detach(), self.P1), _pad(p2.weight.detach().T, self.P1, self.P2, dt),
                         _padv(p2.bias.detach(), self.P2), _padv(p3.weight.detach()[0], self.P2),
                         p3.bias.detach().float().reshape(1).contiguous()]
        self.zero_b = torch.zeros(max(self.P1, self.P2, *dims), dtype=torch.float32, device=dev)

    def _launch(self, features, mask, flux, s, predict: bool, store_w: bool):
        B, K = mask.shape
        self.check_features(features, B, K)
        dev = features.device
        dummy = torch.zeros(1, dtype=torch.float32, device=dev)
        w = torch.zeros(B, K, dtype=torch.float32, device=dev) if store_w else None
        e = torch.zeros(B, 3, dtype=torch.float32, device=dev) if flux is not None else None
        ctx = None if predict else torch.zeros(B, 2 * self.C, dtype=torch.float32, device=dev)
        if B == 0 or K == 0:
            return w, e, ctx
        const, options = self.launch_config(K, predict, store_w, flux is not None)
        opt = lambda t: dummy if t is None else t  # noqa: E731
        with compiling(options["num_warps"]):   # read only where this launch compiles
            _dpm_kernel[(triton.cdiv(B, const["BQ"]),)](
                features.float().contiguous(), mask.to(self.mask_dtype).contiguous(),
                opt(flux if flux is None else flux.float().contiguous()), opt(s if s is None else s.float().contiguous()),
                *self.ext, *self.pred, self.zero_b, opt(w), opt(e), opt(ctx), B, K, **const, **options)
        return w, e, ctx

    def launch_config(self, K: int, predict: bool = True, store_w: bool = True, with_sum: bool = False):
        """(the kernel's constexpr arguments, its launch options) for K photons a point: what a
        launch passes, and what ``tools/gpu/fused_aot.py`` compiles offline."""
        bq, ch, warps = tuple(self.tile) if self.tile else default_tile(K, max(self.H1, self.H2, self.P1))
        nch = math.ceil(K / ch)
        qp = (max(_pow2(bq), 64) if warps == 4 else _pow2(bq)) if self.point_rows is None else int(self.point_rows)
        if qp < bq or qp & (qp - 1):
            raise ValueError(f"point_rows: expected a power of two >= {bq} (the points per program), got {qp}")
        dt = {"fp16": tl.float16, "bf16": tl.bfloat16}.get(self.precision, tl.float32)
        const = dict(NCH=nch, BQ=bq, QP=qp, CH=ch, H1=self.H1, H2=self.H2, C=self.C, P1=self.P1,
                     P2=self.P2, DT=dt, PREC=self.precision, SINGLE=self.single_pass and nch == 1,
                     PREDICT=predict, STORE_W=store_w, SUM=with_sum)
        return const, {"num_warps": warps, "num_stages": 1}
