"""SPH mirror images on a curved rigid die: a particle layer at rest against a fillet."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely

from sph import contact, kernels, passes, records, wall_tiling

DX = 1e-3
H = 1.5 * DX  # the solver's default smoothing ratio
P = 1e8  # uniform pressure, Pa
RELEASE = 0.1 * P  # the images' release stress: never reached under uniform pressure
RHO = 2710.0
ROWS = 6  # the first row's support (2h) ends inside the layer
LEG = 9 * DX  # flat faces on either side of the fillet
MAT = records.MaterialParameters(G=26e9, K=58e9, E=70e9, c=5000.0, y0=0.0, law=0, hmod=0.0,
                                 sk=0.0, sn=0.0, se0=0.0)


def fillet_die(radius, convex, segments=64):
    """A lower die's profile: y = 0 for x <= 0, a quarter fillet, a vertical face at x = R.
    Convex: the die's rounded corner (centre (0, -R)), the body above and to the right of
    it; concave: a rounded inner corner (centre (0, R)), the body in it."""
    phi = np.linspace(0.0, 0.5 * math.pi, segments + 1)
    cy = -radius if convex else radius
    arc = np.column_stack([radius * np.sin(phi), cy + (radius if convex else -radius)
                           * np.cos(phi)])
    end = [radius, cy - 3 * LEG] if convex else [radius, cy + 3 * LEG]
    return np.vstack([[[-3 * LEG, 0.0]], arc, [end]])


def offset_point(radius, convex, s, a):
    """The point at depth s from the die and arc length a from the fillet's bisector along
    the offset curve (flat, arc of radius R +- s, flat; a sharp corner where R - s <= 0)."""
    rad = radius + s if convex else radius - s
    arc = 0.5 * math.pi * max(rad, 0.0)
    corner_x = radius - s if not convex and rad <= 0 else 0.0
    corner_y = s if not convex and rad <= 0 else radius
    if a < -0.5 * arc:
        t = -0.5 * arc - a
        return (-t, s) if convex else (corner_x - t, s)
    if a > 0.5 * arc:
        t = a - 0.5 * arc
        return (radius + s, -radius - t) if convex else (radius - s, corner_y + t)
    phi = (a + 0.5 * arc) / rad
    if convex:
        return rad * math.sin(phi), -radius + rad * math.cos(phi)
    return rad * math.sin(phi), radius - rad * math.cos(phi)


def conforming_layer(radius, convex):
    """Rows at depth (k + 1/2) DX along the offset curves, spaced as near DX as fits; each
    particle's volume is its share of the row's strip (arc spacing x DX). Returns positions,
    volumes, row index and arc length from the bisector."""
    pts, vol, row, arcs = [], [], [], []
    for k in range(ROWS):
        s = (k + 0.5) * DX
        length = 2 * LEG + 0.5 * math.pi * max(radius + s if convex else radius - s, 0.0)
        n = int(round(length / DX))
        ds = length / n
        for q in range(n):
            a = -0.5 * length + (q + 0.5) * ds
            pts.append(offset_point(radius, convex, s, a))
            vol.append(ds * DX)
            row.append(k)
            arcs.append(a)
    return np.array(pts), np.array(vol), np.array(row), np.array(arcs)


def flat_layer():
    xs = np.array([[(q + 0.5) * DX, (k + 0.5) * DX] for k in range(ROWS) for q in range(-20, 20)])
    return (np.array([[-0.1, 0.0], [0.1, 0.0]]), xs, np.full(len(xs), DX * DX),
            np.repeat(np.arange(ROWS), 40), xs[:, 0])


def wall_images(profile, x, vol, corners=True):
    """A layer at rest under uniform pressure P against the lower die `profile`, with its
    images (`select_ghosts`, then `corner_images` when `corners`). Returns the particle
    and neighbour records, the images record and its arrays (gdie, gk, goff, gsw, fg), the
    stress, B, T and rho arrays and the accelerations."""
    n = len(x)
    grid = records.die_grid(contact.SegmentGrid(profile, "below", 2 * H + 2 * DX, DX))
    rho = np.full(n, RHO)
    stress = np.tile([-P, -P, 0.0, -P], (n, 1))
    B, T, acc = np.tile([1.0, 0.0, 1.0], (n, 1)), np.zeros((n, 4)), np.zeros((n, 2))
    body = records.particles(x, m=RHO * vol, rho=rho, stress=stress, B=B, T=T, a_phys=acc)
    found, gap, deff, curv = (np.zeros((1, n), bool), np.zeros((1, n)), np.zeros((1, n)),
                              np.zeros((1, n)))
    nrm = np.zeros((1, n, 2))
    contact.die_geometry(body, np.full(n, 0.5 * DX), grid, 0.0, 0.0, 2 * H + DX,
                         records.proximity(found[0], gap[0], nrm[0], deff[0], curv[0]),
                         np.arange(n))
    nb = records.neighbours(*kernels.build_neighbours(x, 2 * H, 128))
    gdie, gk, fg = np.full(n, -1, np.int64), np.zeros(n, np.int64), np.zeros((1, n, 2))
    goff, gsw = np.zeros((records.IMAGE_SLOTS, n, 2)), np.zeros((records.IMAGE_SLOTS, n))
    im = records.images(gdie, np.zeros((n, 2)), np.zeros(n), np.zeros((n, 2)), np.zeros(n),
                        np.zeros((n, 4)), fg, gk, goff,
                        np.zeros((records.IMAGE_SLOTS, n, 2)), gsw)
    contact.select_ghosts(body, nb, DX, found, gap, nrm, deff, curv, 1, np.zeros((1, 2)),
                          2 * H, im, np.zeros(n), stress[:, :3], RELEASE)
    if corners:
        contact.corner_images(body, nb, DX, found[0], deff[0], grid, 0.0, 0.0, 0, 2 * H, im,
                              stress[:, :3], RELEASE)
    contact.mark_image_neighbours(nb, im)
    return body, nb, im, (gdie, gk, goff, gsw, fg), (stress, B, T, rho), acc


def wall_state(profile, x, vol):
    """Images of a layer at rest under uniform pressure P against the lower die `profile`:
    each particle's net force (stress divergence plus its images' force, N/m) and its
    sum of V W over neighbours, itself and the images."""
    n = len(x)
    body, nb, im, arrays, fields, acc = wall_images(profile, x, vol)
    gdie, gk, goff, gsw, fg = arrays
    stress, B, T, rho = fields
    nbr, count = kernels.build_neighbours(x, 2 * H, 128)
    m = RHO * vol
    passes.velocity_gradient(body, nb, im, H, 0, True, 0.15, False, 1.0, 4.0, True)
    passes.stress_flux(stress, B, rho, T)
    passes.momentum(body, nb, im, MAT, H, 0, 0.0, 0.0, False, False, True, 0.0)
    svw = vol * kernels.kernel_w(0.0, H, 0)
    for i in range(n):
        for j in list(nbr[i, :count[i]]) + [i]:
            r = np.hypot(*(x[i] - x[j]))
            if j != i and r < 2 * H:
                svw[i] += vol[j] * kernels.kernel_w(r, H, 0)
            for q in range(gk[j] if gdie[j] >= 0 else 0):
                r = np.hypot(*(x[i] - x[j] - goff[q, j]))
                svw[i] += gsw[q, j] * vol[j] * kernels.kernel_w(r, H, 0) if r < 2 * H else 0.0
    return m[:, None] * acc + fg[0], svw


def first_row(radius, convex):
    """Net force / (P DX) and sum V W / its flat-die value of the first-row particles within
    LEG - 2h - DX of the bisector (beyond, the layer's own ends are in their support)."""
    profile, x, vol, row, arc = flat_layer()
    _, svw = wall_state(profile, x, vol)
    flat = svw[(row == 0) & (np.abs(arc) < 10 * DX)].mean()
    x, vol, row, arc = conforming_layer(radius, convex)
    force, svw = wall_state(fillet_die(radius, convex), x, vol)
    sel = (row == 0) & (np.abs(arc) < LEG - 2 * H - DX)
    return np.linalg.norm(force[sel], axis=1) / (P * DX), svw[sel] / flat


def test_flat_wall_is_an_exact_equilibrium():
    """The flat die's layer under uniform pressure: no net force on the first row (1e-12
    P DX, max-norm: round-off) and its sum V W is 1 within 1 %: the images complete the
    support, so the fillets' first rows are held to this value."""
    profile, x, vol, row, arc = flat_layer()
    force, svw = wall_state(profile, x, vol)
    inner = np.abs(arc) < 10 * DX
    assert np.abs(force[inner & (row == 0)]).max() < 1e-12 * P * DX
    assert svw[inner & (row == 0)].mean() == pytest.approx(1.0, rel=0.01)


def die_tiling(radius, convex):
    """The die region behind the fillet tiled by its own conforming rows: the layer of the
    other kind flipped about y = 0 (a convex die's inner offsets are a concave layer's, arcs
    of radius R - s turning into a sharp corner where s > R; a concave die's are arcs of
    R + s). Returns positions and volumes."""
    x, vol, _, _ = conforming_layer(radius, not convex)
    return x * [1.0, -1.0], vol


def completed_sums(x, vol, wall_x, wall_vol, which):
    """Under uniform pressure P: the net force / (P DX) on the particles `which` from the
    layer and wall particles that complete its supports (|2 V_i sum_j V_j grad W_ij|), and
    their sum V W over both."""
    pts = np.vstack([x, wall_x])
    vols = np.concatenate([vol, wall_vol])
    w = np.vectorize(lambda r: kernels.kernel_w(r, H, 0))
    dw = np.vectorize(lambda r: kernels.kernel_dw(r, H, 0))
    force, svw = [], []
    for i in which:
        d = x[i] - pts
        r = np.hypot(d[:, 0], d[:, 1])
        near = r < 2 * H
        grad = np.where((r[near] > 0.0)[:, None],
                        (dw(r[near]) / np.maximum(r[near], 1e-300))[:, None] * d[near], 0.0)
        force.append(np.linalg.norm(2 * vol[i] * (vols[near, None] * grad).sum(0)) / DX)
        svw.append((vols[near] * w(r[near])).sum())
    return np.array(force), np.array(svw)


def tiled_flat_value():
    """The flat die's first-row sum V W with the die tiled by the layer's mirror."""
    _, x, vol, row, arc = flat_layer()
    inner = np.flatnonzero((row == 0) & (np.abs(arc) < 10 * DX))
    return completed_sums(x, vol, x * [1.0, -1.0], vol, inner)[1].mean()


@pytest.mark.parametrize("radius", [0.5, 1.0, 2.0, 4.0])
@pytest.mark.parametrize("convex", [True, False], ids=["convex", "concave"])
def test_fillet_bounds_are_met_by_a_die_tiled_with_its_own_rows(radius, convex):
    """Calibration of `test_images_on_a_fillet` on exact completion: wall particles that tile
    the die by its own conforming rows (a die lattice carried with the die) bring the same
    layer's first row within its bounds at every radius (force <= 0.05 P DX, max-norm;
    sum V W within 2 % of the flat value), so what the images miss there is theirs, not
    the layer's nor the statistic's."""
    x, vol, row, arc = conforming_layer(radius * DX, convex)
    first = np.flatnonzero((row == 0) & (np.abs(arc) < LEG - 2 * H - DX))
    force, svw = completed_sums(x, vol, *die_tiling(radius * DX, convex), first)
    assert force.max() <= 0.05
    assert np.abs(svw / tiled_flat_value() - 1.0).max() <= 0.02


@pytest.mark.parametrize("convex", [True, False], ids=["convex", "concave"])
def test_fillet_bounds_catch_a_die_tiling_short_of_volume(convex):
    """The same statistic at R = 1 spacing with the die's rows holding 10 % too little
    volume: the force bound and the sum V W bound both fail, so the bounds can see a tiling
    error of that size."""
    x, vol, row, arc = conforming_layer(DX, convex)
    first = np.flatnonzero((row == 0) & (np.abs(arc) < LEG - 2 * H - DX))
    wall_x, wall_vol = die_tiling(DX, convex)
    force, svw = completed_sums(x, vol, wall_x, 0.9 * wall_vol, first)
    assert force.max() > 0.05
    assert np.abs(svw / tiled_flat_value() - 1.0).max() > 0.02


@pytest.mark.parametrize("radius", [0.5, 1.0, 2.0, 4.0])
@pytest.mark.parametrize("convex", [True, False], ids=["convex", "concave"])
def test_wall_tiling_of_the_die_profile_meets_the_fillet_bounds(radius, convex):
    """`wall_tiling.die_wall_particles` builds the die's rows from its profile alone
    (shapely's inner offsets, resampled): as completion of the layer it meets the bounds of
    `test_images_on_a_fillet` at every radius, as the layer-built tiling does."""
    x, vol, row, arc = conforming_layer(radius * DX, convex)
    first = np.flatnonzero((row == 0) & (np.abs(arc) < LEG - 2 * H - DX))
    wx, wvol, depth, normal = wall_tiling.die_wall_particles(fillet_die(radius * DX, convex),
                                                             "below", DX, 4)
    force, svw = completed_sums(x, vol, wx, wvol, first)
    assert force.max() <= 0.05
    assert np.abs(svw / tiled_flat_value() - 1.0).max() <= 0.02
    assert depth.max() < 4 * DX and np.allclose(np.hypot(*normal.T), 1.0)


def boss_die(radius):
    """An upper die's profile with a boss 8 spacings deep and 10 wide between flats: two
    concave and two convex quarter fillets of `radius` (x non-decreasing)."""
    def quarter(cx, cy, a0, a1):
        t = np.linspace(a0, a1, 17)
        return np.column_stack([cx + radius * np.cos(t), cy + radius * np.sin(t)])
    half, deep, r = 5 * DX, 8 * DX, radius
    return np.vstack([[[-20 * DX, 0.0]], quarter(-half - r, -r, 0.5 * math.pi, 0.0),
                      quarter(-half + r, -deep + r, math.pi, 1.5 * math.pi),
                      quarter(half - r, -deep + r, 1.5 * math.pi, 2.0 * math.pi),
                      quarter(half + r, -r, math.pi, 0.5 * math.pi), [[20 * DX, 0.0]]])


def test_wall_tiling_holds_the_die_band_behind_a_boss():
    """The wall particles of an upper die with a boss (fillets of 1.5 spacings, both kinds)
    lie inside the die, at depths (k + 1/2) spacings for k < 4, and their volumes sum to the
    area of the die within 4 spacings of its surface over a window of 30 spacings to 1 %
    (relative; the window's cut ends straddle particles)."""
    profile = boss_die(1.5 * DX)
    x, vol, depth, _ = wall_tiling.die_wall_particles(profile, "above", DX, 4)
    die = wall_tiling.die_polygon(profile, "above", 6 * DX)
    assert shapely.contains_xy(die, x[:, 0], x[:, 1]).all()
    assert depth.min() > 0.49 * DX and depth.max() < 3.51 * DX
    window = shapely.box(-15 * DX, -1.0, 15 * DX, 1.0)
    band = die.intersection(shapely.LineString(profile).buffer(4 * DX)).intersection(window)
    assert vol[np.abs(x[:, 0]) < 15 * DX].sum() == pytest.approx(band.area, rel=0.01)


UNMET = pytest.mark.xfail(strict=True, reason="mirror images (a fan of them on a concave "
                          "die) cannot tile the die region of a fillet this tight: its rows "
                          "hold no particle on the arc, whose images would fill the die "
                          "behind it; a die tiled by its own rows meets the bounds")


@pytest.mark.parametrize("radius, convex", [
    (4.0, True), (2.0, True), (1.75, True), (4.0, False), (2.0, False),
    pytest.param(1.0, True, marks=UNMET), pytest.param(0.5, True, marks=UNMET),
    pytest.param(1.75, False, marks=UNMET), pytest.param(1.0, False, marks=UNMET),
    pytest.param(0.5, False, marks=UNMET)])
def test_images_on_a_fillet(radius, convex):
    """A layer conforming to a fillet of radius R spacings under uniform pressure: the
    spurious net force on every first-row particle <= 0.05 P DX (max-norm) and its sum V W
    within 2 % of the flat die's. R = 1.75 is the forging's 2 mm fillets at its default
    spacing; concave, the layer's second row holds no particle over the arc there, and no
    image fills the die beyond it."""
    force, svw = first_row(radius * DX, convex)
    assert force.max() <= 0.05
    assert np.abs(svw - 1.0).max() <= 0.02


def corner_layer(gap):
    """Lattice cells (DX) filling an L of ROWS rows in the right-angled inner corner between
    the floor y = 0 and a wall at x = gap (the body x < 0, y > 0; gap > 0 leaves it clear
    of the wall). Returns the die profile, positions, volumes and a first-row mask within
    LEG - 2h - DX of the corner along either face."""
    pts = np.array([[-(q + 0.5) * DX, (k + 0.5) * DX] for q in range(2 * ROWS)
                    for k in range(2 * ROWS) if min(q, k) < ROWS])
    profile = np.array([[-3 * LEG, 0.0], [gap, 0.0], [gap, 3 * LEG]])
    first = (np.minimum(-pts[:, 0], pts[:, 1]) < DX) & \
        (np.maximum(-pts[:, 0], pts[:, 1]) < LEG - 2 * H - DX)
    return profile, pts, np.full(len(pts), DX * DX), first


def test_right_angled_corner_is_an_exact_equilibrium():
    """A lattice in a right-angled inner corner under uniform pressure: each particle's images
    across both faces and through the corner (the method of images) complete every support,
    so the first rows feel no net force (1e-12 P DX, max-norm: round-off) and their sum V W
    is the flat die's (1e-12, relative)."""
    profile, x, vol, row, arc = flat_layer()
    _, svw = wall_state(profile, x, vol)
    flat = svw[(row == 0) & (np.abs(arc) < 10 * DX)].mean()
    profile, x, vol, first = corner_layer(0.0)
    force, svw = wall_state(profile, x, vol)
    assert np.abs(force[first]).max() < 1e-12 * P * DX
    assert np.abs(svw[first] / flat - 1.0).max() < 1e-12


def test_corner_images_wait_for_the_other_face():
    """The same corner with the wall 2 spacings clear of the body (within the images' reach
    of the first rows, but touched by no particle): `corner_images` adds no image, so no
    image pushes the body towards a wall it has not reached; in contact it adds them."""
    for gap, added in ((2 * DX, False), (0.0, True)):
        profile, x, vol, first = corner_layer(gap)
        gk = wall_images(profile, x, vol)[3][1]
        before = wall_images(profile, x, vol, corners=False)[3][1]
        assert (gk > before).any() == added
        assert (gk[first] > before[first]).any() == added
