"""Self-contact of the FEM workpiece outline: U-shaped strips closed on themselves by a die."""

from pathlib import Path

import numpy as np
import pytest
from fem_run import run_forming

from fem_reference.forming import build_model
from verification.case import load_case

# A central web carrying four arms (two U-shaped strips back to back, symmetric about x = 0,
# so the gauge rows hold only free modes): arms T thick, a slot G high between them, L long
# from the centre. The upper die presses each top arm down near its tip with a rounded
# punch (a flat die on a cantilever arm touches it along a line of zero pressure, a penalty
# active set that never settles); the top arms fold down onto the bottom arms.
T, G, L, TW = 2e-3, 1e-3, 15e-3, 2e-3
H = 2 * T + G
XC, R, SLOPE = 10e-3, 3e-3, 0.4  # punch centres, their fillet radius, flank slope
MESH = 1e-3


def u_strip_case(tmp_path: Path, friction=0.0, self_contact=True, reduction=0.3):
    """The case file, with the punches 0.05 mm above the arms at t = 0."""
    v = [(-L, 0), (L, 0), (L, T), (TW / 2, T), (TW / 2, T + G), (L, T + G), (L, H), (-L, H),
         (-L, T + G), (-TW / 2, T + G), (-TW / 2, T), (-L, T)]
    verts = ", ".join(f"[{x!r}, {y - H / 2!r}]" for x, y in v)
    # the rounded apex lies R (sqrt(1 + slope^2) - 1) above the profile's vertex
    apex = float(H / 2 - R * (np.sqrt(1 + SLOPE**2) - 1) + 0.05e-3)
    top = apex + SLOPE * 5e-3
    profile = [(-0.04, top), (-XC - 5e-3, top), (-XC, apex), (-XC + 5e-3, top),
               (XC - 5e-3, top), (XC, apex), (XC + 5e-3, top), (0.04, top)]
    text = f"""
[case]
name = "u_strips"
description = "U-shaped strips closed on themselves by a die"
[materials.aluminium]
youngs_modulus = 70e9
poisson_ratio = 0.3
density = 2710.0
yield_stress = 34e6
hardening = "swift"
swift_k = 180e6
swift_n = 0.20
[workpiece]
material = "aluminium"
shape = "polygon"
vertices = [{verts}]
[[dies]]
name = "upper"
side = "above"
profile = [{", ".join(f"[{x!r}, {y!r}]" for x, y in profile)}]
fillet_radius = {R!r}
velocity = [0.0, -1.0]
[[dies]]
name = "lower"
side = "below"
profile = [[-0.04, {-H / 2!r}], [0.04, {-H / 2!r}]]
velocity = [0.0, 1.0]
[contact]
friction = {friction!r}
[loading]
reduction = {reduction!r}
snapshots = [{reduction!r}]
force_die = "upper"
[sph]
spacing = 1e-3
[fem]
mesh_size = {MESH!r}
self_contact = {str(self_contact).lower()}
"""
    path = tmp_path / "u_strips.toml"
    path.write_text(text)
    return load_case(str(path))


def slot_overlap(model) -> float:
    """Largest depth (m) by which a slot face node of one arm lies behind the facing slot
    face of the other arm (its height interpolated at the node's x), over both slots and
    both faces; <= 0 when the faces do not overlap. Independent of the contact's search."""
    x = model.positions()
    b = np.unique(model.boundary_edges)
    y0 = model.X[b, 1] + H / 2
    worst = -np.inf
    for side in (-1.0, 1.0):
        arm = side * model.X[b, 0] > TW / 2 + 1e-9
        lower = b[arm & (np.abs(y0 - T) < 1e-9)]
        upper = b[arm & (np.abs(y0 - T - G) < 1e-9)]
        for face, other, sign in ((upper, lower, 1.0), (lower, upper, -1.0)):
            o = other[np.argsort(x[other, 0])]
            inside = (x[face, 0] > x[o, 0].min()) & (x[face, 0] < x[o, 0].max())
            height = np.interp(x[face, 0][inside], x[o, 0], x[o, 1])
            depth = sign * (height - x[face, 1][inside])
            worst = max(worst, float(depth.max(initial=-np.inf)))
    return worst


def self_contact_on_top_arms(model) -> float:
    """Upward force (N/m) of the self-contact on the top arms' nodes."""
    sc = model.self_contact
    f, _, _ = sc.evaluate(model.positions(), model.positions(), tangent=False)
    top = model.X[:, 1] > -H / 2 + T + G / 2
    return float(f.reshape(-1, 2)[top, 1].sum())


# the frictional fold runs in make verify: make test keeps under its time budget
@pytest.mark.parametrize("friction", [0.0, pytest.param(0.1, marks=pytest.mark.slow)])
def test_u_strips_fold_without_overlap(tmp_path, friction):
    """The top arms pressed onto the bottom arms (30 % of the 5 mm height). With self-contact
    the slot faces meet without overlap (deepest node under 1 % of the element size, by the
    faces' own interpolation), and the self-contact force on the top arms carries the die
    force less what the web takes in bending: within 5 % below it (the arms' plastic hinge
    moments ~ sigma T^2 / 4 over the 9 mm lever give ~3 %). Without it, the faces run into
    each other by more than 10 % of the element size."""
    forming, writer, extras = run_forming(tmp_path / "on", u_strip_case(tmp_path, friction))
    model = forming.s.model
    assert writer.rows[-1]["reduction"] == pytest.approx(0.3)
    assert slot_overlap(model) < 0.01 * MESH
    die = writer.rows[-1]["force"]
    carried = self_contact_on_top_arms(model)
    assert 0.0 < die - carried <= 0.05 * die
    assert extras["self_contact"]["max_penetration_ratio"] < 0.01
    if friction == 0.0:
        off, _, _ = run_forming(tmp_path / "off",
                                u_strip_case(tmp_path, friction, self_contact=False))
        assert slot_overlap(off.s.model) > 0.1 * MESH


def test_self_contact_tangent_is_exact(tmp_path):
    """The frictionless self-contact tangent against central differences of its force: the top
    arms moved rigidly 2 % of an element into the bottom arms, with a random perturbation of
    every node (1 % of an element) so no pair is aligned; max entry error <= 1e-6 of the
    largest entry."""
    model = build_model(u_strip_case(tmp_path).problem())
    sc = model.self_contact
    rng = np.random.default_rng(1)
    x = model.X + rng.uniform(-0.01, 0.01, model.X.shape) * MESH
    x[model.X[:, 1] > -H / 2 + T + G / 2, 1] -= G + 0.02 * MESH
    f, coo, info = sc.evaluate(x, model.X)
    assert info["pairs"] > 10
    K = np.zeros((model.ndof, model.ndof))
    np.add.at(K, (coo[0], coo[1]), coo[2])
    dofs = np.unique(coo[0])
    eps = 1e-9 * MESH
    worst = 0.0
    for d in dofs:
        xp, xm = x.copy(), x.copy()
        xp.ravel()[d] += eps
        xm.ravel()[d] -= eps
        column = -(sc.evaluate(xp, model.X, tangent=False)[0]
                   - sc.evaluate(xm, model.X, tangent=False)[0]) / (2 * eps)
        worst = max(worst, float(np.abs(column - K[:, d]).max()))
    assert worst <= 1e-6 * np.abs(K).max()


def test_a_body_that_does_not_fold_pays_nothing(tmp_path):
    """The shipped disk (coarse mesh): its outline is nowhere within reach of itself, so the
    search is off and a residual evaluation runs no self-contact at all; the U strips' slot
    (1 mm, one element) arms it from the start."""
    from fem_reference.model import Loads

    model = build_model(load_case("disk_compression", ["fem.mesh_size=4e-3"]).problem())
    assert model.self_contact is not None and not model.self_contact.armed
    _, _, out = model.evaluate(model.u, Loads(die_displacement={}), tangent=False)
    assert "self_contact" not in out
    assert build_model(u_strip_case(tmp_path).problem()).self_contact.armed
