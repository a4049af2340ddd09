"""Training and inference speed of DPM and DPM-L beside the classical PM estimate.

Training: steps/s and points/s (one Adam step on the mu-law loss, batch ``--batch``) for DPM and
DPM-L at each K, for each way of running the step (``--train-modes``; ``dpm_core.nn.train``):
legacy (the step before the queued one, restated: 9 host syncs a step), eager-sync (one sync a
step), eager (queued, one sync at the end), compiled, graphed, compiled+graphed; each with its
setup time and the largest relative difference of its first losses from eager's.
Inference: time to predict ``--points`` shading points (network weights + the Eqn. 2 sum, no
grad) at each K, eager and ``torch.compile``d, beside the uniform-kernel PM
estimate on the same K photons (the same tensors, w = 1). Synthetic inputs of the ShardBatch
shapes (speed does not depend on the values). Reports the compiled-vs-eager max relative
difference of the radiance (the tolerance a compiled inference must meet: float32 rounding).

    python benchmarks/train.py --device cpu --batch 256 --points 4096 --k 50 500
    python benchmarks/train.py --device cuda --batch 2000 --points 262144 --k 50 500 --amp
    python benchmarks/train.py --device cuda --fused-only --precisions fp16 bf16 tf32 --tiles 4,64,4 1,64,8

Fused rows (``dpm_core.nn.fused``, Triton; ``--fused`` / ``--fused-only``) run where Triton can:
CUDA, or the CPU interpreter (``TRITON_INTERPRET=1``, correctness only). ``--mma`` adds the
tensor-core kernel's rows (``dpm_core.nn.fused_mma``; CUDA sm_80+ only), features kept (keep 2)
and recomputed (keep 1).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # run from a checkout without install

from dpm_core.eval.learned import chunk_entries, point_slices  # noqa: E402
from dpm_core.nn.loss import mulaw, tonemapped_loss  # noqa: E402
from dpm_core.nn.models import build_model, estimate_irradiance, preset  # noqa: E402
from dpm_core.nn.train import Trainer, TrainConfig, predict  # noqa: E402


class Batch:
    """ShardBatch-shaped random tensors (the fields dpm_core.nn.train reads)."""

    def __init__(self, B, K, device, seed=0):
        g = torch.Generator().manual_seed(seed)
        self.k = K
        self.features = (torch.rand(B, K, 9, generator=g) * 2 - 1).to(device)
        self.flux = (torch.rand(B, K, 3, generator=g) * 1e-3).to(device)
        self.mask = torch.ones(B, K, dtype=torch.bool, device=device)
        self.radius = (torch.rand(B, generator=g) * 0.01 + 1e-3).to(device)
        self.n_emitted = torch.full((B,), 1e6, dtype=torch.float64, device=device)
        self.n_photons = torch.full((B,), 1e5, dtype=torch.float64, device=device)
        self.albedo = torch.rand(B, 3, generator=g).to(device)
        self.gt = torch.rand(B, 3, generator=g).to(device)
        self.weight = torch.ones(B, device=device)

    def to(self, device):
        return self

    def rows(self, sl):
        """The points ``sl`` of this batch."""
        out = Batch.__new__(Batch)
        out.__dict__ = {k: (v[sl] if torch.is_tensor(v) else v) for k, v in self.__dict__.items()}
        return out


def sync(device):
    if str(device).startswith("cuda"):
        torch.cuda.synchronize()


def timed(fn, device, repeat):
    fn()
    sync(device)  # warm-up (and compilation)
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        sync(device)
        best = min(best, time.perf_counter() - t0)
    return best


class LegacyStep:
    """The step as it was before the queued one (commit 5ec0773), restated for a same-run
    baseline: one host sync per checked field and one for the loss, torch's default Adam."""

    def __init__(self, model, cfg, device):
        self.model, self.cfg = model, cfg
        self.opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
        self.ctx = (lambda: torch.autocast("cuda", dtype=torch.bfloat16)) if cfg.amp and str(device).startswith("cuda") \
            else contextlib.nullcontext

    def train_step(self, b):
        for name in ("features", "flux", "radius", "n_emitted", "n_photons", "albedo", "gt", "weight"):
            x = getattr(b, name)
            if name in ("features", "flux"):
                x = torch.where(b.mask.unsqueeze(-1), x, torch.zeros((), dtype=x.dtype, device=x.device))
            if not bool(torch.isfinite(x).all()):
                return None
        with self.ctx():
            _, t = predict(self.model, b, self.cfg.mu)
        loss = tonemapped_loss(t, mulaw(b.gt, self.cfg.mu), b.weight, self.cfg.loss)
        value = float(loss.detach())
        if not math.isfinite(value):
            raise RuntimeError(f"loss {value}")
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        return value


TRAIN_MODES = {  # name: (TrainConfig fields, how steps are issued)
    "legacy": ({}, "legacy"),                     # the step before: 9 host syncs, default Adam
    "eager-sync": ({"cuda_graphs": False}, "train_step"),  # one host sync per step (Trainer.train_step)
    "eager": ({"cuda_graphs": False}, "submit"),  # queued steps, one sync at the end (Trainer.submit/flush)
    "compiled": ({"compile": True, "cuda_graphs": False}, "submit"),  # + torch.compile of forward and loss
    "graphed": ({"cuda_graphs": True}, "submit"),  # + the whole step as one CUDA graph (CUDA only)
    "compiled+graphed": ({"compile": True, "cuda_graphs": True}, "submit"),
}


def bench_train(arch, K, args):
    """Steps/s of each training-step variant on the same synthetic batches, and the largest
    relative difference of its first ``--check-steps`` losses from the ``eager`` variant's (the
    same initial weights and batches: every variant computes the same step, so this is rounding)."""
    modes = [m for m in args.train_modes if args.device.startswith("cuda") or "graphed" not in m]
    modes = [m for m in modes if args.compile or "compiled" not in m]
    batches = [Batch(args.batch, K, args.device, seed=s) for s in range(4)]
    ref, rows = None, []
    for mode in ["eager"] + [m for m in modes if m != "eager"]:
        kw, how = TRAIN_MODES[mode]
        row = {"what": "train", "arch": arch, "k": K, "batch": args.batch, "mode": mode}
        try:
            torch._dynamo.reset()  # a fresh compile per variant (no recompile limit across models)
            torch.manual_seed(0)
            model = build_model(preset(arch)).to(args.device)
            cfg = TrainConfig(amp=args.amp, **kw)
            tr = LegacyStep(model, cfg, args.device) if how == "legacy" else Trainer(model, cfg, args.device)
            t0 = time.perf_counter()
            losses = [tr.train_step(batches[i % len(batches)]) for i in range(args.check_steps)]  # + warm-up
            sync(args.device)
            row["setup_s"] = time.perf_counter() - t0  # compilation and graph capture included
            if how == "submit":
                run = lambda: ([tr.submit(batches[i % len(batches)]) for i in range(args.train_steps)], tr.flush())  # noqa: E731
            else:
                run = lambda: [tr.train_step(batches[i % len(batches)]) for i in range(args.train_steps)]  # noqa: E731
            dt = timed(run, args.device, args.repeat) / args.train_steps
            row.update(steps_per_s=1 / dt, points_per_s=args.batch / dt)
            if "graphed" in mode:
                row["graphs"] = tr.graphs  # 0: the capture failed (a warning says why) and it ran eager
            if mode == "eager":
                ref = losses
            elif ref is not None:
                diff = max(abs(a - b) / abs(b) for a, b in zip(losses, ref))
                row["max_rel_diff_vs_eager"] = f"{diff:.2g}"  # a string: main rounds floats to 4 decimals
        except Exception as e:  # a variant this torch/device cannot run: say so, time the others
            row["error"] = f"{type(e).__name__}: {str(e).splitlines()[0][:200]}"
        if mode in modes:
            rows.append(row)
    return rows


def bench_infer(arch, K, args):
    torch.manual_seed(0)
    model = build_model(preset(arch)).to(args.device).eval()
    b = Batch(args.points, K, args.device, seed=1)
    ctx = torch.autocast("cuda", dtype=torch.bfloat16) if args.amp and args.device.startswith("cuda") else None

    def run(m):
        with torch.no_grad():
            if ctx is None:
                return predict(m, b)[0]
            with ctx:
                return predict(m, b)[0]

    rows = []
    eager = run(model)
    rows.append({"what": "infer", "arch": arch, "k": K, "mode": "eager", "points": args.points,
                 "ms": 1e3 * timed(lambda: run(model), args.device, args.repeat)})
    slices = point_slices(args.points, K, chunk_entries(model.cfg, args.device))
    if len(slices) > 1:  # the evaluation's way (dpm_core.eval.learned): chunks of points
        step = slices[0].stop
        parts = [b.rows(c) for c in slices]

        def chunked():
            with torch.no_grad(), (ctx or contextlib.nullcontext()):
                return torch.cat([predict(model, p)[0] for p in parts])
        rel = float(((chunked() - eager).abs() / eager.abs().clamp_min(1e-30)).max())
        rows.append({"what": "infer", "arch": arch, "k": K, "mode": f"eager, chunks of {step} points",
                     "points": args.points, "ms": 1e3 * timed(chunked, args.device, args.repeat),
                     "max_rel_diff_vs_eager": rel})
    if args.compile:
        cm = torch.compile(model)
        cm.cfg = model.cfg
        out = run(cm)
        rel = float(((out - eager).abs() / eager.abs().clamp_min(1e-30)).max())
        rows.append({"what": "infer", "arch": arch, "k": K, "mode": "compiled", "points": args.points,
                     "ms": 1e3 * timed(lambda: run(cm), args.device, args.repeat), "max_rel_diff_vs_eager": rel})
    return rows


def bench_fused(arch, K, args):
    """The fused Triton kernel (dpm_core.nn.fused) per precision and tile: "fused" = kernel weights
    then Eqn. 2 in torch (what the evaluation runs), "fused-sum" = the sum in the kernel too.
    Errors of the radiance against the float32 eager model: the largest difference over the
    image's peak, and the 99th percentile of the per-point relative difference (points below
    1e-3 of the peak counted against 1e-3 of the peak)."""
    from dpm_core.nn import fused
    from dpm_core.nn.models import pm_scale

    if not fused.supported(args.device):
        return [{"what": "infer", "arch": arch, "k": K, "mode": "fused", "skipped": "no Triton on this device"}]
    from dpm_core.nn.checkpoint import load_model

    committed = ROOT / "data" / "models" / f"{arch}_k{K}" / "model.safetensors"
    if committed.exists():   # trained weights: the precision error of a real network
        model, source = load_model(committed, device=args.device)[0].eval(), committed.parent.name
    else:                    # an untrained DPM is ~the uniform kernel: O(1) random weights instead
        torch.manual_seed(0)
        model, source = build_model(preset(arch)).to(args.device).eval(), "random"
        with torch.no_grad():
            for p in model.parameters():
                p.add_(torch.randn_like(p) * 0.2 * math.sqrt(64 / max(64, p.shape[-1])))
    b = Batch(args.points, K, args.device, seed=1)
    with torch.no_grad():   # in chunks of 4M photon rows (DPM-L at K = 500 needs ~125 GB at once)
        step = max(1, (1 << 22) // K)
        ref = torch.cat([predict(model, b.rows(slice(i, i + step)))[0] for i in range(0, args.points, step)])
    rows = []
    tiles = [None] + [tuple(int(v) for v in t.split(",")) for t in args.tiles]   # points,rows,warps[,QP]
    nets = []   # (kernel, precision, its row fields, network)
    for precision in args.precisions:
        for tile in tiles:
            tile3, qp = (tile[:3], tile[3] if len(tile) > 3 else None) if tile else (None, None)
            net = fused.FusedNetwork(model, precision, tile3, point_rows=qp)
            nets.append(("triton", precision, {
                "tile": list(tile3 or fused.default_tile(K, max(net.H1, net.H2, net.P1))),
                "point_rows": net.launch_config(K)[0]["QP"]}, net))   # QP as launched
    if args.mma:
        from dpm_core.nn import fused_mma

        if not fused_mma.supported(args.device):
            rows.append({"what": "infer", "arch": arch, "k": K, "mode": "mma", "skipped": "needs CUDA sm_80+"})
        elif max(*model.cfg.extractor, *model.cfg.predictor) > fused_mma.MAX_WIDTH:
            rows.append({"what": "infer", "arch": arch, "k": K, "mode": "mma", "skipped": "layers wider than 64"})
        else:
            for keep in (2, 1):   # features kept in shared memory (one pass where K <= 64) / recomputed
                nets.append(("mma", "fp16", {"keep": keep}, fused_mma.MmaNetwork(model, keep=keep)))
    for kernel, precision, fields, net in nets:

        def summed():
            _, s = net.kernel_sum(b.features, b.mask, b.flux, b.n_photons, K, store_w=False)
            E = (s.double() * pm_scale(b.radius, b.n_emitted)[:, None]).float()
            return b.albedo / math.pi * E

        prefix = "fused" if kernel == "triton" else "mma"
        for mode, fn in ((prefix, lambda: predict(net, b)[0]), (prefix + "-sum", summed)):
            out = fn()
            err = (out - ref).abs()
            peak = float(ref.abs().max())
            rel = (err / ref.abs().clamp_min(1e-3 * peak)).flatten()
            rows.append({"what": "infer", "arch": arch, "k": K, "mode": mode, "precision": precision,
                         "weights": source, **fields,
                         "points": args.points, "ms": 1e3 * timed(fn, args.device, args.repeat),
                         "max_diff_over_peak": float(err.max()) / peak,
                         "p99_rel_diff": float(rel.quantile(0.99)) if rel.numel() <= 1 << 24 else None})
    return rows


def bench_pm(K, args):
    b = Batch(args.points, K, args.device, seed=1)
    ones = torch.ones(args.points, K, device=args.device)

    def pm():
        with torch.no_grad():
            return b.albedo / math.pi * estimate_irradiance(ones, b.flux, b.mask, b.radius, b.n_emitted)

    return {"what": "infer", "arch": "pm_uniform", "k": K, "mode": "eager", "points": args.points,
            "ms": 1e3 * timed(pm, args.device, args.repeat)}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--batch", type=int, default=2000)
    p.add_argument("--points", type=int, default=512 * 512)
    p.add_argument("--k", type=int, nargs="+", default=[50, 500])
    p.add_argument("--arch", nargs="+", default=["dpm", "dpm_l"])
    p.add_argument("--train-steps", type=int, default=20, help="timed steps per repeat (training)")
    p.add_argument("--check-steps", type=int, default=8,
                   help="untimed first steps (warm-up, compilation, capture) whose losses are compared")
    p.add_argument("--train-modes", nargs="+", default=list(TRAIN_MODES), choices=list(TRAIN_MODES),
                   help="training-step variants (graphed ones on CUDA only, compiled ones unless --no-compile)")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--amp", action="store_true", help="bfloat16 autocast (CUDA)")
    p.add_argument("--no-compile", dest="compile", action="store_false")
    p.add_argument("--precisions", nargs="+", default=["fp16"], help="fused kernel: fp16 bf16 tf32 ieee")
    p.add_argument("--tiles", nargs="*", default=[], help="fused kernel tiles besides the default, "
                   "as points,rows,warps[,point rows QP] (e.g. 4,64,4 1,64,8 2,64,4,16)")
    p.add_argument("--fused", action="store_true", help="also the fused kernel's rows (experimental: "
                   "it faults on the GPU with padded neighbourhoods, docs/benchmarks.md)")
    p.add_argument("--mma", action="store_true", help="with --fused/--fused-only: also the tensor-core "
                   "kernel (dpm_core.nn.fused_mma; CUDA sm_80+, DPM-sized layers)")
    p.add_argument("--fused-only", action="store_true", help="only the PM and fused-kernel rows")
    p.add_argument("--infer-only", action="store_true", help="no training rows (PM, eager/compiled inference "
                   "and, with --fused, the fused kernel)")
    args = p.parse_args(argv)
    print(f"# device {args.device}, torch {torch.__version__}, threads {torch.get_num_threads()}", flush=True)
    def emit(rows):   # as each group finishes: a crash later (a CUDA fault kills the process) keeps them
        for r in rows:
            print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()}), flush=True)

    for K in args.k:
        emit([bench_pm(K, args)])
        for arch in args.arch:
            if not args.fused_only:
                if not args.infer_only:
                    emit(bench_train(arch, K, args))
                emit(bench_infer(arch, K, args))
            if args.fused or args.fused_only:
                emit(bench_fused(arch, K, args))


if __name__ == "__main__":
    main()
