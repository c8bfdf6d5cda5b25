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
