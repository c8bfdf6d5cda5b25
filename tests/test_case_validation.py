"""Every case-file rule: a broken case exits 2 with one exact line naming file and key, and
creates no run directory."""

from __future__ import annotations

import copy
import tomllib

import pytest
import tomli_w

from verification.case import CASES_DIR, load_case
from verification.cli import main

DISK = tomllib.loads((CASES_DIR / "disk_compression.toml").read_text())
F = "disk.toml"


def die(raw, name):
    return next(d for d in raw["dies"] if d["name"] == name)


def put(path, value):
    """An edit that sets raw[path] (dotted; dies addressed by name)."""

    def edit(raw):
        keys = path.split(".")
        node = raw
        for key in keys[:-1]:
            node = die(raw, key) if node is raw.get("dies") else node.setdefault(key, {})
            if key == "dies":
                node = raw["dies"]
        node[keys[-1]] = value

    return edit


def drop(path):
    def edit(raw):
        keys = path.split(".")
        node = raw
        for key in keys[:-1]:
            node = raw["dies"] if key == "dies" else (
                die(raw, key) if node is raw.get("dies") else node[key])
        del node[keys[-1]]

    return edit


def run_edit(raw_edit, tmp_path, capsys):
    raw = copy.deepcopy(DISK)
    raw_edit(raw)
    path = tmp_path / F
    path.write_text(tomli_w.dumps(raw))
    out = tmp_path / "run"
    code = main(["run", str(path), "--solver", "sph", "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip()
    return code, err, out


CASES = [
    # types and ranges
    (put("materials.aluminium.poisson_ratio", 0.5),
     "disk.toml: materials.aluminium.poisson_ratio = 0.5: must be >= 0 and < 0.5"),
    (put("materials.aluminium.poisson_ratio", -0.1),
     "disk.toml: materials.aluminium.poisson_ratio = -0.1: must be >= 0 and < 0.5"),
    (put("materials.aluminium.youngs_modulus", 0.0),
     "disk.toml: materials.aluminium.youngs_modulus = 0.0: must be > 0"),
    (put("materials.aluminium.youngs_modulus", "70 GPa"),
     "disk.toml: materials.aluminium.youngs_modulus = '70 GPa': must be a number"),
    (put("materials.aluminium.density", True),
     "disk.toml: materials.aluminium.density = True: must be a number"),
    (put("materials.aluminium.density", float("nan")),
     "disk.toml: materials.aluminium.density = nan: must be finite"),
    (put("materials.aluminium.yield_stress", float("inf")),
     "disk.toml: materials.aluminium.yield_stress = inf: must be finite"),
    (put("materials.aluminium.swift_n", 1.0),
     "disk.toml: materials.aluminium.swift_n = 1.0: must be > 0 and < 1"),
    (put("materials.aluminium.hardening", "swfit"),
     "disk.toml: materials.aluminium.hardening = 'swfit': must be one of \"none\", "
     "\"linear\", \"swift\" (did you mean 'swift'?)"),
    (put("case.name", "Disk Case"),
     "disk.toml: case.name = 'Disk Case': must match [a-z0-9_]+"),
    (put("contact.friction", 1.5), "disk.toml: contact.friction = 1.5: must be >= 0 and <= 1"),
    (put("loading.reduction", 0.96),
     "disk.toml: loading.reduction = 0.96: must be > 0 and <= 0.95"),
    (put("loading.reduction", 0.0),
     "disk.toml: loading.reduction = 0.0: must be > 0 and <= 0.95"),
    (put("workpiece.center", [0.0]),
     "disk.toml: workpiece.center = [0.0]: must be a pair [x, y]"),
    (put("workpiece.diameter", -0.04),
     "disk.toml: workpiece.diameter = -0.04: must be > 0"),
    (put("sph.spacing", 0.0), "disk.toml: sph.spacing = 0.0: must be > 0"),
    (put("fem.mesh_size", "fine"), "disk.toml: fem.mesh_size = 'fine': must be a number"),
    (put("dies.upper.velocity", [0.0, float("nan")]),
     "disk.toml: dies.upper.velocity = [0.0, nan]: must be finite"),
    (put("dies.upper.fillet_radius", -1e-3),
     "disk.toml: dies.upper.fillet_radius = -0.001: must be >= 0"),
    (put("dies.upper.model", "plastic"),
     "disk.toml: dies.upper.model = 'plastic': must be one of \"rigid\", \"elastic\" "
     "(did you mean 'elastic'?)"),
    (put("dies.upper.side", "top"),
     "disk.toml: dies.upper.side = 'top': must be one of \"above\", \"below\""),
    (put("loading.snapshots", "all"),
     "disk.toml: loading.snapshots = 'all': must be a list of numbers"),
    # missing and unknown keys
    (drop("materials.aluminium.density"),
     "disk.toml: materials.aluminium.density: is required (mass density)"),
    (drop("workpiece.material"),
     "disk.toml: workpiece.material: is required (name of a [materials.NAME] table)"),
    (drop("workpiece.diameter"),
     "disk.toml: workpiece.diameter: is required for shape = \"disk\""),
    (drop("case"), "disk.toml: case: section is required (identification)"),
    (drop("workpiece"), "disk.toml: workpiece: section is required (the deforming body)"),
    (drop("dies.upper.velocity"),
     "disk.toml: dies.upper.velocity: is required (constant die velocity after the ramp)"),
    (put("materials.aluminium.youngs_modulu", 70e9),
     "disk.toml: materials.aluminium.youngs_modulu: unknown key (did you mean "
     "'youngs_modulus'?)"),
    (put("sph.spacng", 1e-3), "disk.toml: sph.spacng: unknown key (did you mean 'spacing'?)"),
    (put("loadin", {"reduction": 0.5}),
     "disk.toml: loadin: unknown section (did you mean 'loading'?)"),
    # cross-checks
    (put("workpiece.material", "titanium"),
     "disk.toml: workpiece.material = 'titanium': no such material (defined: "
     "['aluminium', 'steel'])"),
    (put("dies.upper.material", "copper"),
     "disk.toml: dies.upper.material = 'copper': no such material (defined: "
     "['aluminium', 'steel'])"),
    (put("workpiece.width", 0.04),
     "disk.toml: workpiece.width = 0.04: does not apply to shape = \"disk\""),
    (put("materials.aluminium.hardening", "linear"),
     "disk.toml: materials.aluminium.swift_k = 180000000.0: only applies to hardening = "
     "\"swift\" (is \"linear\")"),
    (drop("materials.aluminium.swift_k"),
     "disk.toml: materials.aluminium.swift_k: is required when hardening = \"swift\""),
    (put("materials.aluminium.swift_k", 30e6),
     "disk.toml: materials.aluminium.swift_k = 30000000.0: must be > yield_stress (3.4e+07 Pa)"
     " so that eps0 = (yield_stress/K)^(1/n) < 1"),
    (put("materials.steel.hardening", "swift"),
     "disk.toml: materials.steel.hardening = 'swift': needs yield_stress (hardening of an "
     "elastic-only material)"),
    (put("dies.upper.velocity", [0.0, 6.0]),
     "disk.toml: dies.upper.velocity = [0.0, 6.0]: dies must close toward each other: v_y of "
     "'upper' (above) must be less than v_y of 'lower' (below), 5 m/s"),
    (put("dies.upper.profile", [[-0.04, 0.019], [0.04, 0.019]]),
     "disk.toml: dies.upper.profile: die overlaps the workpiece at t = 0 (by 0.001 m); move "
     "it clear of the workpiece"),
    (put("dies.upper.profile", [[-0.04, 0.023], [0.04, 0.023]]),
     "disk.toml: dies.upper.profile: die starts 0.003 m from the workpiece: must start within"
     " 0.05 h0 = 0.002 m"),
    (put("dies.upper.profile", [[0.04, 0.02], [-0.04, 0.02]]),
     "disk.toml: dies.upper.profile: x must be non-decreasing (point 1 goes back)"),
    (put("dies.upper.profile", [[-0.04, 0.02], [-0.04, 0.02], [0.04, 0.02]]),
     "disk.toml: dies.upper.profile: repeated point 1"),
    (lambda raw: (put("dies.upper.profile", [[-0.04, 0.03], [-0.01, 0.03], [-0.01, 0.02],
                                             [0.01, 0.02], [0.01, 0.03], [0.04, 0.03]])(raw),
                  put("dies.upper.fillet_radius", 0.012)(raw)),
     "disk.toml: dies.upper.fillet_radius: fillet_radius 0.012 m does not fit at point 1 "
     "(needs 0.024 m of a 0.01 m edge)"),
    (put("dies.upper.model", "elastic") if False else
     (lambda raw: (put("dies.upper.model", "elastic")(raw),
                   drop("dies.upper.thickness")(raw))),
     "disk.toml: dies.upper.thickness: is required for model = \"elastic\""),
    (lambda raw: raw["dies"].append(copy.deepcopy(raw["dies"][0])),
     "disk.toml: dies.upper.name = 'upper': die names must be unique"),
    (lambda raw: raw.__setitem__("dies", [raw["dies"][0]]),
     "disk.toml: dies: needs a die with side = \"below\": the workpiece is pressed between a "
     "die above and a die below"),
    (put("loading.snapshots", [0.1, 0.6]),
     "disk.toml: loading.snapshots[1] = 0.6: must be > 0 and <= loading.reduction (0.5)"),
    (put("loading.snapshots", [0.2, 0.1]),
     "disk.toml: loading.snapshots[1] = 0.1: snapshots must increase"),
    (put("loading.force_die", "middle"),
     "disk.toml: loading.force_die = 'middle': no such die (dies: ['upper', 'lower'])"),
    (put("loading.markers", [[0.03, 0.0]]),
     "disk.toml: loading.markers[0] = [0.03, 0.0]: must lie inside the workpiece or on its "
     "outline"),
    (lambda raw: (put("workpiece.shape", "polygon")(raw), drop("workpiece.diameter")(raw),
                  put("workpiece.vertices",
                      [[-0.02, -0.02], [0.02, 0.02], [0.02, -0.02], [-0.02, 0.02]])(raw)),
     "disk.toml: workpiece.vertices: polygon intersects itself (edges 0 and 2)"),
    (lambda raw: (put("workpiece.shape", "polygon")(raw), drop("workpiece.diameter")(raw),
                  put("workpiece.vertices",
                      [[-0.02, -0.02], [-0.02, 0.02], [0.02, 0.02], [0.02, -0.02]])(raw)),
     "disk.toml: workpiece.vertices: vertices must be counter-clockwise (signed area is not "
     "positive)"),
]


@pytest.mark.parametrize("edit, message", CASES, ids=range(len(CASES)))
def test_rule_gives_exact_one_line_message(edit, message, tmp_path, capsys):
    code, err, out = run_edit(edit, tmp_path, capsys)
    assert code == 2
    assert len(err.splitlines()) == 1, err
    assert err == f"error: {message}"
    assert not out.exists(), "invalid input must not create a run directory"


def test_flat_punch_narrower_than_the_workpiece_is_valid(tmp_path):
    raw = copy.deepcopy(DISK)
    put("dies.upper.profile", [[-0.04, 0.03], [-0.01, 0.03], [-0.01, 0.02], [0.01, 0.02],
                               [0.01, 0.03], [0.04, 0.03]])(raw)
    put("dies.upper.fillet_radius", 0.002)(raw)
    path = tmp_path / F
    path.write_text(tomli_w.dumps(raw))
    case = load_case(str(path))
    surface = case.problem()["dies"][0]["surface"]
    assert surface[:, 1].min() == pytest.approx(0.02, abs=1e-12)
    assert len(surface) > 6  # the four corners were rounded


@pytest.mark.parametrize("content, message", [
    (b"", "disk.toml: empty case file: needs at least [case], [materials], [workpiece] and "
          "[[dies]]"),
    (b"  \n\n", "disk.toml: empty case file: needs at least [case], [materials], [workpiece] "
                "and [[dies]]"),
    (b"\x89PNG\r\n\x1a\n\xff\xfe\x00", "disk.toml: not a text file (not valid UTF-8): a case "
                                       "file is TOML"),
    (b"[case]\nname = \"x\n", None),
])
def test_unreadable_files(content, message, tmp_path, capsys):
    path = tmp_path / F
    path.write_bytes(content)
    code = main(["run", str(path), "--solver", "fem", "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    if message is None:
        assert err.startswith("error: disk.toml: TOML syntax error:") and "line 2" in err
    else:
        assert err == f"error: {message}"
    assert not (tmp_path / "run").exists()


def test_set_overrides_layer_over_the_file():
    case = load_case("disk_compression", ["sph.spacing=2e-3", "dies.upper.velocity=[0, -2]",
                                          "contact.friction=0.1", "case.description=swept"])
    assert case.resolved["sph"]["spacing"] == 2e-3
    assert case.resolved["dies"][0]["velocity"] == [0.0, -2.0]
    assert case.resolved["contact"]["friction"] == 0.1
    assert case.resolved["case"]["description"] == "swept"


def test_bad_override_names_the_key(capsys, tmp_path):
    code = main(["run", "disk_compression", "--solver", "sph", "--set", "sph.spacing=-1",
                 "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert err == "error: disk_compression.toml (with --set): sph.spacing = -1.0: must be > 0"
    code = main(["run", "disk_compression", "--solver", "sph", "--set", "dies.middle.model=x"])
    err = capsys.readouterr().err.strip()
    assert err == "error: --set: dies.middle: no such item (known: ['upper', 'lower'])"


def test_unknown_case_lists_shipped_ones(capsys):
    assert main(["show", "no_such_case"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == ("error: no_such_case: no such case file (shipped cases: die_forging, "
                   "disk_compression, homogeneous_compression)")
