"""Properties of the network input: invariances, range, padding, and re-taking a smaller K."""

import math

import numpy as np
import pytest
import torch

from dpm_core.io.shards import neighbour_records
from dpm_core.nn.features import (flux_inverse, flux_transform, local_frame, neighbourhood_radius,
                                  photon_features, retake_k)

Q, K = 64, 40


def _scene(seed=0, q=Q, k=K):
    """Shading points with random normals and K photons around each, sorted by distance."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(q, 3, generator=g, dtype=torch.float64)
    n = torch.nn.functional.normalize(torch.randn(q, 3, generator=g, dtype=torch.float64), dim=-1)
    off = torch.randn(q, k, 3, generator=g, dtype=torch.float64) * 0.05
    d = off.norm(dim=-1)
    d, order = d.sort(dim=1)
    off = off.gather(1, order[..., None].expand(-1, -1, 3))
    p = x[:, None] + off
    wi = torch.nn.functional.normalize(torch.randn(q, k, 3, generator=g, dtype=torch.float64), dim=-1)
    flux = torch.rand(q, k, 3, generator=g, dtype=torch.float64) * 10.0
    valid = torch.randint(k // 2, k + 1, (q,), generator=g)
    angle = torch.rand(q, generator=g, dtype=torch.float64) * 2 * math.pi
    r = d.gather(1, (valid - 1)[:, None])[:, 0]
    return dict(shading_position=x, shading_normal=n, photon_position=p, photon_wi=wi, photon_flux=flux,
                valid=valid, radius=r, angle=angle, n_emitted=torch.full((q,), 1000.0, dtype=torch.float64)), d


def _f(s):
    return photon_features(**s)


def test_frame_is_orthonormal_right_handed_with_normal_last():
    s, _ = _scene()
    fr = local_frame(s["shading_normal"], s["angle"]).double()
    np.testing.assert_allclose((fr @ fr.transpose(1, 2)).numpy(), np.eye(3)[None].repeat(Q, 0), atol=1e-6)
    np.testing.assert_allclose(torch.linalg.det(fr).numpy(), 1.0, atol=1e-6)
    np.testing.assert_allclose(fr[:, 2].numpy(), s["shading_normal"].numpy(), atol=1e-6)


def test_translation_invariance():
    s, _ = _scene()
    t = torch.tensor([3.0, -7.0, 11.0], dtype=torch.float64)
    moved = {**s, "shading_position": s["shading_position"] + t, "photon_position": s["photon_position"] + t}
    torch.testing.assert_close(_f(moved), _f(s), atol=2e-5, rtol=0)


def _rotation_about(axis, phi):
    """Rodrigues rotation matrices [Q,3,3] about unit axes [Q,3] by angles [Q]."""
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    Kx = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(-1, 3, 3)
    I = torch.eye(3, dtype=axis.dtype)[None]
    return I + torch.sin(phi)[:, None, None] * Kx + (1 - torch.cos(phi))[:, None, None] * Kx @ Kx


def test_rotation_about_normal_with_the_angle_is_invariant():
    s, _ = _scene()
    phi = torch.linspace(0.1, 6.0, Q, dtype=torch.float64)
    R = _rotation_about(s["shading_normal"], phi)
    x = s["shading_position"]
    rot = {**s,
           "photon_position": x[:, None] + torch.einsum("qij,qkj->qki", R, s["photon_position"] - x[:, None]),
           "photon_wi": torch.einsum("qij,qkj->qki", R, s["photon_wi"]),
           "angle": s["angle"] + phi}
    torch.testing.assert_close(_f(rot), _f(s), atol=2e-5, rtol=0)
    # and the rotation alone (angle kept) does change the tangential channels: the test has teeth
    assert (_f({**rot, "angle": s["angle"]}) - _f(s))[..., :2].abs().max() > 0.1


@pytest.mark.parametrize("scale", [1e-3, 7.0, 1e4])
def test_uniform_scale_keeping_irradiance_is_invariant(scale):
    s, _ = _scene()
    big = {**s, "shading_position": s["shading_position"] * scale, "photon_position": s["photon_position"] * scale,
           "radius": s["radius"] * scale, "photon_flux": s["photon_flux"] * scale**2}
    torch.testing.assert_close(_f(big), _f(s), atol=3e-5, rtol=0)


@pytest.mark.parametrize("storage", [torch.float32, torch.float16])
def test_channels_finite_and_in_unit_range_over_40_decades_of_flux(storage):
    s, _ = _scene()
    flux = torch.logspace(-20, 20, Q * K * 3, dtype=torch.float64).reshape(Q, K, 3)
    for n_emitted, r in ((1.0, 1e-6), (1e9, 10.0), (1e6, 1e-2)):
        f = _f({**s, "photon_flux": flux, "n_emitted": torch.full((Q,), n_emitted, dtype=torch.float64),
                "radius": torch.full((Q,), r, dtype=torch.float64)}).to(storage)
        assert torch.isfinite(f).all()
        assert f.abs().max() <= 1.0
    # the flux map is monotone over the whole range (float32 before storage)
    y = flux_transform(torch.logspace(-20, 20, 4001, dtype=torch.float64))
    assert (y.diff() >= 0).all() and y[0] >= -1 and y[-1] < 1


def test_flux_transform_closed_form_and_inverse():
    a = 0.01
    u = torch.tensor([0.0, a, 1.0, 1e3], dtype=torch.float64)
    l = torch.log(u + a) - math.log(a)
    torch.testing.assert_close(flux_transform(u).double(), 2 * l / (l + 1) - 1, atol=1e-7, rtol=0)
    assert flux_transform(torch.tensor([0.0]))[0] == -1.0
    torch.testing.assert_close(flux_inverse(flux_transform(u.float())), u, rtol=1e-4, atol=1e-9)


def test_sum_of_inverted_flux_channel_is_the_uniform_estimate():
    s, d = _scene()
    f = _f(s)
    m = (torch.arange(K)[None] < s["valid"][:, None])[..., None]
    E = (flux_inverse(f[..., 6:]) * m).sum(1)              # W/m^2 (padding is 0, not t^-1 of u = 0)
    want = (s["photon_flux"] * m).sum(1) / (s["n_emitted"] * math.pi * s["radius"] ** 2)[:, None]
    torch.testing.assert_close(E, want, rtol=1e-4, atol=0)


def test_padding_never_leaks():
    s, _ = _scene()
    g = torch.Generator().manual_seed(9)
    pad = ~(torch.arange(K)[None] < s["valid"][:, None])
    junk = {}
    for key, scale in (("photon_position", 1e30), ("photon_wi", 5.0), ("photon_flux", 1e30)):
        v = s[key].clone()
        v[pad] = torch.randn(int(pad.sum()), 3, generator=g, dtype=torch.float64) * scale
        v[pad.nonzero()[:3].T.unbind()] = float("nan")
        junk[key] = v
    f = _f({**s, **junk})
    torch.testing.assert_close(f, _f(s), atol=0, rtol=0)
    assert (f[pad] == 0).all()


def test_retake_k_matches_features_computed_at_k():
    s, d = _scene(q=Q, k=K)
    full = {**s, "valid": torch.full((Q,), K), "radius": d[:, -1]}
    stored = _f(full).to(torch.float16)                       # what a shard stores
    for k in (1, 10, K):
        feats, flux, mask, r = retake_k(stored, s["photon_flux"].float(), d.float(), full["valid"],
                                        full["radius"].float(), s["n_emitted"], k)
        direct = _f({**s, "photon_position": s["photon_position"][:, :k], "photon_wi": s["photon_wi"][:, :k],
                     "photon_flux": s["photon_flux"][:, :k], "valid": torch.full((Q,), k), "radius": d[:, k - 1]})
        np.testing.assert_allclose(r.numpy(), d[:, k - 1].numpy(), rtol=1e-6)
        assert mask.all() and feats.shape == (Q, k, 9)
        # float16 storage: 2^-11 relative on positions (rescaled), exact flux channels
        torch.testing.assert_close(feats[..., :6], direct[..., :6], atol=2e-3, rtol=0)
        torch.testing.assert_close(feats[..., 6:], direct[..., 6:], atol=1e-6, rtol=0)


def test_retake_k_with_fewer_photons_than_k_keeps_the_search_radius():
    s, d = _scene()
    valid = torch.full((Q,), 5)
    r = neighbourhood_radius(d.float(), valid, K, search_radius=0.5)
    assert (r == 0.5).all()
    stored = _f({**s, "valid": valid, "radius": r.double()})
    feats, flux, mask, rk = retake_k(stored, s["photon_flux"].float(), d.float(), valid, r, s["n_emitted"], 10)
    assert (rk == 0.5).all() and (mask.sum(1) == 5).all() and (feats[:, 5:] == 0).all() and (flux[:, 5:] == 0).all()
    rk3 = retake_k(stored, s["photon_flux"].float(), d.float(), valid, r, s["n_emitted"], 3)[3]
    np.testing.assert_allclose(rk3.numpy(), d[:, 2].float().numpy())


def test_sample_points_weights_are_unbiased():
    from dpm_core.nn.features import sample_points
    g = np.random.default_rng(1)
    valid = g.random(4000) < 0.8
    caustic = g.random(4000) < 0.05
    value = np.where(caustic, 50.0, 1.0) * g.random(4000)      # what a loss would average
    idx, w = sample_points(valid, caustic, 400_000, 0.5, g)
    share = 0.5 + 0.5 * (caustic & valid).sum() / valid.sum()   # caustic draws + uniform ones landing there
    assert valid[idx].all() and abs(caustic[idx].mean() - share) < 0.005
    np.testing.assert_allclose(w.mean(), 1.0, rtol=1e-5)
    np.testing.assert_allclose((w * value[idx]).mean(), value[valid].mean(), rtol=0.01)
    idx, w = sample_points(valid, np.zeros(4000, bool), 100, 0.5, g)   # no caustic: uniform, weight 1
    assert (w == 1).all()


def test_neighbourhood_rows_match_brute_force():
    from dpm_core.nn.features import neighbourhood_rows
    from dpm_core.photons import PhotonSet
    g = np.random.default_rng(2)
    P, Qn, k = 3000, 32, 20
    pos = np.stack([g.random(P), np.zeros(P), g.random(P)], 1).astype(np.float32)
    up = np.tile(np.float32([0, 1, 0]), (P, 1))
    normal = np.where(g.random((P, 1)) < 0.2, -up, up)          # a fifth face the other way: never neighbours
    photons = PhotonSet(pos, up.copy(), g.random((P, 3)).astype(np.float32), normal.astype(np.float32), n_emitted=10_000)
    x = np.stack([g.uniform(0.2, 0.8, Qn), np.zeros(Qn), g.uniform(0.2, 0.8, Qn)], 1).astype(np.float32)
    rows = neighbourhood_rows(x, np.tile(np.float32([0, 1, 0]), (Qn, 1)), photons, k, g.random(Qn).astype(np.float32))
    rec = neighbour_records(rows, k)
    d = np.linalg.norm(pos[None] - x[:, None], axis=-1)
    d[:, normal[:, 1] < 0] = np.inf
    order = np.argsort(d, 1)[:, :k]
    want = np.take_along_axis(d, order, 1)
    np.testing.assert_allclose(rec["distance"], want, rtol=1e-5)
    np.testing.assert_allclose(rows["radius"], want[:, -1], rtol=1e-5)
    np.testing.assert_array_equal(rec["flux"], photons.flux[order])   # raw float32 flux, bit-exact
    assert (rows["valid"] == k).all() and rec["features"].dtype == np.float16
    f = rec["features"].astype(np.float32)
    assert np.abs(f[..., 0:3]).max() <= 1 and np.abs(f[..., 2]).max() < 1e-3  # flat: n-component 0
    # |position| r is the distance up to float16 rounding (why distance is stored in float32)
    np.testing.assert_allclose(np.linalg.norm(f[..., :3], axis=-1) * rows["radius"][:, None], want, rtol=2e-3)
    np.testing.assert_allclose(f[..., 3:6], np.tile([0, 0, 1.0], (Qn, k, 1)), atol=1e-3)   # wi = up = normal


def test_pack_records_matches_the_host_packing():
    from dpm_core.io.shards import pack_neighbours
    from dpm_core.nn.features import pack_records
    g = torch.Generator().manual_seed(3)
    d, fl, ft = torch.rand(5, 7, generator=g), torch.rand(5, 7, 3, generator=g), torch.rand(5, 7, 9, generator=g) * 2 - 1
    dev = pack_records(d, fl, ft).numpy()
    host = pack_neighbours(d.numpy(), fl.numpy(), ft.numpy())
    np.testing.assert_array_equal(dev.reshape(5, -1), host.view(np.uint8).reshape(5, -1))
