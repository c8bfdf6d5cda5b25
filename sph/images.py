"""Mirror images of particles behind a rigid die: where an image sits and how it moves.

Every pass that sees a die through images (velocity gradient, momentum, projection) uses
these, so the image is the same body in all of them. A particle's images are slots of
`records.Images` (`contact.select_ghosts` writes them): slot q sits at x_b + goff[q, b] and
mirrors b's motion about gsn[q, b]."""

from __future__ import annotations

from numba import njit


@njit(cache=True, inline="always")
def image_offset(xa0, xa1, x, b, goff, q):
    """Vector from image q of particle b to the point xa, and its squared length."""
    d0 = xa0 - (x[b, 0] + goff[q, b, 0])
    d1 = xa1 - (x[b, 1] + goff[q, b, 1])
    return d0, d1, d0 * d0 + d1 * d1


@njit(cache=True, inline="always")
def image_velocity(v, gvd, b, n0, n1):
    """Velocity of an image of b mirrored about normal n: b's velocity relative to the die
    (gvd[b]) with its normal part reversed, so the die surface sees no normal flux."""
    rv0 = v[b, 0] - gvd[b, 0]
    rv1 = v[b, 1] - gvd[b, 1]
    vn = rv0 * n0 + rv1 * n1
    return gvd[b, 0] + rv0 - 2.0 * vn * n0, gvd[b, 1] + rv1 - 2.0 * vn * n1
