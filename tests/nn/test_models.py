"""DPM networks: shapes, masking, permutation invariance, the uniform-kernel limit, the loss and
checkpoints."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dpm_core.density import uniform_estimate
from dpm_core.errors import ArtifactError
from dpm_core.nn.checkpoint import load_checkpoint, load_model, load_training_state, save_checkpoint
from dpm_core.nn.loss import inverse_mulaw, mulaw, radiance_loss
from dpm_core.nn.models import (DPM, ModelConfig, build_model, direct_log_scale, estimate_irradiance,
                                preset, scalar_inputs)

ARCHS = [preset("dpm"), preset("dpm_l"), preset("direct"), preset("dpm", any_k=True)]


def random_inputs(B=5, K=12, valid=None, seed=0):
    """ShardBatch-shaped tensors: features in [-1,1], flux >= 0, the first valid[b] rows real."""
    g = torch.Generator().manual_seed(seed)
    valid = torch.as_tensor(valid if valid is not None else torch.randint(1, K + 1, (B,), generator=g))
    mask = torch.arange(K)[None, :] < valid[:, None]
    features = torch.where(mask[..., None], torch.rand(B, K, 9, generator=g) * 2 - 1, 0.0)
    flux = torch.where(mask[..., None], torch.rand(B, K, 3, generator=g) * 1e-3, 0.0)
    radius = torch.rand(B, generator=g) * 0.1 + 0.01
    n_emitted = torch.full((B,), 1e5, dtype=torch.float64)
    n_photons = torch.full((B,), 3e4, dtype=torch.float64)
    albedo = torch.rand(B, 3, generator=g)
    return dict(features=features, flux=flux, mask=mask, radius=radius, n_emitted=n_emitted,
                n_photons=n_photons, albedo=albedo)


def run(model, x, k=None):
    if model.cfg.arch == "direct":
        return model(x["features"], x["mask"], x["n_photons"],
                     direct_log_scale(x["albedo"], x["radius"], x["n_emitted"]), k)
    return model(x["features"], x["mask"], x["n_photons"], k)


@pytest.mark.parametrize("cfg", ARCHS, ids=lambda c: c.arch + ("_any_k" if c.any_k else ""))
def test_shapes_and_padding_garbage_does_not_change_output(cfg):
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    x = random_inputs(B=6, K=10, valid=[1, 3, 10, 5, 7, 2])
    out = run(model, x, 10)
    assert out.shape == ((6, 3) if cfg.arch == "direct" else (6, 10))
    assert torch.isfinite(out).all()
    if cfg.arch != "direct":
        assert (out[~x["mask"]] == 0).all() and (out[x["mask"]] >= 0).all()
    pad = ~x["mask"]
    y = dict(x)
    y["features"] = x["features"].clone()
    y["features"][pad] = torch.tensor([float("nan"), 1e30, -7.0, float("inf"), 3, 3, 3, 3, 3])
    torch.testing.assert_close(run(model, y, 10), out, rtol=0, atol=0)
    # more padding (the same photons in a K=16 tensor) changes nothing either
    z = dict(x)
    z["features"] = torch.cat([x["features"], torch.randn(6, 6, 9)], 1)
    z["mask"] = torch.cat([x["mask"], torch.zeros(6, 6, dtype=torch.bool)], 1)
    out16 = run(model, z, 10)
    torch.testing.assert_close(out16 if cfg.arch == "direct" else out16[:, :10], out, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("cfg", ARCHS[:3], ids=lambda c: c.arch)
def test_permutation_invariance(cfg):
    torch.manual_seed(1)
    model = build_model(cfg).eval()
    x = random_inputs(B=4, K=9, valid=[9, 9, 9, 9])
    perm = torch.randperm(9)
    y = dict(x, features=x["features"][:, perm])
    a, b = run(model, x), run(model, y)
    # the kernel weights follow their photons; the direct prediction is unchanged
    torch.testing.assert_close(b, a if cfg.arch == "direct" else a[:, perm], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("cfg", [preset("dpm"), preset("dpm", any_k=True)], ids=["dpm", "any_k"])
def test_forward_is_the_predictor_on_the_concatenated_input(cfg):
    """DPM.forward splits the predictor's first layer into a per-photon and a per-point product;
    the paper's network is the predictor on [feature, context, scalars] per photon."""
    torch.manual_seed(2)
    model = build_model(cfg).eval()
    with torch.no_grad():  # away from the uniform-kernel start, so every weight matters
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.3)
    x = random_inputs(B=6, K=11, valid=[1, 4, 11, 6, 2, 9], seed=5)
    with torch.no_grad():
        f, ctx = model.context(x["features"], x["mask"])
        s = scalar_inputs(x["n_photons"], 11, cfg.any_k, f)
        B, K, _ = f.shape
        full = torch.cat([f, ctx[:, None].expand(B, K, -1), s[:, None].expand(B, K, -1)], -1)
        want = torch.where(x["mask"], torch.nn.functional.softplus(model.predictor(full).squeeze(-1)), 0.0)
        got = run(model, x, 11)
    assert want[x["mask"]].std() > 0.1 * want[x["mask"]].mean()  # weights that differ per photon
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)


def test_unit_weights_reproduce_the_uniform_pm_estimate():
    x = random_inputs(B=7, K=20, seed=3)
    x["flux"] = x["flux"] * torch.logspace(-20, 20, 7)[:, None, None]  # 40 orders of magnitude
    d2 = torch.rand(7, 20, dtype=torch.float64) * 0.5
    d2 = torch.where(x["mask"], d2, torch.inf)
    r = d2.where(x["mask"], -1.0).amax(1).sqrt()  # kNN bandwidth: the farthest found photon
    d2[torch.arange(7), x["mask"].sum(1) - 1] = r**2  # ... which lies on the boundary
    w = torch.where(x["mask"], 1.0, 0.0)
    E = estimate_irradiance(w, x["flux"], x["mask"], r.float(), x["n_emitted"])
    ref = uniform_estimate(x["flux"].numpy(), d2.float().numpy(), 100000, device="cpu")
    np.testing.assert_allclose(E.double().numpy(), ref, rtol=2e-6)


def test_estimator_is_finite_for_huge_flux_and_tiny_radius():
    x = random_inputs(B=3, K=50, valid=[50, 50, 50])
    flux = torch.full((3, 50, 3), 1e20)
    radius = torch.tensor([0.0, 1e-9, 1e-3])  # clamped up to 1e-6 m like learned_estimate
    E = estimate_irradiance(torch.ones(3, 50) * 2, flux, x["mask"], radius, torch.ones(3, dtype=torch.float64))
    assert torch.isfinite(E).all()
    np.testing.assert_allclose(E[0].numpy(), 2 * 50 * 1e20 / (math.pi * 1e-12), rtol=1e-6)
    assert torch.isfinite(radiance_loss(E, E * 0.5)).all()


def test_untrained_dpm_is_the_uniform_kernel():
    """Initialisation: w = softplus(log(e-1) + small) ~ 1, so training starts from classical PM."""
    torch.manual_seed(0)
    w = DPM(preset("dpm"))(**{k: v for k, v in random_inputs(B=8, K=30).items()
                              if k in ("features", "mask", "n_photons")})
    m = random_inputs(B=8, K=30)["mask"]
    assert (w[m] - 1).abs().max() < 0.1


def test_dpm_l_has_four_times_the_channels():
    small, large = build_model(preset("dpm")), build_model(preset("dpm_l"))
    ws = [m.out_features for m in small.modules() if isinstance(m, torch.nn.Linear)]
    wl = [m.out_features for m in large.modules() if isinstance(m, torch.nn.Linear)]
    assert len(ws) == len(wl) == 6  # "six fully connected layers"
    assert wl[:-1] == [4 * w for w in ws[:-1]] and wl[-1] == ws[-1] == 1


def test_mulaw_closed_form_and_inverse():
    v = torch.tensor([0.0, 1e-4, 0.5, 1.0, 37.0, 3e38])
    t = mulaw(v)
    ref = np.log1p(5000 * v.double().numpy()) / np.log1p(5000)
    np.testing.assert_allclose(t.double().numpy(), ref, rtol=1e-5, atol=1e-7)
    assert t[0] == 0 and abs(float(t[3]) - 1.0) < 1e-6 and torch.isfinite(t).all()
    torch.testing.assert_close(inverse_mulaw(t[:5]), v[:5], rtol=1e-4, atol=1e-7)
    assert mulaw(torch.tensor([-3.0])) == 0  # negative radiance clamps to 0
    # weights scale the per-point losses; L2 is the square of the L1 distance for one channel
    a, b = torch.tensor([[1.0, 1.0, 1.0], [0.0, 0.0, 0.0]]), torch.zeros(2, 3)
    assert float(radiance_loss(a, b, torch.tensor([2.0, 0.0]))) == pytest.approx(1.0, rel=1e-6)
    assert float(radiance_loss(a * 0 + 1, b, norm="l2")) == pytest.approx(1.0, rel=1e-6)


def test_checkpoint_roundtrip_and_refusals(tmp_path):
    torch.manual_seed(0)
    cfg = preset("dpm", preprocessing="v1")
    model = build_model(cfg)
    opt = torch.optim.Adam(model.parameters())
    path = save_checkpoint(tmp_path / "m.safetensors", model, cfg, step=7,
                           train_state={"optimizer": opt.state_dict(), "loader": {"file": 2, "row": 40}})
    loaded, header = load_model(path)
    assert header["step"] == 7 and header["preprocessing"] == "v1"
    x = random_inputs()
    torch.testing.assert_close(run(loaded, x), run(model, x), rtol=0, atol=0)
    state = load_training_state(path, build_model(cfg))
    assert state["loader"] == {"file": 2, "row": 40} and state["header"]["step"] == 7
    with pytest.raises(ArtifactError, match=r"m\.safetensors: model\.arch"):
        load_checkpoint(path, build_model(preset("direct", preprocessing="v1")))
    with pytest.raises(ArtifactError, match=r"m\.safetensors: model\.arch: checkpoint has 'dpm', .* 'dpm_l'"):
        load_checkpoint(path, build_model(preset("dpm_l", preprocessing="v1")))
    with pytest.raises(ArtifactError, match=r"m\.safetensors: model\.extractor"):
        load_checkpoint(path, build_model(ModelConfig(extractor=(64, 64, 16), preprocessing="v1")))
    with pytest.raises(ArtifactError, match=r"m\.safetensors: preprocessing: checkpoint has 'v1'"):
        load_checkpoint(path, build_model(preset("dpm", preprocessing="v2")))
    with pytest.raises(ArtifactError, match=r"m\.state\.pt: model\.any_k"):
        load_training_state(path, build_model(preset("dpm", preprocessing="v1", any_k=True)))
    bad = tmp_path / "junk.safetensors"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ArtifactError, match="junk.safetensors"):
        load_model(bad)


def test_config_validation():
    with pytest.raises(ValueError, match="model.arch"):
        ModelConfig(arch="transformer")
    with pytest.raises(ValueError, match="six layers"):
        ModelConfig(extractor=(64, 32))
    with pytest.raises(ValueError, match="model.mu: must be a finite number > 0"):
        ModelConfig(mu=0.0)


@pytest.mark.parametrize("kw,message", [
    ({"lr": -1e-4}, "train.lr: must be a finite number > 0"),
    ({"lr": float("nan")}, "train.lr: must be a finite number > 0"),
    ({"mu": 0.0}, "train.mu: must be a finite number > 0"),
    ({"grad_clip": -1.0}, "train.grad_clip: must be a finite number > 0"),   # would flip the gradient
    ({"loss": "huber"}, r"train.loss: expected one of \['l1', 'l2'\]"),
    ({"on_bad_batch": "ignore"}, r"train.on_bad_batch: expected one of \['error', 'skip'\]"),
])
def test_train_config_refuses_settings_that_cannot_train(kw, message):
    from dpm_core.nn.config import TrainConfig

    with pytest.raises(ValueError, match=message):
        TrainConfig(**kw)
    TrainConfig(grad_clip=1.0)   # the field's valid values still pass
