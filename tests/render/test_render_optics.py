"""Fresnel, refraction and reflection helpers, checked against textbook closed forms
in a small test kernel."""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from dpm_core.render.materials import dielectric_event, fresnel_dielectric, mirror_direction, reflect, refract


@wp.kernel
def _optics_kernel(d: wp.array(dtype=wp.vec3), n: wp.array(dtype=wp.vec3), eta: float,
                   F: wp.array(dtype=float), wr: wp.array(dtype=wp.vec3), wt: wp.array(dtype=wp.vec3),
                   eF: wp.array(dtype=float), ewr: wp.array(dtype=wp.vec3), ewt: wp.array(dtype=wp.vec3),
                   mr: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    F[i] = fresnel_dielectric(-wp.dot(d[i], n[i]), eta)
    wr[i] = reflect(d[i], n[i])
    wt[i] = refract(d[i], n[i], eta)
    # the full event on a closed surface whose outward normal is n (entering when eta > 1 side)
    f, a, b = dielectric_event(d[i], n[i], n[i], eta, 0)
    eF[i] = f
    ewr[i] = a
    ewt[i] = b
    mr[i] = mirror_direction(d[i], n[i], n[i])


def run(theta_deg, eta, normal=(0.0, 0.0, 1.0)):
    th = np.radians(np.asarray(theta_deg, np.float64))
    d = np.stack([np.sin(th), np.zeros_like(th), -np.cos(th)], -1)  # arriving against +z
    n = np.tile(np.asarray(normal, np.float64), (len(th), 1))
    k = len(th)
    outs = [wp.empty(k, dtype=float), wp.empty(k, dtype=wp.vec3), wp.empty(k, dtype=wp.vec3),
            wp.empty(k, dtype=float), wp.empty(k, dtype=wp.vec3), wp.empty(k, dtype=wp.vec3), wp.empty(k, dtype=wp.vec3)]
    wp.launch(_optics_kernel, dim=k, inputs=[wp.array(d, dtype=wp.vec3), wp.array(n, dtype=wp.vec3), float(eta)],
              outputs=outs, device="cpu")
    return d, [o.numpy() for o in outs]


def test_fresnel_matches_angle_form_and_R_plus_T_is_one():
    theta = np.linspace(0.5, 89.5, 90)
    for eta in (1.33, 1.5, 1.8):
        _, (F, *_rest) = run(theta, eta)
        ti = np.radians(theta)
        tt = np.arcsin(np.sin(ti) / eta)
        # reflectances in the angle form (Born & Wolf)
        Rs = (np.sin(ti - tt) / np.sin(ti + tt)) ** 2
        Rp = (np.tan(ti - tt) / np.tan(ti + tt)) ** 2
        np.testing.assert_allclose(F, 0.5 * (Rs + Rp), atol=2e-6)
        # transmittances from the amplitude coefficients, weighted by the beam-area ratio
        ci, ct = np.cos(ti), np.cos(tt)
        ts, tp = 2 * ci / (ci + eta * ct), 2 * ci / (eta * ci + ct)
        Ts, Tp = eta * ct / ci * ts ** 2, eta * ct / ci * tp ** 2
        np.testing.assert_allclose(F + 0.5 * (Ts + Tp), 1.0, atol=2e-6)
    _, (F0, *_r) = run([0.0], 1.5)
    assert abs(F0[0] - 0.04) < 1e-6  # ((n - 1) / (n + 1))^2


def test_refraction_obeys_snell_and_stays_in_plane():
    theta = np.linspace(1, 85, 30)
    eta = 1.5
    d, (_, _, wt, *_r) = run(theta, eta)
    sin_t = np.hypot(wt[:, 0], wt[:, 1])
    np.testing.assert_allclose(sin_t * eta, np.sin(np.radians(theta)), atol=2e-6)
    assert np.all(wt[:, 2] < 0) and np.allclose(wt[:, 1], 0, atol=1e-7)
    np.testing.assert_allclose(np.linalg.norm(wt, axis=1), 1.0, atol=1e-6)


def test_total_internal_reflection_past_critical_angle():
    eta = 1.0 / 1.5                     # from glass into air
    crit = math.degrees(math.asin(eta))  # 41.81 deg
    theta = np.array([crit - 2, crit - 0.1, crit + 0.1, crit + 5, 80.0])
    d, (F, wr, wt, eF, ewr, ewt, _) = run(theta, eta)
    assert np.all(F[:2] < 1) and np.all(F[2:] == 1.0)
    assert np.all(np.linalg.norm(wt[2:], axis=1) == 0)
    # the full event: leaving the medium of index 1.5 (ray travels along the outward normal)
    d2, (_, _, _, eF2, ewr2, _, _) = run(theta, 1.5, normal=(0.0, 0.0, -1.0))
    assert np.all(eF2[2:] == 1.0) and np.all(eF2[:2] < 1.0)
    np.testing.assert_allclose(ewr2[2:], d2[2:] * [1, 1, -1], atol=1e-6)


def test_mirror_reflection_is_exact():
    theta = np.linspace(0, 89, 20)
    d, (_, wr, _, _, ewr, _, mr) = run(theta, 1.5)
    exp = d * [1, 1, -1]
    np.testing.assert_allclose(wr, exp, atol=1e-7)
    np.testing.assert_allclose(mr, exp, atol=1e-7)
    np.testing.assert_allclose(ewr, exp, atol=1e-7)
