"""`show`: the geometry without gmsh, and a picture cropped to the workpiece."""

from __future__ import annotations

import sys

import matplotlib.pyplot as plt
import numpy as np

from verification.case import load_case
from verification.cli import main
from verification.show import VIEW_MARGIN, draw_geometry


def test_show_without_gmsh_draws_the_geometry_and_says_why(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "gmsh", None)  # `import gmsh` raises ImportError
    out = tmp_path / "disk.png"
    assert main(["show", "disk_compression", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    notes = [line for line in captured.out.splitlines() if line.startswith("fem:")]
    assert len(notes) == 1 and notes[0].startswith("fem: mesh not drawn: gmsh cannot be imported")
    assert "Traceback" not in captured.err
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000


def test_the_forging_picture_is_cropped_to_the_workpiece():
    """The forging's 200 mm dies would make a 56 mm billet a speck: the picture spans the
    workpiece plus VIEW_MARGIN of its larger extent, whatever the dies' width."""
    problem = load_case("die_forging").problem()
    lo, hi = problem["workpiece"]["box_min"], problem["workpiece"]["box_max"]
    margin = VIEW_MARGIN * float(max(hi - lo))
    fig, ax = plt.subplots()
    draw_geometry(ax, problem, problem["loading"]["h0"])
    fig.canvas.draw()
    assert np.allclose(ax.get_xlim(), (lo[0] - margin, hi[0] + margin))
    assert np.allclose(ax.get_ylim(), (lo[1] - margin, hi[1] + margin))
    die_width = np.ptp(problem["dies"][0]["surface"][:, 0])
    assert die_width > 2 * np.ptp(ax.get_xlim()), "the dies must reach out of the picture"
    plt.close(fig)
