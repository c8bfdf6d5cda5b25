"""The `[sph]` section of a case file, as plain data.

The verification package turns these into validated keys (type, default, unit, range); this
module imports nothing so the solver owns its parameters without depending on the harness.
Each entry: name, kind ("float" | "int" | "bool" | "str" | "choice"), default ("required" for
none), unit, doc, and optionally min / max / min_exclusive / max_exclusive / choices.

Defaults, and why:

* ``smoothing_ratio = 1.5`` (the paper: 1.2-1.5): under 50 % plane-strain
  compression the lattice stretches 2:1 laterally, and with h = 1.3 dx the lateral support
  keeps one neighbour per side; the 20 x 20 homogeneous case then goes unstable at 46 %
  (force -40 %), while h = 1.5 dx stays within 2 % of the exact force to 50 %.
* ``cfl = 0.3`` of the leapfrog stability bound ``COURANT_LIMIT`` = 0.5 (see below), so the
  automatic step is 60 % of the largest step the solver accepts.
* ``viscosity_alpha = 1.0``, ``viscosity_beta = 2.0``: Monaghan's standard values. With
  ``viscosity_reconstruction`` on (default) the viscosity sees only the part of the relative
  velocity that a linear field does not explain, ``v_ij - (L_i + L_j)/2 . r_ij``: it damps
  particle noise and the waves of the start-up ramp but adds nothing under homogeneous flow,
  where plain Monaghan viscosity (alpha c h rho |D| ~ 10 MPa at the shipped press speeds)
  would bias the press force by several per cent.
* ``artificial_stress`` on with epsilon 0.3, n 4 (Gray, Monaghan & Swift 2001).
* ``kernel_correction`` on: the velocity gradient is renormalised, so it is exact for linear
  fields at free surfaces and on the stretched lattices of large deformation. Uncorrected, the
  cubic spline at h = 1.5 dx has a lattice error of 3.4e-3 in sum V W and 6.7e-3 in the first
  gradient moment even inside (1e-3 only at h = 2 dx; tests/test_sph_kernels.py).
* ``correction_min_eigenvalue = 0.15``: the bound must not bind on an undisturbed body, or
  the correction is not exact where it matters most. The smallest eigenvalue of the moment
  matrix is at a corner particle: 0.236 on the square lattice at h = 1.5 dx, 0.205 and 0.184
  with 10 % and 15 % jitter, so a bound of 0.25 would clip the four corners (first moment
  off by 2.7e-2 there); 0.15 stays below them and still bounds the inverse where the support
  is cut.
* ``hourglass_control = 0`` (off): the pair force resists any departure of x_ij from the
  mean F_i, F_j applied to the reference pair with the elastic modulus E, far above the flow
  stress, so under large plastic flow it stiffens the body (measured, coefficient 10:
  frictionless block at 2 mm, force +11.8 % at 50 %; coarse disk, force +53 % and bulge
  31 % of h0 against the FEM; coefficient 1: +37 %, 10 % of h0). It is for small-strain
  elastic dynamics: the oscillating plate meets its 6 % period only with it
  (tests/test_sph_waves.py sets 10). Its cost is small: a few operations per pair in the
  momentum pass, on pairs the pass visits anyway.
* ``contact_stiffness = 2`` P-wave moduli: the penalty penetration under a 300 MPa die
  pressure is 0.15 % of a spacing, and the contact oscillation stays within the step bound.
"""

COURANT_LIMIT = 0.5  # largest accepted dt = COURANT_LIMIT * h / (c + |v|max) (leapfrog)

PARAMETERS = [
    dict(name="spacing", kind="float", default=1.14e-3, unit="m",
         doc="initial particle spacing", min=0.0, min_exclusive=True),
    dict(name="smoothing_ratio", kind="float", default=1.5, unit="",
         doc="smoothing length h / spacing", min=1.0, max=2.0),
    dict(name="kernel", kind="choice", default="cubic_spline", unit="",
         doc="smoothing kernel", choices=["cubic_spline", "wendland_c2"]),
    dict(name="cfl", kind="float", default=0.3, unit="",
         doc="time step dt = cfl * h / (c + |v|max), also cfl/0.5 of the contact bound",
         min=0.0, max=COURANT_LIMIT, min_exclusive=True),
    dict(name="time_step", kind="float", default=0.0, unit="s",
         doc="fixed time step; 0 = from cfl. Refused above the stability bound "
             "0.5 h / (c + |v_die|max) and the contact bound", min=0.0),
    dict(name="ramp_time", kind="float", default=2.0e-4, unit="s",
         doc="die velocity ramps in smoothly, v = V (1 - cos(pi t / T)) / 2, over this time",
         min=0.0),
    dict(name="update", kind="choice", default="radial_return", unit="",
         doc="stress update: exact radial return on the Jaumann-rotated trial stress, or the "
             "paper's forward-Euler Prandtl-Reuss (Dp matrix) tangent",
         choices=["radial_return", "prandtl_reuss"]),
    dict(name="prandtl_reuss_return", kind="bool", default=False, unit="",
         doc="with update = prandtl_reuss: scale the deviator back onto the yield surface after "
             "each step (the drift is measured before it)"),
    dict(name="volume_projection", kind="bool", default=False, unit="",
         doc="the paper's plastic volume projection: pressure-Poisson projection of the "
             "yielded particles' velocity after each kick (P' = 0 on free surfaces)"),
    dict(name="projection_tolerance", kind="float", default=1e-8, unit="",
         doc="relative residual of the PPE solve (BiCGSTAB with ILU)", min=0.0,
         min_exclusive=True, max=1e-2),
    dict(name="projection_eta", kind="float", default=0.1, unit="h",
         doc="eta of the Cummins-Rudman / Shao-Lo Laplacian, in smoothing lengths", min=0.0,
         min_exclusive=True, max=1.0),
    dict(name="projection_operator", kind="choice", default="exact", unit="",
         doc="exact: P' from D G P' = D u*/dt with the solver's own divergence D and "
             "renormalised gradient G, so the projected velocity is divergence-free on every "
             "unknown, free-surface particles corrected too; shao_lo: the paper's "
             "Cummins-Rudman / Shao-Lo Laplacian and symmetric gradient, unknowns only "
             "corrected (use projection_min_support = 1.9 with it: 1.5 went unstable)",
         choices=["exact", "shao_lo"]),
    dict(name="projection_min_support", kind="float", default=1.5, unit="",
         doc="PPE unknowns only where div r >= this (2 = full kernel support); P' = 0 on the "
             "rest (the free surface; 1.9 also takes the layer where the kernel is "
             "truncated)", min=1.0, max=2.0),
    dict(name="projection_max_iterations", kind="int", default=500, unit="",
         doc="iteration cap of the PPE solve", min=1),
    dict(name="kernel_correction", kind="bool", default=True, unit="",
         doc="renormalise the velocity gradient (exact for linear fields, free surfaces too)"),
    dict(name="correction_min_eigenvalue", kind="float", default=0.15, unit="",
         doc="eigenvalues of the renormalisation moment matrix are bounded below by this",
         min=0.01, max=1.0),
    dict(name="viscosity_alpha", kind="float", default=1.0, unit="",
         doc="Monaghan artificial viscosity, linear term", min=0.0, max=5.0),
    dict(name="viscosity_beta", kind="float", default=2.0, unit="",
         doc="Monaghan artificial viscosity, quadratic term", min=0.0, max=10.0),
    dict(name="viscosity_reconstruction", kind="bool", default=True, unit="",
         doc="viscosity acts on v_ij minus the linear field's part (L_i + L_j)/2 . r_ij"),
    dict(name="artificial_stress", kind="bool", default=True, unit="",
         doc="Gray-Monaghan-Swift artificial stress against the tensile instability"),
    dict(name="artificial_stress_epsilon", kind="float", default=0.3, unit="",
         doc="artificial stress factor epsilon", min=0.0, max=1.0),
    dict(name="artificial_stress_exponent", kind="float", default=4.0, unit="",
         doc="artificial stress exponent n, f = (W(r)/W(spacing))^n", min=1.0, max=8.0),
    dict(name="contact_distance", kind="float", default=0.5, unit="spacing",
         doc="a particle touches a die when its centre is this close (capped at its initial "
             "distance to the workpiece outline; an outer particle reaches on to the outline)",
         min=0.0, max=1.0, min_exclusive=True),
    dict(name="hourglass_control", kind="float", default=0.0, unit="",
         doc="stiffness-based hourglass control coefficient (Ganzenmueller 2015) on pairs that "
             "were neighbours initially; 0 = off (for elastic dynamics, e.g. bending)",
         min=0.0, max=100.0),
    dict(name="wall_ghosts", kind="bool", default=True, unit="",
         doc="particles within 2h of a die they touch get mirror images behind it (full "
             "kernel support along loaded dies, frictionless symmetry)"),
    dict(name="contact_stiffness", kind="float", default=2.0, unit="P-wave modulus",
         doc="penalty stiffness per particle, k = this * (K + 4G/3)", min=0.01, max=20.0),
    dict(name="contact_damping", kind="float", default=0.3, unit="",
         doc="normal contact damping, fraction of critical 2 sqrt(k m)", min=0.0, max=1.0),
    dict(name="friction_stiffness", kind="float", default=1.0, unit="",
         doc="tangential (stick) stiffness / normal penalty stiffness", min=0.01, max=10.0),
    dict(name="neighbour_skin", kind="float", default=0.2, unit="spacing",
         doc="Verlet skin of the neighbour list; rebuilt when a particle moved half of it",
         min=0.0, max=2.0),
    dict(name="output_interval", kind="float", default=0.01, unit="",
         doc="history row every this much reduction (plus snapshots)", min=0.0,
         min_exclusive=True, max=0.5),
    dict(name="energy_tolerance", kind="float", default=0.10, unit="",
         doc="stop (exit 3) when |energy error| / external work exceeds this", min=0.0,
         min_exclusive=True, max=1.0),
    dict(name="quasi_static_ratio", kind="float", default=0.01, unit="",
         doc="warn when kinetic / internal energy exceeds this after the ramp", min=0.0,
         min_exclusive=True),
]
