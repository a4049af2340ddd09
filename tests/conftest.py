"""The tests folder on sys.path, so test modules in sub-folders share helpers
(``pipeline_helpers``, fixtures such as ``scene.test_scene_file.ROOT_SCENE``) by name."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
