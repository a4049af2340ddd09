"""Scene model, scene files and procedural scene synthesis."""

from .io import SceneError, dump_scene, load_scene, parse_scene, scene_hash, scene_to_dict
from .meshfile import load_mesh
from .model import (MATERIALS, SHAPES, Box, Bump, BumpMap, Camera, Cylinder, Dielectric, Diffuse, Mesh,
                    Mirror, Quad, QuadLight, Scene, Sphere, Torus)
from .procedural import ProceduralConfig, random_scene

__all__ = [
    "SceneError", "dump_scene", "load_scene", "parse_scene", "scene_hash", "scene_to_dict",
    "load_mesh", "MATERIALS", "SHAPES", "Box", "Bump", "BumpMap", "Camera", "Cylinder", "Dielectric",
    "Diffuse", "Mesh", "Mirror", "Quad", "QuadLight", "Scene", "Sphere", "Torus",
    "ProceduralConfig", "random_scene",
]
