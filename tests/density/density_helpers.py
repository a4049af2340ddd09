"""Helpers shared by the density tests (photon layouts with known densities)."""

import numpy as np


def plane_photons(rng, n, half=1.0, flip_fraction=0.0, z_jitter=0.0):
    """n photons uniform on the square [-half, half]^2 of the plane z=0 (normal +z), a fraction with
    the normal flipped (photons on the back face)."""
    pos = np.zeros((n, 3), np.float32)
    pos[:, :2] = rng.uniform(-half, half, (n, 2))
    pos[:, 2] = rng.normal(0.0, z_jitter, n) if z_jitter else 0.0
    nrm = np.zeros((n, 3), np.float32)
    nrm[:, 2] = np.where(rng.random(n) < flip_fraction, -1.0, 1.0)
    return pos, nrm


def up(n):
    return np.tile(np.float32([0, 0, 1]), (n, 1))


# ---- known densities on the plane z = 0, and the exact mean/variance of a kernel estimate ----

from scipy import integrate, special  # noqa: E402


class Bump:
    """Isotropic Gaussian photon density p(y) = exp(-|y|^2 / 2 s^2) / (2 pi s^2) (1/m^2)."""

    def __init__(self, sigma):
        self.sigma = sigma

    def sample(self, rng, n):
        pos = np.zeros((n, 3), np.float32)
        pos[:, :2] = rng.normal(0.0, self.sigma, (n, 2))
        return pos

    def pdf(self, c):
        s2 = self.sigma**2
        return np.exp(-np.square(c) / (2 * s2)) / (2 * np.pi * s2)

    def laplacian(self, c):
        s2 = self.sigma**2
        return self.pdf(c) * (np.square(c) / s2 - 2.0) / s2

    def ring_mean(self, c, rho):
        """Average of p over the circle of radius rho around a point at distance c from the centre."""
        s2 = self.sigma**2
        return special.i0e(c * rho / s2) * np.exp(-np.square(c - rho) / (2 * s2)) / (2 * np.pi * s2)

    kinks = staticmethod(lambda c, r: [])


class Disk:
    """Uniform photon density 1/(pi a^2) inside the disk |y| < a: a sharp edge."""

    def __init__(self, a):
        self.a = a

    def sample(self, rng, n):
        rho = self.a * np.sqrt(rng.random(n))
        phi = rng.uniform(0, 2 * np.pi, n)
        return np.stack([rho * np.cos(phi), rho * np.sin(phi), np.zeros(n)], 1).astype(np.float32)

    def pdf(self, c):
        return np.where(np.asarray(c) < self.a, 1.0 / (np.pi * self.a**2), 0.0)

    def ring_mean(self, c, rho):
        a = self.a
        if rho <= a - c:
            frac = 1.0
        elif rho >= a + c or (c > a and rho <= c - a):
            frac = 0.0
        else:
            frac = np.arccos(np.clip((c * c + rho * rho - a * a) / (2 * c * rho), -1, 1)) / np.pi
        return frac / (np.pi * a * a)

    def kinks(self, c, r):
        return [x for x in (abs(self.a - c), self.a + c) if 0 < x < r]


def kernel_moments(density, kernel_value, c, r):
    """Exact E[k_r(|x - y|)] and E[k_r^2] for y ~ density, x at distance c from the centre
    (1D radial quadrature of the ring-averaged density)."""
    pts = density.kinks(c, r) or None
    f1 = lambda rho: kernel_value(rho) * density.ring_mean(c, rho) * 2 * np.pi * rho  # noqa: E731
    f2 = lambda rho: kernel_value(rho) ** 2 * density.ring_mean(c, rho) * 2 * np.pi * rho  # noqa: E731
    m1 = integrate.quad(f1, 0, r, points=pts, epsabs=0, epsrel=1e-10, limit=200)[0]
    m2 = integrate.quad(f2, 0, r, points=pts, epsabs=0, epsrel=1e-10, limit=200)[0]
    return m1, m2
