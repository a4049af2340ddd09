"""ProceduralConfig refuses settings that cannot give a valid scene, naming the setting
as the config spells it; settings at the edges of the allowed ranges give scenes that
pass every scene-file check."""

from __future__ import annotations

import pytest

from dpm_core.scene import ProceduralConfig, parse_scene, random_scene, scene_to_dict
from dpm_core.scene.procedural import LIGHT_POWER_RANGE, ROOM_RANGE


@pytest.mark.parametrize("field,value", [
    ("width", 1.5), ("width", 0), ("height", 20000), ("height", "64"), ("width", True),
    ("p_bump", 2.0), ("p_bump", -0.1), ("p_dielectric", 1.5), ("p_dielectric", float("nan")),
    ("p_specular", 0.0), ("p_specular", "a"),
    ("light_power", (-1.0, 10.0)), ("light_power", (200.0, 20.0)), ("light_power", (0.0, 0.0)),
    ("light_power", (1.0, float("inf"))), ("light_power", (1.0,)),
    ("room_size", (8.0, 4.0)), ("room_size", (-4.0, 8.0)), ("room_size", (0.0, 8.0)), ("room_size", "big"),
    ("max_attempts", 0), ("max_attempts", 2.5), ("min_shapes", 0), ("max_lights", 10_000),
])
def test_rejects_unusable_settings(field, value):
    with pytest.raises(ValueError) as e:
        ProceduralConfig(**{field: value})
    msg = str(e.value)
    assert msg.startswith(f"procedural.{field}"), msg
    assert "\n" not in msg and len(msg) < 300


def test_inverted_counts_name_the_pair():
    with pytest.raises(ValueError, match=r"^procedural\.max_shapes: must be >= min_shapes"):
        ProceduralConfig(min_shapes=5, max_shapes=2)
    with pytest.raises(ValueError, match=r"^procedural\.max_lights: must be >= min_lights"):
        ProceduralConfig(min_lights=3, max_lights=1)


@pytest.mark.parametrize("cfg", [
    ProceduralConfig(room_size=(ROOM_RANGE[0],) * 2, max_shapes=1024, min_shapes=1000,
                     light_power=(LIGHT_POWER_RANGE[0],) * 2, p_bump=1.0),
    ProceduralConfig(room_size=(ROOM_RANGE[1],) * 2, light_power=(LIGHT_POWER_RANGE[1],) * 2, max_lights=16,
                     min_lights=16, p_bump=1.0, width=1, height=16384),
])
def test_extreme_settings_still_give_valid_scenes(cfg):
    """The bounds of ProceduralConfig are chosen so every draw passes the scene-file checks."""
    for index in range(2):
        scene = random_scene(3, index, cfg)
        # scene_to_dict is what dump_scene writes, minus the (slow, pure-Python) YAML emitter
        assert parse_scene(scene_to_dict(scene), file="p.yaml") == scene
