"""Quadrature and shape functions of a quadratic (3-node) boundary edge on [0, 1].

Shared by the model (boundary weights, follower pressure), the contact (its points are the
edge Gauss points) and the remesh (outline sampling, boundary fit), so none of them imports
another for it.
"""

from __future__ import annotations

import numpy as np


def gauss3():
    """3-point Gauss-Legendre points and weights on [0, 1] (exact to degree 5)."""
    xi = 0.5 + 0.5 * np.array([-np.sqrt(0.6), 0.0, np.sqrt(0.6)])
    return xi, np.array([5.0, 8.0, 5.0]) / 18.0


def edge_shape(xi):
    """Quadratic edge shape functions and their derivatives at points xi of [0, 1], node
    order (end 0, middle, end 1)."""
    N = np.column_stack([(1 - xi) * (1 - 2 * xi), 4 * xi * (1 - xi), xi * (2 * xi - 1)])
    dN = np.column_stack([4 * xi - 3, 4 - 8 * xi, 4 * xi - 1])
    return N, dN
