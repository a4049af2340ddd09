"""Fused inference of DPM-sized networks on tensor cores: one warp per shading point.

The Triton kernel (``dpm_core.nn.fused``) takes DPM at K = 50 to 4.2 ms for 512x512 points on an
H200, twice the 2 ms target. Read offline (``tools/gpu/fused_aot.py``) it issues 5,504 warp
instructions a point, of which 416 are tensor-core products: the rest is Triton's row-to-point
reductions (selections and shuffles over a [BQ x CH, C] tile), index arithmetic and per-layer
epilogues, at 200 registers (2 programs an SM). This kernel is written for the fragment layouts
instead (``fused_mma.cu``):

* one warp owns one point; its photon rows go 32 at a time through ``mma.sync`` m16n8k16
  products (float16 operands, float32 accumulation, as the Triton kernel's "fp16");
* a layer's accumulators, packed to float16 pairs with the ReLU in the same instruction
  (``cvt.rn.relu.f16x2.f32``), are the next layer's operand fragments as they stand: nothing
  moves between layers, and the bias (packed in accumulator order, ``pack_bias``) is the first
  product's C operand;
* the masked max and sum pool the extractor's packed float16 features (``max.f16x2``; a lane's
  rows summed in float16, then in float32), then 3 shuffle steps over the 8 row groups; the
  context's part of the predictor's first layer is one product whose rows are all this point,
  whose output rows are the bias fragment of every photon row's product (so neither the concat
  nor a broadcast is built);
* the weights are packed once on the host into the B-fragment order (``pack_b``), a lane's
  fragments of two n-tiles side by side: one coalesced 16-byte load, from L1 (the whole network
  is 23 KB).

Neighbourhoods of up to 2 chunks (K <= 64) run in one pass, their features parked lane-privately
in shared memory for the predictor; larger K pools in a first pass and recomputes the extractor
in a second, as the Triton kernel does. Widths up to 64 channels, padded to multiples of 16 (DPM,
DPM-any-K, the direct baseline; DPM-L's 256-wide layers need a block-wide tile: it stays on the
Triton kernel). Figures offline (``tools/gpu/mma_aot.py``): docs/benchmarks.md, "Tensor-core
kernel".

The kernel is a Warp native function (``wp.func_native``) compiled by Warp's NVRTC for the card
(sm_80 or newer: Ampere and later) and launched on torch's current stream. The host side (the
packing, the constants, the checks) runs anywhere, and so does the kernel's code under the PTX
emulator of the tests (``tests/nn/mma_emulator.hpp``), where it matches the eager model; the PTX
only on CUDA. **Status: unchecked on a GPU** (written 2026-12-17, with no device machine lent):
until ``tools/gpu/mma.sh`` passes on a card, nothing uses it by default
(``evaluate.fused_kernel=mma`` opts in).
"""

from __future__ import annotations

import functools
import hashlib
import math
from pathlib import Path

import torch
import warp as wp

from dpm_core.nn.fused import KernelNetwork, _pad, _padv
from dpm_core.nn.models import DPM, Direct

SOURCE = Path(__file__).with_name("fused_mma.cu")
MAX_WIDTH = 64
WARPS_PER_BLOCK = 4   # points a block of 128 threads
ROWS = 32             # photon rows a chunk (2 m-tiles; 64 spilled registers offline)


def _pad16(n: int) -> int:
    return 16 * math.ceil(int(n) / 16)


def fragment_index(kd: int, nd: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(k, n) [kd/16, nd/8, 32, 2, 2] of the B-fragment elements of a [kd, nd] matrix: fragment
    (kk, j), lane l = 4 g + t, register r (0, 1), half h (low, high) holds element
    (16 kk + 2 t + 8 r + h, 8 j + g) (PTX ISA, mma.m16n8k16 "Matrix Fragments for .f16")."""
    kk = torch.arange(kd // 16).view(-1, 1, 1, 1, 1)
    j = torch.arange(nd // 8).view(1, -1, 1, 1, 1)
    lane = torch.arange(32).view(1, 1, -1, 1, 1)
    r = torch.arange(2).view(1, 1, 1, -1, 1)
    h = torch.arange(2).view(1, 1, 1, 1, -1)
    shape = (kd // 16, nd // 8, 32, 2, 2)
    return (torch.broadcast_to(16 * kk + 2 * (lane % 4) + 8 * r + h, shape),
            torch.broadcast_to(8 * j + lane // 4, shape))


def pack_b(w: torch.Tensor) -> torch.Tensor:
    """A [kd, nd] weight (input rows, output columns; kd a multiple of 16, nd of 16 or nd = 8) as
    the B fragments of ``mma.m16n8k16``, int32, each uint32 two float16 (low half first). With nd
    a multiple of 16 the fragments of n-tiles 2p and 2p + 1 sit side by side, one uint4 a lane:
    pair (kk, p) at ``(kk * nd/16 + p) * 32 + lane`` in uint4 units; with nd = 8 fragment kk at
    ``kk * 32 + lane`` in uint2 units."""
    kd, nd = w.shape
    if kd % 16 or not (nd % 16 == 0 or nd == 8):
        raise ValueError(f"pack_b: expected a [16k, 16n] or [16k, 8] matrix, got {tuple(w.shape)}")
    k, n = fragment_index(kd, nd)
    bits = w.detach().float().cpu().to(torch.float16)[k, n].view(torch.int16).to(torch.int32) & 0xFFFF
    regs = bits[..., 0] | (bits[..., 1] << 16)                      # [kk, j, lane, reg]
    if nd > 8:   # [kk, p, h, lane, reg] -> [kk, p, lane, h, reg]
        regs = regs.reshape(kd // 16, nd // 16, 2, 32, 2).transpose(2, 3)
    return regs.reshape(-1).contiguous()


def pack_bias(v: torch.Tensor, n: int) -> torch.Tensor:
    """A bias of ``n`` (a multiple of 8) columns, zero-padded, in accumulator order: float32
    [n/8 * 4 * 4], n-tile j and lane t = lane % 4 at ``(4 j + t) * 4``: columns
    (8j + 2t, 8j + 2t + 1, 8j + 2t, 8j + 2t + 1), the C fragment's rows g and g + 8 alike."""
    j = torch.arange(n // 8).view(-1, 1, 1)
    t = torch.arange(4).view(1, -1, 1)
    col = 8 * j + 2 * t + torch.tensor([0, 1, 0, 1]).view(1, 1, -1)
    return _padv(v.detach(), n).cpu()[col].reshape(-1).contiguous()


def supported(device) -> bool:
    """True where the kernel can run: a CUDA device of compute capability 8.0 or newer."""
    dev = torch.device(device)
    return dev.type == "cuda" and torch.cuda.is_available() and torch.cuda.get_device_capability(dev) >= (8, 0)


class MmaNetwork(KernelNetwork):
    """A trained ``DPM`` or ``Direct`` packed for the tensor-core kernel; called like the model
    (the interface of ``dpm_core.nn.fused.KernelNetwork``). ``keep`` = the most chunks (of 32 rows)
    whose features are kept for the predictor (one pass; shared memory); beyond, recomputed."""

    def __init__(self, model: torch.nn.Module, keep: int = 2):
        if not isinstance(model, (DPM, Direct)):
            raise TypeError(f"MmaNetwork: expected a DPM or Direct model, got {type(model).__name__}")
        super().__init__(model)
        self.rows, self.keep = ROWS, max(1, int(keep))
        ext = [m for m in model.context.extractor if isinstance(m, torch.nn.Linear)]
        widths = [lin.out_features for lin in ext]
        pred = [] if self.direct else [m for m in model.predictor if isinstance(m, torch.nn.Linear)]
        widths += [lin.out_features for lin in pred[:2]]
        if max(widths) > MAX_WIDTH:
            raise ValueError(f"MmaNetwork: layers of at most {MAX_WIDTH} channels (DPM-sized), got {widths}: "
                             f"use dpm_core.nn.fused.FusedNetwork")
        self.H1, self.H2, self.C = (_pad16(w) for w in widths[:3])
        self.P1, self.P2 = (_pad16(w) for w in widths[3:]) if pred else (16, 16)
        c = ext[-1].out_features
        frags, floats = [], []
        self.offsets = {}

        def add_w(name, w, rows, cols):
            self.offsets[name] = sum(f.numel() for f in frags) // 2
            frags.append(pack_b(_pad(w.detach(), rows, cols, torch.float32)))

        def add_b(name, v, n):   # sections of 16n/8 floats: read as float4 (16-byte aligned)
            self.offsets[name] = sum(f.numel() for f in floats)
            floats.append(pack_bias(v, n))

        ins = [16, self.H1, self.H2]
        for i, (lin, o) in enumerate(zip(ext, (self.H1, self.H2, self.C))):
            add_w(f"O{i + 1}", lin.weight.T, ins[i], o)
            add_b(f"B{i + 1}", lin.bias, o)
        if pred:
            p1, p2, p3 = [m for m in model.predictor if isinstance(m, torch.nn.Linear)]
            W = p1.weight.detach().T   # [c + 2c + n_scalars, p1]: rows f | max | mean | s
            ctx = torch.zeros(2 * self.C, p1.out_features)
            ctx[:c], ctx[self.C:self.C + c] = W[c:2 * c], W[2 * c:3 * c]
            add_w("OPF", W[:c], self.C, self.P1)
            add_w("OPC", ctx, 2 * self.C, self.P1)
            add_w("OP2", p2.weight.T, self.P1, self.P2)
            add_w("OP3", p3.weight.T.expand(-1, 8), self.P2, 8)   # p3 in all 8 columns
            add_b("BP1", p1.bias, self.P1)
            add_b("BP2", p2.bias, self.P2)
            ws = torch.zeros(2, self.P1)
            ws[: self.cfg.n_scalars, : p1.out_features] = W[3 * c:].float()
            add_b("WS", ws.reshape(-1), 2 * self.P1)   # the second scalar's at WS + 2 P1
            self.offsets["BP3"] = sum(f.numel() for f in floats)
            floats.append(_padv(p3.bias.detach(), 4).cpu())
        else:
            for name in ("OPF", "OPC", "OP2", "OP3", "BP1", "BP2", "BP3", "WS"):
                self.offsets[name] = 0
        dev = ext[0].weight.device
        self.wts = torch.cat(frags).to(dev)
        self.bs = torch.cat(floats).to(dev)

    def constants(self, K: int, predict: bool, store_w: bool, with_sum: bool) -> dict:
        """The kernel's compile-time constants for K photons a point."""
        nch = math.ceil(max(int(K), 1) / self.rows)
        keep = predict and nch <= self.keep   # the direct baseline has no second pass
        return dict(H1=self.H1, H2=self.H2, C=self.C, P1=self.P1, P2=self.P2, MT=self.rows // 16, WPB=WARPS_PER_BLOCK,
                    CHR=self.rows, NCH=nch if keep else 1, KEEP=int(keep), PREDICT=int(predict),
                    STORE_W=int(store_w), SUM=int(with_sum), **self.offsets)

    def _launch(self, features, mask, flux, s, predict: bool, store_w: bool):
        B, K = mask.shape
        self.check_features(features, B, K)
        dev = features.device
        w = torch.zeros(B, K, dtype=torch.float32, device=dev) if store_w else None
        e = torch.zeros(B, 3, dtype=torch.float32, device=dev) if flux is not None else None
        ctx = None if predict else torch.zeros(B, 2 * self.C, dtype=torch.float32, device=dev)
        if B == 0 or K == 0:
            return w, e, ctx
        if dev.type != "cuda":
            raise RuntimeError(f"MmaNetwork: the kernel runs on CUDA devices only, got {dev}")
        kernel = build_kernel(tuple(sorted(self.constants(K, predict, store_w, flux is not None).items())))
        dummy = torch.zeros(4, dtype=torch.float32, device=dev)
        f32 = lambda t: wp.from_torch((dummy if t is None else t.float().contiguous()).reshape(-1))  # noqa: E731
        args = [f32(features), wp.from_torch(mask.to(torch.int8).contiguous().reshape(-1)), f32(flux), f32(s),
                wp.from_torch(self.wts), wp.from_torch(self.bs), f32(w), f32(e), f32(ctx), B, K]
        wp.launch(kernel, dim=B * 32, inputs=args, device=wp.device_from_torch(dev),
                  stream=wp.stream_from_torch(dev), block_dim=32 * WARPS_PER_BLOCK)
        return w, e, ctx


def constants_header(constants: tuple) -> str:
    """The C++ lines that define the kernel's constants ((name, value) pairs) before its body."""
    return "".join(f"    constexpr int {k} = {int(v)};\n" for k, v in constants)


@functools.lru_cache(maxsize=None)
def build_kernel(constants: tuple):
    """The Warp kernel for one set of constants (Warp caches its compiled module on disk)."""
    snippet = constants_header(constants) + SOURCE.read_text()
    tag = "_".join(f"{k}{int(v)}" for k, v in constants)

    @wp.func_native(snippet)
    def dpm_point(feat: wp.array(dtype=wp.float32), mask: wp.array(dtype=wp.int8), flux: wp.array(dtype=wp.float32),
                  s: wp.array(dtype=wp.float32), wts: wp.array(dtype=wp.int32), bs: wp.array(dtype=wp.float32),
                  w_out: wp.array(dtype=wp.float32), e_out: wp.array(dtype=wp.float32),
                  ctx_out: wp.array(dtype=wp.float32), B: int, K: int, tid: int): ...

    def dpm_mma(feat: wp.array(dtype=wp.float32), mask: wp.array(dtype=wp.int8), flux: wp.array(dtype=wp.float32),
                s: wp.array(dtype=wp.float32), wts: wp.array(dtype=wp.int32), bs: wp.array(dtype=wp.float32),
                w_out: wp.array(dtype=wp.float32), e_out: wp.array(dtype=wp.float32),
                ctx_out: wp.array(dtype=wp.float32), B: int, K: int):
        dpm_point(feat, mask, flux, s, wts, bs, w_out, e_out, ctx_out, B, K, wp.tid())

    dpm_mma.__name__ = dpm_mma.__qualname__ = "dpm_mma_" + hashlib.sha1(tag.encode()).hexdigest()[:12]
    kernel = wp.kernel(dpm_mma, enable_backward=False, module="unique")
    kernel.module.options["block_dim"] = 32 * WARPS_PER_BLOCK   # also what an offline compile builds
    return kernel
