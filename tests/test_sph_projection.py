"""The plastic volume projection (pressure-Poisson equation on the yielded particles)."""

from __future__ import annotations

import numpy as np
import pytest

from sph import kernels, passes, projection
from tests.exact import homogeneous_compression
from tests.test_sph_compression import run_case

DX = 1e-3
H = 1.5 * DX


class Lattice:
    """A 30 x 30 lattice of aluminium particles with the arrays `projection.project` reads."""

    def __init__(self, v_of_x):
        g = np.arange(30) * DX
        x = np.array([[a, b] for b in g for a in g])
        self.x = x - x.mean(axis=0)
        n = len(self.x)
        self.m = np.full(n, 2710.0 * DX * DX)
        self.rho = np.full(n, 2710.0)
        self.nbr, self.count = kernels.build_neighbours(self.x, 2 * H, 80)
        self.h = H
        self.v = v_of_x(self.x)
        self.gdie = np.full(n, -1, np.int64)
        self.gn, self.ggap = np.zeros((n, 2)), np.zeros(n)
        self.gvd, self.gw = np.zeros((n, 2)), np.zeros(n)
        self.B = np.zeros((n, 3))
        self.divergence()  # fills B

    def divergence(self, v=None):
        n = len(self.x)
        v = self.v if v is None else v
        grad = np.zeros(self.nbr.shape)
        L = np.zeros((n, 4))
        passes.velocity_gradient(self.x, v, self.m, self.rho, self.nbr, self.count, H, 0, True,
                                 0.25, grad, grad, False, 1.0, 4.0, L, self.B, False,
                                 self.gdie, self.gn, self.ggap, self.gvd, np.zeros((n, 4)),
                                 self.gw)
        return L[:, 0] + L[:, 3]

    def project(self):
        divr = projection.free_surface(self.x, self.m, self.rho, self.nbr, self.count, H, 0)
        free = divr < 1.9
        yielded = np.ones(len(self.x), dtype=bool)
        return projection.project(self, 0, yielded, free, 1e-7, 0.1, 1e-10, 500), free


def test_divergence_free_field_is_left_unchanged():
    """An isochoric linear field with spin, v = (x + 0.3 y, -y - 0.3 x) m/s per mm: the
    projection changes no velocity (max-norm of dv under 1e-8 of max |v|)."""
    lat = Lattice(lambda x: np.column_stack([x[:, 0] + 0.3 * x[:, 1],
                                             -x[:, 1] - 0.3 * x[:, 0]]) * 1e3)
    (dv, its, res, nu), _ = lat.project()
    assert nu > 100
    assert np.abs(dv).max() <= 1e-8 * np.abs(lat.v).max()


def test_compressive_field_loses_its_divergence_inside():
    """v = -x (div = -2 /s everywhere): after one projection the divergence of the unknowns
    whose whole kernel support is unknowns is under 3 % of its initial magnitude (max-norm;
    measured 2.0 %, median 1.2 %: the mismatch of the Shao-Lo Laplacian and the SPH gradient),
    the solve converged to its tolerance (relative residual <= 1e-10), and the P' = 0 layer is
    left alone. (The unknowns next to that layer keep most of their divergence: the velocity
    jumps where the correction stops; see the solver's VolumeProjectionStep.)"""
    lat = Lattice(lambda x: -x)
    (dv, its, res, nu), free = lat.project()
    div = lat.divergence(lat.v + dv)
    inside = ~free
    deep = np.array([inside[i] and inside[lat.nbr[i, :lat.count[i]]].all()
                     for i in range(len(lat.x))])
    print(f"iterations {its}, residual {res:.2e}, div deep {np.abs(div[deep]).max():.4f}")
    assert deep.sum() > 300
    assert res <= 1e-10 and its >= 1
    assert np.abs(div[deep]).max() < 0.03 * 2.0
    assert np.all(dv[free] == 0.0)


@pytest.mark.slow
def test_homogeneous_compression_with_the_projection(tmp_path):
    """Frictionless compression to 50 % at 1 mm with the projection on (84 s): the PPE solve
    converged on every step (relative residual <= 10 x the 1e-8 tolerance, none flagged), area
    change under 0.5 % on every row (max-norm), force within 3 % of the exact path (rows past
    1 %). (Measured area change -0.167 % with it and -0.166 % without: that is the elastic
    volume change p/K of the pressure, 0.17 % at 50 %, which the projection of the plastic
    flow is not meant to remove.)"""
    problem, extras, h = run_case("homogeneous_compression",
                                  ["sph.spacing=1e-3", "sph.volume_projection=true"], tmp_path)
    assert extras["ppe_solves"] > 1000 and extras["ppe_not_converged"] == 0
    assert extras["ppe_residual_max"] <= 1e-7
    assert np.abs(h.area_change).max() < 0.005
    rows = h[h.reduction >= 0.01]
    exact = homogeneous_compression(problem["workpiece"]["material"], problem["loading"]["h0"],
                                    problem["loading"]["width0"], rows.reduction.values)
    assert np.abs(rows.force.values / exact["force"] - 1).max() < 0.03
    assert any(s["name"] == "volume_projection" for s in extras["physics_steps"])
