"""Remeshing of the deformed workpiece: outline, new mesh, state transfer.

The solver is total Lagrangian from the last meshed configuration. A remesh takes the current
(deformed) configuration as the new reference: the outline of the deformed P2 mesh (vertices,
mid-side nodes and points in between, so curved edges stay curved) is meshed again with gmsh
(meshing.py) at the case's size function, and the new displacement is zero (F = I).

State transfer (transfer_state): the true Cauchy stress and eqps at the old quadrature points
are mapped to the new quadrature points by a local, bounded map (local_map): each new point
is located in the old deformed mesh (its isoparametric map inverted, as scikit-fem's
Basis.probes does; a point just outside takes the nearest point of the old boundary curve),
and the old element's own quadratic least-squares fit of its quadrature values is evaluated
there, limited to the min..max of the old values around that element (its vertex patch). A
conservative correction (conserve) then moves every point by one share of its room within
the same bounds, so int sigma dv and int eqps dv over the current body are the old mesh's
and no eqps exceeds the old local maximum. be follows from the stress (strain_of_cauchy),
and the material's return map (material.hencky_j2) takes a point the map left outside the
yield surface back onto it. Nothing is smoothed across old elements and nothing rescaled.
The contact state of each new contact point comes from the nearest old one
(transfer_contact).

Before meshing, laps are closed (resolve_laps: a free surface that touches or crosses
itself becomes one body) and the boundary edges in contact with a die are kept as they are
(kept_contact_edges: the die force hangs on ~1e-6 m of penetration, which new edges through
the old contact face do not reproduce); after it, the other boundary nodes are fitted so the
new contact points lie on the old curve (fit_boundary_to).

Stress after a remesh. The model computes sigma = tau(be) / J_bar with J_bar the volume ratio
to its reference mesh; the Hencky return keeps det be = J_bar^2, so with the original mesh
sqrt(det be) is the volume ratio to the stress-free body. After a remesh the volume ratio to
the original body is j0 * J_bar (j0 = sqrt(det be) at the remesh, per quadrature point). The
new model's quadrature weights are therefore the original-body volumes dV / j0: with them
int (J / J_bar) tau F^-T : Grad du dV / j0 = int sigma : grad du dv exactly, and the stored
energy and dissipation (per original volume, like tau) keep their meaning. The true current
area is then sum(basis.dx * J) (Model.area), not sum(w * J).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .meshing import mesh_outline
from .quadrature import edge_shape, gauss3

# boundary points sampled on each quadratic edge (the end point belongs to the next edge)
EDGE_SAMPLES = 16


def outline(model, u=None, keep=None) -> np.ndarray:
    """The deformed boundary as one CCW polygon: each P2 boundary edge sampled at
    EDGE_SAMPLES points along its quadratic curve (end nodes and mid-side node included),
    or, for the edges `keep` marks (a mask over model.boundary_edges), by its start node
    only: a segment that long makes mesh_outline keep both its ends as boundary nodes, so
    the new mesh has that edge again (kept_contact_edges).

    Raises RuntimeError when the boundary is not one closed loop (a body torn in two)."""

    x = model.positions(u)
    edges = model.boundary_edges  # oriented with the body on the left: a CCW traversal
    after = {int(e[0]): k for k, e in enumerate(edges)}
    order, k = [], 0
    for _ in range(len(edges)):
        order.append(k)
        k = after.get(int(edges[k, 2]))
        if k is None:
            raise RuntimeError("remesh: the deformed boundary is not a closed chain of edges")
        if k == 0:
            break
    if len(order) != len(edges):
        raise RuntimeError(f"remesh: the boundary has several loops ({len(order)} of "
                           f"{len(edges)} edges in the first)")
    xi = np.arange(EDGE_SAMPLES) / EDGE_SAMPLES
    N, _ = edge_shape(xi)
    pts = np.einsum("qa,bak->bqk", N, x[edges[order]])
    if keep is None:
        return pts.reshape(-1, 2)
    take = np.ones(pts.shape[:2], bool)
    take[np.asarray(keep, bool)[order], 1:] = False
    return pts[take]


def polygon_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def p2_shape(xi):
    """P2 triangle shape functions and reference gradients at (n, 2) reference points, in
    scikit-fem's ElementTriP2 order (vertices, then mid-sides 01, 12, 02)."""
    r, s = xi[:, 0], xi[:, 1]
    t = 1 - r - s
    N = np.column_stack([t * (2 * t - 1), r * (2 * r - 1), s * (2 * s - 1), 4 * r * t,
                         4 * r * s, 4 * s * t])
    dr = np.column_stack([1 - 4 * t, 4 * r - 1, 0 * r, 4 * (t - r), 4 * s, -4 * s])
    ds = np.column_stack([1 - 4 * t, 0 * r, 4 * s - 1, -4 * r, 4 * r, 4 * (t - s)])
    return N, np.stack([dr, ds], axis=-1)


def inverse_map(xe: np.ndarray, points: np.ndarray, iterations: int = 25):
    """Reference coordinates (n, 2) of points (n, 2) in curved P2 elements with node
    positions xe (n, 6, 2), by Newton on the isoparametric map (no clipping: a point
    outside keeps its outside coordinates; NaN where the map is singular there)."""
    xi = np.full((len(points), 2), 1.0 / 3.0)
    with np.errstate(all="ignore"):
        for _ in range(iterations):
            N, dN = p2_shape(xi)
            r = points - np.einsum("na,nak->nk", N, xe)
            jac = np.einsum("nak,nal->nkl", xe, dN)  # dx_k / dxi_l
            det = jac[:, 0, 0] * jac[:, 1, 1] - jac[:, 0, 1] * jac[:, 1, 0]
            step = np.column_stack([jac[:, 1, 1] * r[:, 0] - jac[:, 0, 1] * r[:, 1],
                                    jac[:, 0, 0] * r[:, 1] - jac[:, 1, 0] * r[:, 0]]) / det[:, None]
            xi = xi + step
            if np.all(np.abs(step) < 1e-13) or not np.all(np.isfinite(step)):
                break
    return xi


def probes(x_nodes: np.ndarray, enodes: np.ndarray, t: np.ndarray, points: np.ndarray,
           boundary_edges: np.ndarray | None = None, candidates: int = 64):
    """Sparse (n, N) matrix evaluating a P2 nodal field at points (n, 2) of a curved P2
    mesh (node positions x_nodes (N, 2), element nodes enodes (E, 6), vertex triangles t).

    What scikit-fem's Basis.probes does (invert the isoparametric map in the element that
    holds the point, evaluate the element's basis there), with two changes it needs here:
    the element search is limited to the `candidates` nearest element centroids, tried in
    order until one holds the point (probes
    falls back to all elements for the whole batch once a point is outside, an n x E array,
    and its MappingIsoparametric.invF raises when Newton does not converge in an element far
    from the point), and a nearest-point fallback: a point outside the mesh is evaluated at
    the nearest point of the boundary curve (boundary_edges (B, 3), sampled finely along each
    quadratic edge), or, without boundary_edges, at its reference coordinates clamped into
    the candidate it lies closest to. Returns (matrix, outside mask)."""
    pts = np.asarray(points, float)
    cells, ref, outside = _locate(x_nodes, enodes, t, pts, candidates)
    if outside.any() and boundary_edges is not None:
        moved = nearest_on_boundary(x_nodes, boundary_edges, pts[outside])
        c2, r2, _ = _locate(x_nodes, enodes, t, moved, candidates)
        cells[outside], ref[outside] = c2, r2
    ref = _clamp_to_triangle(ref)
    N, _ = p2_shape(ref)
    cols = enodes[cells]  # (n, 6)
    rows = np.broadcast_to(np.arange(len(pts))[:, None], cols.shape)
    matrix = sp.coo_matrix((N.ravel(), (rows.ravel(), cols.ravel())),
                           shape=(len(pts), len(x_nodes))).tocsr()
    return matrix, outside


def nearest_on_boundary(x_nodes, boundary_edges, points, samples: int = 16):
    """The nearest point of the P2 boundary curve (each edge as `samples` chords) to each
    point."""

    N, _ = edge_shape(np.linspace(0.0, 1.0, samples + 1))
    curve = np.einsum("qa,bak->bqk", N, x_nodes[boundary_edges])  # (B, samples + 1, 2)
    p0 = curve[:, :-1].reshape(-1, 2)
    seg = curve[:, 1:].reshape(-1, 2) - p0
    l2 = np.maximum((seg * seg).sum(1), 1e-300)
    out = np.empty_like(points)
    for i, x in enumerate(points):  # only the few points outside the old mesh
        s = np.clip(((x - p0) * seg).sum(1) / l2, 0.0, 1.0)
        foot = p0 + s[:, None] * seg
        out[i] = foot[np.argmin(((foot - x) ** 2).sum(1))]
    return out


def _locate(x_nodes, enodes, t, pts, candidates):
    """(element, reference coordinates, outside mask) of points: among the `candidates`
    nearest element centroids, the first element holding the point, else the one its
    reference coordinates leave by the least. (Elements of a mesh stretched 2-3 x lie far
    from their centroids' nearest neighbours, so a handful of candidates is not enough.)"""
    from scipy.spatial import cKDTree

    n = len(pts)
    centroids = x_nodes[t].mean(axis=1)
    k = min(candidates, len(t))
    _, cand = cKDTree(centroids).query(pts, k)
    cand = cand.reshape(n, k)
    best = np.full(n, np.inf)
    cells = cand[:, 0].copy()
    ref = np.zeros((n, 2))
    todo = np.arange(n)
    for j in range(k):
        xi = inverse_map(x_nodes[enodes[cand[todo, j]]], pts[todo])
        out = np.max([-xi[:, 0], -xi[:, 1], xi[:, 0] + xi[:, 1] - 1, np.zeros(len(todo))],
                     axis=0)
        out = np.where(np.isfinite(out), out, np.inf)
        take = out < best[todo]
        hit = todo[take]
        best[hit], cells[hit], ref[hit] = out[take], cand[hit, j], xi[take]
        todo = todo[best[todo] > 1e-12]
        if len(todo) == 0:
            break
    return cells, ref, best > 1e-9


def _clamp_to_triangle(ref):
    """Reference coordinates (n, 2) moved into the unit triangle (r, s >= 0, r + s <= 1)."""
    ref = np.where(np.isfinite(ref), ref, 1.0 / 3.0)
    r, s = np.maximum(ref[:, 0], 0.0), np.maximum(ref[:, 1], 0.0)
    over = r + s > 1.0
    total = np.where(over, r + s, 1.0)
    return np.column_stack([np.where(over, r / total, r), np.where(over, s / total, s)])


def transfer_matrix(old_model, new_model):
    """Probe matrix from the old model's nodes to the new model's quadrature points (in the
    old deformed configuration = the new reference), and the outside mask."""
    xq = quadrature_points(new_model)
    return probes(old_model.positions(), old_model.enodes, old_model.mesh.t.T, xq,
                  old_model.boundary_edges)


def quadrature_points(model) -> np.ndarray:
    """(E Q, 2) positions of the model's quadrature points in its reference mesh."""
    return np.asarray(model.basis.global_coordinates()).reshape(2, -1).T


def current_volumes(model) -> np.ndarray:
    """(E, Q) current volume (area) of each quadrature point: reference weight times J."""
    F = model.deformation_gradient(model.u)
    return model.basis.dx * (F[..., 0, 0] * F[..., 1, 1] - F[..., 0, 1] * F[..., 1, 0])


def locate(old_model, points, candidates: int = 64):
    """(old element, reference coordinates in it, outside mask) of points (n, 2) of the old
    deformed configuration; a point outside the old mesh is taken at the nearest point of
    its boundary curve (as probes)."""
    x = old_model.positions()
    t = old_model.mesh.t.T
    pts = np.asarray(points, float)
    cells, ref, outside = _locate(x, old_model.enodes, t, pts, candidates)
    if outside.any():
        moved = nearest_on_boundary(x, old_model.boundary_edges, pts[outside])
        c2, r2, _ = _locate(x, old_model.enodes, t, moved, candidates)
        cells[outside], ref[outside] = c2, r2
    return cells, _clamp_to_triangle(ref), outside


LOCAL_DEGREE = 2  # of local_map's fit (1 on a rule of fewer than 6 points)


def _monomials(ref, degree):
    r, s = ref[:, 0], ref[:, 1]
    cols = [np.ones(len(ref)), r, s] + ([r * r, r * s, s * s] if degree == 2 else [])
    return np.column_stack(cols)


def local_map(old_model, cells, ref, values):
    """Quadrature-point values (E, Q, C) of the old model at points given by their old
    element and reference coordinates: the element's own least-squares fit of its Q values
    (quadratic on 6 or more points, else linear), evaluated there and limited to the min..max
    of each component over the element's vertex patch.
    Returns (values (n, C), lo (n, C), hi (n, C)).

    Local (only the element holding the point contributes: nothing is smoothed across
    elements) and bounded (no new extremum beyond the old values around that element,
    patch_bounds, whatever the fit does near a corner); exact for a field quadratic in the
    element's reference coordinates."""
    xq = np.asarray(old_model.basis.quadrature[0]).T  # (Q, 2) reference coordinates
    degree = LOCAL_DEGREE if old_model.nq >= 6 else 1
    coeffs = np.einsum("kq,eqc->ekc", np.linalg.pinv(_monomials(xq, degree)), values)
    fit = np.einsum("nk,nkc->nc", _monomials(ref, degree), coeffs[cells])
    lo, hi = patch_bounds(old_model, values)
    return np.clip(fit, lo[cells], hi[cells]), lo[cells], hi[cells]


def patch_bounds(model, values):
    """(E, C) min and max of quadrature values (E, Q, C) over each element's vertex patch
    (the elements sharing a vertex with it). A new point near an old vertex lies outside
    the hull of its element's quadrature points, where a smooth field goes past their range
    by the gradient times the distance: bounds of the element alone would cut that (a first
    order error)."""
    t = model.mesh.t.T  # (E, 3) vertices
    emin, emax = values.min(axis=1), values.max(axis=1)
    nv = int(t.max()) + 1
    vmin = np.full((nv, emin.shape[1]), np.inf)
    vmax = np.full((nv, emin.shape[1]), -np.inf)
    for k in range(3):
        np.minimum.at(vmin, t[:, k], emin)
        np.maximum.at(vmax, t[:, k], emax)
    return vmin[t].min(axis=1), vmax[t].max(axis=1)


def conserve(values, lo, hi, weights, target):
    """values (n, C) moved within their bounds lo..hi so that sum(weights * values) equals
    `target` (C,) per component: each point moves the same share of its room towards hi
    (when the sum is short) or lo (when it is over). Bounded by construction; where the room
    is not enough, the values end at their bounds and the sum stays short of the target."""
    out = np.array(values, float)
    w = np.asarray(weights, float)[:, None]
    deficit = np.asarray(target, float) - (w * out).sum(0)
    up = (w * (hi - out)).sum(0)
    down = (w * (out - lo)).sum(0)
    with np.errstate(divide="ignore", invalid="ignore"):
        a_up = np.where(deficit > 0, np.minimum(deficit / np.where(up > 0, up, 1.0), 1.0), 0.0)
        a_dn = np.where(deficit < 0, np.minimum(-deficit / np.where(down > 0, down, 1.0), 1.0),
                        0.0)
    a_up = np.where(up > 0, a_up, 0.0)
    a_dn = np.where(down > 0, a_dn, 0.0)
    return out + a_up * (hi - out) - a_dn * (out - lo)


def l2_projection(model, values):
    """Quadrature-point values (E, Q, ...) to nodal values of the continuous P2 field
    closest to them in L2 over the mesh (its consistent mass matrix, one factorisation for
    every component)."""
    import scipy.sparse.linalg as spla

    b = model.basis
    N = np.stack([np.asarray(b.basis[a][0]) for a in range(6)], axis=-1)  # (E, Q, 6)
    dx = b.dx
    me = np.einsum("eq,eqa,eqb->eab", dx, N, N)
    rows = np.repeat(model.enodes, 6, axis=1).ravel()
    cols = np.tile(model.enodes, (1, 6)).ravel()
    M = sp.csc_matrix((me.ravel(), (rows, cols)), shape=(model.nn, model.nn))
    v = np.asarray(values, float)
    flat = v.reshape(model.ne, model.nq, -1)
    rhs = np.zeros((model.nn, flat.shape[-1]))
    np.add.at(rhs, model.enodes, np.einsum("eq,eqa,eqc->eac", dx, N, flat))
    return spla.splu(M).solve(rhs).reshape((model.nn,) + v.shape[2:])


RECOVERY = "local"  # "local" (local_map), "l2" (L2 projection) or "average" (nodal averages)


def recover(model, values, method):
    """Quadrature-point values to the model's nodes ("l2" or "average")."""
    if method == "l2":
        return l2_projection(model, values)
    return model.nodal_average(values)


def transfer_fields(old_model, new_model, fields: dict, method=None, conservative=True,
                    where=None) -> dict:
    """Quadrature-point arrays (E, Q, ...) of the old model -> (E', Q', ...) of the new one.

    "local" (the default): local_map at each new quadrature point, then, with conservative,
    each component's integral over the current volume restored to the old one (conserve,
    within the same bounds). "l2" / "average": recovery to the old nodes, then the P2 field
    there (smooths: kept to compare against). where: locate()'s answer for the new
    quadrature points, when already known."""
    method = method or RECOVERY
    xq = quadrature_points(new_model)
    if method != "local":
        matrix, _ = probes(old_model.positions(), old_model.enodes, old_model.mesh.t.T, xq,
                           old_model.boundary_edges)
    else:
        cells, ref, _ = where if where is not None else locate(old_model, xq)
        w_old, w_new = current_volumes(old_model), new_model.basis.dx.ravel()
    out = {}
    for name, value in fields.items():
        value = np.asarray(value, float)
        shape = (new_model.ne, new_model.nq) + value.shape[2:]
        flat = value.reshape(old_model.ne, old_model.nq, -1)
        if method != "local":
            nodal = recover(old_model, flat, method).reshape(old_model.nn, -1)
            out[name] = (matrix @ nodal).reshape(shape)
            continue
        moved, lo, hi = local_map(old_model, cells, ref, flat)
        if conservative:
            moved = conserve(moved, lo, hi, w_new, np.einsum("eq,eqc->c", w_old, flat))
        out[name] = moved.reshape(shape)
    return out


def elastic_log_strain(be):
    """Elastic Hencky strain 1/2 ln be, (..., 4) = (xx, yy, xy, zz)."""
    from .material import log_sym2

    exx, eyy, exy = log_sym2(be[..., 0], be[..., 1], be[..., 2])
    return 0.5 * np.stack([exx, eyy, exy, np.log(be[..., 3])], axis=-1)


def elastic_left_cauchy_green(eps):
    """be = exp(2 eps) for (..., 4) = (xx, yy, xy, zz); positive definite for any eps."""
    from .material import exp_sym2

    bxx, byy, bxy = exp_sym2(2 * eps[..., 0], 2 * eps[..., 1], 2 * eps[..., 2])
    return np.stack([bxx, byy, bxy, np.exp(2 * eps[..., 3])], axis=-1)


def _deviator(eps):
    vol = eps[..., 0] + eps[..., 1] + eps[..., 3]
    dev = eps.copy()
    dev[..., [0, 1, 3]] -= vol[..., None] / 3.0
    return vol, dev


def kirchhoff_of_strain(material, eps):
    """Hencky Kirchhoff stress (..., 4) of the elastic log strain."""
    from .material import elastic_moduli

    shear, bulk = elastic_moduli(material)
    vol, dev = _deviator(eps)
    tau = 2.0 * shear * dev
    tau[..., [0, 1, 3]] += (bulk * vol)[..., None]
    return tau


def cauchy_of_strain(material, eps):
    """True Cauchy stress (..., 4) of the elastic log strain: the Kirchhoff stress over the
    volume ratio to the stress-free body, exp(tr eps) = sqrt(det be)."""
    return kirchhoff_of_strain(material, eps) / np.exp(_deviator(eps)[0])[..., None]


def strain_of_cauchy(material, sigma):
    """The inverse of cauchy_of_strain: tr eps from the mean stress, K v exp(-v) = p (by
    Newton from p / K; |v| << 1 in a metal), then the deviator from the stress deviator."""
    from .material import elastic_moduli

    shear, bulk = elastic_moduli(material)
    p = (sigma[..., 0] + sigma[..., 1] + sigma[..., 3]) / 3.0
    v = p / bulk
    for _ in range(8):
        v = v - (bulk * v * np.exp(-v) - p) / (bulk * (1.0 - v) * np.exp(-v))
    eps = np.asarray(sigma, float) * (np.exp(v) / (2.0 * shear))[..., None]
    eps[..., [0, 1, 3]] -= (p * np.exp(v) / (2.0 * shear))[..., None]
    eps[..., [0, 1, 3]] += v[..., None] / 3.0
    return eps


def transfer_state(old_model, new_model, method=None):
    """Move the committed state of old_model onto new_model (whose reference is old_model's
    current configuration). Returns (j0, share of new points outside the old mesh).

    Carried, by transfer_fields (local, bounded, conservative): the true Cauchy stress and
    eqps, so that int sigma dv and int eqps dv over the current body are those of the old
    mesh. be follows from the stress (strain_of_cauchy); the material's return map
    (hencky_j2) then takes a point the map left outside the yield surface back onto it (its
    eqps grows by the plastic multiplier, as in any increment)."""
    from .material import hencky_j2
    from .model import State

    material = old_model.material
    s = old_model.state
    where = locate(old_model, quadrature_points(new_model))
    sigma = cauchy_of_strain(material, elastic_log_strain(s.be))
    moved = transfer_fields(old_model, new_model, dict(sigma=sigma, eqps=s.eqps[..., None]),
                            method, where=where)
    eps = strain_of_cauchy(material, moved["sigma"])
    state = State.initial(new_model.ne, new_model.nq)
    state.be = elastic_left_cauchy_green(eps)
    state.eqps = np.maximum(moved["eqps"][..., 0], 0.0)
    state.tau = kirchhoff_of_strain(material, eps)
    if old_model.plastic:
        state.tau, state.be, state.eqps, _ = hencky_j2(material, state.be, state.eqps)
    new_model.state = state
    j0 = np.exp(_deviator(eps)[0])  # sqrt(det be); the return map keeps it
    # original-body volumes as quadrature weights (see the module docstring)
    new_model.w = new_model.basis.dx / j0
    new_model.volume = new_model.w.sum(1)
    return j0, float(where[2].mean())


def state_integrals(model) -> dict:
    """Integrals over the current body of the committed state: area, eqps dv, sigma dv
    (true Cauchy stress, (xx, yy, xy, zz)), and the largest eqps."""
    dv = current_volumes(model)
    sigma = cauchy_of_strain(model.material, elastic_log_strain(model.state.be))
    return dict(area=float(dv.sum()), eqps=float((dv * model.state.eqps).sum()),
                sigma=[float(v) for v in np.einsum("eq,eqc->c", dv, sigma)],
                eqps_max=float(model.state.eqps.max()))


def relative_change(before, after) -> float:
    """|after - before| / |before| of a scalar or of a tensor's components (Euclidean norm
    over them), 0 where both vanish."""
    b, a = np.asarray(before, float), np.asarray(after, float)
    norm = float(np.linalg.norm(b))
    return float(np.linalg.norm(a - b)) / norm if norm > 0 else float(np.linalg.norm(a))


def outline_corner_angle(mesh) -> float:
    """The smallest interior angle (deg) of the mesh's outline at its boundary vertices: the
    sum of the angles of the elements meeting there. No element at that vertex can have a
    larger angle there than this, whatever the mesher does."""
    p = mesh.p.T
    t = mesh.t.T
    total = np.zeros(len(p))
    for i in range(3):
        a = p[t[:, (i + 1) % 3]] - p[t[:, i]]
        b = p[t[:, (i + 2) % 3]] - p[t[:, i]]
        cos = (a * b).sum(1) / (np.hypot(*a.T) * np.hypot(*b.T))
        np.add.at(total, t[:, i], np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    boundary = np.unique(mesh.facets[:, mesh.boundary_facets()])
    return float(total[boundary].min())


def contact_stretch(model) -> np.ndarray:
    """Reference length / current length of the boundary at each contact point."""

    xi, _ = gauss3()
    _, dN = edge_shape(xi)
    edges = model.contact.edges
    ref = np.hypot(*np.einsum("qa,bak->kbq", dN, model.X[edges]))
    cur = np.hypot(*np.einsum("qa,bak->kbq", dN, model.positions()[edges]))
    return (ref / cur).ravel()


def transfer_contact(old_model, new_model) -> None:
    """Contact state of each new contact point from the nearest old one.

    The penalty acts per unit reference length (RigidContact.weights); a remesh makes the
    current length the reference, so a stretched contact face would come back stiffer by its
    stretch, its penetration and force out of balance. So the new weights carry the old
    reference length per current length, and the penalty per current length is unchanged.
    Also carried: the committed tangential traction (per unit weight), the die each point
    touched and the committed die positions."""
    from scipy.spatial import cKDTree

    old, new = old_model.contact, new_model.contact
    if old is None or new is None:
        return
    for name, d in old.die_disp.items():
        new.die_disp[name] = np.array(d, float)
    xo = old.points(old_model.positions())
    xn = new.points(new_model.positions())
    _, j = cKDTree(xo).query(xn)
    new.weights = new.weights * contact_stretch(old_model)[j]
    new.ft = old.ft[j] / old.weights[j] * new.weights
    new.die_of = old.die_of[j].copy()


def clip_to_dies(points: np.ndarray, dies: list, die_disp: dict, model=None) -> np.ndarray:
    """Outline points deeper inside a rigid die than any contact point of `model` on it moved
    up to that deepest penetration (onto the surface without a model or contact).

    Contact acts at the Gauss points of the boundary edges: between them and at the edge
    ends, a P2 edge folding onto a die can dip into it by ~1 % of the element size, far more
    than the contact points penetrate. A new mesh of that outline puts contact points there,
    with a contact force far out of balance. (The forming run does not clip: clipping removes
    area, and the re-equilibration handles the dips.) Points no deeper than the contact
    points are left alone: the die force is stiff in the penetration."""
    x = np.array(points, float)
    reference = None
    if model is not None and model.contact is not None:
        c = model.contact
        xc = c.points(model.positions())
        gap_c, _, _, which_c = c.gaps(xc, die_disp)
        reference = (xc, np.minimum(gap_c, 0.0), which_c)
    for k, die in enumerate(dies):
        surf = np.asarray(die["surface"], float) + np.asarray(die_disp.get(die["name"],
                                                                          (0.0, 0.0)))
        p0, t = surf[:-1], np.diff(surf, axis=0)
        length = np.hypot(*t.T)
        that = t / length[:, None]
        nrm = np.column_stack([that[:, 1], -that[:, 0]])  # out of an "above" die
        if die["side"] == "below":
            nrm = -nrm
        rel = x[:, None, :] - p0[None]
        s = np.clip((rel * t[None]).sum(-1) / length**2, 0.0, 1.0)
        d = rel - s[..., None] * t[None]
        j = (d * d).sum(-1).argmin(1)
        i = np.arange(len(x))
        inside = (x[:, 0] >= surf[0, 0]) & (x[:, 0] <= surf[-1, 0])
        gap = (d[i, j] * nrm[j]).sum(1)
        deep = np.flatnonzero(inside & (gap < 0.0))
        if len(deep) == 0:
            continue
        allowed = 0.0
        if reference is not None and np.any(reference[2] == k):
            allowed = float(reference[1][reference[2] == k].min())
        move = gap[deep] < allowed
        deep = deep[move]
        foot = p0[j[deep]] + s[deep, j[deep]][:, None] * t[j[deep]]
        x[deep] = foot + allowed * nrm[j[deep]]
    return x


# outline self-contact (a lap): parts of the outline this close, in local element sizes,
# and this far apart along it, are taken as touching
LAP_GAP = 0.25
LAP_ARC = 3.0
LAP_MAX_SHARE = 0.02  # a pocket larger than this share of the area is no lap: refuse
FIT_MAX_MISS = 1e-2  # boundary points fitted onto the old curve only when this close (x edge)


def _segment_crossings(poly):
    """Pairs (k, l), k < l, of non-adjacent segments of the closed polygon that cross, and
    the crossing points (segment k runs from poly[k] to poly[k + 1])."""
    from scipy.spatial import cKDTree

    n = len(poly)
    a, b = poly, np.roll(poly, -1, axis=0)
    mid = 0.5 * (a + b)
    half = 0.5 * float(np.hypot(*(b - a).T).max())
    pairs = cKDTree(mid).query_pairs(2.0 * half + 1e-300, output_type="ndarray")
    if len(pairs) == 0:
        return np.zeros((0, 2), int), np.zeros((0, 2))
    k, m = pairs.min(1), pairs.max(1)
    keep = (m - k > 1) & ~((k == 0) & (m == n - 1))
    k, m = k[keep], m[keep]
    d1, d2 = b[k] - a[k], b[m] - a[m]
    den = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    rel = a[m] - a[k]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (rel[:, 0] * d2[:, 1] - rel[:, 1] * d2[:, 0]) / den
        t = (rel[:, 0] * d1[:, 1] - rel[:, 1] * d1[:, 0]) / den
    hit = (den != 0) & (s >= 0) & (s < 1) & (t >= 0) & (t < 1)
    return np.column_stack([k[hit], m[hit]]), a[k[hit]] + s[hit, None] * d1[hit]


def _close_pocket(poly, i, j, point):
    """Cut the closed outline into the loop through vertices i + 1 .. j and the rest, joined
    at `point` (a crossing; None: vertices i .. j and the rest, joined by the chord from j
    to i), and drop the loop that is a pocket: clockwise (outside space pinched off: a void
    the fold closes, filled) or counter-clockwise but inside the other loop (material lapped
    over the body: covered twice, so the body loses that area). Returns (outline, the area
    change: + the void filled, - the area covered twice) or None when neither loop is one
    (two bodies touching, or a thin neck of material)."""
    if point is None:
        inner = poly[i: j + 1]
        outer = np.vstack([poly[j:], poly[: i + 1]])
    else:
        cap = np.asarray(point, float)[None]
        inner = np.vstack([cap, poly[i + 1: j + 1]])
        outer = np.vstack([poly[j + 1:], poly[: i + 1], cap])
    total = polygon_area(poly)
    for loop, keep in ((inner, outer), (outer, inner)):
        area = polygon_area(loop)
        if abs(area) > LAP_MAX_SHARE * abs(total) or len(keep) < 3:
            continue
        if area < 0:
            return keep, -area
        if point is not None and _inside(keep, loop).mean() > 0.5:
            return keep, -area
    return None


def _inside(poly, points):
    """Whether each point lies inside the closed polygon (even-odd rule)."""
    a, b = poly, np.roll(poly, -1, axis=0)
    x, y = points[:, 0][:, None], points[:, 1][:, None]
    crosses = (a[:, 1] > y) != (b[:, 1] > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xc = a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    return (crosses & (x < xc)).sum(1) % 2 == 1


def resolve_laps(poly, size):
    """The outline with every lap closed: where the free surface touches or crosses itself
    (a fold), the pocket of outside space it pinches off is filled, so material lapped onto
    itself becomes one body, as in a forging fold. (The FEM has no self-contact, so the two
    surfaces of a fold run into each other, and gmsh cannot mesh an outline that crosses
    itself or whose resampled chords would.)

    Touching: two points of the outline closer than LAP_GAP local element sizes (`size` at
    the points) while more than LAP_ARC sizes apart along it. Only pockets (loops of outside
    space, clockwise) are closed, never a thin neck of material. Returns (outline, events:
    one dict per closed lap with its kind, position and the area it added)."""
    poly = np.asarray(poly, float)
    events = []
    for _ in range(len(poly)):
        pairs, points = _segment_crossings(poly)
        done = False
        for (k, m), x in zip(pairs, points, strict=True):
            closed = _close_pocket(poly, int(k), int(m), x)
            if closed is not None:
                poly = closed[0]
                events.append(dict(kind="crossing", x=float(x[0]), y=float(x[1]),
                                   area_added=float(closed[1])))
                done = True
                break
        if done:
            continue
        if len(pairs):
            k, m = pairs[0]
            raise RuntimeError(f"remesh: the outline crosses itself at ({points[0][0]:.4g}, "
                               f"{points[0][1]:.4g}) m without pinching off a pocket of "
                               "outside space (two bodies)")
        for i, j in _touching_pairs(poly, size):
            closed = _close_pocket(poly, i, j, None)
            if closed is not None:
                x = 0.5 * (poly[i] + poly[j])
                poly = closed[0]
                events.append(dict(kind="touching", x=float(x[0]), y=float(x[1]),
                                   area_added=float(closed[1])))
                break
        else:
            break
    return poly, events


def _touching_pairs(poly, size):
    """Pairs (i, j), i < j, of outline vertices closer than LAP_GAP local sizes and more
    than LAP_ARC sizes apart along the outline, farthest apart along it first."""
    from scipy.spatial import cKDTree

    h = np.asarray(size(poly), float)
    seg = np.hypot(*(np.roll(poly, -1, axis=0) - poly).T)
    s = np.concatenate([[0.0], np.cumsum(seg)[:-1]])
    perimeter = float(seg.sum())
    pairs = cKDTree(poly).query_pairs(LAP_GAP * float(h.max()), output_type="ndarray")
    if len(pairs) == 0:
        return []
    i, j = pairs.min(1), pairs.max(1)
    hmin = np.minimum(h[i], h[j])
    dist = np.hypot(*(poly[i] - poly[j]).T)
    arc = np.abs(s[j] - s[i])
    arc = np.minimum(arc, perimeter - arc)
    ok = np.flatnonzero((dist < LAP_GAP * hmin) & (arc > LAP_ARC * hmin))
    # the pair farthest apart along the outline first: the mouth of the fold, so the whole
    # pocket closes at once (a pair deeper inside would leave a notch at the mouth)
    ok = ok[np.argsort(-arc[ok], kind="stable")]
    return [(int(i[k]), int(j[k])) for k in ok]


def nearest_on_curve(x_nodes, boundary_edges, points, samples: int = 16,
                     iterations: int = 4):
    """The nearest point of the P2 boundary curve to each point: the nearest of `samples`
    chords per edge (nearest_on_boundary), then Newton on the edge's quadratic parameter
    (the chords are off the curve by their sagitta, which can be as large as the contact
    penetration)."""

    nodes = x_nodes[boundary_edges]  # (B, 3, 2)
    s_grid = np.linspace(0.0, 1.0, samples + 1)
    N, _ = edge_shape(s_grid)
    curve = np.einsum("qa,bak->bqk", N, nodes)
    p0 = curve[:, :-1].reshape(-1, 2)
    seg = curve[:, 1:].reshape(-1, 2) - p0
    l2 = np.maximum((seg * seg).sum(1), 1e-300)
    edge = np.empty(len(points), int)
    s = np.empty(len(points))
    for i, x in enumerate(points):
        t = np.clip(((x - p0) * seg).sum(1) / l2, 0.0, 1.0)
        foot = p0 + t[:, None] * seg
        k = int(np.argmin(((foot - x) ** 2).sum(1)))
        edge[i], s[i] = k // samples, s_grid[k % samples] + t[k] / samples
    xe = nodes[edge]
    for _ in range(iterations):
        # minimise |x(s) - p|^2: x(s) = sum N_a(s) x_a, x'' = 4 (x_0 - 2 x_1 + x_2)
        N, dN = edge_shape(s)
        x = np.einsum("na,nak->nk", N, xe)
        dx = np.einsum("na,nak->nk", dN, xe)
        ddx = 4.0 * (xe[:, 0] - 2.0 * xe[:, 1] + xe[:, 2])
        r = x - points
        g, hess = (r * dx).sum(1), (dx * dx).sum(1) + (r * ddx).sum(1)
        s = np.clip(s - g / np.where(hess > 0, hess, np.inf), 0.0, 1.0)
    N, _ = edge_shape(s)
    return np.einsum("na,nak->nk", N, xe)


def fit_boundary_to(mesh, old_model, hold=None):
    """The new mesh with its boundary nodes moved so that the Gauss points of its boundary
    edges (the contact points) lie on the old deformed boundary curve.

    The new P2 edges interpolate points of the old curve at their nodes only; between them
    they miss it (the old curve kinks at its own vertices) by about the contact penetration
    itself. Left alone, the new contact zone starts out narrower with its points deeper, and
    the re-equilibration moves the stress state it was handed (the die force drops). A
    least-squares fit of the node offsets (3 Gauss points per edge on 3 nodes, vertices
    shared: not exact) brings the new Gauss points towards the old curve, those within
    FIT_MAX_MISS edge lengths of it. Nodes at the positions `hold` (k, 2) (the kept contact
    edges' nodes, already on the old curve) are held where they are."""
    import scipy.sparse.linalg as spla
    from scipy.spatial import cKDTree


    facets = mesh.boundary_facets()
    edges = np.column_stack([mesh.facets[0, facets], mesh.nvertices + facets,
                             mesh.facets[1, facets]])
    X = mesh.doflocs.T.copy()
    xi, _ = gauss3()
    N, _ = edge_shape(xi)
    gauss = np.einsum("qa,bak->bqk", N, X[edges]).reshape(-1, 2)
    target = nearest_on_curve(old_model.positions(), old_model.boundary_edges, gauss)
    length = np.repeat(np.hypot(*(X[edges[:, 2]] - X[edges[:, 0]]).T), 3)
    # a point farther off than that is at a corner the new edge cuts or by a lap closed
    # before meshing (the old curve there is no longer the outline): not fitted
    use = np.hypot(*(target - gauss).T) <= FIT_MAX_MISS * length
    nodes, local = np.unique(edges, return_inverse=True)
    local = local.reshape(edges.shape)
    nb = len(edges)
    rows = np.repeat(np.arange(3 * nb), 3)
    cols = np.repeat(local, 3, axis=0).ravel()
    A = sp.csr_matrix((np.tile(N.ravel(), nb) * np.repeat(use, 3), (rows, cols)),
                      shape=(3 * nb, len(nodes)))
    normal = A.T @ A
    # a node without fitted points stays where it is; a held node does
    pin = np.full(len(nodes), 1e-9)
    if hold is not None and len(hold):
        d, _ = cKDTree(np.asarray(hold, float)).query(X[nodes])
        pin[d <= 1e-9 * float(np.ptp(X, axis=0).max())] = 1e6
    normal = (normal + normal.diagonal().max() * sp.diags(pin)).tocsc()
    offset = spla.splu(normal).solve(A.T @ ((target - gauss) * use[:, None]))
    # a node the fitted points hardly constrain (its other edge's points unfitted) can be
    # thrown far by the least squares: such nodes are left where they are
    reach = np.zeros(len(nodes))
    np.maximum.at(reach, local, np.repeat(FIT_MAX_MISS * length[::3, None], 3, axis=1))
    offset[np.hypot(*offset.T) > reach] = 0.0
    X[nodes] += offset
    return type(mesh)(X.T.copy(), mesh.t)


KEEP_CONTACT_STRETCH = 1.5  # contact edges longer than this x the local size are resampled
KEEP_MAX_TURN = 90.0  # deg: contact edges turning more than this along them are resampled


def kept_contact_edges(model, size) -> np.ndarray:
    """Mask over model.boundary_edges of the edges a remesh keeps as they are: those with a
    contact point in a die, no longer than KEEP_CONTACT_STRETCH local sizes and turning by
    no more than KEEP_MAX_TURN.

    The contact force hangs on a penetration of about a micrometre, and the old contact face
    is wavy at that scale: new edges through it put their contact points elsewhere on it,
    and the die force drops after the re-equilibration. Keeping the contact edges keeps the
    old mesh's contact discretisation on the new mesh."""
    c = model.contact
    if c is None:
        return np.zeros(len(model.boundary_edges), bool)
    x = model.positions()
    _, _, info = c.evaluate(x, x, c.die_disp, tangent=False)
    touching = info["active"].reshape(-1, 3).any(1)
    a, m, b = (x[model.boundary_edges[:, k]] for k in range(3))
    length = np.hypot(*(b - a).T)
    local = size(m)
    # the tangent turn along the quadratic edge, end to end: a contact edge lies along its
    # die (a few degrees on flat faces, more round a fillet or at the contact front); one
    # folded back onto itself (near 180 deg) is a hook the next remesh must not keep
    t0, t1 = 4 * m - 3 * a - b, a - 4 * m + 3 * b
    turn = np.degrees(np.abs(np.arctan2(t0[:, 0] * t1[:, 1] - t0[:, 1] * t1[:, 0],
                                        (t0 * t1).sum(1))))
    return touching & (length <= KEEP_CONTACT_STRETCH * local) & (turn <= KEEP_MAX_TURN)


def restore_kept_edges(mesh, model, keep):
    """The new mesh with the mid-side node of each kept edge (both its ends nodes of the new
    boundary) put back at the old edge's mid-side node (mesh_outline leaves it on the
    chord), so the edge's curve, and its contact points, are the old ones."""
    from scipy.spatial import cKDTree

    x = model.positions()
    old = model.boundary_edges[np.asarray(keep, bool)]
    if len(old) == 0:
        return mesh
    facets = mesh.boundary_facets()
    X = mesh.doflocs.T.copy()
    v0, v1 = mesh.facets[0, facets], mesh.facets[1, facets]
    tree = cKDTree(X[: mesh.nvertices])
    d0, a = tree.query(x[old[:, 0]])
    d1, b = tree.query(x[old[:, 2]])
    tol = 1e-9 * float(np.ptp(X, axis=0).max())
    lookup = {(int(p), int(q)): k for k, (p, q) in enumerate(zip(v0, v1, strict=True))}
    lookup.update({(q, p): k for (p, q), k in list(lookup.items())})
    for i in np.flatnonzero((d0 < tol) & (d1 < tol)):
        k = lookup.get((int(a[i]), int(b[i])))
        if k is not None:
            X[mesh.nvertices + facets[k]] = x[old[i, 1]]
    return type(mesh)(X.T.copy(), mesh.t)


def remesh_mesh(model, size, dies=None, die_disp=None, algorithm: int = 6):
    """A new P2 mesh of model's deformed outline (clipped to the dies when given; laps
    closed, resolve_laps), its boundary fitted to the old curve (fit_boundary_to), the
    relative area change against the deformed old mesh, and the laps closed (events)."""
    from skfem import Basis, ElementTriP2

    keep = kept_contact_edges(model, size)
    poly = outline(model, keep=keep)
    if dies:
        poly = clip_to_dies(poly, dies, die_disp or {}, model)
    poly, laps = resolve_laps(poly, size)
    mesh = restore_kept_edges(mesh_outline(poly, size, algorithm), model, keep)
    mesh = fit_boundary_to(mesh, model, hold=model.positions()[
        np.unique(model.boundary_edges[keep])])
    new_area = float(Basis(mesh, ElementTriP2(), intorder=4).dx.sum())
    old_area = model.area()
    return mesh, (new_area - old_area) / old_area, laps


def relaxed_equilibrium(model, loads, params, stats, stages: int, on_commit=None):
    """Equilibrium at fixed loads reached in `stages` steps: the out-of-balance force R0 of
    the transferred state is released gradually, R(u) = (1 - k / stages) R0, each step
    committed (on_commit(out) after each but the last), the last one the true equilibrium.
    For a re-equilibration whose Newton from R0 at once fails (every line-search step
    inverting an element: a transfer onto a mesh that resolves the contact zone differently
    from the old one). Returns newton's (u, out, history, iterations) of the last step."""
    from .solver import newton

    R0, _, _ = model.evaluate(model.u, loads, tangent=False)
    evaluate = model.evaluate
    try:
        for k in range(1, stages + 1):
            rest = 1.0 - k / stages

            def shifted(u, loads, tangent=True, state=None, trial_state=True, rest=rest):
                R, K, out = evaluate(u, loads, tangent=tangent, state=state,
                                     trial_state=trial_state)
                return R - rest * R0, K, out

            model.evaluate = shifted
            result = newton(model, loads, params, stats)
            if k < stages:
                model.commit(result[0], result[1])
                if on_commit is not None:
                    on_commit(result[1])  # e.g. the dissipation of this step
    finally:
        del model.evaluate  # the instance attribute; the class method again
    return result
