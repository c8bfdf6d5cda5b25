"""Every case-file rule: a broken case exits 2 with one exact line naming file and key, and
creates no run directory. The corpus of broken files is tests/malformed/ (expected.toml holds
the line each must print)."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path

import pytest
import tomli_w

from verification.case import CASES_DIR, load_case
from verification.cli import main
from verification.schema import CaseError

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


MALFORMED = Path(__file__).parent / "malformed"
EXPECTED = tomllib.loads((MALFORMED / "expected.toml").read_text())


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_malformed_corpus_gives_exact_one_line_message(name, tmp_path, capsys):
    """Each file of tests/malformed/ breaks one rule of the case contract."""
    out = tmp_path / "run"
    code = main(["run", str(MALFORMED / name), "--solver", "sph", "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert err == f"error: {EXPECTED[name]}"
    assert not out.exists(), "invalid input must not create a run directory"


def test_corpus_covers_every_rule_family():
    messages = " ".join(EXPECTED.values())
    for phrase in ("is required", "unknown key", "unknown section", "must be a number",
                   "must be finite", "must be >=", "must be one of", "no such material",
                   "intersects itself", "counter-clockwise", "close toward each other",
                   "overlaps the workpiece", "never touches", "non-decreasing",
                   "does not fit", "<= loading.reduction", "must increase", "empty case file",
                   "not a text file", "TOML syntax error", "no such die", "must lie inside"):
        assert phrase in messages, phrase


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
    shipped = ", ".join(sorted(p.stem for p in CASES_DIR.glob("*.toml")))
    assert "disk_compression" in shipped and "die_forging" in shipped
    assert err == f"error: no_such_case: no such case file (shipped cases: {shipped})"


def test_empty_override_removes_a_key():
    case = load_case("disk_compression", ["materials.aluminium.hardening=none",
                                          "materials.aluminium.swift_k=",
                                          "materials.aluminium.swift_n="])
    assert case.resolved["materials"]["aluminium"]["hardening"] == "none"
    assert "swift_k" not in case.resolved["materials"]["aluminium"]


def test_unwritable_run_directory_fails_at_start(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    out = blocker / "run"
    code = main(["run", "homogeneous_compression", "--solver", "sph", "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    assert err.startswith(f"error: {out}: --out: cannot write the run directory here")


def test_full_disk_fails_at_start(tmp_path, capsys, monkeypatch):
    import shutil
    from collections import namedtuple

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda path: usage(10**9, 10**9 - 2**20, 2**20))
    out = tmp_path / "run"
    code = main(["run", "homogeneous_compression", "--solver", "fem", "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert err == (f"error: {out}: --out: only 1.0 MiB free on this disk; a run needs at least "
                   "64 MiB")
    assert not out.exists()


def test_a_name_with_a_newline_is_refused_on_one_line(tmp_path):
    """A die named "\\n" appears in the key path of its own error: escaped, still one line."""
    raw = tomllib.loads((CASES_DIR / "die_forging.toml").read_text())
    raw["dies"][0]["name"] = "\n"
    path = tmp_path / "edited.toml"
    path.write_text(tomli_w.dumps(raw))
    with pytest.raises(CaseError) as caught:
        load_case(str(path))
    message = str(caught.value)
    assert "\n" not in message and message.startswith("edited.toml: dies.\\n.name")
