"""Rigid dies: the shared surface polylines, a segment grid, and penalty contact with friction.

A rigid die translates with its prescribed (ramped) velocity, so its surface is stored once in
its own frame and particles are looked up at x - u_die(t). Each polyline segment carries the
normal pointing out of the die (into the workpiece). A workpiece particle i touches a die when
its signed distance g to the surface is below its contact distance d_i: half a spacing,
capped at the particle's initial distance to the workpiece outline, so the particle body's
surface sits where the FEM sees it; the layer deforms with the body, d_i = d_i0 |F^T n|
(without this the particle column between the die contacts is compressed by the full
stroke and the strain is n/(n-1) times too large for n particles across).

Along a loaded die the particles within 2h of it also get mirror images behind the surface
(`select_ghosts`; frictionless symmetry: mirrored position, stress and normal velocity), which
complete their kernel support, so a uniform stress state is an exact equilibrium next to the
die and the die's reaction is the stress flux, not a truncated-kernel surface layer spread
over several rows. The images' forces are part of the die's reaction and of its work. An
image mirrors the normal velocity only once the body has landed (before, it moves with its
particle: no strain before touch). A die pushes and never pulls: the images stand only where
the body's wall-normal stress is compressive (`pressed_share`, on the kernel mean of
`contact_stress`), so a part of the body the flow pulls off the die is let go, as the FEM's
contact opens. On a curved die its volume follows the curvature (a fan of images where a
concave die spreads them), and near a concave corner `corner_images` adds the images behind
the other faces and the corner.

Contact law (penalty with damping — chosen over a kinematic constraint because it needs no
iteration, conserves momentum between workpiece and die exactly, and its work is accounted:
the interface work is the die work minus the work done on the particles and the images'
share of the stress power, so it holds the penalty springs' energy, their damping and the
friction dissipation):

    f_n = max(0, k_i (d_i - g) - c v_n),  c = 2 zeta sqrt(k_i m_i),  k_i = k m_i / m_cell
    f_t: elastic stick spring of stiffness k_t m_i / m_cell, capped at mu (f_n + images'
         normal load), opposing the velocity relative to the die; a stick state per particle
         and die, on every particle that carries normal load (the images spread it over 2h).

Springs per unit mass (m_cell: a full lattice cell's mass) give a particle whose cell the
outline clips the contact frequency of a full one, so it does not lower the time step.

A particle whose centre has crossed the surface (g < 0) is reported as inside the die.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .kernels import kernel_w
from .records import IMAGE_SLOTS


def polyline_distance(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """Distance from each point (n, 2) to an open polyline (K, 2), numpy, chunked."""
    a, b = polyline[:-1], polyline[1:]
    ab = b - a
    len2 = np.maximum((ab ** 2).sum(axis=1), 1e-300)
    out = np.empty(len(points))
    for s in range(0, len(points), 512):
        p = points[s:s + 512]
        t = np.clip(((p[:, None, :] - a[None]) * ab[None]).sum(axis=2) / len2, 0.0, 1.0)
        q = a[None] + t[..., None] * ab[None]
        out[s:s + 512] = np.linalg.norm(p[:, None, :] - q, axis=2).min(axis=1)
    return out


class SegmentGrid:
    """Die surface segments (die frame) binned into square cells for O(1) particle lookup.

    Parameters
    ----------
    surface : (K, 2) float array
        Surface polyline, x non-decreasing.
    side : str
        "above" | "below": where the die body lies.
    reach : float
        Particles farther than this from every segment are never tested.
    cell : float
        Cell size, m.
    """

    def __init__(self, surface: np.ndarray, side: str, reach: float, cell: float):
        surface = np.asarray(surface, dtype=float)
        a, b = surface[:-1], surface[1:]
        keep = np.linalg.norm(b - a, axis=1) > 0.0
        a, b = a[keep], b[keep]
        t = b - a
        t /= np.linalg.norm(t, axis=1)[:, None]
        if side == "above":
            normal = np.column_stack([t[:, 1], -t[:, 0]])
        else:
            normal = np.column_stack([-t[:, 1], t[:, 0]])
        self.seg = np.ascontiguousarray(np.column_stack([a, b]))
        self.normal = np.ascontiguousarray(normal)
        self.vertex_turn, self.vertex_rate, self.vertex_spread = vertex_turning(a, b, normal,
                                                                                cell)
        self.x_range = np.array([surface[0, 0], surface[-1, 0]])
        lo = np.minimum(a, b).min(axis=0) - reach
        hi = np.maximum(a, b).max(axis=0) + reach
        self.origin = lo
        self.cell = float(cell)
        self.nx = int(np.ceil((hi[0] - lo[0]) / cell)) + 1
        self.ny = int(np.ceil((hi[1] - lo[1]) / cell)) + 1
        buckets = [[] for _ in range(self.nx * self.ny)]
        for k in range(len(a)):
            smin = np.minimum(a[k], b[k]) - reach
            smax = np.maximum(a[k], b[k]) + reach
            i0, j0 = ((smin - lo) / cell).astype(int)
            i1, j1 = ((smax - lo) / cell).astype(int)
            for jj in range(max(j0, 0), min(j1, self.ny - 1) + 1):
                for ii in range(max(i0, 0), min(i1, self.nx - 1) + 1):
                    buckets[ii + self.nx * jj].append(k)
        self.start = np.zeros(self.nx * self.ny + 1, np.int64)
        self.start[1:] = np.cumsum([len(bk) for bk in buckets])
        self.items = np.array([k for bk in buckets for k in bk], dtype=np.int64)


def vertex_turning(a: np.ndarray, b: np.ndarray, normal: np.ndarray, cell: float):
    """Curvature of a polyline (segments a -> b, unit normals out of the die) at its
    vertices. Each interior vertex turns the normal by dn . t (> 0 where the die is convex
    towards the body). Where the shorter segment beside it is under `cell`, that turn is a
    sampled curve's: a hat of half width `spread` (that segment) and height turn / spread,
    which tile a uniformly sampled arc into its curvature 1/R. Where both segments are longer,
    the vertex is a sharp corner: no hat (its faces are flat up to it), and
    `corner_images` adds the images behind it. Returns (turn, rate, spread) per vertex (0 at
    the polyline's ends)."""
    length = np.linalg.norm(b - a, axis=1)
    t = (b - a) / length[:, None]
    turn = np.zeros(len(a) + 1)
    rate = np.zeros(len(a) + 1)
    spread = np.full(len(a) + 1, float(cell))
    if len(a) > 1:
        tv = t[:-1] + t[1:]
        tv /= np.maximum(np.linalg.norm(tv, axis=1), 1e-300)[:, None]
        turn[1:-1] = ((normal[1:] - normal[:-1]) * tv).sum(axis=1)
        shorter = np.minimum(length[:-1], length[1:])
        curve = shorter <= cell
        spread[1:-1][curve] = shorter[curve]
        rate[1:-1][curve] = turn[1:-1][curve] / shorter[curve]
    return np.ascontiguousarray(turn), np.ascontiguousarray(rate), np.ascontiguousarray(spread)


@njit(cache=True, inline="always")
def foot_curvature(fx, fy, k, seg, rate, spread):
    """Curvature of the die surface at the foot point f on segment k, 1/m: the sum of the
    hats of the segment's two end vertices (`vertex_turning`)."""
    d0 = math.hypot(fx - seg[k, 0], fy - seg[k, 1])
    d1 = math.hypot(fx - seg[k, 2], fy - seg[k, 3])
    return (rate[k] * max(0.0, 1.0 - d0 / spread[k])
            + rate[k + 1] * max(0.0, 1.0 - d1 / spread[k + 1]))


@njit(cache=True, inline="always")
def closest_on_surface(px, py, seg, normal, origin, cell, nx, ny, start, items, xlo, xhi):
    """Signed distance from a die-frame point to the surface and the contact normal.

    Returns
    -------
    (found, gap, nx, ny, k)
        found False when no segment is within reach or the point is beyond the die's x range;
        gap > 0 outside the die; (nx, ny) the unit normal out of the die at the closest point;
        k the segment that point lies on (-1 when not found).
    """
    ci = int(math.floor((px - origin[0]) / cell))
    cj = int(math.floor((py - origin[1]) / cell))
    if ci < 0 or cj < 0 or ci >= nx or cj >= ny:
        return False, 0.0, 0.0, 0.0, -1
    c = ci + nx * cj
    best = 1e300
    bk = -1
    bt = 0.0
    bqx = 0.0
    bqy = 0.0
    for s in range(start[c], start[c + 1]):
        k = items[s]
        ax = seg[k, 0]
        ay = seg[k, 1]
        ex = seg[k, 2] - ax
        ey = seg[k, 3] - ay
        t = ((px - ax) * ex + (py - ay) * ey) / (ex * ex + ey * ey)
        if t < 0.0:
            t = 0.0
        elif t > 1.0:
            t = 1.0
        qx = ax + t * ex
        qy = ay + t * ey
        d2 = (px - qx) ** 2 + (py - qy) ** 2
        if d2 < best:
            best = d2
            bk = k
            bt = t
            bqx = qx
            bqy = qy
    if bk < 0:
        return False, 0.0, 0.0, 0.0, -1
    nseg = seg.shape[0]
    mx = normal[bk, 0]
    my = normal[bk, 1]
    if bt <= 0.0 or bt >= 1.0:
        if (bt <= 0.0 and bk == 0) or (bt >= 1.0 and bk == nseg - 1):
            if px < xlo or px > xhi:
                return False, 0.0, 0.0, 0.0, -1
        else:
            adj = bk - 1 if bt <= 0.0 else bk + 1
            mx += normal[adj, 0]
            my += normal[adj, 1]
            nm = math.sqrt(mx * mx + my * my)
            if nm > 0.0:
                mx /= nm
                my /= nm
    dxp = px - bqx
    dyp = py - bqy
    dist = math.sqrt(best)
    side = dxp * mx + dyp * my
    if bt > 0.0 and bt < 1.0:
        return True, side, mx, my, bk
    sgn = 1.0 if side >= 0.0 else -1.0
    if dist > 1e-12 * cell:
        return True, sgn * dist, sgn * dxp / dist, sgn * dyp / dist, bk
    return True, 0.0, mx, my, bk


@njit(cache=True, inline="always")
def closest_on_grid(px, py, grid):
    """`closest_on_surface` against a die's `records.DieGrid`."""
    return closest_on_surface(px, py, grid.seg, grid.normal, grid.origin, grid.cell, grid.nx,
                              grid.ny, grid.start, grid.items, grid.xlo, grid.xhi)


@njit(cache=True, parallel=True)
def die_geometry(body, dcon, grid, ux, uy, reach, prox, candidates):
    """Closest-point geometry of every particle against one rigid die.

    Parameters
    ----------
    body : records.Particles
        Reads the positions x and deformation gradients F: the contact distance is a
        material layer, so it is scaled by |F^T n| (the thickness ratio of a layer with
        current normal n).
    dcon : (N,) float array
        Contact distance of each particle in the reference configuration, m.
    grid : records.DieGrid
        The die's segment grid.
    ux, uy : float
        Die displacement since t = 0, m.
    reach : float
        A particle farther than this outside the surface is not found (the solver passes
        2h + twice the contact distance: every particle that can get a mirror image). The
        grid's cells start at its lower-left corner, so how far beyond its `SegmentGrid`
        reach a segment's bucket covers depends on where the die lies: without this cut an
        upper and a lower die find particles to different depths, the mirror images are
        chosen asymmetrically and a compressed block shears into a trapezoid.
    prox : records.Proximity, out
        found (the die is within reach), gap, nrm, deff (d_i0 |F^T n|) and curv (the die's
        curvature at the closest point) of each particle.
    candidates : (C,) int array
        The particles that can be within reach (`SegmentGrid` box); the others are not found.
    """
    x = body.x
    F = body.F
    found = prox.found
    gap = prox.gap
    nrm = prox.nrm
    deff = prox.deff
    curv = prox.curv
    found[:] = False
    for c in prange(candidates.shape[0]):  # candidates are distinct: no write conflicts
        i = candidates[c]
        f, g, a, b, k = closest_on_grid(x[i, 0] - ux, x[i, 1] - uy, grid)
        if f and g > reach:
            f = False
        found[i] = f
        gap[i] = g
        nrm[i, 0] = a
        nrm[i, 1] = b
        curv[i] = foot_curvature(x[i, 0] - ux - g * a, x[i, 1] - uy - g * b, k, grid.seg,
                                 grid.vrate, grid.vspread) if f else 0.0
        if f:
            gx = F[i, 0] * a + F[i, 2] * b
            gy = F[i, 1] * a + F[i, 3] * b
            deff[i] = dcon[i] * math.sqrt(gx * gx + gy * gy)
        else:
            deff[i] = 0.0


# Gap, in contact distances, at which a touching particle's images start to weigh in
# (`select_ghosts`).
GHOST_APPROACH = 1.75
# Gap, in contact distances, below which the images start to mirror the normal velocity: the
# images hold the body at a gap a few 1e-3 contact distances above d (they, not the penalty,
# carry the load), so the switch sits just above d; the gap closed while it ramps in is
# compressed as if touching, hence short.
GHOST_LANDING = 1.02

# Wall-normal compression, as a share of the workpiece's initial yield stress (of its shear
# modulus / 1000 when elastic), below which a particle's images are released
# (`pressed_share`): a die pushes and never pulls.
RELEASE_SHARE = 0.1
# Memory time of the friction strength against an elastic die, in kernel-support crossings
# 2h / c (`body_contact`): the shortest time the particles resolve.
FRICTION_MEMORY = 1.0
# Largest image volume ratio on a concave die (`image_jacobian`), where a conforming layer's
# images spread and the ratio grows without bound as the gap nears the radius.
IMAGE_JACOBIAN_MAX = 3.0
# Largest image fan on a concave die (`select_ghosts`): the spread images of a particle are
# split into up to this many, each of at most its own volume.
FAN_MAX = 6


@njit(cache=True, inline="always")
def pressed_share(stress, j, n0, n1, release):
    """1 while the wall-normal stress n.sigma.n at particle j (`contact_stress`) is
    compressive by `release` (Pa) or more, falling to 0 as it rises to zero: the images are
    the die's reaction, and contact carries no tension, so a part of the body that the die
    no longer presses is let go as the FEM's is."""
    snn = stress[j, 0] * n0 * n0 + 2.0 * stress[j, 2] * n0 * n1 + stress[j, 1] * n1 * n1
    return smoothstep(-snn / release)


@njit(cache=True, parallel=True)
def contact_stress(body, nb, found, gap, deff, h, kind, out):
    """The in-plane stress [xx, yy, xy] that `pressed_share` reads, at each particle within
    the images' approach of a die: the kernel (Shepard) mean over the particle and its
    neighbours, so that a single particle's stress noise (a tensile particle amid a loaded
    contact patch) does not let go of the die. Other rows of `out` are left as they are."""
    x = body.x
    stress = body.stress
    m = body.m
    rho = body.rho
    nbr = nb.nbr
    count = nb.count
    nd = found.shape[0]
    supp2 = 4.0 * h * h
    for j in prange(x.shape[0]):
        near = False
        for d in range(nd):
            if found[d, j] and gap[d, j] < GHOST_APPROACH * deff[d, j]:
                near = True
        if not near:
            continue
        w = kernel_w(0.0, h, kind) * m[j] / rho[j]
        total = w
        s0 = w * stress[j, 0]
        s1 = w * stress[j, 1]
        s2 = w * stress[j, 2]
        for kk in range(count[j]):
            k = nbr[j, kk]
            dx = x[k, 0] - x[j, 0]
            dy = x[k, 1] - x[j, 1]
            if dx * dx + dy * dy >= supp2:
                continue  # the list's skin: W = 0
            w = kernel_w(math.hypot(dx, dy), h, kind) * (m[k] / rho[k])
            total += w
            s0 += w * stress[k, 0]
            s1 += w * stress[k, 1]
            s2 += w * stress[k, 2]
        out[j, 0] = s0 / total
        out[j, 1] = s1 / total
        out[j, 2] = s2 / total


@njit(cache=True, parallel=True)
def contact_patch(F, spacing, found, gap, nrm, deff, sbar, release):
    """Per die and touching particle j (gap < GHOST_APPROACH d_j), what `select_ghosts` reads
    of it from each neighbour: half its lateral spacing along the die, its images' weight
    (approach times `pressed_share`) and its landing share; half is -1 where j does not
    touch. Once per particle, not once per pair."""
    nd, n = found.shape
    half = np.full((nd, n), -1.0)
    weight = np.zeros((nd, n))
    landing = np.zeros((nd, n))
    for j in prange(n):
        for d in range(nd):
            if not found[d, j] or gap[d, j] >= GHOST_APPROACH * deff[d, j]:
                continue
            n0 = nrm[d, j, 0]
            n1 = nrm[d, j, 1]
            gx = F[j, 0] * n0 + F[j, 2] * n1
            gy = F[j, 1] * n0 + F[j, 3] * n1
            thin = math.sqrt(gx * gx + gy * gy)
            half[d, j] = 0.5 * spacing / max(thin, 1e-12)
            landing[d, j] = smoothstep((GHOST_LANDING * deff[d, j] - gap[d, j]) / (
                (GHOST_LANDING - 1.0) * deff[d, j]))
            weight[d, j] = smoothstep((GHOST_APPROACH * deff[d, j] - gap[d, j]) / (
                (GHOST_APPROACH - 1.0) * deff[d, j])) * pressed_share(sbar, j, n0, n1, release)
    return half, weight, landing


@njit(cache=True, inline="always")
def smoothstep(u):
    """0 for u <= 0, 1 for u >= 1, 3u^2 - 2u^3 between."""
    if u >= 1.0:
        return 1.0
    if u <= 0.0:
        return 0.0
    return u * u * (3.0 - 2.0 * u)


@njit(cache=True, inline="always")
def image_jacobian(x, nbr, count, found, nrm, i, g, near):
    """Area ratio of the mirror map x -> x - 2 g n(x) at particle i: 1 - 2 g dn/ds, with the
    tangential derivative dn/ds of the die normal field (1 / radius of the offset curve,
    positive on a convex die) fitted by least squares over i's neighbours that see the same
    die. On a flat die it is 1; on a curved one the images of a conforming layer crowd
    (convex) or spread (concave), and their volume follows."""
    n0 = nrm[i, 0]
    n1 = nrm[i, 1]
    num = 0.0
    den = 0.0
    for kk in range(count[i]):
        j = nbr[i, kk]
        ex = x[j, 0] - x[i, 0]
        ey = x[j, 1] - x[i, 1]
        if not found[j] or ex * ex + ey * ey > near * near:
            continue
        # the normal lines of i and j meet at the centre of curvature, 1 / c from i:
        # c = (n_i x n_j) / ((x_j - x_i) x n_j), exact on an arc for any pair
        q = ex * nrm[j, 1] - ey * nrm[j, 0]
        sn = n1 * nrm[j, 0] - n0 * nrm[j, 1]
        num += sn * q
        den += q * q
    if num == 0.0 or den == 0.0:
        return 1.0
    jac = 1.0 - 2.0 * g * num / den
    return min(max(jac, 0.0), IMAGE_JACOBIAN_MAX)


@njit(cache=True, inline="always")
def concave_spread(g, kap):
    """Area ratio |(1 - g kap) / (1 + g kap)| of the mirror map across a point at distance g
    on a die of curvature kap < 0 (radius -1/kap), capped at FAN_MAX: it grows without bound
    as g nears the radius (beyond it, seen through the centre of curvature, the map turns
    the image over and the ratio falls again)."""
    den = abs(1.0 + g * kap)
    num = abs(1.0 - g * kap)
    if den * FAN_MAX <= num:
        return float(FAN_MAX)
    return num / den


@njit(cache=True, parallel=True)
def select_ghosts(body, nb, spacing, found, gap, nrm, deff, curv, rigid, vdie, reach, im,
                  landed_share, sbar, release):
    """Which particles get a mirror image behind a die, and of which die.

    The image is the die's reaction written as a symmetry plane, so it may only stand where
    the body touches the die: a particle gets one when it is within `reach` (2h) of the die's
    surface beyond its own contact distance and its foot point on the die lies on the contact
    patch — some touching particle j (gap < GHOST_APPROACH d_j; itself included; its data
    from `contact_patch`) is within half the
    current lateral spacing of it along the die, |t . (x_i - x_j)| <= s_j / 2 with
    s_j = spacing / |F_j^T n| (the lattice spacing stretched along the die by the layer's
    thinning, J = 1). The columns above the touching particles get images (their kernel support
    is completed next to a loaded die); the particles beside the contact edge do not: an
    image there would push them off the die across an open gap, widening the contact by up
    to 2h (and the force and bulge with it). The nearest such die wins.

    The image's weight (its volume fraction, `gw`) follows the touching particle's approach
    and its load: `pressed_share` of its wall-normal stress (the kernel mean `sbar`, up to
    `release` Pa of compression) times 1 at gap <= d_j, 0 at gap >= GHOST_APPROACH d_j, a
    smoothstep between, so a particle
    rolling onto the die (the contact patch growing by one particle at a time) brings its
    images in over a distance instead of at once (at once, the force jumps as each column
    lands). The ramp length is a regularisation: a shorter one lets the force rise in steps
    as columns land, a longer one brings images in beside the contact edge and widens the
    contact.

    The weight completes the kernel support; the velocity is mirrored only on landing. Until
    a column within 2.5 lateral spacings (this one or the next two) is within GHOST_LANDING
    d_j of the die, the images move with their own particle (the image of b has b's
    velocity: no velocity gradient, no strain before touch); the mirrored normal velocity
    ramps in (smoothstep) between GHOST_LANDING d_j and d_j. Mirroring from the first weight
    on compresses an approaching block as against a symmetry plane (the landing tests of
    tests/test_sph_landing.py). The neighbouring columns' landing counts so that a contact
    patch spreading over a curved body keeps the approach ramp at its edge.

    On a curved die the images of a conforming layer crowd (convex) or spread (concave):
    each image's volume is scaled by the mirror map's area ratio. On a convex die that ratio
    is fitted from the neighbours' normals (`image_jacobian`), which spreads the jump at a
    fillet's ends over a particle's width (on a flat, where the fit sees a concave fillet
    beside it, the ratio stays 1). On a concave die it is taken from the die's own
    curvature at the foot, J = (1 - g kappa) / (1 + g kappa) (`concave_spread`), and the
    image is split into a fan of k = round(J) images, each of volume J / k, turned about the
    foot's centre of curvature to stand J / k lateral spacings apart: one image of volume
    J would stand for a row J spacings long (the fit underestimates J there, and the
    single image leaves the force of an unresolved row). Near a concave corner the die
    behind the other faces is filled by `corner_images`.

    Parameters
    ----------
    body : records.Particles
        Reads the positions x, velocities v and deformation gradients F.
    nb : records.Neighbours
    spacing : float
        Initial spacing, m.
    found, gap, deff, curv : (D, N) arrays; nrm : (D, N, 2) — from `die_geometry` per die.
    rigid : int
        Dies 0 .. rigid - 1 are rigid, with a surface curvature (curv); the others are
        elastic particle dies, whose images keep the fitted volume ratio.
    vdie : (D, 2) float array
        Die velocities.
    reach : float
    im : records.Images, out
        gdie, gn, ggap, gvd, gw, gk, gc and gdth of each particle (see
        `passes.velocity_gradient`); gvd is the velocity the image's normal motion is
        mirrored about: the die's once landed, the particle's own before, a blend between.
    landed_share : (N,) float array, out
        That blend's die share (0 before landing, 1 landed), so a caller with a local die
        velocity (an elastic die's partner particle) blends the same way.
    sbar : (N, 3) float array
        The stress the release test reads (`contact_stress`), Pa.
    release : float
        Wall-normal compression at which the images stand in full (`pressed_share`), Pa.
    """
    x = body.x
    v = body.v
    F = body.F
    nbr = nb.nbr
    count = nb.count
    gdie = im.gdie
    gn = im.gn
    ggap = im.ggap
    gvd = im.gvd
    gw = im.gw
    gk = im.gk
    nd = found.shape[0]
    n = nbr.shape[0]
    half, weight, landing = contact_patch(F, spacing, found, gap, nrm, deff, sbar, release)
    for i in prange(n):
        best = -1
        bg = 1e300
        bw = 0.0
        bl = 0.0
        for d in range(nd):
            if not found[d, i] or gap[d, i] - deff[d, i] > reach or gap[d, i] <= 0.0:
                continue
            touch = False
            wmax = 0.0
            landed = 0.0
            for kk in range(count[i] + 1):
                j = nbr[i, kk] if kk < count[i] else np.int64(i)
                if half[d, j] < 0.0:
                    continue
                off = abs(-(x[i, 0] - x[j, 0]) * nrm[d, j, 1]
                          + (x[i, 1] - x[j, 1]) * nrm[d, j, 0])
                if off <= 5.0 * half[d, j] and landing[d, j] > landed:
                    landed = landing[d, j]  # this or the next column has landed
                if off <= half[d, j]:
                    touch = True
                    if weight[d, j] > wmax:
                        wmax = weight[d, j]
            if touch and gap[d, i] < bg:
                bg = gap[d, i]
                best = d
                bw = wmax
                bl = landed
        gdie[i] = best
        landed_share[i] = bl
        if best >= 0:
            gn[i, 0] = nrm[best, i, 0]
            gn[i, 1] = nrm[best, i, 1]
            ggap[i] = gap[best, i]
            if bl >= 1.0:
                gvd[i, 0] = vdie[best, 0]
                gvd[i, 1] = vdie[best, 1]
            else:
                gvd[i, 0] = v[i, 0] + bl * (vdie[best, 0] - v[i, 0])
                gvd[i, 1] = v[i, 1] + bl * (vdie[best, 1] - v[i, 1])
            gx = F[i, 0] * gn[i, 0] + F[i, 2] * gn[i, 1]
            gy = F[i, 1] * gn[i, 0] + F[i, 3] * gn[i, 1]
            thin = max(math.sqrt(gx * gx + gy * gy), 1e-12)
            kap = curv[best, i]
            if kap < 0.0:
                jac = concave_spread(ggap[i], kap)
                k = max(1, int(jac + 0.5))
                gw[i] = bw * jac / k
                # the fan's images J / k lateral spacings apart on the image's arc about
                # the foot's centre of curvature (1 / |kap| from it on the body side)
                cx = x[i, 0] - (ggap[i] + 1.0 / kap) * gn[i, 0]
                cy = x[i, 1] - (ggap[i] + 1.0 / kap) * gn[i, 1]
                arc = math.hypot(x[i, 0] - cx, x[i, 1] - cy) + 2.0 * ggap[i]
                gk[i] = put_fan(im, i, 0, x[i, 0], x[i, 1], cx, cy, gn[i, 0], gn[i, 1],
                                ggap[i], gw[i], k, jac * spacing / thin / (k * arc))
            else:
                # the nearest neighbours along the die: the curvature is local, within 1.1
                # of the current spacing along it (the fit over 2h smears a fillet into its
                # flats); a flat foot beside a concave fillet keeps its own volume
                near = 1.1 * spacing / thin
                jac = image_jacobian(x, nbr, count, found[best], nrm[best], i, ggap[i], near)
                gw[i] = bw * (min(jac, 1.0) if best < rigid else jac)
                gk[i] = put_fan(im, i, 0, x[i, 0], x[i, 1], 0.0, 0.0, gn[i, 0], gn[i, 1],
                                ggap[i], gw[i], 1, 0.0)
        else:
            ggap[i] = 0.0
            gw[i] = 0.0
            gk[i] = 0


@njit(cache=True, inline="always")
def put_fan(im, i, start, px, py, cx, cy, n0, n1, g, w, k, dth):
    """Write k images of particle i into its slots from `start` (as many as fit): its mirror
    image (from its position p) across the plane at distance g with normal n, turned about
    (cx, cy) by
    (q - (k - 1) / 2) dth for q < k, each mirroring about the normal turned with it, each of
    weight w. Returns the slots now used."""
    k = min(k, IMAGE_SLOTS - start)
    for q in range(k):
        s = start + q
        if k == 1:
            im.goff[s, i, 0] = -(2.0 * g * n0)
            im.goff[s, i, 1] = -(2.0 * g * n1)
            im.gsn[s, i, 0] = n0
            im.gsn[s, i, 1] = n1
        else:
            a = (q - 0.5 * (k - 1)) * dth
            ca = math.cos(a)
            sa = math.sin(a)
            p0 = px - 2.0 * g * n0 - cx
            p1 = py - 2.0 * g * n1 - cy
            im.goff[s, i, 0] = cx + ca * p0 - sa * p1 - px
            im.goff[s, i, 1] = cy + sa * p0 + ca * p1 - py
            im.gsn[s, i, 0] = ca * n0 - sa * n1
            im.gsn[s, i, 1] = sa * n0 + ca * n1
        im.gsw[s, i] = w
    return start + k


@njit(cache=True, inline="always")
def line_touch(x, F, sbar, spacing, found, deff, i, nbr, count, fx, fy, m0, m1, window,
               release):
    """Approach weight of the die face through f with normal m near particle i: the largest
    `select_ghosts` ramp over i and its neighbours within `window` lateral spacings of f
    along the face, by their distance to the face's line and their load on it
    (`pressed_share`)."""
    w = 0.0
    for kk in range(count[i] + 1):
        j = nbr[i, kk] if kk < count[i] else np.int64(i)
        if not found[j]:
            continue
        ex = x[j, 0] - fx
        ey = x[j, 1] - fy
        gx = F[j, 0] * m0 + F[j, 2] * m1
        gy = F[j, 1] * m0 + F[j, 3] * m1
        lateral = spacing / max(math.sqrt(gx * gx + gy * gy), 1e-12)
        if abs(-ex * m1 + ey * m0) > window * lateral:
            continue
        g = ex * m0 + ey * m1
        if g > 0.0 and g < GHOST_APPROACH * deff[j]:
            w = max(w, smoothstep((GHOST_APPROACH * deff[j] - g)
                                  / ((GHOST_APPROACH - 1.0) * deff[j]))
                    * pressed_share(sbar, j, m0, m1, release))
    return w


@njit(cache=True, parallel=True)
def corner_images(body, nb, spacing, found, deff, grid, ux, uy, die, reach, im, sbar,
                  release):
    """Images of the particles near a rigid die's concave corners across its other faces.

    A particle's mirror image (`select_ghosts`) fills the die behind its own face. Near a
    concave corner the die behind the other face, and the wedge behind the corner, are
    filled by nobody: each particle b there also gets the image 2 f - b for every other
    critical point f of its distance to the surface within `reach` (the perpendicular foot
    on another face, and the corner itself where that distance has a maximum), kept when
    f is also the image's own closest surface point (the image lies in the part of the die
    that f is the nearest surface of; on a sharp right-angled corner these are the method
    of images' second and third images). Its weight is the approach ramp of that face (the
    corner's: the lesser of its two faces'), so a face the body does not yet touch gets no
    image; on a curved stretch it is a fan as in `select_ghosts`.

    Parameters
    ----------
    body, nb : the workpiece's records.Particles and records.Neighbours.
    spacing : float
    found, deff : (N,) arrays of this die (`die_geometry`).
    grid : records.DieGrid
    ux, uy : float
        The die's displacement, m.
    die : int
        The die's index in the images (gdie).
    reach : float
    im : records.Images, in and out: the slots after gk of this die's imaged particles.
    sbar, release : the release test's stress and scale, as for `select_ghosts`.
    """
    x = body.x
    F = body.F
    nbr = nb.nbr
    count = nb.count
    seg = grid.seg
    normal = grid.normal
    nseg = seg.shape[0]
    tol = 0.05 * spacing
    for i in prange(x.shape[0]):
        if im.gdie[i] != die or im.gk[i] >= IMAGE_SLOTS:
            continue
        px = x[i, 0] - ux
        py = x[i, 1] - uy
        ci = int((px - grid.origin[0]) / grid.cell)
        cj = int((py - grid.origin[1]) / grid.cell)
        if ci < 0 or cj < 0 or ci >= grid.nx or cj >= grid.ny:
            continue
        c = ci + grid.nx * cj
        n0 = im.gn[i, 0]
        n1 = im.gn[i, 1]
        # the images so far (their positions, die frame; the mirror image itself before its
        # fan) against duplicates: between two chords of a sampled arc the distance has a
        # maximum next to the foot, whose image is the mirror image again
        kept0 = np.empty(IMAGE_SLOTS + 1)
        kept1 = np.empty(IMAGE_SLOTS + 1)
        kept0[0] = px - 2.0 * im.ggap[i] * n0
        kept1[0] = py - 2.0 * im.ggap[i] * n1
        nk = 1
        for q in range(im.gk[i]):
            kept0[nk] = px + im.goff[q, i, 0]
            kept1[nk] = py + im.goff[q, i, 1]
            nk += 1
        for s in range(grid.start[c], grid.start[c + 1]):
            if im.gk[i] >= IMAGE_SLOTS:
                break
            k = grid.items[s]
            ax = seg[k, 0]
            ay = seg[k, 1]
            ex = seg[k, 2] - ax
            ey = seg[k, 3] - ay
            ll = ex * ex + ey * ey
            for corner in range(2):
                if corner == 0:
                    # the perpendicular foot on segment k, another face than the particle's
                    t = ((px - ax) * ex + (py - ay) * ey) / ll
                    if t < 0.0 or t > 1.0:
                        continue
                    m0 = normal[k, 0]
                    m1 = normal[k, 1]
                    if m0 * n0 + m1 * n1 > 0.9:
                        continue
                    fx = ax + t * ex
                    fy = ay + t * ey
                    if (px - fx) * m0 + (py - fy) * m1 <= 0.0:
                        continue
                    kap = foot_curvature(fx, fy, k, seg, grid.vrate, grid.vspread)
                else:
                    # the corner at the segment's end: a maximum of the distance there
                    if k + 1 >= nseg or grid.vturn[k + 1] >= 0.0:
                        continue
                    fx = seg[k, 2]
                    fy = seg[k, 3]
                    if (fx - px) * ex + (fy - py) * ey <= 0.0:
                        continue
                    if ((fx - px) * (seg[k + 1, 2] - fx) + (fy - py) * (seg[k + 1, 3] - fy)
                            >= 0.0):
                        continue
                    kap = grid.vrate[k + 1] if grid.vrate[k + 1] < 0.0 else -np.inf
                dist = math.hypot(px - fx, py - fy)
                if dist > reach or dist == 0.0:
                    continue
                if corner == 1:
                    m0 = (px - fx) / dist
                    m1 = (py - fy) / dist
                yx = 2.0 * fx - px
                yy = 2.0 * fy - py
                dup = False
                for q in range(nk):
                    if (kept0[q] - yx) ** 2 + (kept1[q] - yy) ** 2 < (0.3 * spacing) ** 2:
                        dup = True
                if dup:
                    continue
                # the image must lie where f is the die's nearest surface point
                ok, depth, qn0, qn1, _ = closest_on_grid(yx, yy, grid)
                if not ok or depth >= 0.0 or math.hypot(yx - depth * qn0 - fx,
                                                       yy - depth * qn1 - fy) > tol:
                    continue
                if corner == 0:
                    w = line_touch(x, F, sbar, spacing, found, deff, i, nbr, count, fx + ux,
                                   fy + uy, m0, m1, 0.5, release)
                else:
                    w = min(line_touch(x, F, sbar, spacing, found, deff, i, nbr, count,
                                       fx + ux, fy + uy, normal[k, 0], normal[k, 1], 1.0,
                                       release),
                            line_touch(x, F, sbar, spacing, found, deff, i, nbr, count,
                                       fx + ux, fy + uy, normal[k + 1, 0], normal[k + 1, 1],
                                       1.0, release))
                if w <= 0.0 or nk > IMAGE_SLOTS:
                    continue
                kept0[nk] = yx
                kept1[nk] = yy
                nk += 1
                jac = 1.0
                kf = 1
                cx = 0.0
                cy = 0.0
                dth = 0.0
                if kap < 0.0 and kap > -np.inf:
                    jac = concave_spread(dist, kap)
                    kf = max(1, int(jac + 0.5))
                    if kf > 1:
                        cx = fx - m0 / kap
                        cy = fy - m1 / kap
                        gx = F[i, 0] * m0 + F[i, 2] * m1
                        gy = F[i, 1] * m0 + F[i, 3] * m1
                        lateral = spacing / max(math.sqrt(gx * gx + gy * gy), 1e-12)
                        dth = jac * lateral / (kf * math.hypot(yx - cx, yy - cy))
                first = im.gk[i]
                last = put_fan(im, i, first, px, py, cx, cy, m0, m1, dist, w * jac / kf, kf,
                               dth)
                # a fan's images off the curved stretch (past its ends) lie where another
                # face is the nearest: they are not this foot's, drop them
                used = first
                for q in range(first, last):
                    ok, depth, qn0, qn1, _ = closest_on_grid(px + im.goff[q, i, 0],
                                                             py + im.goff[q, i, 1], grid)
                    if not ok or depth >= 0.0 or \
                            qn0 * im.gsn[q, i, 0] + qn1 * im.gsn[q, i, 1] < 0.95:
                        continue
                    im.goff[used, i, 0] = im.goff[q, i, 0]
                    im.goff[used, i, 1] = im.goff[q, i, 1]
                    im.gsn[used, i, 0] = im.gsn[q, i, 0]
                    im.gsn[used, i, 1] = im.gsn[q, i, 1]
                    im.gsw[used, i] = im.gsw[q, i]
                    used += 1
                im.gk[i] = used


@njit(cache=True)
def mark_image_neighbours(nb, im):
    """gnear: whether the particle or one of its neighbours has an image, so the passes
    sweep for images only where there are some. Scattered from the few particles with an
    image over their rows (the table is symmetric), not gathered over every row."""
    gnear = im.gnear
    gdie = im.gdie
    nbr = nb.nbr
    count = nb.count
    gnear[:] = False
    for i in range(count.shape[0]):
        if gdie[i] >= 0:
            gnear[i] = True
            for kk in range(count[i]):
                gnear[nbr[i, kk]] = True


@njit(cache=True)
def total_force(f):
    """Sum over particles of an (N, 2) force array, N/m (a plain loop: numpy's reduction
    along the long axis of so narrow an array is the slower one)."""
    sx = 0.0
    sy = 0.0
    for i in range(f.shape[0]):
        sx += f[i, 0]
        sy += f[i, 1]
    return np.array([sx, sy])


@njit(cache=True, inline="always")
def coulomb_return(ftx, fty, rvx, rvy, vn, nxv, nyv, kt, dt, cap):
    """Stick-spring trial traction, kept tangential and returned onto |f_t| <= cap.

    Returns the new traction and whether the point sticks (trial inside the cone).
    """
    tx = ftx - kt * (rvx - vn * nxv) * dt
    ty = fty - kt * (rvy - vn * nyv) * dt
    tn = tx * nxv + ty * nyv
    tx -= tn * nxv
    ty -= tn * nyv
    mag = math.sqrt(tx * tx + ty * ty)
    if mag > cap:
        if mag > 0.0:
            tx *= cap / mag
            ty *= cap / mag
        return tx, ty, False
    return tx, ty, True


@njit(cache=True)
def penalty_contact(body, prox, vx, vy, law, dt, ft, fg):
    """Penalty contact of one body with one rigid die; adds the contact forces into body.fc.

    Parameters
    ----------
    body : records.Particles
        Reads the velocities v and masses m; adds this die's part of the contact force on
        each particle into fc (N/m).
    prox : records.Proximity
        This die's geometry from `die_geometry`.
    vx, vy : float
        Die velocity, m/s.
    law : records.ContactLaw
        Penalty stiffness, damping, Coulomb coefficient, stick stiffness, friction on/off;
        each particle's springs are scaled by m_i / m_cell.
    dt : float
        Time step (stick-spring increment).
    ft : (N, 2) float array, in/out
        Tangential force state of each particle against this die.
    fg : (N, 2) float array
        Force of this die's mirror images on each particle (zeros without images). The images
        carry most of the die's normal load, spread over the particles within 2h of it, so
        friction acts where the normal load acts: on every particle with f_n + fg . n > 0,
        capped at mu (f_n + fg . n).

    Returns
    -------
    tuple
        (Fx, Fy) total force on the particles from this die (N/m), number in contact,
        number sticking, the largest penetration d_i - gap of a touching particle (m: how far
        the particle body's face is pressed past the die surface), index of a particle
        inside the die (-1 if none), its gap (m).
    """
    v = body.v
    m = body.m
    fc = body.fc
    found = prox.found
    gap = prox.gap
    nrm = prox.nrm
    deff = prox.deff
    k = law.k
    zeta = law.zeta
    mu = law.mu
    kt = law.kt
    friction = law.friction
    m_cell = law.m_cell
    n = v.shape[0]
    fx_tot = 0.0
    fy_tot = 0.0
    ncon = 0
    nstick = 0
    bad = -1
    bad_gap = 0.0
    pen = 0.0
    for i in range(n):
        if not found[i]:
            if friction:
                ft[i, 0] = 0.0
                ft[i, 1] = 0.0
            continue
        si = m[i] / m_cell
        ki = k * si
        g = gap[i]
        nxv = nrm[i, 0]
        nyv = nrm[i, 1]
        touching = g < deff[i]
        rvx = v[i, 0] - vx
        rvy = v[i, 1] - vy
        vn = rvx * nxv + rvy * nyv
        fn = 0.0
        if touching:
            if g < 0.0 and bad < 0:
                bad = i
                bad_gap = g
            if deff[i] - g > pen:
                pen = deff[i] - g
            fn = ki * (deff[i] - g) - 2.0 * zeta * math.sqrt(ki * m[i]) * vn
            if fn < 0.0:
                fn = 0.0
            ncon += 1
        fxi = fn * nxv
        fyi = fn * nyv
        if friction:
            load = fn + max(fg[i, 0] * nxv + fg[i, 1] * nyv, 0.0)
            if load <= 0.0:
                ft[i, 0] = 0.0
                ft[i, 1] = 0.0
            else:
                tx, ty, stuck = coulomb_return(ft[i, 0], ft[i, 1], rvx, rvy, vn, nxv, nyv,
                                               kt * si, dt, mu * load)
                if stuck and touching:
                    nstick += 1
                ft[i, 0] = tx
                ft[i, 1] = ty
                fxi += tx
                fyi += ty
        if fxi == 0.0 and fyi == 0.0:
            continue
        fc[i, 0] += fxi
        fc[i, 1] += fyi
        fx_tot += fxi
        fy_tot += fyi
    return fx_tot, fy_tot, ncon, nstick, pen, bad, bad_gap


@njit(cache=True)
def inside_any(x, grid, ux, uy):
    """Signed gaps of the points x (N, 2) to one die (`records.DieGrid`) displaced by
    (ux, uy), for diagnostics and tests: nan where out of reach."""
    n = x.shape[0]
    out = np.full(n, np.nan)
    for i in range(n):
        found, gap, a, b, _ = closest_on_grid(x[i, 0] - ux, x[i, 1] - uy, grid)
        if found:
            out[i] = gap
    return out


@njit(cache=True)
def body_contact(work, die, surf, prox, partner, share, law, dt, ft, fg, strength, relax):
    """Penalty contact of the workpiece with a particle die body (same laws as a rigid die),
    on the geometry of `body_geometry` (the same step's positions).

    Each workpiece particle i meets the die surface interpolated between its two partners
    (`body_geometry`), the die body's surface particles j and q with shares 1 - tau and tau.
    Normal force f_n = max(0, k_ij (d_i - g) - 2 zeta sqrt(k_ij m_i) v_n) with v_n the normal
    velocity relative to the die there (v_j, v_q blended by the shares) and
    k_ij = k min(m_i / m_cell, m_die / m_cell_die), m_die blended alike; Coulomb stick spring
    (k_t scaled alike) relative to the same velocity, capped at the friction strength s_i;
    f on i, -f on the die split between j and q by the shares.
    The strength follows mu (f_n + images' normal load), the load of a rigid die's cap (the
    images carry most of it), with a fading memory, s += relax (mu load - s): steady sliding
    with Coulomb friction between two elastic solids is ill-posed, its disturbances growing
    the faster the shorter their wavelength, and a strength with a fading memory of the
    normal stress makes it well-posed (Ranjith & Rice 2001, JMPS 49). With the instantaneous
    cap a block sliding between elastic steel dies at mu = 0.3 went unstable at the default
    step. The memory time is FRICTION_MEMORY kernel-support crossings 2h / c (the solver's
    `relax` = 1 - exp(-dt / that)), so any loading slower than the particles resolve sees
    Coulomb's law. Every image force on a
    workpiece particle (fg) is the die's reaction too and goes, reversed, to the particle's
    partners alike (to the nearest surface particle where it has none), so the two bodies'
    momentum changes only by the drive.

    Parameters
    ----------
    work : records.Particles
        The workpiece: reads x, v, m; adds the contact forces into fc.
    die : records.Particles
        The die body: reads x, v; adds the reactions into fc.
    surf : records.Surface
        The die body's surface particles (idx, n0, dcon).
    prox : records.Proximity
        This die's geometry from `body_geometry`.
    partner : (N, 2) int64 array
        Each workpiece particle's two surface particles (die body indices; the same one
        twice, with share 0, at the surface's end; -1 for none).
    share : (N,) float array
        The second partner's share tau.
    law : records.ContactLaw
    dt : float
        Time step (stick-spring increment).
    ft : (N, 2) float array, in/out
        Tangential force state of each workpiece particle against this die.
    fg : (N, 2) float array
        Force of this die's mirror images on each workpiece particle (zeros without images).
    strength : (N,) float array, in/out
        Friction strength of each workpiece particle against this die (N/m).
    relax : float
        Its relaxation towards mu times the normal load in this step, in (0, 1].

    Returns
    -------
    tuple
        (Fx, Fy) total force on the workpiece from the die (images included), number in
        contact, number sticking, largest penetration d_i - g (m), a workpiece particle whose
        centre crossed the die surface (-1 if none), its gap (m).
    """
    xw = work.x
    vw = work.v
    mw = work.m
    fcw = work.fc
    xs = die.x
    vs = die.v
    fcs = die.fc
    sidx = surf.idx
    found = prox.found
    gap = prox.gap
    nrm = prox.nrm
    deff = prox.deff
    k = law.k
    zeta = law.zeta
    mu = law.mu
    kt = law.kt
    friction = law.friction
    m_cell = law.m_cell
    m_cell_die = law.m_cell_die
    ms = die.m
    n = xw.shape[0]
    fx_tot = 0.0
    fy_tot = 0.0
    ncon = 0
    nstick = 0
    bad = -1
    bad_gap = 0.0
    pen = 0.0
    for i in range(n):
        gxi = fg[i, 0]
        gyi = fg[i, 1]
        j = partner[i, 0]
        q = partner[i, 1]
        tau = share[i]
        if gxi != 0.0 or gyi != 0.0:
            if j < 0:
                j = nearest_surface_particle(xw[i, 0], xw[i, 1], xs, sidx)
                q = j
            fcs[j, 0] -= (1.0 - tau) * gxi
            fcs[j, 1] -= (1.0 - tau) * gyi
            fcs[q, 0] -= tau * gxi
            fcs[q, 1] -= tau * gyi
            fx_tot += gxi
            fy_tot += gyi
        if not found[i]:
            if friction:
                ft[i, 0] = 0.0
                ft[i, 1] = 0.0
                strength[i] = 0.0
            continue
        si = min(mw[i] / m_cell, (ms[j] + tau * (ms[q] - ms[j])) / m_cell_die)
        ki = k * si
        g = gap[i]
        nxv = nrm[i, 0]
        nyv = nrm[i, 1]
        di = deff[i]
        touching = g < di
        rvx = vw[i, 0] - vs[j, 0] - tau * (vs[q, 0] - vs[j, 0])
        rvy = vw[i, 1] - vs[j, 1] - tau * (vs[q, 1] - vs[j, 1])
        vn = rvx * nxv + rvy * nyv
        fn = 0.0
        if touching:
            if g < 0.0 and bad < 0:
                bad = i
                bad_gap = g
            if di - g > pen:
                pen = di - g
            fn = ki * (di - g) - 2.0 * zeta * math.sqrt(ki * mw[i]) * vn
            if fn < 0.0:
                fn = 0.0
            ncon += 1
        fxi = fn * nxv
        fyi = fn * nyv
        if friction:
            load = fn + max(gxi * nxv + gyi * nyv, 0.0)
            if load <= 0.0:
                ft[i, 0] = 0.0
                ft[i, 1] = 0.0
                strength[i] = 0.0
            else:
                strength[i] += relax * (mu * load - strength[i])
                tx, ty, stuck = coulomb_return(ft[i, 0], ft[i, 1], rvx, rvy, vn, nxv, nyv,
                                               kt * si, dt, strength[i])
                if stuck and touching:
                    nstick += 1
                ft[i, 0] = tx
                ft[i, 1] = ty
                fxi += tx
                fyi += ty
        if fxi == 0.0 and fyi == 0.0:
            continue
        fcw[i, 0] += fxi
        fcw[i, 1] += fyi
        fcs[j, 0] -= (1.0 - tau) * fxi
        fcs[j, 1] -= (1.0 - tau) * fyi
        fcs[q, 0] -= tau * fxi
        fcs[q, 1] -= tau * fyi
        fx_tot += fxi
        fy_tot += fyi
    return fx_tot, fy_tot, ncon, nstick, pen, bad, bad_gap


@njit(cache=True, inline="always")
def nearest_surface_particle(px, py, xs, sidx):
    """Index (die body) of the surface particle nearest to (px, py), no distance limit."""
    best = 1e300
    jb = sidx[0]
    for s in range(sidx.shape[0]):
        j = sidx[s]
        d2 = (px - xs[j, 0]) ** 2 + (py - xs[j, 1]) ** 2
        if d2 < best:
            best = d2
            jb = j
    return jb


def surface_neighbours(xs: np.ndarray, n0: np.ndarray, spacing: float) -> np.ndarray:
    """For each surface particle (reference positions xs (S, 2), outward normals n0), the
    nearest other surface particle behind and ahead along its tangent (-n0y, n0x), within
    1.5 spacings and half a spacing of its tangent line: (S, 2) positions in the list, -1
    where the surface ends."""
    side = np.full((len(xs), 2), -1, np.int64)
    for s in range(len(xs)):
        e = xs - xs[s]
        along = -e[:, 0] * n0[s, 1] + e[:, 1] * n0[s, 0]
        across = np.abs(e[:, 0] * n0[s, 0] + e[:, 1] * n0[s, 1])
        dist = np.hypot(e[:, 0], e[:, 1])
        for k, sign in enumerate((-1.0, 1.0)):
            ok = (sign * along > 1e-9 * spacing) & (across <= 0.5 * spacing) & (
                dist <= 1.5 * spacing)
            if ok.any():
                side[s, k] = int(np.flatnonzero(ok)[np.argmin(dist[ok])])
    return side


@njit(cache=True, inline="always")
def surface_point(xs, Fs, sidx, n0, ds, s):
    """The die surface at surface particle s (list position): its current outward normal
    F^-T n0 (normalised), and the point x_j + d_j n_j, d_j = ds |F^T n|: the die body's
    surface sits its contact distance in front of the particle."""
    j = sidx[s]
    a = n0[s, 0]
    b = n0[s, 1]
    det = Fs[j, 0] * Fs[j, 3] - Fs[j, 1] * Fs[j, 2]
    px = (Fs[j, 3] * a - Fs[j, 2] * b) / det
    py = (-Fs[j, 1] * a + Fs[j, 0] * b) / det
    ln = math.sqrt(px * px + py * py)
    px /= ln
    py /= ln
    gx = Fs[j, 0] * px + Fs[j, 2] * py
    gy = Fs[j, 1] * px + Fs[j, 3] * py
    dj = ds[s] * math.sqrt(gx * gx + gy * gy)
    return xs[j, 0] + dj * px, xs[j, 1] + dj * py, px, py


@njit(cache=True, inline="always")
def chord_foot(ax, ay, cx, cy, nx, ny, dx, dy):
    """The share tau at which the normal n + tau d, blended along the chord c from a surface
    point to its neighbour, passes through the particle at a from that point:
    (a - tau c) x (n + tau d) = 0, the root that tends to the flat answer as d -> 0 (so the
    foot and normal are continuous where the particle passes from one chord to the next)."""
    qa = -(cx * dy - cy * dx)
    qb = ax * dy - ay * dx - (cx * ny - cy * nx)
    qc = ax * ny - ay * nx
    disc = qb * qb - 4.0 * qa * qc
    if disc < 0.0:
        disc = 0.0
    den = qb + math.copysign(math.sqrt(disc), qb)
    if den == 0.0:
        return 0.0
    return -2.0 * qc / den


@njit(cache=True)
def body_geometry(work, dw, die, surf, reach, search, prox, partner, share):
    """Gaps, normals and contact distances of the workpiece particles to a particle die body,
    for its contact (`body_contact`) and the mirror images (`select_ghosts`).

    A workpiece particle's partners are the die body's nearest surface particle j within
    `search` (centre to centre) and j's neighbour along the surface on the particle's side
    (`surface_neighbours`) whose chord holds the particle's foot. The die surface is
    interpolated between the two: at each, the point x + d n (n = F^-T n0 normalised, out of
    the die, d = ds |F^T n|); along the chord point and normal are the blends (1 - tau, tau)
    of the two, and the particle's foot is where the blended normal passes through it
    (`chord_foot`), so gap and normal are continuous as a particle passes from one partner to
    the next. (The plane of j alone jumps there, and a body whose lattice sits midway between
    the die's surface particles, a tie at every particle, was pushed sideways by the
    tie-breaking: a frictionless disk slid off the axis between elastic plates.)

    As against a rigid die (`die_geometry`), the die is found when g <= `reach` (the solver
    passes the rigid dies' reach, 2h + twice the contact distance, so elastic dies reach the
    same particles); `search` must cover that reach plus the surface particle's contact
    distance and half the surface row's spacing. Arguments as `body_contact`; `dw` the
    workpiece particles' reference contact distances; the result in `prox`
    (records.Proximity), `partner` ((N, 2) die body indices: j twice, share 0, where the
    surface ends; -1 when no surface particle is within `search`; kept also where
    g > reach) and `share` (tau, the second partner's weight)."""
    xw = work.x
    Fw = work.F
    xs = die.x
    Fs = die.F
    sidx = surf.idx
    n0 = surf.n0
    ds = surf.dcon
    side = surf.side
    found = prox.found
    gap = prox.gap
    nrm = prox.nrm
    deff = prox.deff
    n = xw.shape[0]
    ns = sidx.shape[0]
    r2 = search * search
    for i in range(n):
        best = r2
        sb = -1
        for s in range(ns):
            j = sidx[s]
            ex = xw[i, 0] - xs[j, 0]
            ey = xw[i, 1] - xs[j, 1]
            if ex > search or ex < -search or ey > search or ey < -search:
                continue
            d2 = ex * ex + ey * ey
            if d2 < best:
                best = d2
                sb = s
        share[i] = 0.0
        if sb < 0:
            found[i] = False
            partner[i, 0] = -1
            partner[i, 1] = -1
            deff[i] = 0.0
            continue
        qx, qy, px, py = surface_point(xs, Fs, sidx, n0, ds, sb)
        partner[i, 0] = sidx[sb]
        partner[i, 1] = sidx[sb]
        tau = -1.0
        rx = ry = mx = my = 0.0
        sq = -1
        for k in (1, 0):  # the chord ahead, else the one behind, that holds the foot
            if tau < 0.0 and side[sb, k] >= 0:
                sq = side[sb, k]
                rx, ry, mx, my = surface_point(xs, Fs, sidx, n0, ds, sq)
                tau = chord_foot(xw[i, 0] - qx, xw[i, 1] - qy, rx - qx, ry - qy, px, py,
                                 mx - px, my - py)
        if tau > 0.0:
            tau = min(tau, 1.0)
            qx += tau * (rx - qx)
            qy += tau * (ry - qy)
            px += tau * (mx - px)
            py += tau * (my - py)
            ln = math.sqrt(px * px + py * py)
            px /= ln
            py /= ln
            partner[i, 1] = sidx[sq]
            share[i] = tau
        g = (xw[i, 0] - qx) * px + (xw[i, 1] - qy) * py
        gap[i] = g
        nrm[i, 0] = px
        nrm[i, 1] = py
        if g > reach:
            found[i] = False
            deff[i] = 0.0
            continue
        found[i] = True
        gx = Fw[i, 0] * px + Fw[i, 2] * py
        gy = Fw[i, 1] * px + Fw[i, 3] * py
        deff[i] = dw[i] * math.sqrt(gx * gx + gy * gy)
