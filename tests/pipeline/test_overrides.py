"""Bad config overrides: each a one-line error naming the key, before any work (in-process:
the same compose + validate that every stage's entry point runs)."""

import pytest
from hydra import compose, initialize_config_dir

from pipeline import config
from pipeline.errors import UserError
from pipeline.stage import CONF_DIR, register_configs


def _validate(*overrides):
    register_configs()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("config", overrides=list(overrides))
    return config.validate(cfg)


BAD = [
    # wrong types
    ("trace.sets.eval.paths=abc", "trace.sets.eval.paths: Value 'abc'"),
    ("trace.sets.train.seeds=x", "trace.sets.train.seeds: Value 'x'"),
    ("gt.alpha=abc", "gt.alpha: Value 'abc'"),
    ("gt.paths=abc", "gt.paths: Value 'abc'"),
    ("gt.paths=1.5", "gt.paths: Value '1.5'"),
    ("gt.paths_per_pass=2.5", "gt.paths_per_pass: Value '2.5'"),
    ("seed=1.5", "seed: Value '1.5'"),
    ("seed=abc", "seed: Value 'abc'"),
    ("force=maybe", "force: Value 'maybe'"),
    ("procedural.width=1.5", "procedural.width: Value '1.5'"),
    ("procedural.count=abc", "procedural.count: Value 'abc'"),
    ("photons.max_depth=deep", "photons.max_depth: Value 'deep'"),
    ("trace.camera_depth=[1,2]", "trace.camera_depth:"),
    ("scenes.num_shards=two", "scenes.num_shards: Value 'two'"),
    ("scenes.shard=0.5", "scenes.shard: Value '0.5'"),
    ("gt.time_budget_s=soon", "gt.time_budget_s: Value 'soon'"),
    ("gt.log_every=1.5", "gt.log_every: Value '1.5'"),
    ("trace.chunk_paths=1e3.5", "trace.chunk_paths: Value"),
    ("paths.out=[a,b]", "paths.out:"),
    ("stages=trace", "stages:"),
    # out of range
    ("photons.rr_depth=-1", "photons.rr_depth: must be in [1, 1024], got -1"),
    ("photons.rr_depth=0", "photons.rr_depth: must be in [1, 1024], got 0"),
    ("photons.max_depth=0", "photons.max_depth: must be in [1, 1024], got 0"),
    ("photons.max_stored=0", "photons.max_stored: must be in [1, 64], got 0"),
    ("photons.max_stored=1000", "photons.max_stored: must be in [1, 64], got 1000"),
    ("trace.camera_depth=0", "trace.camera_depth: must be in [1, 1024], got 0"),
    ("trace.chunk_paths=0", "trace.chunk_paths: must be in [1, 2.14748e+09], got 0"),
    ("trace.sets.eval.paths=0", "trace.sets.eval.paths: must be in [1, "),
    ("trace.sets.eval.paths=-5", "trace.sets.eval.paths: must be in [1, "),
    ("trace.sets.train.seeds=-1", "trace.sets.train.seeds: must be in [0, 10000], got -1"),
    ("gt.log_every=0", "gt.log_every: must be >= 1, got 0"),
    ("gt.alpha=0", "gt.alpha: must be in (0, 1], got 0.0"),
    ("gt.alpha=1.5", "gt.alpha: must be in (0, 1], got 1.5"),
    ("gt.alpha=-0.5", "gt.alpha: must be in (0, 1], got -0.5"),
    ("gt.alpha=nan", "gt.alpha: must be finite, got nan"),
    ("gt.initial_radius_px=inf", "gt.initial_radius_px: must be finite, got inf"),
    ("gt.initial_radius_px=0", "gt.initial_radius_px: must be in (0, 1e+06], got 0.0"),
    ("gt.initial_radius_px=-2", "gt.initial_radius_px: must be in (0, 1e+06], got -2.0"),
    ("gt.paths=0", "gt.paths: must be in [1, 1e+12], got 0"),
    ("gt.paths=1e20", "gt.paths: must be in [1, 1e+12], got 100000000000000000000"),
    ("gt.paths_per_pass=0", "gt.paths_per_pass: must be >= 1, got 0"),
    ("gt.time_budget_s=0", "gt.time_budget_s: must be > 0, got 0.0"),
    ("gt.time_budget_s=-1", "gt.time_budget_s: must be > 0, got -1.0"),
    ("gt.checkpoint_every_s=-1", "gt.checkpoint_every_s: must be >= 0, got -1.0"),
    ("seed=-1", "seed: must be in [0, "),
    ("scenes.num_shards=0", "scenes.num_shards: must be >= 1, got 0"),
    ("scenes.shard=-1", "scenes.shard: must be >= 0, got -1"),
    ("procedural.count=0", "procedural.count: must be in [1, 1e+07], got 0"),
    ("procedural.count=-3", "procedural.count: must be in [1, 1e+07], got -3"),
    # the networks' and training's settings, checked by the library's own dataclasses at start-up
    # (a negative lr or grad_clip would train uphill; mu <= 0 breaks the mu-law)
    ("train.lr=-1", "train.lr: must be a finite number > 0, got -1.0"),
    ("train.lr=0", "train.lr: must be a finite number > 0, got 0.0"),
    ("train.grad_clip=-1", "train.grad_clip: must be a finite number > 0, got -1.0"),
    ("train.mu=0", "train.mu: must be a finite number > 0, got 0.0"),
    ("model.mu=-5", "model.mu: must be a finite number > 0, got -5.0"),
    ("train.loss=l3", "train.loss: expected one of ['l1', 'l2'], got 'l3'"),
    ("train.on_bad_batch=ignore", "train.on_bad_batch: expected one of ['error', 'skip'], got 'ignore'"),
    ("train.amp=maybe", "train.amp: expected true, false or auto, got 'maybe'"),
    ("train.compile=2", "train.compile: expected true, false or auto, got '2'"),
    ("model.arch=transformer", "model.arch: expected one of ['dpm', 'dpm_l', 'direct'], got 'transformer'"),
    ("model.extractor=[0,1,1]", "model: extractor needs 3 and predictor 2 positive widths"),
    ("model.k_range=[500,8]", "model.k_range: expected [lo, hi] with 1 <= lo <= hi <= 4096, got [500, 8]"),
    ("model.k_range=[8]", "model.k_range: expected [lo, hi]"),
    # shard: cross-field (an unknown role would replace every scene's shards by none)
    ("shard.roles=[validation]", "shard.roles: ['validation'] not among the photon-set roles of trace.sets (train, eval)"),
    ("shard.roles=[]", "shard.roles: empty"),
    ("shard.split.train=0.9", "shard.split: train + val + test must sum to 1"),
    ("shard.compression=gzip", "shard.compression: expected one of"),
    # photon slots per launch (paths x photons.max_stored < 2^31), checked for every stage at start-up
    ("trace.chunk_paths=500000000", "trace.chunk_paths: at most 429496729 paths per chunk"),
    ("evaluate.chunk_paths=268435456 photons.max_stored=16", "evaluate.chunk_paths: at most 134217727 paths per chunk"),
    ("gt.paths=1e9 gt.paths_per_pass=5e8", "gt.paths_per_pass: at most 429496729 paths per pass"),
    # evaluate's lists and the metric names
    ("evaluate.k=[50,0]", "evaluate.k: every entry must be a finite number > 0, got 0"),
    ("evaluate.photon_budgets=[-1]", "evaluate.photon_budgets: every entry must be a finite number > 0, got -1"),
    ("evaluate.time_budgets_s=[] evaluate.photon_budgets=[]", "evaluate.time_budgets_s/photon_budgets: no budget"),
    ("evaluate.metrics=[mse]", "evaluate.metrics: unknown ['mse']"),
    ("report.metric=mse", "report.metric: expected one of ['relmse', 'psnr', 'ssim', 'flip'], got 'mse'"),
    # unknown keys (a misspelling must not be silently ignored)
    ("+gt.alpah=0.5", "gt.alpah: unknown key"),
    ("+trace.max_depht=3", "trace.max_depht: unknown key"),
    ("+foo=1", "foo: unknown key"),
    ("+scenes.files=x.yaml", "scenes.files: unknown key"),
    ("+procedural.widht=3", "procedural.widht: unknown key"),
    ("+photons.rr=2", "photons.rr: unknown key"),
    ("+trace.sets.eval.path=3", "trace.sets.eval.path: unknown key"),
]


@pytest.mark.parametrize("override,message", BAD, ids=[b[0] for b in BAD])
def test_bad_override_is_one_line_naming_the_key(override, message):
    with pytest.raises(UserError) as e:
        _validate(*override.split(" "))
    text = str(e.value)
    assert "\n" not in text and len(text) < 300, text
    assert text.startswith(message), text


def test_at_least_fifty_cases():
    assert len(BAD) >= 50


@pytest.mark.parametrize("override,key,value", [
    ("gt.paths=1e9", "gt.paths", 1_000_000_000),           # Hydra reads 1e9 as a float
    ("trace.sets.eval.paths=8e5", "trace.sets.eval.paths", 800_000),
    ("force=no", "force", False),
    ("force=true", "force", True),
    ("+trace.sets.val={paths:1000,seeds:1}", "trace.sets.val.paths", 1000),
    ("gt.time_budget_s=null", "gt.time_budget_s", None),
])
def test_good_overrides_are_typed(override, key, value):
    cfg = _validate(override)
    node = cfg
    for part in key.split("."):
        node = node[part]
    assert node == value and type(node) is type(value)


def test_every_experiment_validates():
    for exp in ("smoke", "paper"):
        cfg = _validate(f"experiment={exp}")
        assert cfg.name == exp
        config.procedural_config(cfg)   # the library accepts the generator settings


def test_paths_out_that_is_a_file_is_one_line_before_hydra_makes_its_log_folder(tmp_path):
    """Hydra makes <paths.out>/logs/... before any stage code runs: a paths.out that is a file
    must still end in one line and exit 2 (it was Hydra's NotADirectoryError traceback), for a run
    and for a sweep, and the file is left as it was."""
    from pipeline_helpers import run_cli

    f = tmp_path / "not_a_folder"
    f.write_text("keep me")
    for extra in ((), ("-m", "seed=0,1")):
        p = run_cli("pipeline.scenes", *extra, "experiment=smoke", f"paths.out={f}", check=False, timeout=120)
        assert p.returncode == 2, p.stderr[-2000:]
        assert p.stderr.strip().splitlines()[-1] == f"error: paths.out: {f} exists and is not a folder"
    assert f.read_text() == "keep me"
