"""The tests folder on sys.path, so test modules in sub-folders share helpers
(``pipeline_helpers``, fixtures such as ``scene.test_scene_file.ROOT_SCENE``) by name.

Without an NVIDIA GPU, Triton kernels (``dpm_core.nn.fused``) run in Triton's interpreter on
the CPU: the variable must be set before Triton's ``@jit`` decorators run, i.e. here."""

import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
if not Path("/dev/nvidia0").exists():
    os.environ.setdefault("TRITON_INTERPRET", "1")
