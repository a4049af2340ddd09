"""Config composition: every experiment composes, and overrides only what differs."""

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from pipeline.stage import CONF_DIR, register_configs

EXPERIMENTS = sorted(p.stem for p in (Path(CONF_DIR) / "experiment").glob("*.yaml"))


def _compose(*overrides):
    register_configs()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose("config", overrides=list(overrides))


def test_experiments_exist():
    assert {"smoke", "paper"} <= set(EXPERIMENTS)


@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_experiment_composes_and_resolves(experiment):
    cfg = _compose(f"experiment={experiment}")
    plain = OmegaConf.to_container(cfg, resolve=True)
    assert plain["name"] == experiment
    assert plain["paths"]["out"] == f"data/runs/{experiment}"
    assert plain["device"] in ("auto", "cpu", "cuda")


def test_smoke_is_small_and_cpu():
    cfg = _compose("experiment=smoke")
    assert cfg.device == "cpu"
    assert cfg.procedural.count <= 4
    assert cfg.procedural.width * cfg.procedural.height <= 64 * 64


def test_paper_is_paper_scale():
    cfg = _compose("experiment=paper")
    assert cfg.procedural.count == 500
    assert (cfg.procedural.width, cfg.procedural.height) == (512, 512)
    assert cfg.gt.paths == 1_000_000_000 and cfg.device == "cuda"


def test_experiment_overrides_only_what_differs():
    base = OmegaConf.to_container(_compose(), resolve=True)
    smoke = OmegaConf.to_container(_compose("experiment=smoke"), resolve=True)
    # Untouched keys keep the defaults.
    assert smoke["procedural"]["p_specular"] == base["procedural"]["p_specular"]
    assert smoke["seed"] == base["seed"]


def test_paths_out_override():
    cfg = _compose("paths.out=/tmp/elsewhere")
    assert cfg.paths.out == "/tmp/elsewhere"
