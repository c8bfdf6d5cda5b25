"""Schema, defaults round trip, run-directory contract, command line."""

from __future__ import annotations

import json
import re
import tomllib

import meshio
import numpy as np
import pandas as pd
import pytest

from verification import schema
from verification.case import CASES_DIR, load_case
from verification.cli import main
from verification.rundir import HISTORY_COLUMNS, REQUIRED_POINT_DATA, RunWriter

SHIPPED = sorted(p.stem for p in CASES_DIR.glob("*.toml"))


@pytest.mark.parametrize("name", SHIPPED)
def test_resolved_case_round_trips(name, tmp_path):
    """The resolved TOML is itself a valid case that resolves to the same tables."""
    case = load_case(name)
    path = tmp_path / "resolved.toml"
    path.write_text(case.resolved_toml())
    again = load_case(str(path))
    assert again.resolved == case.resolved
    assert np.array_equal(again.outline.polygon, case.outline.polygon)


def test_defaults_fill_every_key_the_file_leaves_out():
    raw = tomllib.loads((CASES_DIR / "homogeneous_compression.toml").read_text())
    case = load_case("homogeneous_compression")
    filled = 0
    for section in schema.SECTIONS:
        if section.many:
            continue
        for key in section.keys:
            if key.name in raw.get(section.name, {}):
                continue
            if key.default not in (schema.REQUIRED, schema.ABSENT):
                assert case.resolved[section.name][key.name] == key.default
                filled += 1
    assert filled >= 5
    # named and array sections get their defaults too
    assert case.resolved["dies"][0]["fillet_radius"] == 0.0
    assert case.resolved["dies"][0]["model"] == "rigid"


def uncomment(text: str, prefix: str = "# ") -> str:
    """The template with `prefix` taken off the lines that start with it."""
    return "\n".join(line.removeprefix(prefix) for line in text.splitlines()) + "\n"


def test_schema_prints_a_toml_template_that_is_a_valid_case(capsys, tmp_path):
    """`schema` is TOML as printed and, with its "# key = value" lines uncommented, a case the
    loader accepts, holding every key at its default; no line runs past 100 columns."""
    assert main(["schema"]) == 0
    text = capsys.readouterr().out
    assert max(len(line) for line in text.splitlines()) <= 100
    tomllib.loads(text)
    for section in schema.SECTIONS:
        for key in section.keys:
            assert re.search(rf"^#{{1,2}} {key.name} = ", text, re.M), key.name
    assert not re.search(r"= (True|False)\b", text)
    path = tmp_path / "from_schema.toml"
    path.write_text(uncomment(text))
    case = load_case(str(path))
    example = schema.TEMPLATE_EXAMPLE
    for section in schema.SECTIONS:
        if section.many:
            continue
        for key in section.keys:
            if key.default not in (schema.REQUIRED, schema.ABSENT) and key.name not in (
                    example.get(section.name, {})):
                assert case.resolved[section.name][key.name] == key.default, key.name
    assert case.resolved["materials"]["aluminium"]["swift_k"] == 180e6
    assert [d["side"] for d in case.resolved["dies"]] == ["above", "below"]
    # the other workpiece shapes' keys ("## key = value") work when uncommented by hand
    rectangle = []
    for line in uncomment(text).splitlines():
        if line.startswith(("## width = ", "## height = ")):
            line = line.removeprefix("## ")
        elif line == 'shape = "disk"':
            line = 'shape = "rectangle"'
        elif line.startswith("diameter = "):
            continue
        rectangle.append(line)
    path.write_text("\n".join(rectangle) + "\n")
    assert load_case(str(path)).resolved["workpiece"]["shape"] == "rectangle"


def test_show_draws_each_case(tmp_path, capsys):
    for name in ("disk_compression", "die_forging"):
        out = tmp_path / f"{name}.png"
        assert main(["show", name, "--out", str(out)]) == 0
        assert out.stat().st_size > 10_000
        assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_help_for_every_command(capsys):
    for command in ("run", "verify", "show", "schema"):
        with pytest.raises(SystemExit) as exit_info:
            main([command, "--help"])
        assert exit_info.value.code == 0
        assert "Exit codes" in capsys.readouterr().out


def row(k):
    r = {c: float(k) for c in HISTORY_COLUMNS}
    r["reduction"] = 0.1 * k
    return r


def test_run_writer_contract(tmp_path):
    case = load_case("homogeneous_compression")
    out = tmp_path / "run"
    (out / "fields").mkdir(parents=True)
    (out / "fields" / "snapshot_007.vtu").write_text("old")
    (out / "notes.txt").write_text("the user's")
    writer = RunWriter(out, "sph", case.resolved_toml(), quiet=True)
    assert not (out / "fields" / "snapshot_007.vtu").exists(), (
        "an old run's files must not sit beside new ones")
    assert (out / "notes.txt").read_text() == "the user's", "a run deletes only its own files"
    assert json.loads((out / "summary.json").read_text())["status"] == "running"
    points = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    data = {k: np.arange(3.0) for k in REQUIRED_POINT_DATA}
    data["displacement"] = np.ones((3, 2))
    for k in range(3):
        writer.history(row(k))
        writer.markers(float(k), 0.1 * k, np.array([[k, 0.0], [0.0, k]]))
    writer.snapshot(0.0, 0.0, points, data)
    writer.snapshot(0.2, 2.0, points, data, cells=("triangle", np.array([[0, 1, 2]])))
    with pytest.raises(ValueError, match="non-finite"):
        writer.history({**row(4), "force": float("nan")})
    with pytest.raises(ValueError, match="lacks"):
        writer.history({"time": 1.0})
    summary = writer.finish("completed", "", dict(n_particles=3))
    history = pd.read_csv(out / "history.csv")
    assert list(history.columns[: len(HISTORY_COLUMNS)]) == HISTORY_COLUMNS
    assert len(history) == 3 and history["reduction"].iloc[-1] == pytest.approx(0.2)
    markers = pd.read_csv(out / "markers.csv")
    assert list(markers.columns) == ["time", "reduction", "marker", "x", "y"]
    assert len(markers) == 6
    mesh = meshio.read(out / "fields" / "snapshot_001.vtu")
    assert mesh.point_data["displacement"].shape == (3, 3)
    assert "triangle" in mesh.cells_dict
    assert meshio.read(out / "fields" / "snapshot_000.vtu").cells_dict["vertex"].shape == (3, 1)
    pvd = (out / "fields" / "fields.pvd").read_text()
    assert pvd.count("<DataSet") == 2 and 'file="snapshot_001.vtu"' in pvd
    saved = json.loads((out / "summary.json").read_text())
    assert saved["status"] == summary["status"] == "completed"
    assert saved["n_particles"] == 3 and "numpy" in saved["versions"]
    assert tomllib.loads((out / "resolved_case.toml").read_text())["case"]["name"] == (
        "homogeneous_compression")
    assert not list(out.rglob(".*tmp*")), "temporary files left behind"


def test_run_writer_resumes_exactly_from_its_checkpoint(tmp_path):
    case = load_case("homogeneous_compression")
    out = tmp_path / "run"
    writer = RunWriter(out, "fem", case.resolved_toml(), quiet=True, checkpoint_interval_s=0)
    for k in range(3):
        writer.history(row(k))
    assert writer.checkpoint_due()
    writer.save_checkpoint(dict(u=np.arange(4.0) / 3, step=np.int64(3)))
    writer.history(row(3))  # written after the checkpoint: lost with the crash
    writer.flush()
    resumed = RunWriter(out, "fem", case.resolved_toml(), quiet=True, resume=True)
    state = resumed.resume_state()
    assert np.array_equal(state["u"], np.arange(4.0) / 3) and int(state["step"]) == 3
    assert len(pd.read_csv(out / "history.csv")) == 3
    resumed.history(row(3))
    resumed.finish("completed")
    assert not (out / "checkpoint.npz").exists()
    changed = load_case("homogeneous_compression", ["contact.friction=0.1"])
    with pytest.raises(Exception, match="case changed"):
        w = RunWriter(out, "fem", case.resolved_toml(), quiet=True, checkpoint_interval_s=0)
        w.save_checkpoint(dict(a=1.0))
        RunWriter(out, "fem", changed.resolved_toml(), quiet=True, resume=True)
