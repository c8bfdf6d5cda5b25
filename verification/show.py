"""`show`: the case geometry drawn to scale, with particles and mesh where the solvers exist."""

from __future__ import annotations

import importlib
import textwrap
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from . import geometry  # noqa: E402
from .case import Case  # noqa: E402
from .harness import SOLVER_PACKAGES  # noqa: E402

# Modules a solver's discretisation imports only when it is made (the FEM meshes in a forked
# process, where a failed import would surface as a RuntimeError): tried here first.
NEEDS = {"fem": ("gmsh",)}


def missing_module(name: str) -> str | None:
    """Why the discretisation of solver `name` cannot be made here, or None."""
    for needed in NEEDS.get(name, ()):
        try:
            importlib.import_module(needed)
        except (ImportError, OSError) as exc:  # OSError: a shared library gmsh links is absent
            return f"{needed} cannot be imported ({exc})"
    return None


def solver_discretisation(name: str, function: str, problem: dict):
    """The solver's initial discretisation, or (None, why not) when it is not available."""
    try:
        module = importlib.import_module(SOLVER_PACKAGES[name])
    except ImportError as exc:
        return None, f"{name}: not available ({exc})"
    func = getattr(module, function, None)
    if func is None:
        return None, f"{name}: no {function}() yet"
    why = missing_module(name)
    if why:
        return None, f"{name}: {function} not drawn: {why}; the geometry is drawn without it"
    result = func(problem)
    if name == "sph" and not isinstance(result, dict):
        result = {"workpiece": np.asarray(result)}
    if name == "fem" and isinstance(result, dict):
        result = (result["points"], result["cells"])
    elif name == "fem" and hasattr(result, "p") and hasattr(result, "t"):  # a scikit-fem mesh
        result = (np.asarray(result.p).T, np.asarray(result.t).T)
    return result, None


def draw_case(case: Case, out: Path) -> list[str]:
    problem = case.problem()
    notes = []
    particles, note = solver_discretisation("sph", "particles", problem)
    notes += [note] if note else []
    mesh, note = solver_discretisation("fem", "mesh", problem)
    notes += [note] if note else []
    panels = 1 + (particles is not None) + (mesh is not None)
    fig, axes = plt.subplots(1, panels, figsize=(6 * panels, 5.5), squeeze=False)
    axes = axes[0]
    titles = ["geometry"]
    if particles is not None:
        titles.append("SPH particles")
    if mesh is not None:
        titles.append("FEM mesh")
    h0 = problem["loading"]["h0"]
    for ax, title in zip(axes, titles, strict=True):
        draw_geometry(ax, problem, h0)
        ax.set_title(title)
    k = 1
    if particles is not None:
        ax = axes[k]
        k += 1
        size = max(0.5, 2000.0 / max(1, sum(len(p) for p in particles.values())))
        for body, xy in particles.items():
            ax.scatter(xy[:, 0], xy[:, 1], s=size, label=f"{body}: {len(xy)}")
        ax.legend(loc="upper right", fontsize=8)
    if mesh is not None:
        ax = axes[k]
        points, cells = mesh
        tri = np.asarray(cells)[:, :3]
        ax.triplot(points[:, 0], points[:, 1], tri, lw=0.3, color="k")
        ax.text(0.02, 0.02, f"{len(points)} nodes, {len(tri)} elements",
                transform=ax.transAxes, fontsize=8)
    title = f"{case.name}: {case.resolved['case']['description']}"
    fig.suptitle(textwrap.fill(title, 60 * panels), fontsize=9)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.tmp{out.suffix}")
    fig.savefig(tmp, dpi=130)
    plt.close(fig)
    tmp.replace(out)
    return notes


VIEW_MARGIN = 0.3  # the picture shows the workpiece plus this fraction of its larger extent


def view_window(problem: dict) -> tuple[float, float, float, float]:
    """(x min, x max, y min, y max) of the picture: the workpiece and a margin, so that dies
    much wider than the workpiece do not shrink it to a speck."""
    lo, hi = problem["workpiece"]["box_min"], problem["workpiece"]["box_max"]
    margin = VIEW_MARGIN * float(max(hi - lo))
    return lo[0] - margin, hi[0] + margin, lo[1] - margin, hi[1] + margin


def draw_geometry(ax, problem: dict, h0: float) -> None:
    boundary = problem["workpiece"]["boundary"]
    closed = np.vstack([boundary, boundary[:1]])
    ax.plot(closed[:, 0], closed[:, 1], "k-", lw=1.0)
    x_min, x_max, y_min, y_max = view_window(problem)
    centre_x = 0.5 * (problem["workpiece"]["box_min"][0] + problem["workpiece"]["box_max"][0])
    for die in problem["dies"]:
        depth = die["thickness"] or 0.15 * h0
        body = geometry.die_body(die["surface"], die["side"], depth)
        ax.fill(body[:, 0], body[:, 1], facecolor="0.8", edgecolor="0.3", hatch="///", lw=0.8)
        arrow = die["velocity"] / max(np.linalg.norm(die["velocity"]), 1e-300) * 0.1 * h0
        # label and arrow at the die's point nearest the workpiece, inside the picture
        surface = die["surface"]
        mid = np.array([centre_x, np.interp(centre_x, surface[:, 0], surface[:, 1])])
        offset = min(0.5 * depth, 0.5 * (y_max - mid[1] if die["side"] == "above"
                                         else mid[1] - y_min))
        anchor = mid + np.array([0.0, offset if die["side"] == "above" else -offset])
        ax.annotate("", xy=anchor + arrow, xytext=anchor,
                    arrowprops=dict(arrowstyle="->", color="tab:red"))
        ax.text(anchor[0], anchor[1], f" {die['name']} ({die['model']})", fontsize=7,
                va="center")
    markers = problem["loading"]["markers"]
    if len(markers):
        ax.plot(markers[:, 0], markers[:, 1], "r+", ms=8)
    ax.set_xlim(x_min, x_max)
    ax.set_ylim(y_min, y_max)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
