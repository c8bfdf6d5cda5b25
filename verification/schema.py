"""The case-file contract: every key, its type, default, unit and allowed range.

The same `Key` definitions validate a case, fill its defaults and print `schema`, so the
documentation cannot drift from what is enforced. The solver sections `[sph]` and `[fem]`
come from the solver packages' own plain-data ``PARAMETERS`` lists, so each solver owns its
parameters without importing this package.
"""

from __future__ import annotations

import difflib
import json
import math
import re
import textwrap
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import fem_reference.parameters as fem_parameters
import sph.parameters as sph_parameters


class CaseError(Exception):
    """Invalid case input: one line naming the file, the key path and what is allowed."""

    def __init__(self, source: str, key: str, message: str, value: Any = None, show_value=True):
        self.source, self.key, self.message = source, key, message
        where = f"{source}: {key}" if key else f"{source}"
        if show_value and value is not None:
            where += f" = {format_value(value)}"
        super().__init__(one_line(f"{where}: {message}"))


def one_line(text: str) -> str:
    """`text` with its control characters escaped: a key path holds user strings (a die's
    name), and the error must stay one line."""
    return "".join(c if c.isprintable() else c.encode("unicode_escape").decode() for c in text)


def format_value(value: Any) -> str:
    if isinstance(value, str):
        return repr(value)
    if isinstance(value, float):
        return repr(value)
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


REQUIRED = object()  # sentinel default: the key must be given
ABSENT = object()  # sentinel default: the key may be left out and then stays out


@dataclass(frozen=True)
class Key:
    """One case-file key.

    kind: "float", "int", "bool", "str", "choice", "point" ([x, y]), "points" ([[x, y], ...]),
    "floats" ([f, ...]).
    """

    name: str
    kind: str
    default: Any
    unit: str = ""
    doc: str = ""
    min: float | None = None
    max: float | None = None
    min_exclusive: bool = False
    max_exclusive: bool = False
    choices: tuple = ()
    pattern: str | None = None

    def range_text(self) -> str:
        if self.kind == "choice":
            return "one of " + ", ".join(f'"{c}"' for c in self.choices)
        if self.pattern:
            return f"matches {self.pattern}"
        parts = []
        if self.min is not None:
            parts.append(f"{'>' if self.min_exclusive else '>='} {self.min:g}")
        if self.max is not None:
            parts.append(f"{'<' if self.max_exclusive else '<='} {self.max:g}")
        return " and ".join(parts)


def key_from_spec(spec: dict) -> Key:
    """Build a Key from a solver package's plain-data parameter description."""
    default = spec["default"]
    if default == "required":
        default = REQUIRED
    return Key(
        name=spec["name"],
        kind=spec["kind"],
        default=default,
        unit=spec.get("unit", ""),
        doc=spec.get("doc", ""),
        min=spec.get("min"),
        max=spec.get("max"),
        min_exclusive=spec.get("min_exclusive", False),
        max_exclusive=spec.get("max_exclusive", False),
        choices=tuple(spec.get("choices", ())),
    )


@dataclass
class Section:
    """A table of keys. `many` sections are tables of named tables or arrays of tables."""

    name: str
    keys: list[Key]
    doc: str = ""
    many: str | None = None  # None | "named" ([materials.NAME]) | "array" ([[dies]])
    required: bool = True
    by_name: dict = field(init=False)

    def __post_init__(self):
        self.by_name = {k.name: k for k in self.keys}


POSITIVE = dict(min=0.0, min_exclusive=True)

SECTIONS: list[Section] = [
    Section(
        "case",
        [
            Key("name", "str", REQUIRED, doc="case identifier", pattern=r"[a-z0-9_]+"),
            Key("description", "str", "", doc="free text shown in reports"),
        ],
        doc="identification",
    ),
    Section(
        "materials",
        [
            Key("youngs_modulus", "float", REQUIRED, "Pa", "Young's modulus E", **POSITIVE),
            Key("poisson_ratio", "float", REQUIRED, "", "Poisson's ratio", min=0.0, max=0.5,
                max_exclusive=True),
            Key("density", "float", REQUIRED, "kg/m^3", "mass density", **POSITIVE),
            Key("yield_stress", "float", ABSENT, "Pa",
                "initial yield stress; leave out for an elastic-only material", **POSITIVE),
            Key("hardening", "choice", "none", "", "hardening law",
                choices=("none", "linear", "swift")),
            Key("hardening_modulus", "float", 0.0, "Pa",
                "linear: sigma_y = yield_stress + H * eps_p", min=0.0),
            Key("swift_k", "float", ABSENT, "Pa",
                "swift: sigma_y = K (eps0 + eps_p)^n, eps0 = (yield_stress/K)^(1/n)", **POSITIVE),
            Key("swift_n", "float", ABSENT, "", "swift hardening exponent", min=0.0, max=1.0,
                min_exclusive=True, max_exclusive=True),
        ],
        doc="named materials: [materials.NAME]",
        many="named",
    ),
    Section(
        "workpiece",
        [
            Key("material", "str", REQUIRED, doc="name of a [materials.NAME] table"),
            Key("shape", "choice", REQUIRED, choices=("disk", "rectangle", "polygon")),
            Key("center", "point", [0.0, 0.0], "m", "disk, rectangle: centre"),
            Key("diameter", "float", ABSENT, "m", "disk: diameter", **POSITIVE),
            Key("width", "float", ABSENT, "m", "rectangle: x extent", **POSITIVE),
            Key("height", "float", ABSENT, "m", "rectangle: y extent", **POSITIVE),
            Key("vertices", "points", ABSENT, "m", "polygon: vertices, counter-clockwise"),
        ],
        doc="the deforming body",
    ),
    Section(
        "dies",
        [
            Key("name", "str", REQUIRED, doc="die identifier", pattern=r"[a-z0-9_]+"),
            Key("side", "choice", REQUIRED, doc="where the die body lies relative to its profile",
                choices=("above", "below")),
            Key("profile", "points", REQUIRED, "m",
                "surface polyline, x non-decreasing (vertical walls allowed)"),
            Key("fillet_radius", "float", 0.0, "m",
                "rounds every profile corner with a tangent arc", min=0.0),
            Key("velocity", "point", REQUIRED, "m/s", "constant die velocity after the ramp"),
            Key("model", "choice", "rigid", choices=("rigid", "elastic")),
            Key("material", "str", ABSENT, doc="elastic dies: name of a [materials.NAME] table"),
            Key("thickness", "float", ABSENT, "m",
                "elastic dies: depth of the die body behind its profile", **POSITIVE),
        ],
        doc="one [[dies]] table per die",
        many="array",
    ),
    Section(
        "contact",
        [Key("friction", "float", 0.0, "", "Coulomb coefficient workpiece/dies", min=0.0,
             max=1.0)],
        doc="workpiece-die interaction",
        required=False,
    ),
    Section(
        "loading",
        [
            Key("reduction", "float", 0.5, "", "stop when stroke / h0 reaches this", min=0.0,
                max=0.95, min_exclusive=True),
            Key("snapshots", "floats", [], "", "reductions at which fields are written"),
            Key("force_die", "str", ABSENT,
                doc="die whose reaction is `force` (default: first die)"),
            Key("markers", "points", [], "m", "material points whose path is written"),
        ],
        doc="press stroke and outputs; stroke = how far the dies have closed since t = 0",
        required=False,
    ),
    Section("sph", [key_from_spec(s) for s in sph_parameters.PARAMETERS],
            doc="SPH solver parameters", required=False),
    Section("fem", [key_from_spec(s) for s in fem_parameters.PARAMETERS],
            doc="FEM reference parameters", required=False),
    Section(
        "compare",
        [
            Key("bulge_tolerance", "float", 0.02, "h0",
                "max_abs of SPH - FEM width, height and marker displacements, fraction of h0",
                **POSITIVE),
            Key("force_tolerance", "float", 0.05, "",
                "max_abs relative force difference (SPH - FEM) / FEM beyond "
                "force_from_reduction", **POSITIVE),
            Key("force_from_reduction", "float", 0.1, "", "force compared from this reduction on",
                min=0.0, max=0.95),
            Key("eqps_l2_tolerance", "float", 0.15, "",
                "rel_l2 difference of the eqps fields inside both outlines, each snapshot",
                **POSITIVE),
            Key("hausdorff_tolerance", "float", 2.0, "spacings",
                "symmetric Hausdorff distance between the final outlines", **POSITIVE),
            Key("require_target", "bool", True, "",
                "both solvers must reach loading.reduction"),
            Key("exact", "choice", "none", "", "exact solution the case has",
                choices=("none", "homogeneous_compression")),
            Key("sph_exact_force_tolerance", "float", 0.03, "",
                "exact cases: max_abs relative SPH force error beyond force_from_reduction",
                **POSITIVE),
            Key("fem_exact_force_tolerance", "float", 0.005, "",
                "exact cases: max_abs relative FEM force error beyond force_from_reduction",
                **POSITIVE),
            Key("coarse_sph_exact_force_tolerance", "float", 0.06, "",
                "sph_exact_force_tolerance, coarse rung", **POSITIVE),
            Key("coarse_fem_exact_force_tolerance", "float", 0.01, "",
                "fem_exact_force_tolerance, coarse rung", **POSITIVE),
            Key("coarse_factor", "float", 2.0, "",
                "the coarse rung (make test, verify --quick): spacing and mesh size times this",
                min=1.0),
            Key("coarse_bulge_tolerance", "float", 0.04, "h0", "bulge_tolerance, coarse rung",
                **POSITIVE),
            Key("coarse_force_tolerance", "float", 0.10, "", "force_tolerance, coarse rung",
                **POSITIVE),
            Key("coarse_eqps_l2_tolerance", "float", 0.30, "", "eqps_l2_tolerance, coarse rung",
                **POSITIVE),
            Key("coarse_hausdorff_tolerance", "float", 2.0, "spacings",
                "hausdorff_tolerance, coarse rung", **POSITIVE),
            Key("ladder", "floats", [2.0, 1.5, 1.0, 0.75], "",
                "resolution ladder: spacing and mesh size times each factor"),
            Key("stability", "bool", False, "", "run the stability matrix on this case"),
            Key("fem_perturbation", "bool", False, "",
                "run the FEM at the coarse rung with fem.remesh_min_jacobian_ratio 0.05 either "
                "side of the case's own (`verify`, full set): the spread of the three widens "
                "the FEM's band at the final reduction (for a case whose FEM remeshes)"),
            Key("quick", "bool", True, "",
                "part of the reduced set of `verify --quick` (`make verify QUICK=1`)"),
            Key("full", "bool", True, "",
                "part of the default set of `verify` without case names (`make verify`); a "
                "case with false runs only when named"),
        ],
        doc="SPH/FEM agreement tolerances and studies (verification harness)",
        required=False,
    ),
]
SECTION_BY_NAME = {s.name: s for s in SECTIONS}


def suggest(name: str, candidates) -> str:
    close = difflib.get_close_matches(name, list(candidates), n=1, cutoff=0.5)
    return f" (did you mean '{close[0]}'?)" if close else ""


def check_value(key: Key, value: Any, source: str, path: str) -> Any:
    """Type- and range-check one value; return it normalised (ints to floats, lists)."""

    def fail(message):
        raise CaseError(source, path, message, value)

    def number(v, what="a number"):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            fail(f"must be {what}")
        v = float(v)
        if not math.isfinite(v):
            fail("must be finite")
        return v

    if key.kind == "float":
        value = number(value)
        if key.min is not None and (value <= key.min if key.min_exclusive else value < key.min):
            fail(f"must be {key.range_text()}")
        if key.max is not None and (value >= key.max if key.max_exclusive else value > key.max):
            fail(f"must be {key.range_text()}")
        return value
    if key.kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            fail("must be an integer")
        if key.min is not None and value < key.min or key.max is not None and value > key.max:
            fail(f"must be {key.range_text()}")
        return value
    if key.kind == "bool":
        if not isinstance(value, bool):
            fail("must be true or false")
        return value
    if key.kind == "str":
        if not isinstance(value, str):
            fail("must be a string")
        if key.pattern and not re.fullmatch(key.pattern, value):
            fail(f"must match {key.pattern}")
        return value
    if key.kind == "choice":
        if value not in key.choices:
            fail(f"must be {key.range_text()}" + (suggest(value, key.choices)
                                                  if isinstance(value, str) else ""))
        return value
    if key.kind == "point":
        if not isinstance(value, list) or len(value) != 2:
            fail("must be a pair [x, y]")
        return [number(v, "a pair of numbers [x, y]") for v in value]
    if key.kind == "points":
        if not isinstance(value, list) or any(
            not isinstance(p, list) or len(p) != 2 for p in value
        ):
            fail("must be a list of pairs [[x, y], ...]")
        return [[number(v, "a list of number pairs") for v in p] for p in value]
    if key.kind == "floats":
        if not isinstance(value, list):
            fail("must be a list of numbers")
        return [number(v, "a list of numbers") for v in value]
    raise AssertionError(f"unknown key kind {key.kind}")


def resolve_table(section: Section, table: Any, source: str, prefix: str) -> dict:
    """Reject unknown keys, check each given value, fill defaults; REQUIRED keys must be given."""
    if not isinstance(table, dict):
        raise CaseError(source, prefix, "must be a table", table)
    for name in table:
        if name not in section.by_name:
            raise CaseError(source, f"{prefix}.{name}",
                            "unknown key" + suggest(name, section.by_name), show_value=False)
    resolved = {}
    for key in section.keys:
        path = f"{prefix}.{key.name}"
        if key.name in table:
            resolved[key.name] = check_value(key, table[key.name], source, path)
        elif key.default is REQUIRED:
            raise CaseError(source, path, "is required" + (f" ({key.doc})" if key.doc else ""))
        elif key.default is not ABSENT:
            default = key.default
            resolved[key.name] = list(default) if isinstance(default, list) else default
    return resolved


def resolve_sections(raw: dict, source: str) -> dict:
    """Layer built-in defaults under the raw case tables; structural checks only."""
    if not isinstance(raw, dict) or not raw:
        raise CaseError(source, "", "empty case file: needs at least [case], [materials], "
                        "[workpiece] and [[dies]]")
    for name in raw:
        if name not in SECTION_BY_NAME:
            raise CaseError(source, name, "unknown section" + suggest(name, SECTION_BY_NAME),
                            show_value=False)
    resolved: dict = {}
    for section in SECTIONS:
        given = raw.get(section.name)
        if given is None:
            if section.required:
                raise CaseError(source, section.name, f"section is required ({section.doc})")
            given = {} if section.many is None else None
        if section.many == "named":
            if not isinstance(given, dict) or not given:
                raise CaseError(source, section.name,
                                "needs at least one named table, e.g. [materials.aluminium]")
            resolved[section.name] = {}
            for item, table in given.items():
                if not re.fullmatch(r"[A-Za-z0-9_]+", item):
                    raise CaseError(source, f"{section.name}.{item}",
                                    "table names must match [A-Za-z0-9_]+", show_value=False)
                resolved[section.name][item] = resolve_table(
                    section, table, source, f"{section.name}.{item}")
        elif section.many == "array":
            if not isinstance(given, list) or not given:
                raise CaseError(source, section.name,
                                "needs at least one [[dies]] table", show_value=False)
            items = []
            for index, table in enumerate(given):
                label = table.get("name", index) if isinstance(table, dict) else index
                items.append(resolve_table(section, table, source, f"{section.name}.{label}"))
            resolved[section.name] = items
        else:
            resolved[section.name] = resolve_table(section, given, source, section.name)
    return resolved


# What the `schema` template shows for the keys that have no default: with every "# key = "
# line uncommented, the template is this case (an aluminium disk between two flat rigid dies).
TEMPLATE_EXAMPLE = {
    "case": {"name": "my_case"},
    "materials": {"aluminium": {"youngs_modulus": 70e9, "poisson_ratio": 0.3, "density": 2710.0,
                                "yield_stress": 34e6, "hardening": "swift", "swift_k": 180e6,
                                "swift_n": 0.2}},
    "workpiece": {"material": "aluminium", "shape": "disk", "diameter": 0.04},
    "dies": [
        {"name": "upper", "side": "above", "profile": [[-0.05, 0.02], [0.05, 0.02]],
         "velocity": [0.0, -4.0], "material": "aluminium", "thickness": 0.004},
        {"name": "lower", "side": "below", "profile": [[-0.05, -0.02], [0.05, -0.02]],
         "velocity": [0.0, 4.0]},
    ],
    "loading": {"force_die": "upper"},
}
# Keys of another choice than the example's (a rectangle or polygon workpiece): shown as
# "## key = value", to uncomment by hand.
TEMPLATE_ALTERNATIVES = {
    "workpiece": {"width": 0.04, "height": 0.04,
                  "vertices": [[-0.02, -0.02], [0.02, -0.02], [0.02, 0.02], [-0.02, 0.02]]},
}
TEMPLATE_WIDTH = 100


def toml_value(value: Any) -> str:
    """`value` written as TOML (true/false, quoted strings, inline arrays)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, int):
        return repr(value)
    if isinstance(value, float):
        if value == 0.0 or 1e-3 <= abs(value) < 1e5:
            return repr(value)
        return np.format_float_scientific(value, unique=True, trim="-")  # 7e+10, exactly
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML form for {type(value)}")


def value_lines(name: str, value: Any, prefix: str) -> list[str]:
    """`prefix + name = value`, an array spread over lines where it would not fit."""
    line = f"{prefix}{name} = {toml_value(value)}"
    if len(line) <= TEMPLATE_WIDTH or not isinstance(value, list):
        return [line]
    return ([f"{prefix}{name} = ["] + [f"{prefix}    {toml_value(v)}," for v in value]
            + [f"{prefix}]"])


def doc_lines(text: str) -> list[str]:
    return textwrap.wrap(text, TEMPLATE_WIDTH, initial_indent="## ", subsequent_indent="##   ")


def key_doc(key: Key, example: bool) -> str:
    bits = [key.kind]
    if key.unit:
        bits.append(key.unit)
    if key.range_text():
        bits.append(key.range_text())
    if key.default is REQUIRED:
        state = "required (an example value below)"
    elif key.default is ABSENT:
        state = "optional, no default" + (" (an example value below)" if example else "")
    else:
        state = f"default {toml_value(key.default)}"
    return f"{key.name}: {key.doc + '. ' if key.doc else ''}{', '.join(bits)}; {state}"


def section_lines(section: Section, example: dict, alternatives: dict, header: str) -> list[str]:
    lines = [header]
    for key in section.keys:
        if key.name in example:
            value, prefix = example[key.name], "# "
        elif key.default not in (REQUIRED, ABSENT):
            value, prefix = key.default, "# "
        elif key.name in alternatives:
            value, prefix = alternatives[key.name], "## "
        else:
            raise AssertionError(f"the template has no value for {section.name}.{key.name}")
        lines += doc_lines(key_doc(key, key.name in example))
        lines += value_lines(key.name, value, prefix)
    return lines


def schema_text() -> str:
    """Every key with its default, unit and range, as a TOML template a case can start from.

    Lines "## ..." document; lines "# key = value" hold a key's default, or an example value
    where it has none: remove the "# " to set a key. With every such line uncommented the
    template is a valid case (TEMPLATE_EXAMPLE with every default written out).
    """
    lines = doc_lines("Case-file template (TOML, SI units), generated from "
                      "verification/schema.py. Lines '# key = value' hold a key's default, or an "
                      "example where it has none: remove the '# ' to set a key (with all of "
                      "them uncommented this is a valid case). Lines '## key = value' belong to "
                      "another choice than the example's. The [sph] and [fem] sections are "
                      "each solver's own, [compare] the verification harness's.")
    for section in SECTIONS:
        example = TEMPLATE_EXAMPLE.get(section.name, {})
        alternatives = TEMPLATE_ALTERNATIVES.get(section.name, {})
        lines.append("")
        lines += doc_lines(f"[{section.name}]: {section.doc}"
                           + ("" if section.required else " (optional section)"))
        if section.many == "named":
            for name, table in example.items():
                lines += section_lines(section, table, alternatives,
                                       f"[{section.name}.{name}]")
        elif section.many == "array":
            first, *others = example
            lines += section_lines(section, first, alternatives, f"[[{section.name}]]")
            for table in others:
                lines += ["", f"[[{section.name}]]"]
                for key in section.keys:
                    if key.name in table:
                        lines += value_lines(key.name, table[key.name], "# ")
        else:
            lines += section_lines(section, example, alternatives, f"[{section.name}]")
    return "\n".join(lines) + "\n"
