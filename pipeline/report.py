"""Stage ``report``: ``eval/report.md`` (and ``eval/report.html``, the same content) from the
``evaluate`` stage's ``eval/metrics.parquet``.

Per scene: the ground truth's own convergence (final PPM radius in pixel footprints, change over
the last doubling of paths), a paragraph generated from the numbers, log-log speed-accuracy plots
(error against total time and against photons, Pareto front marked: ``eval/<scene>/curves.png``),
the equal-photon and equal-time tables (measured), the equal-time table interpolated at the
reference's total times, the equal-quality table (photons and seconds each method needs to reach
the reference's errors, interpolated in log-log on its measured curve), and an image grid (ground
truth, every method at the largest budget, zoomed insets of the brightest caustic window, error
maps: ``eval/<scene>/grid.png``). Then the hardware and package versions. Usage::

    python -m pipeline.report report.metric=flip
"""

from __future__ import annotations

import datetime
import html
import math
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from omegaconf import DictConfig, OmegaConf
from PIL import Image

from dpm_core.eval import figures, summary
from dpm_core.eval.metrics import brightest_window
from dpm_core.density import pixel_footprint
from dpm_core.io import read_exr
from dpm_core.scene import load_scene
from .artifacts import atomic_path, read_json, write_text_atomic
from .errors import UserError
from .stage import Stage, entry_point, log

NAME = "report"
COLS = ("method", "paths", "photons", "t_trace", "t_search", "t_estimate", "t_total", "relmse", "psnr", "ssim", "flip")


def _save(fig, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")


def _gt_section(out: Path, sid: str) -> list:
    d = out / "scenes" / sid
    try:
        scene = load_scene(d / "scene.yaml")
        gb, _ = read_exr(d / "gbuffer.exr", ["position.XYZ", "mask.Y"])
        gt, meta = read_exr(d / "gt.exr", ["radius.Y", "RGB"])
        log_rows = np.loadtxt(d / "gt_convergence.csv", delimiter=",", skiprows=1, ndmin=2)
    except (OSError, ValueError) as e:
        return [("p", f"Ground-truth convergence unavailable: {e}")]
    m = gb["mask.Y"] > 0.5
    lit = m & (np.abs(gt["RGB"]).sum(2) > 0)   # unlit points keep the initial radius: not a convergence figure
    c = summary.gt_convergence(gt["radius.Y"][lit], pixel_footprint(scene.camera, gb["position.XYZ"][lit]),
                               log_rows[:, 1] if log_rows.size else [], log_rows[:, 4] if log_rows.size else [])
    rec = ((read_json(d / "_manifest.json") or {}).get("gt") or {}).get("convergence") or {}
    measured = rec.get("change_last_doubling")
    r0 = rec.get("initial_radius_px")
    return [("table", ["emitted paths", "passes", "initial radius (px)", "final radius (px, median of lit points)",
                       "final radius (px, p90)", "rel. L1 change over the last doubling of paths (image at half the "
                       "paths vs final)", "same, bound from the log (sum of logged changes)",
                       "rel. L1 change, last logged step"],
             [[meta.get("n_emitted", "?"), meta.get("passes", "?"), summary.fmt(r0) if r0 is not None else "n/a",
               summary.fmt(c["radius_px_median"]), summary.fmt(c["radius_px_p90"]),
               summary.fmt(measured) if measured is not None else "n/a",
               summary.fmt(c["change_bound_last_doubling"]), summary.fmt(c["change_last_pass"])]]),
            ("p", "A PPM ground truth is biased where its radius straddles a caustic edge; its uniform kernel has "
                  "compact support, so pixels farther from an edge than the initial radius are not biased by it "
                  "(measured against a closed form by benchmarks/gt_bias.py, table in docs/benchmarks.md). The change over the last doubling is what "
                  "noise and the remaining radius shrink still move the image.")]


def _measured(rows: list[dict], kind: str) -> list:
    t = summary.budget_table(rows, kind)
    if not t:
        return [("p", f"No {kind} budgets were evaluated.")]
    unit = "tracing time (s)" if kind == "time" else "target photons"
    body = [[f"{r['budget']:g}"] + [r[c] if isinstance(r[c], str) else summary.fmt(float(r[c])) for c in COLS]
            for r in t]
    return [("table", [unit, *COLS], body)]


def _equal_time(rows: list[dict], ref: str, metric: str) -> list:
    t = summary.equal_cost(rows, ref, metric, "t_total")
    names = sorted(summary.by_method(rows))
    body = [[summary.fmt(r["cost"], " s")] + [summary.fmt(r[n]) for n in names] for r in t]
    return [("p", f"{metric} error (error form for PSNR/SSIM) interpolated (log-log, monotone envelope) on each "
                  f"method's error-vs-total-time curve at the reference's measured total times; n/a = outside "
                  f"that method's measured range (never extrapolated)."),
            ("table", ["total time", *names], body)]


def _equal_quality(rows: list[dict], ref: str, metric: str) -> list:
    names = sorted(summary.by_method(rows))
    body = []
    for q in summary.equal_quality(rows, ref, metric):
        for n in names:
            (bp, vp, xp), (bs, vs, xs) = q["photons"][n], q["seconds"][n]
            body.append([summary.fmt(q["target"]), n, _bound(bp, vp), _bound(bp, xp, "x"), _bound(bs, vs, " s"),
                         _bound(bs, xs, "x")])
    return [("p", f"Photons and seconds each method needs to reach each {metric} error the reference reached "
                  f"(x = times the reference's need; '<=' reached already at the cheapest measured point, "
                  f"'>' not reached within the measured range)."),
            ("table", ["target", "method", "photons", "x ref", "seconds", "x ref"], body)]


def _bound(b: str, v: float, unit: str = "") -> str:
    if b == "?" or not math.isfinite(v):
        return "n/a"
    return {"=": "", "<": "<= ", ">": "> "}[b] + summary.fmt(v, unit)


def _grid(out: Path, sid: str, rows: list[dict], inset: int) -> list:
    ev = out / "eval" / sid
    with_img = [r for r in rows if r.get("image")]
    if not with_img or not (ev / "gt.png").is_file():
        return [("p", "No images (evaluate.images=false).")]
    kind = "photons" if any(r["budget_kind"] == "photons" for r in with_img) else "time"
    big = max(r["budget"] for r in with_img if r["budget_kind"] == kind)
    sel = sorted((r for r in with_img if r["budget_kind"] == kind and r["budget"] == big), key=lambda r: r["method"])
    gt = read_exr(out / "scenes" / sid / "gt.exr", ["RGB"])[0]["RGB"]
    mask = read_exr(out / "scenes" / sid / "gbuffer.exr", ["mask.Y"])[0]["mask.Y"]
    cols = [("ground truth", np.asarray(Image.open(ev / "gt.png")), None)]
    cols += [(f"{r['method']}\nrelMSE {r['relmse']:.3g}", np.asarray(Image.open(ev / f"{r['image']}.png")),
              np.asarray(Image.open(ev / f"{r['image']}_err.png"))) for r in sel]
    fig = figures.image_grid(cols, brightest_window(gt, mask, inset), f"{sid}: {big:g} {kind} budget")
    _save(fig, ev / "grid.png")
    return [("img", f"{sid}/grid.png", f"{sid} images")]


def build(out: Path, rc) -> list:
    """The report as blocks: (h1|h2|h3|p, text), (table, header, rows), (img, path, alt)."""
    path = out / "eval" / "metrics.parquet"
    if not path.is_file():
        raise UserError(f"{path}: missing (run the evaluate stage first)")
    try:
        rows = pq.read_table(path).to_pylist()
    except Exception as e:  # noqa: BLE001 -- pyarrow raises several types for a damaged file
        raise UserError(f"{path}: unreadable Parquet ({e}); rerun evaluate with force=true") from None
    if not rows:
        raise UserError(f"{path}: no rows (evaluate found no scene with ground truth)")
    metric = str(rc.metric)   # one of METRICS: config.validate checked it
    try:
        ref, why = summary.pick_reference(rows, metric, rc.reference)
    except ValueError as e:
        raise UserError(f"report.reference: {e}") from None
    man, stopped = _provenance(out, sorted({r["scene"] for r in rows}))
    hw = man.get("hardware", {})
    b: list = [("h1", f"Evaluation report: {out.name}"),
               ("p", f"Generated {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M UTC} from "
                     f"eval/metrics.parquet (code {man.get('code_version', '?')}, device "
                     f"{hw.get('device', '?')}: {hw.get('device_name', '?')})." + stopped),
               ("p", "Metrics over shading points only: relMSE = mean((x - y)^2 / (y^2 + 0.01)) over pixels and "
                     "RGB channels; PSNR and SSIM (scikit-image) on linear radiance with data_range = the ground "
                     "truth's maximum RGB value; FLIP = mean HDR-FLIP (flip-evaluator; FLIP's exposure-range formula "
                     "on the ground truth's lit shading points). Times: tracing + neighbour search + estimation "
                     "on the same device, after an untimed warm-up; methods of one budget share the photon map "
                     "and kNN and each reports those shared times as its own. SPPM gathers at the G-buffer's "
                     "fixed points (no jittered camera pass yet), so it equals PPM up to rounding."),
               ("p", f"Reference method: **{ref}**, {why}. Curves and tables use {metric}.")]
    methods, head = summary.headline(rows, metric)
    b += [("h2", "Summary"), ("p", f"{metric} at each scene's largest budget (lower is better for relmse/flip, "
                                   f"higher for psnr/ssim)."),
          ("table", ["scene", "budget", *methods, "best"], head)]
    for sid in sorted({r["scene"] for r in rows}):
        rs = [r for r in rows if r["scene"] == sid]
        b += [("h2", f"Scene {sid}"), ("h3", "Ground truth convergence"), *_gt_section(out, sid),
              ("h3", "What the numbers show"), ("p", summary.paragraph(sid, rs, ref, metric))]
        if any(r["method"] == ref for r in rs):
            _save(figures.speed_accuracy(rs, metric, f"{sid}: {metric}"), out / "eval" / sid / "curves.png")
            b += [("img", f"{sid}/curves.png", f"{sid} speed-accuracy"),
                  ("h3", "Equal photons (measured)"), *_measured(rs, "photons"),
                  ("h3", "Equal time (measured: same tracing time)"), *_measured(rs, "time"),
                  ("h3", "Equal time (interpolated: same total time)"), *_equal_time(rs, ref, metric),
                  ("h3", "Equal quality"), *_equal_quality(rs, ref, metric)]
        b += [("h3", "Images"), *_grid(out, sid, rs, int(rc.inset_px))]
    pk = hw.get("packages", {})
    b += [("h2", "Hardware and packages"),
          ("table", ["item", "value"], [[k, str(hw.get(k, "?"))] for k in ("device", "device_name", "cpu", "cpu_count",
                                                                           "python", "platform")]
           + [[k, v] for k, v in sorted(pk.items())])]
    return b


def _provenance(out: Path, scenes: list[str]) -> tuple[dict, str]:
    """(code version and hardware record, a note): from the evaluate stage's manifest, or, where
    evaluate stopped before writing it, from the first scene record that has them."""
    man = read_json(out / "stages" / "evaluate" / "_manifest.json") or {}
    if man.get("hardware"):
        return man, ""
    for sid in scenes:
        rec = (read_json(out / "scenes" / sid / "_manifest.json") or {}).get("evaluate") or {}
        if rec.get("hardware"):
            return rec, (" The evaluate run stopped before its end (no stage manifest): these are the scenes "
                         "it finished, and code and hardware come from their records.")
    return man, ""


def to_markdown(blocks: list) -> str:
    out = []
    for blk in blocks:
        if blk[0] in ("h1", "h2", "h3"):
            out.append("#" * int(blk[0][1]) + " " + blk[1])
        elif blk[0] == "p":
            out.append(blk[1])
        elif blk[0] == "img":
            out.append(f"![{blk[2]}]({blk[1]})")
        else:
            cell = lambda v: str(v).replace("|", "\\|").replace("\n", " ")  # noqa: E731
            out += ["| " + " | ".join(map(cell, blk[1])) + " |", "|" + "---|" * len(blk[1])]
            out += ["| " + " | ".join(map(cell, r)) + " |" for r in blk[2]]
        out.append("")
    return "\n".join(out)


def to_html(blocks: list, title: str) -> str:
    e = lambda v: html.escape(str(v)).replace("\n", "<br>")  # noqa: E731
    out = [f"<!doctype html><html><head><meta charset='utf-8'><title>{e(title)}</title><style>"
           "body{font-family:sans-serif;max-width:1200px;margin:auto}table{border-collapse:collapse;font-size:12px}"
           "td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}img{max-width:100%}</style></head><body>"]
    for blk in blocks:
        if blk[0] in ("h1", "h2", "h3", "p"):
            text = e(blk[1])
            while "**" in text:   # the only markdown the paragraphs use
                text = text.replace("**", "<b>", 1).replace("**", "</b>", 1)
            out.append(f"<{blk[0]}>{text}</{blk[0]}>")
        elif blk[0] == "img":
            out.append(f"<p><img src='{e(blk[1])}' alt='{e(blk[2])}'></p>")
        else:
            out.append("<table><tr>" + "".join(f"<th>{e(h)}</th>" for h in blk[1]) + "</tr>"
                       + "".join("<tr>" + "".join(f"<td>{e(v)}</td>" for v in r) + "</tr>" for r in blk[2])
                       + "</table>")
    return "\n".join(out + ["</body></html>\n"])


def run(cfg: DictConfig) -> None:
    rc = cfg.report
    stage = Stage(NAME, cfg, {NAME: OmegaConf.to_container(rc, resolve=True)})
    blocks = build(stage.out, rc)
    ev = stage.out / "eval"
    write_text_atomic(ev / "report.md", to_markdown(blocks))
    written = ["report.md"] + [blk[1] for blk in blocks if blk[0] == "img"]
    if rc.html:
        write_text_atomic(ev / "report.html", to_html(blocks, f"Evaluation report: {stage.out.name}"))
        written.append("report.html")
    stage.finish(outputs=written)
    log(NAME, f"-> {ev / 'report.md'} ({len(written)} files)")


main = entry_point(run)

if __name__ == "__main__":
    main()
