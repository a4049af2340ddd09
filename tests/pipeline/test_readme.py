"""The README's library example runs as written (keeps the README true)."""

import os
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]


def test_readme_library_example_runs():
    src = (ROOT / "README.md").read_text()
    code = src[src.index("## Library"):].split("```python")[1].split("```")[0]
    cwd = os.getcwd()
    os.chdir(ROOT)
    try:
        ns: dict = {}
        exec(compile(code, "README.md", "exec"), ns)
    finally:
        os.chdir(cwd)
    # w = 1 is exactly the uniform kernel (paper Eqn. 2 with F(i) = 1).
    np.testing.assert_allclose(ns["E_dpm"], ns["E_uniform"], rtol=1e-12)
    assert np.isfinite(ns["L_ppm"]).all() and (ns["L_ppm"] >= 0).all()
    assert ns["L_ppm"].max() > 0 and ns["E_cone"].max() > 0
