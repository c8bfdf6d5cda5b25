"""Quadratic triangles from an outline polygon: gmsh (Python API) -> meshio -> scikit-fem.

The outline is resampled at the local element size between its corners (so a densely sampled
arc does not force tiny boundary elements), meshed by gmsh with order-2 triangles, and the
mid-side nodes of boundary edges are then moved onto the original outline, so a sampled arc
becomes a curved P2 edge. The same function meshes a deformed outline (remesh.py).
"""

from __future__ import annotations

import numpy as np

CORNER_ANGLE_DEG = 10.0  # an outline vertex turning more than this is kept as a corner
CORNER_MERGE = 0.5  # of two corners closer than this many local sizes only the sharper is kept


def polyline_distance(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """Distance from each point (n, 2) to an open polyline (k, 2)."""
    p0, p1 = polyline[:-1], polyline[1:]
    t = p1 - p0
    l2 = np.maximum((t * t).sum(1), 1e-300)
    rel = points[:, None, :] - p0[None]
    s = np.clip((rel * t[None]).sum(-1) / l2, 0.0, 1.0)
    d = rel - s[..., None] * t[None]
    return np.sqrt((d * d).sum(-1).min(1))


def size_function(h: float, dies: list[np.ndarray] | None = None, ratio: float = 1.0,
                  band: float = 0.0):
    """Element size at points: h, graded down to ratio*h within `band` of any die surface."""
    def size(points: np.ndarray) -> np.ndarray:
        points = np.atleast_2d(points)
        if not dies or ratio >= 1.0 or band <= 0.0:
            return np.full(len(points), h)
        dist = np.min([polyline_distance(points, d) for d in dies], axis=0)
        return h * (ratio + (1.0 - ratio) * np.clip(dist / band, 0.0, 1.0))
    return size


def corners(polygon: np.ndarray, h_min: float, sizes: np.ndarray | None = None) -> np.ndarray:
    """Indices of outline vertices kept exactly: sharp turns, or ends of long segments.

    With `sizes` (the element size at each vertex), of two corners closer along the outline
    than half the local size only the sharper is kept: two kinks a fraction of an element
    apart (a deformed outline where a free surface folds onto a die: 0.22 mm apart on a
    4 mm mesh) would force a boundary edge that short, and slivers (4.5 deg) beside it."""
    prev = polygon - np.roll(polygon, 1, axis=0)
    nxt = np.roll(polygon, -1, axis=0) - polygon
    a = np.arctan2(prev[:, 0] * nxt[:, 1] - prev[:, 1] * nxt[:, 0], (prev * nxt).sum(1))
    long = (np.hypot(*prev.T) >= 0.5 * h_min) | (np.hypot(*nxt.T) >= 0.5 * h_min)
    keep = (np.abs(np.degrees(a)) > CORNER_ANGLE_DEG) | long
    idx = np.flatnonzero(keep)
    if sizes is not None and len(idx) > 1:
        s = np.concatenate([[0.0], np.cumsum(np.hypot(*nxt.T))])
        perimeter, s = s[-1], s[:-1]
        chosen = []
        for i in idx[np.argsort(-np.abs(a[idx]), kind="stable")]:
            gap = np.abs(s[chosen] - s[i])
            gap = np.minimum(gap, perimeter - gap)
            if np.all(gap >= CORNER_MERGE * np.minimum(sizes[chosen], sizes[i])):
                chosen.append(i)
        idx = np.sort(np.array(chosen))
    return idx if len(idx) else np.array([0])


def resample_outline(polygon: np.ndarray, size) -> np.ndarray:
    """Boundary points at the local element size, corners kept, on the original outline."""
    poly = np.asarray(polygon, dtype=float)
    h_dense = size(poly)
    keep = corners(poly, float(h_dense.min()), h_dense)
    out = []
    n = len(poly)
    for k, start in enumerate(keep):
        stop = keep[(k + 1) % len(keep)]
        if stop <= start:
            stop += n
        run = poly[np.arange(start, stop + 1) % n]
        seg = np.hypot(*np.diff(run, axis=0).T)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        hs = size(run)
        count = np.concatenate([[0.0], np.cumsum(seg * 0.5 * (1 / hs[1:] + 1 / hs[:-1]))])
        m = max(1, int(round(count[-1])))
        targets = np.linspace(0.0, count[-1], m + 1)[:-1]
        sk = np.interp(targets, count, s)
        out.append(np.column_stack([np.interp(sk, s, run[:, 0]), np.interp(sk, s, run[:, 1])]))
    return np.vstack(out)


def project_to_outline(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    closed = np.vstack([polygon, polygon[:1]])
    p0, p1 = closed[:-1], closed[1:]
    t = p1 - p0
    l2 = np.maximum((t * t).sum(1), 1e-300)
    rel = points[:, None, :] - p0[None]
    s = np.clip((rel * t[None]).sum(-1) / l2, 0.0, 1.0)
    d = rel - s[..., None] * t[None]
    j = (d * d).sum(-1).argmin(1)
    i = np.arange(len(points))
    return p0[j] + s[i, j][:, None] * t[j]


# Wall-clock limit of one gmsh mesh generation: on a badly distorted outline gmsh's 2D
# generation can run forever; with the limit it fails as a RuntimeError, and the remesh tries
# its next gmsh algorithm. Normal generations here take well under a second.
GMSH_TIMEOUT_S = 60.0


def _generate(boundary, lc, size, algorithm):
    """gmsh: the P2 mesh of the closed polyline `boundary` (sizes lc at its points, size(x)
    inside); (node tags, coordinates, element types, connectivity)."""
    import gmsh

    started = gmsh.isInitialized()
    if not started:
        # interruptible=False: no SIGINT handler (installing one raises outside the main
        # thread)
        gmsh.initialize(readConfigFiles=False, interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("workpiece")
        tags = [gmsh.model.geo.addPoint(x, y, 0.0, c)
                for (x, y), c in zip(boundary, lc, strict=True)]
        lines = [gmsh.model.geo.addLine(tags[i], tags[(i + 1) % len(tags)])
                 for i in range(len(tags))]
        # one element edge per outline segment: gmsh would otherwise split a segment a bit
        # longer than the local size in two, at its chord midpoint, off a curved outline by
        # the sagitta (the area would shrink)
        for line in lines:
            gmsh.model.geo.mesh.setTransfiniteCurve(line, 2)
        loop = gmsh.model.geo.addCurveLoop(lines)
        surface = gmsh.model.geo.addPlaneSurface([loop])
        gmsh.model.geo.synchronize()
        gmsh.model.addPhysicalGroup(2, [surface])
        gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
        gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 0)
        gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 0)
        gmsh.option.setNumber("Mesh.Algorithm", algorithm)
        gmsh.model.mesh.setSizeCallback(
            lambda dim, tag, x, y, z, lc: float(size(np.array([[x, y]]))[0]))
        gmsh.model.mesh.generate(2)
        gmsh.model.mesh.setOrder(2)
        node_tags, xyz, _ = gmsh.model.mesh.getNodes()
        types, _, conn = gmsh.model.mesh.getElements(2)
    finally:
        gmsh.model.remove()
        if not started:
            gmsh.finalize()
    return node_tags, xyz, list(types), [np.asarray(c) for c in conn]


def _generate_in_child(pipe, *args):
    try:
        pipe.send(_generate(*args))
    except Exception as exc:  # reported to the parent, which raises it as a RuntimeError
        pipe.send(f"{type(exc).__name__}: {exc}")
    finally:
        pipe.close()


def _generate_with_timeout(boundary, lc, size, algorithm, timeout: float = GMSH_TIMEOUT_S):
    """_generate in a forked process, killed after `timeout` s (RuntimeError): gmsh offers
    no way to interrupt a generation that does not end. Where fork is unavailable, in
    process without the limit."""
    import multiprocessing

    if "fork" not in multiprocessing.get_all_start_methods():
        return _generate(boundary, lc, size, algorithm)
    context = multiprocessing.get_context("fork")
    receive, send = context.Pipe(duplex=False)
    child = context.Process(target=_generate_in_child,
                            args=(send, boundary, lc, size, algorithm), daemon=True)
    child.start()
    send.close()
    try:
        if not receive.poll(timeout):
            raise RuntimeError(f"gmsh (algorithm {algorithm}) did not finish meshing the "
                               f"outline ({len(boundary)} points) in {timeout:g} s")
        result = receive.recv()
    except EOFError:
        raise RuntimeError(f"gmsh (algorithm {algorithm}) died meshing the outline "
                           f"(exit code {child.exitcode})") from None
    finally:
        if child.is_alive():
            child.kill()
        child.join()
        receive.close()
    if isinstance(result, str):
        raise RuntimeError(f"gmsh (algorithm {algorithm}): {result}")
    return result


def mesh_outline(polygon: np.ndarray, size, algorithm: int = 6):
    """A scikit-fem MeshTri2 of the region inside the CCW polygon, sized by size(points)."""
    import meshio
    from skfem.io.meshio import from_meshio

    boundary = resample_outline(polygon, size)
    lc = size(boundary)
    node_tags, xyz, types, conn = _generate_with_timeout(boundary, lc, size, algorithm)
    if list(types) != [9]:
        raise RuntimeError(f"gmsh returned element types {list(types)}, expected 6-node tri")
    index = np.zeros(int(node_tags.max()) + 1, dtype=np.int64)
    index[node_tags.astype(np.int64)] = np.arange(len(node_tags))
    cells = index[conn[0].astype(np.int64)].reshape(-1, 6)
    points = xyz.reshape(-1, 3)[:, :2].copy()
    used = np.unique(cells)
    remap = np.full(len(points), -1)
    remap[used] = np.arange(len(used))
    points, cells = points[used], remap[cells]
    # orient counter-clockwise
    a, b, c = points[cells[:, 0]], points[cells[:, 1]], points[cells[:, 2]]
    cw = ((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0]) < 0
    cells[cw] = cells[cw][:, [0, 2, 1, 5, 4, 3]]
    mesh = from_meshio(meshio.Mesh(np.column_stack([points, np.zeros(len(points))]),
                                   [("triangle6", cells)]))
    # mid-side nodes of boundary edges onto the original outline (curved P2 edges)
    facets = mesh.boundary_facets()
    mid = mesh.nvertices + facets
    doflocs = mesh.doflocs.copy()
    doflocs[:, mid] = project_to_outline(doflocs[:, mid].T, np.asarray(polygon, float)).T
    return type(mesh)(doflocs, mesh.t)
