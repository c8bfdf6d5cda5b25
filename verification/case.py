"""Load, layer, validate and resolve a case file into the plain data both solvers read.

Layering: built-in defaults (schema.py) < the case file < `--set key.path=value` overrides.
Every error is a `CaseError`: one line naming the file, the key path and what is allowed.
"""

from __future__ import annotations

import copy
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tomli_w

from . import geometry
from .schema import CaseError, resolve_sections

CASES_DIR = Path(__file__).parent / "cases"
ARC_TOLERANCE_FRACTION = 1e-5  # chord sagitta of sampled arcs, as a fraction of h0


def find_case_file(name_or_path: str) -> Path:
    """A path, or the name of a shipped case (`disk_compression`)."""
    path = Path(name_or_path)
    if path.exists():
        return path
    shipped = CASES_DIR / f"{name_or_path.removesuffix('.toml')}.toml"
    if shipped.exists():
        return shipped
    known = ", ".join(sorted(p.stem for p in CASES_DIR.glob("*.toml")))
    raise CaseError(str(name_or_path), "", f"no such case file (shipped cases: {known})")


REMOVE = object()  # `--set key=` with nothing after '=' removes the key


def parse_override(text: str) -> tuple[list[str], object]:
    """`a.b.c=value` with a TOML value; a bare word is taken as a string; `a.b.c=` removes."""
    if "=" not in text:
        raise CaseError("--set", text, "must look like key.path=value", show_value=False)
    path, raw = text.split("=", 1)
    keys = [k.strip() for k in path.strip().split(".")]
    if not all(keys):
        raise CaseError("--set", path, "key path has an empty part", show_value=False)
    if not raw.strip():
        return keys, REMOVE
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return keys, value


def apply_override(raw: dict, keys: list[str], value) -> None:
    node = raw
    for depth, key in enumerate(keys[:-1]):
        if isinstance(node, list):
            match = [t for t in node if isinstance(t, dict) and t.get("name") == key]
            if key.isdigit() and int(key) < len(node):
                node = node[int(key)]
            elif match:
                node = match[0]
            else:
                names = [t.get("name") for t in node if isinstance(t, dict)]
                raise CaseError("--set", ".".join(keys[: depth + 1]),
                                f"no such item (known: {names})", show_value=False)
        else:
            node = node.setdefault(key, {})
            if not isinstance(node, (dict, list)):
                raise CaseError("--set", ".".join(keys[: depth + 1]), "is not a table",
                                show_value=False)
    if isinstance(node, list):
        raise CaseError("--set", ".".join(keys), "name an item of the array first, e.g. "
                        "dies.upper.velocity", show_value=False)
    if value is REMOVE:
        node.pop(keys[-1], None)
    else:
        node[keys[-1]] = value


def read_toml(path: Path) -> dict:
    source = path.name
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise CaseError(source, "", f"cannot read the file ({exc.strerror})") from None
    if not data.strip():
        raise CaseError(source, "", "empty case file: needs at least [case], [materials], "
                        "[workpiece] and [[dies]]")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise CaseError(source, "", "not a text file (not valid UTF-8): a case file is TOML"
                        ) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CaseError(source, "", f"TOML syntax error: {exc}") from None


@dataclass
class Case:
    """A validated case: resolved tables, derived geometry, and the source file name."""

    source: str
    resolved: dict
    outline: geometry.Outline
    profiles: dict  # die name -> geometry.Profile
    h0: float
    file_stem: str | None = None  # the case file's stem, when it was given as a path
    overrides: tuple = ()  # the `--set` overrides layered over the file, as given

    @property
    def run_name(self) -> str:
        """What names the case's default run folder: the file a user gave (a copy of a shipped
        case keeps the shipped [case] name), or the shipped case's name."""
        return self.file_stem or self.name

    @property
    def name(self) -> str:
        return self.resolved["case"]["name"]

    def resolved_toml(self) -> str:
        header = (f"# Resolved case: built-in defaults < {self.source} < --set overrides.\n"
                  "# Every key the solvers used, with its value.\n")
        return header + tomli_w.dumps(self.resolved)

    def problem(self) -> dict:
        """The plain data handed to a solver (see docs/contracts.md)."""
        r = self.resolved
        materials = {name: material_data(name, m) for name, m in r["materials"].items()}
        box_min = self.outline.polygon.min(axis=0)
        box_max = self.outline.polygon.max(axis=0)
        dies = []
        for die in r["dies"]:
            surface = self.profiles[die["name"]].points
            elastic = die["model"] == "elastic"
            dies.append(dict(
                name=die["name"],
                side=die["side"],
                surface=surface.copy(),
                velocity=np.array(die["velocity"], dtype=float),
                model=die["model"],
                material=materials[die["material"]] if elastic else None,
                thickness=die.get("thickness") if elastic else None,
                body=geometry.die_body(surface, die["side"], die["thickness"])
                if elastic else None,
            ))
        loading = r["loading"]
        return dict(
            case_name=self.name,
            workpiece=dict(
                boundary=self.outline.polygon.copy(),
                shape=copy.deepcopy(self.outline.description),
                material=materials[r["workpiece"]["material"]],
                area=self.outline.exact_area,
                polygon_area=geometry.signed_area(self.outline.polygon),
                box_min=box_min,
                box_max=box_max,
            ),
            dies=dies,
            contact=dict(friction=r["contact"]["friction"]),
            loading=dict(
                reduction=loading["reduction"],
                snapshots=np.array(loading["snapshots"], dtype=float),
                force_die=loading["force_die"],
                markers=np.array(loading["markers"], dtype=float).reshape(-1, 2),
                h0=self.h0,
                width0=float(box_max[0] - box_min[0]),
                closing_speed=closing_speed(r["dies"]),
            ),
            sph=dict(r["sph"]),
            fem=dict(r["fem"]),
        )


def material_data(name: str, m: dict) -> dict:
    data = dict(name=name, youngs_modulus=m["youngs_modulus"], poisson_ratio=m["poisson_ratio"],
                density=m["density"], yield_stress=m.get("yield_stress"),
                hardening=m["hardening"], hardening_modulus=m["hardening_modulus"],
                swift_k=m.get("swift_k"), swift_n=m.get("swift_n"), swift_eps0=None,
                plastic=m.get("yield_stress") is not None)
    if data["hardening"] == "swift":
        data["swift_eps0"] = (data["yield_stress"] / data["swift_k"]) ** (1.0 / data["swift_n"])
    return data


def closing_speed(dies: list[dict]) -> float:
    """Rate at which the gap between the dies shrinks: mean v_y below minus mean v_y above."""
    above = [d["velocity"][1] for d in dies if d["side"] == "above"]
    below = [d["velocity"][1] for d in dies if d["side"] == "below"]
    return float(np.mean(below) - np.mean(above))


def load_case_text(path) -> Case:
    """A case from a resolved_case.toml beside a run (already layered and complete)."""
    path = Path(path)
    return cross_check(resolve_sections(read_toml(path), path.name), path.name)


def load_case(name_or_path: str, overrides: list[str] | tuple = ()) -> Case:
    path = find_case_file(name_or_path)
    raw = read_toml(path)
    source = path.name
    for text in overrides:
        keys, value = parse_override(text)
        apply_override(raw, keys, value)
    if overrides:
        source += " (with --set)"
    resolved = resolve_sections(raw, source)
    case = cross_check(resolved, source)
    if Path(name_or_path).exists():
        case.file_stem = path.stem
    case.overrides = tuple(overrides)
    return case


def cross_check(r: dict, source: str) -> Case:
    def fail(key, message, value=None, show_value=True):
        raise CaseError(source, key, message, value, show_value)

    materials = r["materials"]
    for name, m in materials.items():
        p = f"materials.{name}"
        law = m["hardening"]
        if law != "none" and "yield_stress" not in m:
            fail(f"{p}.hardening", "needs yield_stress (hardening of an elastic-only material)",
                 law)
        if law == "swift":
            for key in ("swift_k", "swift_n"):
                if key not in m:
                    fail(f"{p}.{key}", "is required when hardening = \"swift\"")
            if m["swift_k"] <= m["yield_stress"]:
                fail(f"{p}.swift_k", f"must be > yield_stress ({m['yield_stress']:g} Pa) so that "
                     "eps0 = (yield_stress/K)^(1/n) < 1", m["swift_k"])
        else:
            for key in ("swift_k", "swift_n"):
                if key in m:
                    fail(f"{p}.{key}", f"only applies to hardening = \"swift\" (is \"{law}\")",
                         m[key])
        if law != "linear" and m["hardening_modulus"] != 0.0:
            fail(f"{p}.hardening_modulus", f"only applies to hardening = \"linear\" "
                 f"(is \"{law}\")", m["hardening_modulus"])

    work = r["workpiece"]
    if work["material"] not in materials:
        fail("workpiece.material", f"no such material (defined: {sorted(materials)})",
             work["material"])
    shape = work["shape"]
    needs = {"disk": ("diameter",), "rectangle": ("width", "height"), "polygon": ("vertices",)}
    for key in needs[shape]:
        if key not in work:
            fail(f"workpiece.{key}", f"is required for shape = \"{shape}\"")
    for key in ("diameter", "width", "height", "vertices"):
        if key in work and key not in needs[shape]:
            fail(f"workpiece.{key}", f"does not apply to shape = \"{shape}\"", work[key])
    if shape == "polygon":
        try:
            outline = geometry.polygon_outline(work["vertices"])
        except geometry.GeometryError as exc:
            fail("workpiece.vertices", str(exc), show_value=False)
    elif shape == "rectangle":
        outline = geometry.rectangle_outline(work["center"], work["width"], work["height"])
    else:
        h0 = work["diameter"]
        outline = geometry.disk_outline(work["center"], work["diameter"],
                                        ARC_TOLERANCE_FRACTION * h0)
    polygon = outline.polygon
    h0 = float(polygon[:, 1].max() - polygon[:, 1].min())
    tolerance = ARC_TOLERANCE_FRACTION * h0

    dies = r["dies"]
    names = [d["name"] for d in dies]
    for i, name in enumerate(names):
        if name in names[:i]:
            fail(f"dies.{name}.name", "die names must be unique", name)
    profiles = {}
    sides = {"above": [], "below": []}
    for die in dies:
        p = f"dies.{die['name']}"
        if die["model"] == "elastic":
            for key in ("material", "thickness"):
                if key not in die:
                    fail(f"{p}.{key}", "is required for model = \"elastic\"")
        if "material" in die and die["material"] not in materials:
            fail(f"{p}.material", f"no such material (defined: {sorted(materials)})",
                 die["material"])
        try:
            profile = geometry.fillet_profile(die["profile"], die["fillet_radius"], tolerance)
        except geometry.GeometryError as exc:
            key = "fillet_radius" if "fillet" in str(exc) else "profile"
            fail(f"{p}.{key}", str(exc), show_value=False)
        profiles[die["name"]] = profile
        sides[die["side"]].append(die)
        check_die_placement(die, profile, polygon, h0, r["loading"]["reduction"], source)
    for side in ("above", "below"):
        if not sides[side]:
            fail("dies", f"needs a die with side = \"{side}\": the workpiece is pressed between "
                 "a die above and a die below", show_value=False)
    for upper in sides["above"]:
        for lower in sides["below"]:
            if lower["velocity"][1] - upper["velocity"][1] <= 0.0:
                fail(f"dies.{upper['name']}.velocity",
                     f"dies must close toward each other: v_y of '{upper['name']}' (above) must "
                     f"be less than v_y of '{lower['name']}' (below), "
                     f"{lower['velocity'][1]:g} m/s", upper["velocity"])

    loading = r["loading"]
    target = loading["reduction"]
    snaps = loading["snapshots"]
    for i, s in enumerate(snaps):
        if not 0.0 < s <= target:
            fail(f"loading.snapshots[{i}]", f"must be > 0 and <= loading.reduction ({target:g})",
                 s)
        if i and s <= snaps[i - 1]:
            fail(f"loading.snapshots[{i}]", "snapshots must increase", s)
    if "force_die" not in loading:
        loading["force_die"] = names[0]
    elif loading["force_die"] not in names:
        fail("loading.force_die", f"no such die (dies: {names})", loading["force_die"])
    markers = np.array(loading["markers"], dtype=float).reshape(-1, 2)
    if len(markers):
        inside = geometry.contains(polygon, markers, margin=-2 * ARC_TOLERANCE_FRACTION * h0)
        if not inside.all():
            k = int(np.argmin(inside))
            fail(f"loading.markers[{k}]", "must lie inside the workpiece or on its outline",
                 loading["markers"][k])
    return Case(source, r, outline, profiles, h0)


def check_die_placement(die: dict, profile: geometry.Profile, polygon: np.ndarray, h0: float,
                        reduction: float, source: str) -> None:
    """No overlap with the workpiece at t = 0, and a start gap the loading can close (both
    solvers close a gap without load: the dies touch once the stroke has used it up)."""
    surface = profile.points
    key = f"dies.{die['name']}.profile"
    tol = 1e-9 * h0
    region = geometry.die_region(surface, die["side"], 100.0 * h0)
    poked = geometry.contains(region, polygon, margin=tol)
    poking = geometry.contains(polygon, surface, margin=tol)
    if poked.any() or poking.any():
        depth = max(
            geometry.distance_to_polyline(polygon[poked], surface).max() if poked.any() else 0,
            geometry.distance_to_polyline(surface[poking], np.vstack([polygon, polygon[:1]])).max()
            if poking.any() else 0)
        raise CaseError(source, key, f"die overlaps the workpiece at t = 0 (by {depth:.3g} m); "
                        "move it clear of the workpiece", show_value=False)
    gap = min(geometry.distance_to_polyline(polygon, surface).min(),
              geometry.distance_to_polyline(surface, np.vstack([polygon, polygon[:1]])).min())
    stroke = reduction * h0
    if gap >= stroke:
        raise CaseError(source, key, f"die starts {gap:.4g} m from the workpiece: the dies "
                        f"close only loading.reduction x h0 = {stroke:.4g} m, so it never "
                        "touches", show_value=False)
    if not math.isfinite(gap):
        raise CaseError(source, key, "non-finite geometry", show_value=False)
