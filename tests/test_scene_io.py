"""Moved to tests/scene/test_scene_file.py. This stub only keeps the fixtures that
tests/test_scenes_stage.py imports (``from test_scene_io import OBJ, ROOT_SCENE``);
delete it once that import reads ``from scene.test_scene_file import OBJ, ROOT_SCENE``."""

from scene.test_scene_file import OBJ, ROOT_SCENE  # noqa: F401
