"""Resolved Mitsuba element tree -> the project's :class:`~dpm_core.scene.model.Scene`.

Frames: Mitsuba's world frame is taken as the project's world frame (both right-handed,
metres assumed); every ``to_world`` is a 4x4 affine map applied to column vectors.
"""

from __future__ import annotations

import logging
import math
import re
from pathlib import Path
from typing import Optional

import numpy as np

from .. import model as m
from ..io import SceneError
from ..meshfile import load_mesh
from ..meshuv import load_mesh_uv
from ..texture import read_texels
from . import bsdf as mb
from . import transform as tf
from .serialized import read_serialized
from .values import Props, number
from .xmltree import Node, fail

log = logging.getLogger("dpm_core.scene.mitsuba")

SEGMENTS = 128  # disk / cylinder tessellation: chord sagitta r (1 - cos(pi / 128)) = 3.0e-4 r
IGNORED = {"integrator", "sampler", "rfilter"}
SHAPES = "sphere, rectangle, cube, disk, cylinder, obj, ply, serialized"
MAX_PIXELS = 1 << 14


class Converter:
    def __init__(self, top_file: Path, lenient: bool):
        self.top_dir = top_file.resolve().parent
        self.lenient = lenient
        self.warnings: list[str] = []
        self.ignored: list[str] = []
        self.meshes: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self.mesh_uvs: dict[str, np.ndarray] = {}     # mesh name -> per-vertex UVs [V, 2]
        self.textures: dict[str, np.ndarray] = {}     # texture name -> float32 heights [H, W]

    # ----------------------------------------------------------- diagnostics
    def unsupported(self, node: Node, what: str, alternative: str) -> None:
        msg = f"{node.file}: {node.path}: {what} is not supported (nearest supported: {alternative})"
        if not self.lenient:
            raise SceneError(msg)
        self.warn(msg + "; skipped")

    def warn(self, msg: str) -> None:
        self.warnings.append(msg)
        log.warning("%s", msg)

    # ---------------------------------------------------------------- scene
    def scene(self, root: Node, name: str) -> m.Scene:
        camera, shapes, lights = None, [], []
        k_shape = 0
        for node in root.children:
            if node.tag == "shape":
                out = self.shape(node, k_shape)
                k_shape += 1
                for x in out:
                    (lights if isinstance(x, m.QuadLight) else shapes).append(x)
            elif node.tag == "sensor":
                if camera is not None:
                    self.ignored.append(f"sensor {node.path} (only the first sensor is used)")
                    continue
                camera = self.sensor(node)
            elif node.tag == "emitter":
                self.unsupported(node, f"a free-standing emitter of type {node.get('type')!r}",
                                 "an <emitter type=\"area\"> inside a rectangle shape")
            elif node.tag in IGNORED:
                self.ignored.append(f"{node.tag} {node.get('type')!r}")
            elif node.tag in ("bsdf", "texture") and node.get("id") is not None:
                continue  # a declaration for <ref>; used where referenced
            else:
                self.unsupported(node, f"a top-level <{node.tag} type={node.get('type')!r}>",
                                 "shape, sensor, bsdf (with id), integrator, sampler")
        if self.ignored:
            log.info("Mitsuba import ignores (no effect on the scene model): %s", ", ".join(self.ignored))
        if camera is None:
            raise SceneError(f"{root.file}: scene: no supported sensor (a <sensor type=\"perspective\">)")
        if not lights:
            raise SceneError(f"{root.file}: scene: no supported emitter (an <emitter type=\"area\"> inside "
                             f"a rectangle shape); the project's scenes need at least one light")
        return m.Scene(camera=camera, shapes=tuple(shapes), lights=tuple(lights), name=name)

    # --------------------------------------------------------------- sensor
    def sensor(self, node: Node) -> Optional[m.Camera]:
        if node.get("type") != "perspective":
            self.unsupported(node, f"sensor type {node.get('type')!r}", "perspective")
            return None
        p = Props(node)
        width, height = 768, 576  # Mitsuba's hdrfilm defaults
        for c in node.children:
            if c.tag == "film":
                fp = Props(c)
                width = fp.int("width", 768, 1, MAX_PIXELS)
                height = fp.int("height", 576, 1, MAX_PIXELS)
                for key in ("crop_offset_x", "crop_offset_y"):
                    if fp.int(key, 0, 0, MAX_PIXELS) != 0:
                        self.unsupported(fp.node_of(key), "a film crop window", "the full film")
                for key, full in (("crop_width", width), ("crop_height", height)):
                    if fp.int(key, full, 1, MAX_PIXELS) != full:
                        self.unsupported(fp.node_of(key), "a film crop window", "the full film")
                self.ignored += [f"film rfilter {r.get('type')!r}" for r in c.children if r.tag == "rfilter"]
            elif c.tag in IGNORED:
                self.ignored.append(f"{c.tag} {c.get('type')!r}")
        for key in ("principal_point_offset_x", "principal_point_offset_y"):
            if p.float(key, 0.0) != 0.0:
                self.unsupported(p.node_of(key), "a principal point offset", "a centred principal point (0)")
        tan_y = self._tan_half_vertical(node, p, width, height)
        M = p.transform("to_world")
        lin = M[:3, :3]
        if np.abs(np.linalg.norm(lin, axis=0) - 1).max() > 1e-4 or np.abs(lin.T @ lin - np.eye(3)).max() > 1e-4:
            fail(p.node_of("to_world") or node, "the sensor's to_world must be a rigid motion "
                 "(Mitsuba refuses scale factors in the camera-to-world transform)")
        if np.linalg.det(lin) < 0:
            self.unsupported(p.node_of("to_world") or node, "a mirror-imaged sensor frame (to_world with "
                             "negative determinant, e.g. <scale x=\"-1\"/>)", "a rotation + translation")
            return None
        # Mitsuba's camera looks along its local +z, local +y is image up and local +x is
        # image LEFT (its sample space is scaled by -0.5 in x). With a proper rotation,
        # image right = -x = z cross y = forward cross up: the project's camera convention.
        eye, fwd, up = M[:3, 3], lin[:, 2], lin[:, 1]
        fov = math.degrees(2 * math.atan(tan_y))
        if not 0 < fov < 180:
            fail(node, f"vertical field of view {fov} degrees is outside (0, 180)")
        return m.Camera(eye=_t(eye), look_at=_t(eye + fwd), up=_t(up), fov=fov, width=width, height=height)

    def _tan_half_vertical(self, node: Node, p: Props, width: int, height: int) -> float:
        """tan(vertical fov / 2) from Mitsuba's ``fov`` + ``fov_axis`` (default ``x``) or
        ``focal_length`` (35 mm equivalent: the 36 x 24 mm diagonal, Mitsuba's convention)."""
        if p.has("fov") and p.has("focal_length"):
            fail(node, "give fov or focal_length, not both")
        if p.has("fov"):
            fov = p.float("fov")
            if not 0 < fov < 180:
                fail(p.node_of("fov"), f"must be in (0, 180) degrees, got {fov}")
            t = math.tan(math.radians(fov) / 2)
            axis = (p.string("fov_axis", "x") or "").lower()
        else:
            text = p.string("focal_length", "50mm") or ""
            mm = re.fullmatch(r"\s*([0-9.eE+-]+)\s*(mm)?\s*", text)
            f = number(p.node_of("focal_length") or node, mm.group(1) if mm else text, "focal_length")
            if f <= 0:
                fail(p.node_of("focal_length"), f"must be > 0, got {text!r}")
            t, axis = math.hypot(36.0, 24.0) / (2 * f), "diagonal"
        if axis == "smaller":
            axis = "y" if width > height else "x"
        elif axis == "larger":
            axis = "x" if width > height else "y"
        if axis == "x":
            return t * height / width
        if axis == "y":
            return t
        if axis == "diagonal":
            return t * height / math.hypot(width, height)
        fail(p.node_of("fov_axis"), f"expected x, y, diagonal, smaller or larger, got {axis!r}")

    # --------------------------------------------------------------- shapes
    def shape(self, node: Node, k: int) -> list:
        kind = node.get("type")
        if kind not in SHAPES.split(", "):
            self.unsupported(node, f"shape type {kind!r}", f"one of {SHAPES} (or export it as PLY)")
            return []
        p = Props(node)
        M = p.transform("to_world")
        flip = p.bool("flip_normals", False)
        for c in node.children:
            if c.tag not in ("bsdf", "emitter") and c.tag not in ("float", "integer", "boolean", "string",
                                                                 "point", "vector", "transform", "rgb"):
                self.unsupported(c, f"<{c.tag}> inside a shape", "bsdf, emitter and the shape's properties")
        emitters = [c for c in node.children if c.tag == "emitter"]
        bsdfs = [c for c in node.children if c.tag == "bsdf"]
        for group in (emitters, bsdfs):
            if len(group) > 1:
                fail(group[1], f"a shape takes one <{group[1].tag}>, got {len(group)}")
        if emitters:
            light = self.area_light(emitters[0], kind, M, flip)
            if light is not None:
                if bsdfs:
                    self.ignored.append(f"the bsdf of the emitting {node.path} (lights are not surfaces here)")
                return [light]
        spec = mb.map_bsdf(bsdfs[0], self.unsupported, self.warn) if bsdfs else None
        if spec is None:  # no BSDF, or a leniently skipped one: Mitsuba's default
            spec = mb.MatSpec(m.Diffuse((0.5, 0.5, 0.5)))
        if spec.thin and kind != "rectangle":
            self.unsupported(bsdfs[0], f"thindielectric on a {kind}", "thindielectric on a rectangle, "
                             "or dielectric (a solid)")
            spec = mb.MatSpec(m.Diffuse((0.5, 0.5, 0.5)))
        return self.geometry(node, k, kind, p, M, flip, spec)

    def geometry(self, node: Node, k: int, kind: str, p: Props, M, flip: bool, spec: mb.MatSpec) -> list:
        """The shape itself: an analytic primitive where exact, else a baked mesh."""
        dielectric = isinstance(spec.material, m.Dielectric)
        inside_out = dielectric and (flip != spec.inside_out)
        mat = spec.material
        if kind == "sphere":
            radius = p.float("radius", 1.0)
            if radius <= 0:
                fail(p.node_of("radius"), f"must be > 0, got {radius}")
            full = M @ tf.translate(p.point("center", (0, 0, 0))) @ tf.scale([radius] * 3)
            s = tf.orthogonal_scales(full[:3, :3])
            if s is not None and np.ptp(s) <= 1e-6 * s.max() and not inside_out:
                if spec.bump is None:
                    return [m.Sphere(center=_t(full[:3, 3]), radius=float(s.mean()), material=mat)]
                R = full[:3, :3] / s.mean()
                if np.linalg.det(R) < 0:
                    self.unsupported(spec.bump.node, "a bumpmap on a mirrored sphere (to_world with negative "
                                     "determinant)", "a rotation + uniform scale")
                    return [m.Sphere(center=_t(full[:3, 3]), radius=float(s.mean()), material=mat)]
                return [m.Sphere(center=_t(full[:3, 3]), radius=float(s.mean()), material=mat,
                                 rotation=tf.euler_xyz_from_matrix(R), bump_map=self.bump_map(spec.bump, k))]
            self.no_bump(spec, "a tessellated sphere (non-uniform scale or inside-out dielectric)")
            v, f, _ = _geo().tessellate_sphere(1.0)
            why = "an inside-out dielectric" if inside_out else "a non-uniformly scaled sphere"
            self.warn(f"{node.file}: {node.path}: {why} cannot be the analytic sphere: tessellated "
                      f"(64 x 128 UV sphere, chord error <= 1.2e-3 of the radius)")
            # Mitsuba's sphere normal is analytic (outward): undo a mirroring to_world's reversal.
            rev = bool(np.linalg.det(full[:3, :3]) < 0) ^ inside_out
            return [self.mesh(node, k, "sphere", v, _outward(v, f), full, rev, mat)]
        if kind in ("cube", "disk", "cylinder"):
            self.no_bump(spec, f"a {kind}")
        if kind == "cube":
            s = tf.orthogonal_scales(M[:3, :3])
            if s is not None and not inside_out:
                R = M[:3, :3] / s
                if np.linalg.det(R) < 0:
                    R[:, 0] = -R[:, 0]  # the box is mirror-symmetric: a reflection is a rotation here
                return [m.Box(center=_t(M[:3, 3]), size=_t(2 * s), rotation=tf.euler_xyz_from_matrix(R),
                              material=mat)]
            v, f, _ = _geo().tessellate_box(np.ones(3))
            return [self.mesh(node, k, "cube", v, _outward(v, f), M, inside_out, mat)]
        if kind == "rectangle":
            corner, eu, ev, n, swapped = _rectangle(M, flip)
            if dielectric and not spec.thin:
                # A solid dielectric interface (Mitsuba's meaning): a quad would be a thin pane.
                v = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], np.float64)
                f = np.array([[0, 1, 2], [0, 2, 3]])
                uv = (v[:, :2] + 1) / 2 if spec.bump is not None else None  # Mitsuba's rectangle UVs
                return [self.mesh(node, k, "rectangle", v, f, M, (np.linalg.det(M[:3, :3]) < 0) != inside_out, mat,
                                  uv, spec)]
            if spec.inside_out:
                self.unsupported(node, "thindielectric with int_ior < ext_ior", "int_ior > ext_ior")
                mat = m.Diffuse((0.5, 0.5, 0.5))
            # With the edges swapped (flip_normals) the quad's u is Mitsuba's v: transpose the texture.
            bump = self.bump_map(spec.bump, k, transpose=swapped) if spec.bump is not None else None
            return [m.Quad(corner=_t(corner), edge_u=_t(eu), edge_v=_t(ev), material=mat, bump_map=bump)]
        if kind in ("disk", "cylinder"):
            p0, p1 = p.point("p0", (0, 0, 0)), p.point("p1", (0, 0, 1))
            r = p.float("radius", 1.0)
            if kind == "disk":
                v, f = _disk()
                full = M
            else:
                if r <= 0 or np.linalg.norm(p1 - p0) == 0:
                    fail(node, "cylinder needs radius > 0 and p0 != p1")
                v, f = _tube()
                full = M @ tf.translate(p0) @ _frame_z(p1 - p0) @ tf.scale([r, r, np.linalg.norm(p1 - p0)])
            # Mitsuba's analytic normal is the inverse-transpose image of the local one; a
            # mirroring to_world would reverse the baked winding, so reverse it back.
            rev = bool(np.linalg.det(full[:3, :3]) < 0) ^ flip ^ spec.inside_out
            return [self.mesh(node, k, kind, v, f, full, rev, mat)]
        if kind == "serialized":
            self.no_bump(spec, "a serialized mesh")
        v, f, label = self.load_file_mesh(node, p, kind)
        uv = None
        if spec.bump is not None:
            v, f, uv = self.file_mesh_uv(node, p, kind, v, f)
        return [self.mesh(node, k, label, v, f, M, flip != spec.inside_out, mat, uv, spec)]

    def mesh(self, node, k, label, v, f, M, reverse: bool, mat, uv=None, spec=None) -> m.Mesh:
        """Bake ``M`` into a triangle mesh, reverse its winding if asked, register it (with its
        per-vertex ``uv`` and the bump map of ``spec`` when given)."""
        verts = tf.apply_point(M, v)
        faces = np.asarray(f, np.int64)[:, [0, 2, 1]] if reverse else np.asarray(f, np.int64)
        if not np.isfinite(verts).all():
            fail(node, "transformed vertices are not finite")
        name = f"meshes/{k:03d}_{re.sub(r'[^A-Za-z0-9_.-]', '_', label)}.ply"
        self.meshes[name] = (verts.astype(np.float32), faces.astype(np.int32))
        bump = None
        if uv is not None and spec is not None and spec.bump is not None:
            self.mesh_uvs[name] = np.asarray(uv, np.float32)
            bump = self.bump_map(spec.bump, k)
        return m.Mesh(file=name, material=mat, bump_map=bump)

    # ----------------------------------------------------------- bump maps
    def no_bump(self, spec: mb.MatSpec, what: str) -> None:
        if spec.bump is not None:
            self.unsupported(spec.bump.node, f"a bumpmap on {what} (no UV parameterisation here)",
                             "a bumpmap on a sphere, rectangle, obj or ply")

    def bump_map(self, b: mb.BumpSpec, k: int, transpose: bool = False) -> m.BumpMap:
        """Read the bitmap as Mitsuba would (sRGB-decoded unless ``raw`` or EXR, luminance) and
        register it as ``textures/<k>_<stem>.exr``; ``transpose`` swaps u and v."""
        fp = Props(b.node)
        target = self.resolve(b.node, fp.node_of("filename"), b.filename, "texture")
        try:
            h = read_texels(target, srgb=not b.raw and target.suffix.lower() == ".png")
        except SceneError as e:
            raise SceneError(f"{b.node.file}: {fp.node_of('filename').path}: {e}") from None
        name = f"textures/{k:03d}_{re.sub(r'[^A-Za-z0-9_.-]', '_', target.stem)}.exr"
        self.textures[name] = np.ascontiguousarray((h.T if transpose else h).astype(np.float32))
        return m.BumpMap(file=name, scale=float(b.scale), filter=b.filter, wrap=b.wrap)

    def file_mesh_uv(self, node: Node, p: Props, kind: str, v, f):
        """Split the file mesh's vertices by UV (Mitsuba keeps one UV per vertex): vertices,
        faces and per-vertex UVs, v flipped per ``flip_tex_coords`` (OBJ default true, PLY false)."""
        target = self.resolve(node, p.node_of("filename"), p.string("filename"), "mesh")
        try:
            uv = np.array(load_mesh_uv(target), np.float64)  # OBJ: v already 1 - vt_v
        except SceneError as e:
            raise SceneError(f"{node.file}: {node.path}: {e}") from None
        if p.bool("flip_tex_coords", kind == "obj") != (kind == "obj"):
            uv[..., 1] = 1.0 - uv[..., 1]
        keys = np.concatenate([np.asarray(f, np.float64).reshape(-1, 1), uv.reshape(-1, 2)], axis=1)
        uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
        return v[uniq[:, 0].astype(np.int64)], inverse.reshape(-1, 3), uniq[:, 1:]

    def resolve(self, node: Node, fnode: Node | None, fname: str | None, what: str) -> Path:
        """``fname`` (of property node ``fnode``) relative to ``node``'s file, else the scene's
        folder; never outside the scene's folder."""
        if not fname:
            fail(node, f"needs <string name=\"filename\"> (the {what} file)")
        here = Path(node.file).resolve().parent
        for base in (here, self.top_dir):  # the including file's folder, then the scene's
            try:
                cand = (base / fname).resolve()
                inside = not Path(fname).is_absolute() and self.top_dir in cand.parents
                found = inside and cand.is_file()
            except (OSError, ValueError) as e:
                fail(fnode or node, f"cannot use {what} path {fname!r} ({getattr(e, 'strerror', None) or e})")
            if not inside:
                fail(fnode or node, f"must be a path inside the scene's folder {self.top_dir}, got {fname!r}")
            if found:
                return cand
        fail(fnode or node, f"{what} file not found: {fname!r}")

    def load_file_mesh(self, node: Node, p: Props, kind: str):
        fname = p.string("filename")
        if not fname:
            fail(node, f"a {kind} shape needs <string name=\"filename\">")
        target = self.resolve(node, p.node_of("filename"), fname, "mesh")
        try:
            if kind == "serialized":
                index = p.int("shape_index", 0, 0, 1 << 30)
                v, f = read_serialized(target, index, str(target))
                return v, f, f"{target.stem}_{index}"
            if target.suffix.lower() != f".{kind}":
                fail(p.node_of("filename"), f"a {kind} shape needs a .{kind} file, got {fname!r}")
            v, f = load_mesh(target)
        except SceneError as e:
            raise SceneError(f"{node.file}: {node.path}: {e}") from None
        self.ignored += [f"{node.path} {x}" for x in ("face_normals",) if p.has(x)]
        return np.asarray(v, np.float64), np.asarray(f, np.int64), target.stem

    # -------------------------------------------------------------- emitter
    def area_light(self, node: Node, kind: str, M, flip: bool) -> Optional[m.QuadLight]:
        if node.get("type") != "area":
            self.unsupported(node, f"emitter type {node.get('type')!r}", "area (on a rectangle)")
            return None
        if kind != "rectangle":
            self.unsupported(node, f"an area emitter on a {kind}", "an area emitter on a rectangle")
            return None
        p = Props(node)
        if not p.has("radiance"):
            fail(node, "an area emitter needs a radiance (<rgb name=\"radiance\" value=...>)")
        L = mb.color(node, p, "radiance", 0.0, self.unsupported)
        if L is None:
            return None
        if min(L) < 0:
            fail(p.node_of("radiance"), f"must be >= 0 per channel, got {list(L)}")
        corner, eu, ev, _, _ = _rectangle(M, flip)
        area = float(np.linalg.norm(np.cross(eu, ev)))
        # One-sided, emitting along Mitsuba's normal: _rectangle orders the edges so that
        # cross(edge_u, edge_v) is that normal, the side a QuadLight emits into.
        return m.QuadLight(corner=_t(corner), edge_u=_t(eu), edge_v=_t(ev),
                           power=tuple(float(c * math.pi * area) for c in L))


def _rectangle(M, flip: bool):
    """Corner, edges and unit normal of Mitsuba's rectangle [-1,1]^2 x {0} (normal +z, or -z
    with flip_normals) under ``M``; edges ordered so that cross(edge_u, edge_v) is along n, and
    whether they were swapped for that (then edge_u runs along Mitsuba's v)."""
    corner = tf.apply_point(M, [-1.0, -1.0, 0.0])
    eu, ev = M[:3, :3] @ [2.0, 0, 0], M[:3, :3] @ [0, 2.0, 0]
    n = np.linalg.inv(M[:3, :3]).T @ [0, 0, -1.0 if flip else 1.0]
    n /= np.linalg.norm(n)
    swapped = bool(np.cross(eu, ev) @ n < 0)
    if swapped:
        eu, ev = ev, eu
    return corner, eu, ev, n, swapped


def _disk():
    phi = np.arange(SEGMENTS) * (2 * math.pi / SEGMENTS)
    v = np.concatenate([[[0.0, 0.0, 0.0]], np.stack([np.cos(phi), np.sin(phi), np.zeros(SEGMENTS)], -1)])
    j = np.arange(SEGMENTS)
    return v, np.stack([np.zeros(SEGMENTS, np.int64), 1 + j, 1 + (j + 1) % SEGMENTS], -1)  # CCW about +z


def _tube():
    phi = np.arange(SEGMENTS) * (2 * math.pi / SEGMENTS)
    ring = np.stack([np.cos(phi), np.sin(phi), np.zeros(SEGMENTS)], -1)
    v = np.concatenate([ring, ring + [0, 0, 1.0]])
    j = np.arange(SEGMENTS)
    k = (j + 1) % SEGMENTS
    # Outward: for the quad (j, k, n+k, n+j) cross(k - j, n+j - j) points radially out.
    return v, np.concatenate([np.stack([j, k, SEGMENTS + k], -1), np.stack([j, SEGMENTS + k, SEGMENTS + j], -1)])


def _frame_z(d) -> np.ndarray:
    """A rotation taking local +z to ``d`` (any roll: the tube is symmetric about its axis)."""
    z = np.asarray(d, np.float64) / np.linalg.norm(d)
    a = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    out = np.eye(4)
    out[:3, :3] = np.stack([x, np.cross(z, x), z], -1)
    return out


def _outward(v, f):
    """Faces of a closed local mesh wound so that its signed volume is positive."""
    return f if _geo().signed_volume(v, f) > 0 else f[:, [0, 2, 1]]


def _geo():
    from ...render import geometry  # numpy-only helpers; imported lazily (no Warp at import)
    return geometry


def _t(v) -> tuple[float, float, float]:
    return tuple(float(x) for x in v)  # type: ignore[return-value]
