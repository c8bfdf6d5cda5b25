"""Rigid-die contact geometry: the contact normal on sampled fillets."""

import numpy as np

from fem_reference.contact import RigidContact


def _contact(surface, side="above"):
    # one dummy P2 edge: the geometry queries do not use the mesh
    X = np.array([[0.0, 0.0], [0.5, 0.0], [1.0, 0.0]])
    dies = [dict(name="d", side=side, surface=np.asarray(surface, float))]
    return RigidContact(np.array([[0, 1, 2]]), X, dies, 0.0, 1.0, 1.0, 1.0)


def _arc(radius, n):
    """A quarter arc sampled with n chords, centre at the origin, from (0, r) to (r, 0):
    increasing x, as a die profile."""
    theta = np.linspace(0.5 * np.pi, 0.0, n + 1)
    return np.column_stack([radius * np.cos(theta), radius * np.sin(theta)])


def test_normal_on_a_sampled_arc_is_continuous_and_close_to_the_exact_one():
    """A lower die whose surface is a quarter arc (its body inside the circle), and points
    1e-6 off it, swept along it: the contact normal turns smoothly (largest change between
    neighbouring points far under the 2.25 degree chord angle, which the segment normal
    jumps by at every vertex) and stays within half a chord angle of the exact radial normal;
    the gap is the offset to within the chord sagitta."""
    r, n = 2e-3, 40
    c = _contact(_arc(r, n), side="below")
    phi = np.linspace(0.1, 0.5 * np.pi - 0.1, 4001)
    chord = np.degrees(0.5 * np.pi / n)
    sagitta = r * (1 - np.cos(0.25 * np.pi / n))
    exact = np.column_stack([np.cos(phi), np.sin(phi)])
    for offset in (1e-6, -1e-6):  # outside the die and penetrating
        gap, normal, _, which = c.gaps((r + offset) * exact, {})
        assert (which == 0).all()
        turn = np.degrees(np.abs(np.diff(np.unwrap(np.arctan2(normal[:, 1], normal[:, 0])))))
        assert turn.max() < 0.1 * chord
        off = np.degrees(np.arccos(np.clip((normal * exact).sum(1), -1.0, 1.0)))
        assert off.max() < 0.5 * chord + 1e-9
        assert np.abs(gap - offset).max() < sagitta + 1e-12


def test_straight_die_and_sharp_corner_keep_their_segment_normals():
    """A flat die gives exactly the flat normal everywhere; at a 90 degree corner (a
    designed corner, not a sampled arc) the normal is not blended: each side keeps its own."""
    c = _contact([[-1.0, 0.0], [0.0, 0.0], [1.0, 0.0]])
    x = np.column_stack([np.linspace(-0.9, 0.9, 101), np.full(101, 1e-6)])
    gap, normal, tangent, _ = c.gaps(x, {})
    assert np.array_equal(normal, np.tile([0.0, -1.0], (101, 1)))
    np.testing.assert_allclose(gap, -1e-6, rtol=1e-9)
    corner = _contact([[-1.0, 0.0], [0.0, 0.0], [0.0, -1.0]])
    near = np.array([[-1e-3, 1e-6], [-1e-6, -1e-3]])
    _, normal, _, _ = corner.gaps(near, {})
    np.testing.assert_allclose(normal, [[0.0, -1.0], [-1.0, 0.0]], atol=1e-12)


def test_nearest_segment_kernel_is_the_array_expression_to_the_bit():
    """contact._nearest_segments against the points x segments array expression it replaced
    (clip of the projection, offset, argmin of the squared distance), on a sampled fillet of
    the forging's kind and on points on, inside and far off it: segment, parameter, offset and
    squared distance equal to the last bit."""
    from fem_reference.contact import _nearest_segments

    angle = np.linspace(0.0, 0.5 * np.pi, 46)
    arc = np.column_stack([2e-3 * np.sin(angle), 2e-3 * (1.0 - np.cos(angle))])
    surface = np.vstack([[[-0.02, 0.0]], arc, [[0.02, arc[-1, 1]]]])
    p0, t = surface[:-1], surface[1:] - surface[:-1]
    length = np.hypot(*t.T)
    rng = np.random.default_rng(2)
    x = np.vstack([surface, 0.5 * (surface[1:] + surface[:-1]),
                   rng.uniform([-0.025, -0.005], [0.025, 0.01], size=(500, 2))])
    rel = x[:, None, :] - p0[None]
    s = np.clip((rel * t[None]).sum(-1) / length**2, 0.0, 1.0)
    d = rel - s[..., None] * t[None]
    dist = (d * d).sum(-1)
    j = dist.argmin(1)
    i = np.arange(len(x))
    segment, along, dist2 = np.empty(len(x), np.int64), np.empty(len(x)), np.empty(len(x))
    offset = np.empty((len(x), 2))
    _nearest_segments(x, p0, t, length**2, segment, along, offset, dist2)
    assert np.array_equal(segment, j)
    assert np.array_equal(along, s[i, j])
    assert np.array_equal(offset, d[i, j])
    assert np.array_equal(dist2, dist[i, j])


def _gaps_as_arrays(contact, x, die_disp):
    """RigidContact.gaps as the array expressions that the compiled _die_gaps replaced."""
    from fem_reference.contact import _nearest_segments

    n = len(x)
    best, gap = np.full(n, np.inf), np.full(n, np.inf)
    normal, tangent, which = np.zeros((n, 2)), np.zeros((n, 2)), np.full(n, -1)
    for k, die in enumerate(contact.dies):
        surf = die["surface"] + np.asarray(die_disp.get(die["name"], (0.0, 0.0)))
        t, length, nrm, vertex_normal, blend = die["segments"]
        j, s, dist, d = np.empty(n, np.int64), np.empty(n), np.empty(n), np.empty((n, 2))
        _nearest_segments(x, np.ascontiguousarray(surf[:-1]), t, length**2, j, s, d, dist)
        along = s * length[j]
        b0, b1 = blend[j], blend[j + 1]
        w0 = np.where(b0 > 0.0, np.clip(1.0 - along / np.maximum(b0, 1e-300), 0.0, 1.0), 0.0)
        w1 = np.where(b1 > 0.0, np.clip(1.0 - (length[j] - along) / np.maximum(b1, 1e-300),
                                        0.0, 1.0), 0.0)
        nj = (nrm[j] + w0[:, None] * (vertex_normal[j] - nrm[j])
              + w1[:, None] * (vertex_normal[j + 1] - nrm[j]))
        nj /= np.hypot(*nj.T)[:, None]
        sign = 1.0 if die["side"] != "below" else -1.0
        tj = sign * np.column_stack([-nj[:, 1], nj[:, 0]])
        inside = (x[:, 0] >= surf[0, 0]) & (x[:, 0] <= surf[-1, 0])
        take = inside & (np.sqrt(dist) < best)
        best = np.where(take, np.sqrt(dist), best)
        gap = np.where(take, (d * nj).sum(1), gap)
        normal[take], tangent[take], which[take] = nj[take], tj[take], k
    return gap, normal, tangent, which


def test_compiled_gaps_are_the_array_expressions_to_the_bit():
    """RigidContact.gaps (compiled per die) against the array expressions it replaced, for two
    dies with sampled fillets (blended normals) and a sharp corner, displaced, on points on,
    between, inside and far off them, and beyond a die's ends: gap, normal, tangent and die
    index equal to the last bit."""
    angle = np.linspace(0.0, 0.5 * np.pi, 46)
    arc = np.column_stack([2e-3 * np.sin(angle), 2e-3 * (1.0 - np.cos(angle))])
    upper = np.vstack([[[-0.02, 0.0]], arc, [[0.01, arc[-1, 1]], [0.01, 0.01], [0.02, 0.01]]])
    lower = np.column_stack([upper[:, 0], -upper[:, 1]])[::-1]
    lower[:, 0] = -lower[:, 0]
    X = np.array([[0.0, 0.0], [0.5, 0.0], [1.0, 0.0]])
    dies = [dict(name="upper", side="above", surface=upper + [0.0, 0.004]),
            dict(name="lower", side="below", surface=lower - [0.0, 0.004])]
    contact = RigidContact(np.array([[0, 1, 2]]), X, dies, 0.0, 1.0, 1.0, 1.0)
    rng = np.random.default_rng(3)
    x = np.vstack([upper + [0.0, 0.004], 0.5 * (upper[1:] + upper[:-1]) + [0.0, 0.004],
                   rng.uniform([-0.03, -0.01], [0.03, 0.015], size=(2000, 2))])
    disp = {"upper": np.array([1e-4, -2e-3]), "lower": np.array([0.0, 1.5e-3])}
    got = contact.gaps(x, disp)
    want = _gaps_as_arrays(contact, x, disp)
    assert (got[3] == 0).any() and (got[3] == 1).any() and (got[3] == -1).any()
    for a, b in zip(got, want, strict=True):
        assert np.array_equal(a, b)
