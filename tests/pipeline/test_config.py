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


def test_a_model_of_your_own_is_a_yaml_file_in_a_model_folder(tmp_path):
    """The presets (model=dpm|dpm_l|direct|dpm_any_k) come from the library's own widths; a
    variant is a YAML file in a `model/` folder of a config directory (conf/model/ of a checkout,
    or one added with hydra.searchpath), selected by its name, merged over the schema's
    defaults and validated like the presets."""
    from dpm_core.nn.models import build_model
    from pipeline import config
    from pipeline.errors import UserError
    from pipeline.train import model_config

    (tmp_path / "model").mkdir()
    (tmp_path / "model" / "wide.yaml").write_text("arch: dpm\nextractor: [128, 128, 32]\npredictor: [128, 64]\n")
    (tmp_path / "model" / "five.yaml").write_text("arch: dpm\nextractor: [64, 32]\npredictor: [64, 32]\n")
    search = f"hydra.searchpath=[file://{tmp_path}]"
    cfg = config.validate(_compose(search, "model=wide"))
    m = model_config(cfg, "dpm-features/test")
    assert (m.extractor, m.predictor, m.any_k) == ((128, 128, 32), (128, 64), False)
    net = build_model(m)
    assert [lin.out_features for lin in net.modules() if hasattr(lin, "out_features")][:3] == [128, 128, 32]
    with pytest.raises(UserError, match=r"extractor needs 3 and predictor 2 positive widths"):
        config.validate(_compose(search, "model=five"))
