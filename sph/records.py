"""Records that the compiled kernels take instead of long lists of arrays.

A record is a numba `structref` holding references to a body's existing arrays (no copies):
the kernels read and write through it, Python code keeps using the arrays themselves. A
structref is typed from its proxy object's stored type, so passing one costs about as much as
passing one array, where a named tuple of arrays is typed field by field on every call. Each
record is built once (a body's state at set-up, its neighbour table at each rebuild) by a
cached compiled constructor. The fields have fixed types: C-contiguous float64 arrays unless
noted.

Material and contact constants are plain named tuples of scalars (`MaterialParameters`,
`ContactLaw`), cheap to type and built once per run.

The kernels take a record's fields into locals one statement each, before their loops: a
tuple assignment (`a, b = rec.a, rec.b`) ahead of a prange loop lost the loop's writes to
one of the arrays (numba 0.68).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit, types
from numba.experimental import structref

F1 = types.Array(types.float64, 1, "C")
F2 = types.Array(types.float64, 2, "C")
F3 = types.Array(types.float64, 3, "C")
# Images a particle may have (`Images.gk`): a fan of up to contact.FAN_MAX mirror images and
# the images across a concave corner's other faces.
IMAGE_SLOTS = 10
I1 = types.Array(types.int64, 1, "C")
I2 = types.Array(types.int64, 2, "C")
B1 = types.Array(types.boolean, 1, "C")


@structref.register
class ParticlesType(types.StructRef):
    pass


@structref.register
class NeighboursType(types.StructRef):
    pass


@structref.register
class ImagesType(types.StructRef):
    pass


@structref.register
class DieGridType(types.StructRef):
    pass


@structref.register
class ProximityType(types.StructRef):
    pass


@structref.register
class SurfaceType(types.StructRef):
    pass


class Particles(structref.StructRefProxy):
    """The state arrays of one particle body (N particles).

    Fields
    ------
    x, v : (N, 2)
        Positions (m) and velocities (m/s).
    m, rho : (N,)
        Masses (kg per m of thickness) and densities (kg/m^3).
    X0 : (N, 2)
        Reference positions, m.
    stress : (N, 4)
        Cauchy stress [xx, yy, xy, zz], Pa, tension positive.
    eqps : (N,)
        Equivalent plastic strain.
    F : (N, 4)
        Deformation gradient [xx, xy, yx, yy].
    L : (N, 4)
        Velocity gradient [dvx/dx, dvx/dy, dvy/dx, dvy/dy], 1/s.
    B : (N, 3)
        Kernel-correction matrix [xx, xy, yy].
    T : (N, 4)
        Stress flux sigma B / rho for the momentum pass.
    R : (N, 3)
        Artificial stress [xx, yy, xy].
    a_phys, a_num : (N, 2)
        Accelerations from the stress and from the numerical terms, m/s^2.
    fc : (N, 2)
        Contact forces, N/m.
    """


class Neighbours(structref.StructRefProxy):
    """One body's neighbour table (K entries per row) and the pass-1 factors per entry.

    Fields
    ------
    nbr : (N, K) int64
        Neighbour indices; the first count[i] of row i are valid.
    count : (N,) int64
    grad : (N, K)
        g_ij = W'(r_ij) / r_ij (0 outside the support).
    art_factor : (N, K)
        (W(r_ij) / W(spacing))^n for the artificial stress.
    """


class Images(structref.StructRefProxy):
    """Mirror images of the particles behind the dies they touch (`contact.select_ghosts`).

    Fields
    ------
    gdie : (N,) int64
        Die of each particle's image, -1 for none.
    gn : (N, 2)
        Die normal at the particle's closest point.
    ggap : (N,)
        The particle's gap to that die, m (the image sits at x - 2 gap n).
    gvd : (N, 2)
        That die's velocity, m/s.
    gw : (N,)
        Weight (volume fraction) of each of the particle's images.
    gk : (N,) int64
        Number of images of the particle (slots 0 .. gk - 1 of the three below): its mirror
        image, a fan of them where a concave die spreads it, and images across the die's
        other faces near a concave corner (`contact.select_ghosts`, `contact.corner_images`).
    goff : (IMAGE_SLOTS, N, 2)
        Each image's position relative to the particle, m (slot-major: the slot-0 images
        of neighbouring particles share cache lines).
    gsn : (IMAGE_SLOTS, N, 2)
        The die normal each image is mirrored about (Q = I - 2 n n^T).
    gsw : (IMAGE_SLOTS, N)
        Each image's weight (volume fraction).
    gnear : (N,) bool
        The particle or one of its neighbours has an image (`contact.mark_image_neighbours`):
        the passes skip the image sweep of the others.
    Lg : (N, 4)
        The images' part of the velocity gradient.
    fg : (D, N, 2)
        Force on each particle from the images of die d, N/m.
    """


class DieGrid(structref.StructRefProxy):
    """A rigid die's surface segments binned into square cells (`contact.SegmentGrid`).

    Fields
    ------
    seg : (S, 4)
        Segments [ax, ay, bx, by] in the die frame.
    normal : (S, 2)
        Unit normals out of the die.
    origin : (2,)
        Lower-left corner of the grid, m.
    cell : float
        Cell size, m.
    nx, ny : int
        Cells along x and y.
    start : (nx ny + 1,) int64
        items[start[c]:start[c + 1]] are the segments of cell c.
    items : (M,) int64
    xlo, xhi : float
        The die's x range.
    vturn, vrate, vspread : (S + 1,)
        Each vertex's turn of the normal (> 0 where the die is convex towards the body) and
        the surface's curvature as hats at its vertices (`contact.vertex_turning`): height,
        1/m (0 at a sharp corner), and half width, m.
    """


class Proximity(structref.StructRefProxy):
    """Closest-point geometry of a body's particles against one die (per particle).

    Fields
    ------
    found : (N,) bool
        The die is within reach.
    gap : (N,)
        Signed distance to the surface (> 0 outside the die), m.
    nrm : (N, 2)
        Unit normal out of the die at the closest point.
    deff : (N,)
        Current contact distance d_i0 |F^T n|, m.
    curv : (N,)
        Die surface curvature at the closest point (`contact.foot_curvature`; 0 for an
        elastic die), 1/m.
    """


class Surface(structref.StructRefProxy):
    """The contact rows of an elastic particle die.

    Fields
    ------
    idx : (S,) int64
        The die body's surface particles.
    n0 : (S, 2)
        Their reference outward normals.
    dcon : (S,)
        Their reference contact distances, m.
    side : (S, 2) int64
        Each one's neighbours along the surface (positions in this list, -1 for none): the
        nearest behind and ahead along the reference tangent (-n0y, n0x), so the die surface
        is interpolated between neighbours (`contact.body_geometry`).
    """


PARTICLE_FIELDS = [("x", F2), ("v", F2), ("m", F1), ("rho", F1), ("X0", F2),
                   ("stress", F2), ("eqps", F1), ("F", F2), ("L", F2), ("B", F2), ("T", F2),
                   ("R", F2), ("a_phys", F2), ("a_num", F2), ("fc", F2)]
PARTICLES_TYPE = ParticlesType(PARTICLE_FIELDS)
NEIGHBOURS_TYPE = NeighboursType([("nbr", I2), ("count", I1), ("grad", F2),
                                  ("art_factor", F2)])
IMAGES_TYPE = ImagesType([("gdie", I1), ("gn", F2), ("ggap", F1), ("gvd", F2), ("gw", F1),
                          ("gk", I1), ("goff", F3), ("gsn", F3), ("gsw", F2), ("gnear", B1),
                          ("Lg", F2), ("fg", F3)])
DIE_GRID_TYPE = DieGridType([("seg", F2), ("normal", F2), ("origin", F1),
                             ("cell", types.float64), ("nx", types.int64),
                             ("ny", types.int64), ("start", I1), ("items", I1),
                             ("xlo", types.float64), ("xhi", types.float64),
                             ("vturn", F1), ("vrate", F1), ("vspread", F1)])
PROXIMITY_TYPE = ProximityType([("found", B1), ("gap", F1), ("nrm", F2), ("deff", F1),
                                ("curv", F1)])
SURFACE_TYPE = SurfaceType([("idx", I1), ("n0", F2), ("dcon", F1), ("side", I2)])

for _proxy, _type in [(Particles, ParticlesType), (Neighbours, NeighboursType),
                      (Images, ImagesType), (DieGrid, DieGridType),
                      (Proximity, ProximityType), (Surface, SurfaceType)]:
    structref.define_boxing(_type, _proxy)


@njit(cache=True)
def _particles(fields):
    """The record on a tuple of arrays in PARTICLE_FIELDS order (one argument: a tuple is
    typed as fast as an array)."""
    x, v, m, rho, X0, stress, eqps, F, L, B, T, R, a_phys, a_num, fc = fields
    r = structref.new(PARTICLES_TYPE)
    r.x = x
    r.v = v
    r.m = m
    r.rho = rho
    r.X0 = X0
    r.stress = stress
    r.eqps = eqps
    r.F = F
    r.L = L
    r.B = B
    r.T = T
    r.R = R
    r.a_phys = a_phys
    r.a_num = a_num
    r.fc = fc
    return r


@njit(cache=True)
def _neighbours(nbr, count, grad, art_factor):
    r = structref.new(NEIGHBOURS_TYPE)
    r.nbr = nbr
    r.count = count
    r.grad = grad
    r.art_factor = art_factor
    return r


@njit(cache=True)
def _images(gdie, gn, ggap, gvd, gw, gk, goff, gsn, gsw, gnear, Lg, fg):
    r = structref.new(IMAGES_TYPE)
    r.gdie = gdie
    r.gn = gn
    r.ggap = ggap
    r.gvd = gvd
    r.gw = gw
    r.gk = gk
    r.goff = goff
    r.gsn = gsn
    r.gsw = gsw
    r.gnear = gnear
    r.Lg = Lg
    r.fg = fg
    return r


@njit(cache=True)
def _die_grid(seg, normal, origin, cell, nx, ny, start, items, xlo, xhi, vturn, vrate,
              vspread):
    r = structref.new(DIE_GRID_TYPE)
    r.seg = seg
    r.normal = normal
    r.origin = origin
    r.cell = cell
    r.nx = nx
    r.ny = ny
    r.start = start
    r.items = items
    r.xlo = xlo
    r.xhi = xhi
    r.vturn = vturn
    r.vrate = vrate
    r.vspread = vspread
    return r


@njit(cache=True)
def _proximity(found, gap, nrm, deff, curv):
    r = structref.new(PROXIMITY_TYPE)
    r.found = found
    r.gap = gap
    r.nrm = nrm
    r.deff = deff
    r.curv = curv
    return r


@njit(cache=True)
def _surface(idx, n0, dcon, side):
    r = structref.new(SURFACE_TYPE)
    r.idx = idx
    r.n0 = n0
    r.dcon = dcon
    r.side = side
    return r


def _c(a, dtype=np.float64):
    """The array itself when it already has the record's type (so the kernels write into
    the caller's array), else a C-contiguous copy (inputs only)."""
    a = np.asarray(a)
    if a.dtype == dtype and a.flags.c_contiguous:
        return a
    return np.ascontiguousarray(a, dtype=dtype)


def particles(x, v=None, m=None, rho=None, X0=None, stress=None, eqps=None, F=None, L=None,
              B=None, T=None, R=None, a_phys=None, a_num=None, fc=None) -> Particles:
    """A `Particles` record on the given arrays; fields not given get fresh arrays (zeros;
    F the identity, B the identity, X0 a copy of x, m and rho ones)."""
    x = _c(x)
    n = len(x)

    def given(a, shape, fill=0.0):
        return _c(a) if a is not None else np.full(shape, fill)

    if F is None:
        F = np.tile(np.array([1.0, 0.0, 0.0, 1.0]), (n, 1))
    if B is None:
        B = np.tile(np.array([1.0, 0.0, 1.0]), (n, 1))
    return _particles((x, given(v, (n, 2)), given(m, n, 1.0), given(rho, n, 1.0),
                       given(X0, (n, 2)) if X0 is not None else x.copy(),
                       given(stress, (n, 4)), given(eqps, n), _c(F), given(L, (n, 4)), _c(B),
                       given(T, (n, 4)), given(R, (n, 3)), given(a_phys, (n, 2)),
                       given(a_num, (n, 2)), given(fc, (n, 2))))


def neighbours(nbr, count, grad=None, art_factor=None) -> Neighbours:
    """A `Neighbours` record; grad and art_factor default to fresh zero tables."""
    nbr = _c(nbr, np.int64)
    grad = _c(grad) if grad is not None else np.zeros(nbr.shape)
    art = _c(art_factor) if art_factor is not None else np.zeros(nbr.shape)
    return _neighbours(nbr, _c(count, np.int64), grad, art)


def images(gdie, gn, ggap, gvd, gw, Lg, fg, gk=None, goff=None, gsn=None, gsw=None,
           gnear=None) -> Images:
    """An `Images` record; gk, goff, gsn, gsw and gnear default to fresh arrays (no image)."""
    n = len(gdie)
    return _images(_c(gdie, np.int64), _c(gn), _c(ggap), _c(gvd), _c(gw),
                   _c(gk, np.int64) if gk is not None else np.zeros(n, np.int64),
                   _c(goff) if goff is not None else np.zeros((IMAGE_SLOTS, n, 2)),
                   _c(gsn) if gsn is not None else np.zeros((IMAGE_SLOTS, n, 2)),
                   _c(gsw) if gsw is not None else np.zeros((IMAGE_SLOTS, n)),
                   _c(gnear, np.bool_) if gnear is not None else np.zeros(n, np.bool_), _c(Lg),
                   _c(fg))


def no_images(n: int, dies: int = 1) -> Images:
    """An `Images` record with no image (gdie = -1 everywhere)."""
    return images(np.full(n, -1, np.int64), np.zeros((n, 2)), np.zeros(n), np.zeros((n, 2)),
                  np.zeros(n), np.zeros((n, 4)), np.zeros((dies, n, 2)))


def die_grid(grid) -> DieGrid:
    """The `DieGrid` record of a `contact.SegmentGrid`."""
    return _die_grid(_c(grid.seg), _c(grid.normal), _c(grid.origin), float(grid.cell),
                     int(grid.nx), int(grid.ny), _c(grid.start, np.int64),
                     _c(grid.items, np.int64), float(grid.x_range[0]), float(grid.x_range[1]),
                     _c(grid.vertex_turn), _c(grid.vertex_rate), _c(grid.vertex_spread))


def proximity(found, gap, nrm, deff, curv=None) -> Proximity:
    """A `Proximity` record; curv defaults to a fresh zero array."""
    curv = _c(curv) if curv is not None else np.zeros(len(gap))
    return _proximity(_c(found, np.bool_), _c(gap), _c(nrm), _c(deff), curv)


def surface(idx, n0, dcon, side) -> Surface:
    return _surface(_c(idx, np.int64), _c(n0), _c(dcon), _c(side, np.int64))


class MaterialParameters(NamedTuple):
    """Constants of one body's material law (the kernels' `mat`).

    Fields
    ------
    G, K, E : float
        Shear, bulk and Young's moduli, Pa.
    c : float
        Sound speed sqrt((K + 4G/3) / rho0), m/s.
    y0 : float
        Initial yield stress, Pa (0 when elastic).
    law : int
        Hardening code (`material.HARDENING_CODES`).
    hmod : float
        Linear hardening modulus, Pa.
    sk, sn, se0 : float
        Swift K (Pa), n and eps0.
    """

    G: float
    K: float
    E: float
    c: float
    y0: float
    law: int
    hmod: float
    sk: float
    sn: float
    se0: float


class ContactLaw(NamedTuple):
    """The penalty contact law (`contact.penalty_contact`, `contact.body_contact`).

    Fields
    ------
    k : float
        Normal penalty stiffness, N/m per m of thickness.
    zeta : float
        Damping, fraction of critical.
    mu : float
        Coulomb coefficient.
    kt : float
        Tangential stick stiffness.
    friction : bool
        False: frictionless (no tangential state).
    m_cell, m_cell_die : float
        A full lattice cell's mass in the workpiece and in the die body (inf: rigid die).
        A pair's springs are k and kt times the smaller of m_i / m_cell and m_j / m_cell_die,
        so a particle whose cell the outline clips keeps a full one's contact frequency.
    """

    k: float
    zeta: float
    mu: float
    kt: float
    friction: bool
    m_cell: float
    m_cell_die: float
