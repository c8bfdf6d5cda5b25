"""Reports rebuilt from run directories alone: `reports/<case>/index.html` and
`reports/index.html`. A changed plot never means rerunning a solver."""

from __future__ import annotations

import html
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from . import floors, metrics  # noqa: E402
from .rundir import run_state  # noqa: E402
from .runner import code_version  # noqa: E402

INDEX = "index.json"
SOLVERS = ("sph", "fem")


# The attribution of a difference above its sampling floor where no FEM ladder gives the
# reference's own uncertainty.
UNKNOWN_BAND = "not attributed: above the sampling floor, but the FEM's own uncertainty is " \
    "not measured for this case"


@dataclass
class Check:
    case: str
    name: str
    norm: str
    tolerance: float
    measured: float
    note: str = ""
    # What the check's value is made of, in the units of `measured` (nan where unknown):
    # the metric's own error on exact data, and the FEM reference's own uncertainty.
    sampling_floor: float = math.nan
    reference_band: float = math.nan

    @property
    def passed(self) -> bool:
        return bool(math.isfinite(self.measured) and self.measured <= self.tolerance)

    @property
    def attribution(self) -> str:
        """Whether a difference is SPH's, or lies within what the comparison cannot resolve.
        It is charged to SPH only where the FEM's own uncertainty is known: a floor alone
        cannot say the reference is right."""
        known = [v for v in (self.sampling_floor, self.reference_band) if math.isfinite(v)]
        if not known or not math.isfinite(self.measured):
            return "not attributed"
        if self.measured <= sum(known):
            return "not distinguishable from the reference's own error"
        if not math.isfinite(self.reference_band):
            return UNKNOWN_BAND
        return "SPH error"


@dataclass
class CaseReport:
    name: str
    checks: list = field(default_factory=list)
    sections: list = field(default_factory=list)  # (title, html)
    tables: dict = field(default_factory=dict)
    # the FEM's remesh-path spread (uncertainty.Perturbation), which widens its bands
    perturbation: object = None
    environment: list = field(default_factory=list)  # the runs whose versions the footer lists


class StaleRunError(RuntimeError):
    pass


class ReportInputError(ValueError):
    """A file the report reads (the run index, shortfalls.toml) is malformed: the message
    names the file, the entry and the key."""


SHORTFALLS_FILE = Path(__file__).with_name("shortfalls.toml")
SHORTFALL_KEYS = ("case", "check", "reason", "measured", "band")


@dataclass(frozen=True)
class Shortfall:
    """A check known to fail: why, the value it was measured at, and the band (in the check's
    own units) its value must stay in to be this shortfall rather than a new failure."""

    case: str
    check: str
    reason: str
    measured: float
    band: tuple[float, float]

    def covers(self, value: float) -> bool:
        lo, hi = self.band
        return bool(math.isfinite(value) and lo <= value <= hi)


def known_shortfalls(path: Path | None = None) -> dict[tuple[str, str], Shortfall]:
    """(case, check name) -> its Shortfall, from verification/shortfalls.toml (or `path`)."""
    import tomllib

    path = Path(path or SHORTFALLS_FILE)
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ReportInputError(f"{path}: not valid TOML: {exc}") from None
    extra = sorted(set(data) - {"shortfall"})
    if extra:
        raise ReportInputError(f"{path}: {extra[0]}: unknown table (only [[shortfall]])")
    entries = data.get("shortfall", [])
    if not isinstance(entries, list):
        raise ReportInputError(f"{path}: shortfall: must be an array of tables [[shortfall]]")
    known = {}
    for number, entry in enumerate(entries, 1):
        shortfall = parse_shortfall(path, number, entry)
        key = (shortfall.case, shortfall.check)
        if key in known:
            raise ReportInputError(f"{path}: shortfall {number} ({key[0]} / {key[1]}): "
                                   "the same case and check as an earlier entry")
        known[key] = shortfall
    return known


def parse_shortfall(path: Path, number: int, entry: dict) -> Shortfall:
    """One [[shortfall]] entry, checked key by key."""
    name = f"{entry.get('case', '?')} / {entry.get('check', '?')}"

    def refuse(key, message):
        value = f" = {entry[key]!r}" if key in entry else ""
        raise ReportInputError(f"{path}: shortfall {number} ({name}): {key}{value}: {message}")

    for key in sorted(set(entry) - set(SHORTFALL_KEYS)):
        refuse(key, f"unknown key (keys: {', '.join(SHORTFALL_KEYS)})")
    for key in SHORTFALL_KEYS:
        if key not in entry:
            refuse(key, "missing")
    for key in ("case", "check", "reason"):
        if not isinstance(entry[key], str) or not entry[key].strip():
            refuse(key, "must be a non-empty string")

    def number_ok(v):
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

    if not number_ok(entry["measured"]):
        refuse("measured", "must be a finite number, in the check's own units")
    band = entry["band"]
    if not (isinstance(band, list) and len(band) == 2 and all(map(number_ok, band))
            and band[0] < band[1]):
        refuse("band", "must be [lo, hi], two finite numbers with lo < hi")
    if not band[0] <= entry["measured"] <= band[1]:
        refuse("measured", f"outside its own band {band}")
    return Shortfall(entry["case"], entry["check"], entry["reason"], float(entry["measured"]),
                     (float(band[0]), float(band[1])))


def shortfall_state(check: Check, shortfall: Shortfall | None) -> str:
    """How a check stands against shortfalls.toml: "" (passes, no entry), "stale" (passes but
    has an entry), "known" (fails within its entry's band), "outside band" or "unknown"."""
    if check.passed:
        return "stale" if shortfall else ""
    if shortfall is None:
        return "unknown"
    return "known" if shortfall.covers(check.measured) else "outside band"


def explain_failures(checks, known: dict | None = None) -> None:
    """A failing check says whether it is a known shortfall (by name and within its band) and
    why; one outside its band or not listed says "NOT a known shortfall"; a passing check that
    is still listed says its entry is stale."""
    known = known_shortfalls() if known is None else known
    for c in checks:
        entry = known.get((c.case, c.name))
        state = shortfall_state(c, entry)
        if not state:
            continue
        if state == "known":
            text = f"known shortfall: {entry.reason}"
        elif state == "outside band":
            lo, hi = entry.band
            text = (f"NOT a known shortfall: {c.measured:.4g} lies outside the band "
                    f"[{lo:.4g}, {hi:.4g}] of its shortfalls.toml entry (measured "
                    f"{entry.measured:.4g}; its reason: {entry.reason})")
        elif state == "stale":
            text = ("passes, but shortfalls.toml still lists it as a known shortfall: a stale "
                    "entry, remove it")
        else:
            text = "NOT a known shortfall"
        if not c.passed and c.attribution == UNKNOWN_BAND:
            text = f"{text}; {c.attribution} (sampling floor {c.sampling_floor:.3g})"
        elif not c.passed and c.attribution != "not attributed":
            text = (f"{text}; {c.attribution} (FEM band {c.reference_band:.3g}, sampling "
                    f"floor {c.sampling_floor:.3g})")
        c.note = f"{text}; {c.note}" if c.note else text


INDEX_KEYS = ("case", "solver", "label", "study", "directory")


def load_index(root: Path) -> list[dict]:
    path = Path(root) / INDEX
    if not path.exists():
        raise FileNotFoundError(f"{path}: no run index; run `python -m verification verify` first")
    try:
        entries = json.loads(path.read_text())
    except ValueError as exc:
        raise ReportInputError(f"{path}: not valid JSON ({exc}); run `verify` again") from None
    return checked_entries(entries, path)


def checked_entries(entries, source) -> list[dict]:
    """The index entries, each with the keys the report reads (else ReportInputError naming
    the entry and the key)."""
    if not isinstance(entries, list):
        raise ReportInputError(f"{source}: must be a list of run entries")
    for number, e in enumerate(entries, 1):
        if not isinstance(e, dict):
            raise ReportInputError(f"{source}: entry {number}: must be an object")
        for key in INDEX_KEYS:
            if not isinstance(e.get(key), str) or not e[key]:
                raise ReportInputError(f"{source}: entry {number}: {key}: missing or not a "
                                       "non-empty string")
        if e["solver"] not in SOLVERS:
            raise ReportInputError(f"{source}: entry {number}: solver = {e['solver']!r}: "
                                   f"must be one of {', '.join(SOLVERS)}")
    return entries


def write_index(root: Path, entries: list[dict]) -> None:
    from .rundir import atomic_write

    Path(root).mkdir(parents=True, exist_ok=True)
    atomic_write(Path(root) / INDEX, json.dumps(entries, indent=1) + "\n")


def runs_of(entries, case, study=None, label=None, solver=None):
    """The runs of `case` (optionally of one study, label, solver) whose folder holds a
    readable summary. The others are left out here; `missing_run_checks` makes each of them
    a failing check, so none is dropped without a word."""
    from .rundir import read_summary

    out = []
    for e in entries:
        if e["case"] != case or (study and e["study"] != study) or (
                label and e["label"] != label) or (solver and e["solver"] != solver):
            continue
        if read_summary(e["directory"]) is None:
            continue
        out.append((e, metrics.Run(Path(e["directory"]))))
    return out


def missing_run_checks(entries, case) -> list[Check]:
    """A failing check for each run of `case` in the index whose folder or summary is gone."""
    from .rundir import read_summary

    checks = []
    for e in entries:
        if e["case"] != case:
            continue
        directory = Path(e["directory"])
        if not directory.is_dir():
            why = f"{directory}: no such run folder"
        elif read_summary(directory) is None:
            why = f"{directory}: no readable summary.json"
        else:
            continue
        checks.append(Check(case, f"[{e['study']}] {e['solver']} {e['label']} run on disk",
                            "run folder with its summary", 0.0, math.inf, why))
    return checks


def check_versions(entries, allow_stale: bool) -> None:
    current = {s: code_version(s) for s in ("sph", "fem")}
    stale = []
    for e in entries:
        run = metrics.Run(Path(e["directory"]))
        try:
            version = run.summary.get("code_version")
        except (OSError, ValueError):
            continue
        if version and version != current[e["solver"]]:
            stale.append(str(run.directory))
    if stale and not allow_stale:
        raise StaleRunError(
            f"{len(stale)} runs were made by another code version than the current one "
            f"(first: {stale[0]}); rerun `verify`, or pass --allow-stale to compare them anyway")


# --------------------------------------------------------------------------- building


def report_folder(case: str) -> str:
    """A case's report folder under reports/: the case file's stem for a case given by path,
    the name of a shipped case (the run folders under the run root are named the same way)."""
    return Path(case).stem


def build(root: Path, reports: Path, allow_stale: bool = False,
          entries: list[dict] | None = None) -> list[Check]:
    """Write the reports for the runs listed in `root`'s index (or in `entries`).

    Nothing the index lists is dropped without a word: a run missing on disk, a section that
    raises and a check that was expected but not made are each a failing check."""
    root, reports = Path(root), Path(reports)
    entries = load_index(root) if entries is None else checked_entries(entries, "entries")
    check_versions(entries, allow_stale)
    known = known_shortfalls()
    reports.mkdir(parents=True, exist_ok=True)
    cases = sorted({e["case"] for e in entries})
    all_checks = []
    case_reports = []
    for case in cases:
        out = reports / report_folder(case)
        out.mkdir(parents=True, exist_ok=True)
        report = CaseReport(case)
        report.checks += missing_run_checks(entries, case)
        for study in ("default", "coarse"):
            pair = pair_of(entries, case, study)
            if pair:
                guarded(report, f"[{study}] comparison", compare_pair, report, pair, study, out)
                guarded(report, f"[{study}] snapshots", snapshot_checks, report, pair, study)
        guarded(report, "[ladder] error against run time", ladder_section, report, entries,
                case, out)
        guarded(report, "[perturbation] remesh path", perturbation_section, report, entries,
                case)
        guarded(report, "[remesh] FEM remeshes", remesh_section, report, entries, case)
        guarded(report, "[uncertainty] reference bands", uncertainty_section, report, entries,
                case)
        guarded(report, "[stability] matrix", stability_section, report, entries, case)
        guarded(report, "[expected] checks of the case", count_checks, report, entries)
        explain_failures(report.checks, known)
        runs = runs_of(entries, case)
        report.environment = [run for _, run in runs]
        write_case_html(report, out, runs)
        all_checks += report.checks
        case_reports.append(report)
    write_summary_html(case_reports, reports, entries)
    return all_checks


def guarded(report: CaseReport, name: str, section, *args) -> None:
    """Run one part of a case report; if it raises, the exception is a failing check with
    its reason, never a silent gap in the report."""
    try:
        section(*args)
    except Exception as exc:  # any error in a comparison is a result to show, not a crash
        report.checks.append(Check(report.name, f"{name} raised", "no exception", 0.0,
                                   math.inf, f"{type(exc).__name__}: {exc}"))


PAIR_STUDIES = ("default", "coarse")
# Studies only the full set makes; an index with one of them plans the pairs and, where the
# case asks for it, the stability matrix too.
FULL_STUDIES = ("ladder", "stability")


def expected_check_names(entries, case: str) -> dict[str, list[str]]:
    """study -> the names of the checks a case must produce, from its [compare] keys and the
    studies its index entries plan (not from what the runs wrote)."""
    from .case import load_case
    from .studies import stability_variants, unperturbed_sets

    mine = [e for e in entries if e["case"] == case]
    studies = {e["study"] for e in mine}
    base = load_case(case)
    if studies & set(FULL_STUDIES):
        studies |= set(PAIR_STUDIES)
        if base.resolved["compare"]["stability"]:
            studies.add("stability")
    expected = {}
    for study in PAIR_STUDIES:
        if study in studies:
            sets = next((e.get("sets", []) for e in mine if e["study"] == study
                         and e["solver"] == "sph"), [])
            expected[study] = pair_check_names(load_case(case, list(sets)).resolved, study)
    if "stability" in studies:
        expected["stability"] = [f"[stability] {v.name} ({s})"
                                 for v, _ in stability_variants(base) for s in v.solvers]
    if "perturbation" in studies or (studies & set(FULL_STUDIES)
                                     and base.resolved["compare"]["fem_perturbation"]):
        sets = next((e.get("sets", []) for e in mine if e["study"] == "perturbation"), [])
        expected["perturbation"] = perturbation_check_names(load_case(case,
                                                                      unperturbed_sets(sets)))
    return expected


def perturbation_check_names(case) -> list[str]:
    """The checks perturbation_section makes: each run reaches the target, and the spread is
    measured there."""
    from .studies import PERTURBED_KEY, perturbation_values

    target = case.resolved["loading"]["reduction"]
    return ([f"[perturbation] fem {PERTURBED_KEY}={v:g} reaches {target:g}"
             for v in perturbation_values(case)]
            + [f"[perturbation] spread at {target:g} measured"])


def pair_check_names(resolved: dict, study: str) -> list[str]:
    """The checks compare_pair makes for a case whose runs both complete."""
    tag = f"[{study}]"
    compare = resolved["compare"]
    names = []
    if compare["require_target"]:
        names += [f"{tag} {s} reaches {resolved['loading']['reduction']:g}" for s in SOLVERS]
    names += [f"{tag} bulge SPH - FEM",
              f"{tag} force SPH vs FEM beyond {compare['force_from_reduction']:g}"]
    if compare["exact"] == "homogeneous_compression":
        names += [f"{tag} {s} force vs exact" for s in SOLVERS]
    if any(r > 0 for r in resolved["loading"]["snapshots"]):
        names += [f"{tag} eqps field SPH vs FEM, worst snapshot",
                  f"{tag} outline, final snapshot"]
    return names


def count_checks(report: CaseReport, entries) -> None:
    """One check per planned study: every check the case should produce was made."""
    made = {c.name for c in report.checks}
    for study, names in expected_check_names(entries, report.name).items():
        missing = [n for n in names if n not in made]
        note = (f"made {len(names) - len(missing)} of {len(names)}; not made: "
                + "; ".join(missing)) if missing else ""
        report.checks.append(Check(report.name, f"[{study}] every expected check made",
                                   "expected checks not made", 0.0, float(len(missing)), note))


SNAPSHOT_MATCH = 0.01  # reduction: how far a run's snapshot may lie from the case's (as compared)


def snapshot_checks(report: CaseReport, pair, study: str) -> None:
    """Each snapshot the case asks for (up to the reduction both runs reached) is in both
    runs' summaries and on disk; a missing one fails, naming the run and the reduction."""
    if not all(run.completed for run in pair):
        return  # the pair's "completes" checks say why
    reached = min(float(run.history["reduction"].max()) for run in pair)
    wanted = [r for r in pair[0].case["loading"]["snapshots"] if 0 < r <= reached + 1e-9]
    missing = []
    for run in pair:
        listed = run.summary.get("snapshots", [])
        for r in wanted:
            near = [s for s in listed if abs(s["reduction"] - r) <= SNAPSHOT_MATCH + 1e-9]
            if not near:
                missing.append(f"{run.solver} {r:g}: not in summary.json")
            elif not (run.directory / near[0]["file"]).is_file():
                missing.append(f"{run.solver} {r:g}: {near[0]['file']} missing")
    report.checks.append(Check(report.name, f"[{study}] snapshots on disk",
                               "snapshots missing", 0.0, float(len(missing)),
                               "; ".join(missing)))


def pair_of(entries, case, study):
    label = "default" if study == "default" else "coarse"
    sph = runs_of(entries, case, label=label, solver="sph")
    fem = runs_of(entries, case, label=label, solver="fem")
    if not sph or not fem:
        return None
    return sph[0][1], fem[0][1]


def compare_pair(report: CaseReport, pair, study: str, out: Path) -> None:
    sph, fem = pair
    prefix = "" if study == "default" else "coarse_"
    tag = f"[{study}]"
    rows = []
    status = {r.solver: run_state(r.summary) for r in pair}
    for run in pair:
        # A refused run has a summary only: no resolved case, no history.
        wrote = (run.directory / "history.csv").exists()
        history = run.history if wrote else None
        rows.append(dict(solver=run.solver, status=status[run.solver],
                         reason=run.summary.get("reason", ""),
                         resolution=run.spacing if wrote else math.nan,
                         size=run.summary.get("n_particles") or run.summary.get("n_nodes"),
                         wall_time_s=run.summary.get("wall_time_s"),
                         reduction_reached=float(history["reduction"].max())
                         if wrote and len(history) else math.nan,
                         max_energy_error=float(np.abs(history["energy_error"]).max())
                         if wrote and len(history) else math.nan,
                         area_drift=area_drift(run) if wrote else math.nan))
    table = pd.DataFrame(rows)
    report.tables[f"{prefix}runs"] = table
    html_parts = [f"<p>Both solvers at the {study} resolution.</p>", table_html(table)]
    if not all(r.completed for r in pair):
        for run in pair:
            if not run.completed:
                report.checks.append(Check(report.name, f"{tag} {run.solver} completes", "status",
                                           0.0, math.inf, run.summary.get("reason", "")
                                           or str(status[run.solver])))
        report.sections.append((f"Comparison ({study})", "".join(html_parts)))
        return
    case = sph.case
    compare = case["compare"]

    def tol(key: str) -> float:
        """The tolerance `key` of this study (its coarse_ variant on the coarse rung)."""
        return compare[f"{prefix}{key}"]

    h0 = sph_h0(sph)
    note = die_model_note(sph.case, fem.case)
    if note:
        html_parts.insert(1, f"<p><b>Note:</b> {html.escape(note)}</p>")
    target = case["loading"]["reduction"]
    if compare["require_target"]:
        for run in pair:
            short = max(0.0, target - float(run.history["reduction"].max()))
            report.checks.append(Check(report.name, f"{tag} {run.solver} reaches {target:g}",
                                       "target - reached", 1e-3, short))
    bulge = metrics.bulge_difference(sph, fem, h0)
    marker_text, marker_floor = marker_note(report, prefix, sph, fem, h0)
    report.checks.append(Check(report.name, f"{tag} bulge SPH - FEM", "max_abs / h0",
                               tol("bulge_tolerance"), bulge["max_abs"], marker_text,
                               sampling_floor=marker_floor))
    start = compare["force_from_reduction"]
    force = metrics.curve_difference(sph.history, fem.history, "force", start=start,
                                     relative=True)
    norms = metrics.force_norms(sph.history, fem.history, start)
    report.tables[f"{prefix}force"] = pd.DataFrame([dict(from_reduction=start, **norms)])
    report.checks.append(Check(report.name, f"{tag} force SPH vs FEM beyond {start:g}",
                               "max_abs relative", tol("force_tolerance"), force["max_abs"],
                               f"rel_l2 {norms['sampled_rel_l2']:.3g}; impulse-averaged SPH "
                               f"force: max_abs {norms['impulse_max_abs']:.3g}, rel_l2 "
                               f"{norms['impulse_rel_l2']:.3g}",
                               sampling_floor=floors.force_floor(sph.history, fem.history,
                                                                 start)))
    if compare["exact"] == "homogeneous_compression":
        for run in pair:
            err = exact_force_error(run, start)
            key = f"{prefix}{run.solver}_exact_force_tolerance"
            report.checks.append(Check(report.name, f"{tag} {run.solver} force vs exact",
                                       "max_abs relative", compare[key], err))
    figure_curves(sph, fem, h0, out / f"{prefix}curves.png", exact=compare["exact"])
    html_parts.append(f'<img src="{prefix}curves.png" width="100%">')
    html_parts += [table_html(report.tables[key]) for key in (f"{prefix}force",
                                                              f"{prefix}markers")
                   if key in report.tables]
    # fields at each snapshot
    field_rows = []
    for snap in sph.summary.get("snapshots", []):
        r = snap["reduction"]
        if r <= 0:
            continue
        try:
            diff, outlines = snapshot_difference(sph, fem, r)
        except Exception as exc:  # a snapshot that cannot be compared fails, with its reason
            report.checks.append(Check(report.name, f"{tag} fields at reduction {r:.2f}",
                                       "compared", 0.0, math.inf, f"{type(exc).__name__}: {exc}"))
            continue
        field_rows.append(field_row(r, diff, outlines, sph.spacing))
        name = f"{prefix}fields_{r:.2f}.png"
        figure_fields(sph, fem, r, diff, outlines, out / name)
        html_parts.append(f'<h4>reduction {r:.2f}</h4><img src="{name}" width="100%">')
    if field_rows:
        fields = pd.DataFrame(field_rows)
        report.tables[f"{prefix}fields"] = fields
        html_parts.insert(2, table_html(fields))
        report.checks += field_checks(report.name, tag, fields, tol)
    report.sections.append((f"Comparison ({study})", "".join(html_parts)))


def field_row(r: float, diff: dict, outlines: dict, spacing: float) -> dict:
    """One snapshot's field and outline norms beside the floors of the same norms."""
    at, floor = diff["particles"], diff["floor"]
    return dict(reduction=r, eqps_rel_l2=at["rel_l2"], eqps_floor=floor["eqps_particles"],
                eqps_outside_share=at["outside_share"], eqps_grid_rel_l2=diff["rel_l2"],
                eqps_grid_floor=floor["eqps_grid"], eqps_max_abs=at["max_abs"],
                fem_eqps_max=at["ref_max"],
                hausdorff_spacings=outlines["hausdorff"] / spacing,
                hausdorff_floor_spacings=floor["outline_hausdorff"] / spacing,
                mean_distance_spacings=outlines["mean"] / spacing,
                mean_floor_spacings=floor["outline_mean"] / spacing,
                p95_distance_spacings=outlines["p95"] / spacing,
                p95_floor_spacings=floor["outline_p95"] / spacing, floor_method=floor["method"])


def field_checks(case: str, tag: str, fields: pd.DataFrame, tol) -> list[Check]:
    """The eqps check (worst snapshot) and the outline check (final one), each with its
    sampling floor."""
    finite = fields["eqps_rel_l2"].dropna()
    worst = fields.loc[finite.idxmax()] if len(finite) else fields.iloc[-1]  # nan: it fails
    final = fields.iloc[-1]
    eqps = Check(case, f"{tag} eqps field SPH vs FEM, worst snapshot",
                 "rel_l2 at particles", tol("eqps_l2_tolerance"), float(worst["eqps_rel_l2"]),
                 f"sampling floor {worst['eqps_floor']:.3g} ({worst['floor_method']}) at "
                 f"reduction {worst['reduction']:.2f}; {100 * worst['eqps_outside_share']:.1f} % "
                 f"of the SPH volume outside the FEM body; common grid: rel_l2 "
                 f"{worst['eqps_grid_rel_l2']:.3g}, floor {worst['eqps_grid_floor']:.3g}",
                 sampling_floor=float(worst["eqps_floor"]))
    outline = Check(case, f"{tag} outline, final snapshot", "hausdorff / spacing",
                    tol("hausdorff_tolerance"), float(final["hausdorff_spacings"]),
                    f"sampling floor {final['hausdorff_floor_spacings']:.3g} "
                    f"({final['floor_method']}); mean {final['mean_distance_spacings']:.3g} "
                    f"(floor {final['mean_floor_spacings']:.3g}), p95 "
                    f"{final['p95_distance_spacings']:.3g} (floor "
                    f"{final['p95_floor_spacings']:.3g}) spacings",
                    sampling_floor=float(final["hausdorff_floor_spacings"]))
    return [eqps, outline]


def marker_note(report: CaseReport, prefix: str, sph, fem, h0: float) -> tuple[str, float]:
    """The markers' floor: the FEM displacement through the SPH marker fit against the exact
    P2 value (table `markers`); the note the bulge check carries, and the floor itself (max
    over the snapshots, / h0: the bulge check's sampling floor; nan without markers)."""
    from . import floors

    rows = floors.marker_floor(sph, fem, h0)
    if not rows:
        return "", math.nan
    table = pd.DataFrame(rows)
    report.tables[f"{prefix}markers"] = table
    floor = float(table["marker_floor_max_abs_h0"].max())
    return (f"marker fit floor (FEM displacement through the SPH marker MLS fit vs exact): "
            f"max_abs {floor:.3g} h0"), floor


def die_model_note(sph_case: dict, fem_case: dict) -> str:
    """Say where the two solvers model a die differently (the FEM has rigid dies only)."""
    fem_models = {d["name"]: d.get("model") for d in fem_case["dies"]}
    differ = [d["name"] for d in sph_case["dies"] if d.get("model") != fem_models.get(d["name"])]
    if not differ:
        return ""
    return (f"die(s) {', '.join(differ)} are elastic particle bodies in SPH and rigid in the "
            "FEM reference (rigid dies only): the difference includes the dies' elastic "
            "compliance.")


def sph_h0(run) -> float:
    """h0 of the case geometry (the y extent of the workpiece outline)."""
    from .case import load_case_text

    return load_case_text(run.directory / "resolved_case.toml").h0


def area_drift(run) -> float:
    h = run.history
    if not len(h):
        return math.nan
    return float(h["area"].iloc[-1] / h["area"].iloc[0] - 1.0)


def exact_force_error(run, start: float) -> float:
    from .exact import homogeneous_compression

    case = run.case
    material = dict(case["materials"][case["workpiece"]["material"]])
    h = run.history[run.history["reduction"] >= start]
    h0 = case["workpiece"]["height"]
    w0 = case["workpiece"]["width"]
    exact = homogeneous_compression(material, h0, w0, h["reduction"].to_numpy())
    return float(np.max(np.abs(h["force"].to_numpy() / exact["force"] - 1.0)))


def snapshot_difference(sph, fem, reduction):
    """Both fields on the common grid (the picture; `diff` itself), at the SPH particles
    (`diff["particles"]`) and the sampling floors of both (`diff["floor"]`); the outlines."""
    from . import floors

    rs, ms = sph.snapshot(reduction)
    rf, mf = fem.snapshot(reduction)
    if abs(rs - rf) > 0.01:
        raise ValueError("no matching snapshot")
    volumes = metrics.particle_volumes(ms, sph.spacing, sph_density(sph))
    displaced = metrics.FieldSampler(np.asarray(ms.points)[:, :2],
                                     dict(ms.point_data, volume=volumes), None, sph.spacing)
    ref = metrics.FieldSampler.from_mesh(mf, fem.spacing)
    diff = metrics.field_difference(displaced, ref, "eqps")
    diff["particles"] = metrics.particle_field_difference(ms.points, volumes,
                                                          ms.point_data["eqps"], mf)
    diff["floor"] = floors.sampling_floor(ms, mf, fem, rf, volumes, sph.spacing, ref)
    sph_outline, fem_outline = displaced.outline(), ref.outline()
    outlines = metrics.outline_distance(sph_outline, fem_outline)
    outlines["sph"], outlines["fem"] = sph_outline, fem_outline
    return diff, outlines


def sph_density(run) -> float | None:
    """The workpiece material's density of the run's case (the particles' rest density)."""
    case = run.case
    return case["materials"][case["workpiece"]["material"]].get("density")


# --------------------------------------------------------------------------- figures


def figure_curves(sph, fem, h0, path: Path, exact: str = "none") -> None:
    fig, axes = plt.subplots(2, 2, figsize=(11, 8))
    ax = axes[0, 0]
    for run, style in ((sph, "-"), (fem, "--")):
        ax.plot(run.history["reduction"], run.history["force"] / 1e3, style, label=run.solver)
    impulse = metrics.impulse_force(sph.history)
    ax.plot(impulse["reduction"], impulse["force"] / 1e3, ".", ms=3,
            label="sph, impulse-averaged")
    if exact == "homogeneous_compression":
        from .exact import homogeneous_compression

        case = sph.case
        material = case["materials"][case["workpiece"]["material"]]
        r = np.linspace(0, case["loading"]["reduction"], 200)
        ex = homogeneous_compression(material, case["workpiece"]["height"],
                                     case["workpiece"]["width"], r)
        ax.plot(r, ex["force"] / 1e3, "k:", label="exact")
    ax.set(xlabel="reduction", ylabel="force [kN/m]", title="press force")
    ax.legend()
    ax = axes[0, 1]
    d = metrics.curve_difference(sph.history, fem.history, "force", start=0.02, relative=True)
    ax.plot(d["reduction"], 100 * d["difference"], label="sampled")
    d = metrics.curve_difference(impulse, fem.history, "force", start=0.02, relative=True)
    ax.plot(d["reduction"], 100 * d["difference"], label="impulse-averaged")
    ax.legend(fontsize=7)
    ax.set(xlabel="reduction", ylabel="(SPH - FEM) / FEM [%]", title="force difference")
    ax.axhline(0, color="k", lw=0.5)
    ax = axes[1, 0]
    for column, colour in (("width_change", "tab:blue"), ("height_change", "tab:orange")):
        for run, style in ((sph, "-"), (fem, "--")):
            changes = metrics.extent_changes(run.history)
            ax.plot(changes["reduction"], changes[column] / h0, style, color=colour,
                    label=f"{column} {run.solver}")
    ms, mf = metrics.marker_displacements(sph), metrics.marker_displacements(fem)
    ax.set(xlabel="reduction", ylabel="extent change / h0", title="bulge (paper Fig. 7)")
    ax.legend(fontsize=7)
    ax = axes[1, 1]
    if ms is not None and mf is not None:
        for k in sorted(set(ms["marker"])):
            for comp, style in (("ux", "-"), ("uy", "--")):
                a, b = ms[ms["marker"] == k], mf[mf["marker"] == k]
                diff = metrics.curve_difference(a, b, comp, scale=h0)
                ax.plot(diff["reduction"], 100 * diff["difference"], style,
                        label=f"marker {k} {comp}")
        ax.legend(fontsize=7)
    ax.set(xlabel="reduction", ylabel="SPH - FEM [% h0]", title="marker displacement difference")
    ax.axhline(0, color="k", lw=0.5)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def figure_fields(sph, fem, reduction, diff, outlines, path: Path) -> None:
    """SPH | FEM on one colour scale, each shown as a filled field (each particle as its
    nearest-particle cell inside the SPH outline, the FEM on its triangulation); below, SPH -
    FEM at the particles and on the common grid (the picture of the grid norm)."""
    import matplotlib.tri as mtri

    rs, ms = sph.snapshot(reduction)
    rf, mf = fem.snapshot(reduction)
    at = diff["particles"]
    fem_sampler = metrics.FieldSampler.from_mesh(mf, fem.spacing)
    vmax = float(np.nanmax([np.nanmax(at["test"]), np.nanmax(mf.point_data["eqps"]), 1e-12]))
    both = np.vstack([outlines["sph"], outlines["fem"]])
    aspect = np.ptp(both[:, 1]) / max(np.ptp(both[:, 0]), 1e-300)
    fig, axes = plt.subplots(2, 2, figsize=(13, 1.5 + 2 * 5.5 * min(aspect, 1.0)),
                             sharex=True, sharey=True, layout="constrained")
    cells = particle_cells(at["where"], outlines["sph"], sph.spacing)
    image = cells.pop("image")
    shown = axes[0, 0].imshow(np.where(image >= 0, at["test"][image], np.nan), cmap="viridis",
                              vmin=0.0, vmax=vmax, **cells)
    axes[0, 0].set_title(f"SPH eqps, reduction {rs:.2f} (particle cells)", fontsize=9)
    tri = mtri.Triangulation(fem_sampler.points[:, 0], fem_sampler.points[:, 1],
                             fem_sampler.triangles)
    axes[0, 1].tripcolor(tri, fem_sampler.data["eqps"], cmap="viridis", vmin=0.0, vmax=vmax,
                         shading="gouraud")
    axes[0, 1].set_title(f"FEM eqps, reduction {rf:.2f}", fontsize=9)
    fig.colorbar(shown, ax=axes[0, :], label="eqps", shrink=0.8)
    delta = at["test"] - at["ref"]
    grid = diff["test"] - diff["ref"]
    finite = np.concatenate([delta[np.isfinite(delta)], grid[np.isfinite(grid)], [1e-12]])
    span = float(np.abs(finite).max())
    shown = axes[1, 0].imshow(np.where(image >= 0, delta[image], np.nan), cmap="coolwarm",
                              vmin=-span, vmax=span, **cells)
    axes[1, 0].set_title(f"SPH - FEM at the particles: rel L2 {at['rel_l2']:.3f} (floor "
                         f"{diff['floor']['eqps_particles']:.3f})", fontsize=9)
    xs, ys = diff["grid_x"], diff["grid_y"]
    step = xs[1] - xs[0] if len(xs) > 1 else 1.0
    axes[1, 1].imshow(grid, origin="lower", cmap="coolwarm", vmin=-span, vmax=span,
                      extent=(xs[0] - step / 2, xs[-1] + step / 2, ys[0] - step / 2,
                              ys[-1] + step / 2), interpolation="nearest")
    axes[1, 1].set_title(f"SPH - FEM on the common grid: rel L2 {diff['rel_l2']:.3f} (floor "
                         f"{diff['floor']['eqps_grid']:.3f})", fontsize=9)
    fig.colorbar(shown, ax=axes[1, :], label="eqps difference", shrink=0.8)
    for ax in axes.ravel():
        for name, colour in (("sph", "black"), ("fem", "magenta")):
            loop = np.vstack([outlines[name], outlines[name][:1]])
            ax.plot(loop[:, 0], loop[:, 1], color=colour, lw=1.0, label=f"{name} outline")
        ax.set_aspect("equal")
    axes[0, 0].legend(fontsize=7, loc="lower left")
    fig.savefig(path, dpi=100)
    plt.close(fig)


def particle_cells(where: np.ndarray, outline: np.ndarray, spacing: float) -> dict:
    """imshow arguments drawing each particle as the region nearest to it inside the SPH
    outline (cells of about the particle's own area, no gaps): `image` holds the particle
    index of each pixel, -1 outside."""
    from matplotlib.path import Path as MplPath
    from scipy.spatial import cKDTree

    step = spacing / 6
    lo, hi = outline.min(0) - step, outline.max(0) + step
    xs, ys = np.arange(lo[0], hi[0], step), np.arange(lo[1], hi[1], step)
    gx, gy = np.meshgrid(xs, ys)
    pixels = np.column_stack([gx.ravel(), gy.ravel()])
    index = cKDTree(where).query(pixels)[1]
    index[~MplPath(outline).contains_points(pixels)] = -1
    return dict(image=index.reshape(gx.shape), origin="lower", interpolation="nearest",
                extent=(xs[0] - step / 2, xs[-1] + step / 2, ys[0] - step / 2,
                        ys[-1] + step / 2))


def figure_error_time(table: pd.DataFrame, path: Path, error_column: str, title: str,
                      band: float = 0.0, reference: str = "") -> None:
    """Error against run time (wall_time_s: compiling kernels excluded) and against spacing,
    with the reference's own uncertainty as a grey band: errors inside it are not resolved."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6))
    for solver, marker in (("sph", "o-"), ("fem", "s--")):
        t = table[(table["solver"] == solver) & np.isfinite(table[error_column])
                  & (table[error_column] > 0)]
        if not len(t):
            continue
        timed = timed_here(t)
        axes[0].loglog(timed["wall_time_s"], timed[error_column], marker, label=solver)
        order = fitted_order(t, error_column, band)
        axes[1].loglog(t["resolution"], t[error_column], marker, label=f"{solver} " + (
            f"(order {order:.2f})" if math.isfinite(order) else "(no order: < 2 errors above "
            "the band)"))
    axes[0].set(xlabel="wall time without compiling [s]", ylabel=error_column,
                title=f"{title}: error vs run time")
    axes[1].set(xlabel="spacing / mesh size [m]", ylabel=error_column,
                title="observed order of convergence")
    for ax in axes:
        if band > 0 and math.isfinite(band):
            low = min(ax.get_ylim()[0], band / 10)
            ax.axhspan(low, band, color="0.6", alpha=0.35, lw=0,
                       label=f"reference uncertainty {band:.2g}")
            ax.set_ylim(bottom=low)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
        ax.grid(True, which="both", lw=0.3)
    if reference:
        fig.text(0.01, 0.005, f"errors against {reference}", fontsize=8)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def timed_here(table: pd.DataFrame) -> pd.DataFrame:
    """The rungs whose run times this sweep measured: the shipped reference's was measured
    once, elsewhere, and is no time to compare."""
    from .uncertainty import SHIPPED

    return table[table["rung"] != SHIPPED] if "rung" in table else table


def fitted_order(t: pd.DataFrame, column: str, floor: float = 0.0) -> float:
    """Slope of log error against log spacing, over the errors above `floor` (the reference's
    band: an error inside it says nothing about the rung)."""
    floor = floor if math.isfinite(floor) else 0.0
    ok = t[np.isfinite(t[column]) & (t[column] > max(floor, 0.0))]
    if len(ok) < 2:
        return math.nan
    return float(np.polyfit(np.log(ok["resolution"]), np.log(ok[column]), 1)[0])


# --------------------------------------------------------------------------- ladder, stability


def ladder_reference(fem_rungs, start: float, n: int = 200) -> dict:
    """The reference curves of force and width beyond `start`: per reduction the FEM's
    Richardson value where its three finest rungs converge monotonically (two rungs: the
    assumed-order value), else the finest rung (the shipped reference where there is one);
    with its band (rel_l2 of the band over that of the curve) and a sentence saying which."""
    from . import uncertainty as unc

    histories = [g.run.history for g in fem_rungs]
    lo = max([start] + [h["reduction"].min() for h in histories])
    hi = min(h["reduction"].max() for h in histories)
    r = np.linspace(lo, hi, n) if hi > lo else np.array([])
    out = dict(reduction=r)
    spacings = [g.spacing for g in fem_rungs]
    for column in ("force", "width"):
        curves = np.array([np.interp(r, h["reduction"], h[column]) for h in histories])
        best, band, methods = unc.pointwise(curves, spacings) if len(r) else ([], [], [])
        out[column] = np.asarray(best)
        out[f"{column}_band"] = (float(np.linalg.norm(band) / max(np.linalg.norm(best), 1e-300))
                                 if len(r) else math.nan)
        out[f"{column}_methods"] = methods
    methods, finest = out["force_methods"], fem_rungs[0]
    extrapolated = sum(m in ("gci3", "gci2") for m in methods)
    where = (f"the shipped FEM reference ({finest.spacing:g} m)" if finest.label ==
             unc.SHIPPED else f"the finest FEM rung ({finest.spacing:g} m)")
    if extrapolated:
        kind = "Richardson (three rungs)" if "gci3" in methods else "two-rung Richardson"
        out["label"] = (f"the FEM's {kind} value" if extrapolated == len(methods) else
                        f"the FEM's {kind} value at {extrapolated} of {len(methods)} "
                        f"reductions, {where} at the others")
    else:
        out["label"] = where + ("" if "shipped" in where else ", whose own error is unknown")
    return out


def initial_area_error(run: metrics.Run) -> float:
    """The body's area at t = 0 (its history's first row) against the exact area of the
    outline in its resolved case, relative: the material a rung starts with, apart from the
    method (an SPH lattice that does not tile the outline starts with more or less)."""
    from .case import load_case_text

    exact = load_case_text(run.directory / "resolved_case.toml").outline.exact_area
    return float(run.history["area"].iloc[0] / exact - 1.0)


def ladder_row(rung, ref: dict, compare: dict, start: float) -> dict:
    run = rung.run
    row = dict(solver=run.solver, rung=rung.label, resolution=run.spacing,
               size=run.summary.get("n_particles") or run.summary.get("n_nodes"),
               wall_time_s=run.summary.get("wall_time_s"),
               compile_s=run.summary.get("compile_s"),
               initial_area_error=initial_area_error(run))
    for column in ("force", "width"):
        r = ref["reduction"]
        ok = r <= run.history["reduction"].max() + 1e-12
        mine = np.interp(r[ok], run.history["reduction"], run.history[column])
        best = ref[column][ok]
        row[f"{column}_error_vs_reference"] = (
            float(np.linalg.norm(mine - best) / max(np.linalg.norm(best), 1e-300))
            if ok.any() else math.nan)
    if compare["exact"] == "homogeneous_compression":
        row["force_error_vs_exact"] = exact_force_error(run, start)
    return row


def ladder_section(report: CaseReport, entries, case, out: Path) -> None:
    from . import uncertainty as unc
    from .reference import shipped_for

    rungs = [(e, r) for e, r in runs_of(entries, case)
             if e["study"] in ("ladder", "default")]
    # a rung that did not complete is left out of the fit, and said so beside the table
    left_out = [(e, r) for e, r in rungs if r.summary.get("status") != "completed"]
    rungs = [(e, r) for e, r in rungs if r.summary.get("status") == "completed"]
    fem = [r for e, r in rungs if e["solver"] == "fem"]
    if len(rungs) < 3 or not fem:
        return
    shipped, note = shipped_for(case, min(fem, key=lambda r: r.spacing))
    ladders = unc.ladder_rungs(rungs, shipped, studies=("ladder", "default"))
    compare = ladders["fem"][0].run.case["compare"]
    start = compare["force_from_reduction"]
    ref = ladder_reference(ladders["fem"], start)
    table = pd.DataFrame([ladder_row(g, ref, compare, start) for s in ("sph", "fem")
                          for g in ladders[s]]).sort_values(["solver", "resolution"])
    report.tables["ladder"] = table
    exact = compare["exact"] != "none"
    column = "force_error_vs_exact" if exact else "force_error_vs_reference"
    band = 0.0 if exact else ref["force_band"]
    reference = "the exact path" if exact else ref["label"]
    figure_error_time(table, out / "error_time.png", column, case, band, reference)
    orders = {s: fitted_order(table[table["solver"] == s], column, band) for s in ("sph", "fem")}
    verdict = sooner(table, column, band)
    text = (f"<p>Error norm: <code>{column}</code> (rel_l2 of the force curve beyond reduction "
            f"{start:g}, or max_abs relative against the exact path) against "
            f"{html.escape(reference)}; the reference's own uncertainty in that norm is "
            f"{band:.3g} (grey band on the figure). The <code>_vs_reference</code> columns "
            f"are against {html.escape(ref['label'])} (relative uncertainty "
            f"{ref['force_band']:.3g} on the force). {html.escape(note)} Run times are "
            "<code>wall_time_s</code>, compiling kernels excluded (the shipped reference's, "
            "measured once elsewhere, is listed but not compared). "
            "<code>initial_area_error</code>: the body's area at the start against the "
            "outline's exact area; a rung whose particles do not tile the outline starts with "
            "more or less material, and its errors carry that. Observed order of "
            f"convergence (errors above the band): SPH {orders['sph']:.2f}, "
            f"FEM {orders['fem']:.2f}. {html.escape(verdict)}</p>")
    if left_out:
        items = "".join(
            f"<li>{e['solver'].upper()} {e['label']} ({run.spacing:g} m): "
            f"{html.escape(str(run_state(run.summary)))}: "
            f"{html.escape(str(run.summary.get('reason', ''))[:400])}</li>"
            for e, run in left_out)
        text += f"<p>Rungs left out of the table and the fit (not completed):</p><ul>{items}</ul>"
    report.sections.append(("Error against run time", text + table_html(table)
                            + '<img src="error_time.png" width="100%">'))


def sooner(table: pd.DataFrame, column: str, band: float = 0.0) -> str:
    """Which solver reaches the best error both solvers reach, sooner (rungs timed in this
    sweep); no answer where that error lies inside the reference's own uncertainty `band`."""
    ok = timed_here(table[np.isfinite(table[column])])
    best = {}
    for solver in ("sph", "fem"):
        t = ok[ok["solver"] == solver]
        if len(t):
            best[solver] = t
    if len(best) < 2:
        return ""
    level = max(best["sph"][column].min(), best["fem"][column].min())
    if math.isfinite(band) and level <= band:
        return (f"Both solvers reach an error of {level:.3g} ({column}), inside the "
                f"reference's own uncertainty {band:.3g}: which reaches a given error first is "
                "not answered there.")
    times = {s: t[t[column] <= level]["wall_time_s"].min() for s, t in best.items()}
    winner = min(times, key=times.get)
    return (f"For an error of {level:.3g} ({column}), {winner.upper()} gets there sooner: "
            f"{times[winner]:.1f} s against {times[[s for s in times if s != winner][0]]:.1f} s.")


def perturbation_section(report: CaseReport, entries, case) -> None:
    """The FEM's remesh-path perturbation (studies.perturbation_specs, coarse rung): each run's
    force, bulge, eqps and remesh count at the target, their spread (report.perturbation,
    which uncertainty_section adds to the FEM's bands), and the FEM's differences between
    ladder rungs beside it. A planned run that is missing or did not reach the target fails
    its check, by name."""
    from . import uncertainty as unc
    from .case import load_case
    from .studies import PERTURBED_KEY, unperturbed_sets

    planned = [e for e in entries if e["case"] == case and e["study"] == "perturbation"]
    if not planned:
        return
    base = load_case(case, unperturbed_sets(planned[0].get("sets", [])))
    target, own = base.resolved["loading"]["reduction"], base.resolved["fem"][PERTURBED_KEY]
    rungs, rows = {}, []
    for e in planned:
        value = float(dict(map(tuple, e.get("meta", []))).get(PERTURBED_KEY, math.nan))
        rung = perturbation_run(report, e, value, target)
        rows.append(dict(remesh_min_jacobian_ratio=value, run=e["label"],
                         status=run_state(rung.run.summary) if rung else "missing"))
        if rung is not None and rung.run.completed:
            rungs[value] = rung
    spread = unc.perturbation_spread(list(rungs.values()), target)
    reference = rungs.get(own)
    for row in rows:
        rung = rungs.get(row["remesh_min_jacobian_ratio"])
        if rung is not None:
            row.update(perturbation_values_row(rung, reference, target, base.h0))
    rows.append(dict(remesh_min_jacobian_ratio=math.nan, run="spread (max - min; distances: "
                     "largest pairwise)", status=f"{len(rungs)} of {len(planned)} runs",
                     **spread_row(spread, base.h0)))
    report.perturbation = spread if len(rungs) >= 2 else None
    report.checks.append(spread_check(case, spread, target, base.h0, reference))
    report.tables["perturbation"] = table = pd.DataFrame(rows)
    values = "/".join(f"{v:g}" for v in sorted(r["remesh_min_jacobian_ratio"] for r in rows[:-1]))
    text = (f"<h3>FEM remesh-path perturbation (coarse rung, fem.{PERTURBED_KEY} = {values})"
            f"</h3><p>The FEM at the coarse rung, remeshing on another trigger, at reduction "
            f"{target:g}. Distances (<code>_vs_own</code>) are against the run at the case's own "
            f"{own:g}. The spread row is added to the FEM's band at {target:g} in the "
            "uncertainty tables (at the coarse rung's value, for every rung).</p>")
    parts = [text + table_html(table)] + rung_differences(report, entries, case, target,
                                                         base.h0, spread, reference)
    report.sections.append(("FEM-to-FEM differences: rungs and remesh path", "".join(parts)))


def perturbation_run(report: CaseReport, entry: dict, value: float, target: float):
    """The Rung of one planned perturbation run, or None; its check: it reaches `target`."""
    from . import uncertainty as unc
    from .rundir import read_summary
    from .studies import PERTURBED_KEY

    name = f"[perturbation] fem {PERTURBED_KEY}={value:g} reaches {target:g}"
    if read_summary(entry["directory"]) is None:
        report.checks.append(Check(report.name, name, "target - reached", 1e-3, math.inf,
                                   f"{entry['directory']}: no run (no readable summary.json)"))
        return None
    run = metrics.Run(Path(entry["directory"]))
    short, why = math.inf, f"{run_state(run.summary)}: {run.summary.get('reason', '')}"
    if run.completed:
        short, why = max(0.0, target - float(run.history["reduction"].max())), ""
    report.checks.append(Check(report.name, name, "target - reached", 1e-3, short,
                               why if why else str(run.directory)))
    return unc.Rung(run, entry["label"])


def perturbation_values_row(rung, reference, target: float, h0: float) -> dict:
    """One perturbation run's quantities at `target`, distances against `reference`."""
    from . import uncertainty as unc

    v = unc.scalars(rung, [target], -math.inf)
    field, outline = (unc.distances(rung, reference, target) if reference is not None
                      else (math.nan, math.nan))
    return dict(remeshes=rung.run.summary.get("remeshes", math.nan),
                force_N=v.get(("force", target), math.nan),
                width_change_over_h0=v.get(("width_change", target), math.nan) / h0,
                height_change_over_h0=v.get(("height_change", target), math.nan) / h0,
                eqps_max=v.get(("eqps_max", target), math.nan),
                eqps_mean=v.get(("eqps_mean", target), math.nan),
                eqps_rel_l2_vs_own=field, outline_hausdorff_vs_own_m=outline)


def spread_row(spread, h0: float) -> dict:
    s = spread.scalars
    return dict(force_N=s.get("force", math.nan),
                width_change_over_h0=s.get("width_change", math.nan) / h0,
                height_change_over_h0=s.get("height_change", math.nan) / h0,
                eqps_max=s.get("eqps_max", math.nan), eqps_mean=s.get("eqps_mean", math.nan),
                eqps_rel_l2_vs_own=spread.field, outline_hausdorff_vs_own_m=spread.outline)


SPREAD_QUANTITIES = ("force", "width_change", "height_change", "eqps_max")


def spread_check(case: str, spread, target: float, h0: float, reference) -> Check:
    """The spread is measured at the target: every quantity it widens a band with is finite
    (a lost run or snapshot leaves it unmeasured, and the band would silently lack it)."""
    got = [spread.scalars.get(k, math.nan) for k in SPREAD_QUANTITIES]
    got += [spread.field, spread.outline]
    missing = sum(not math.isfinite(v) for v in got)
    force = spread.scalars.get("force", math.nan)
    own = (force_at(reference, target) if reference is not None else math.nan)
    note = (f"at the coarse rung, over {spread.runs} runs: force {force / abs(own):.3g} of "
            f"the own run's, bulge {spread.bulge(h0):.3g} h0, eqps max "
            f"{spread.scalars.get('eqps_max', math.nan):.3g}, eqps field rel_l2 "
            f"{spread.field:.3g}, outline {spread.outline:.3g} m")
    return Check(case, f"[perturbation] spread at {target:g} measured",
                 "quantities without a spread", 0.0, float(missing), note)


def force_at(rung, reduction: float) -> float:
    """A Rung's force at `reduction` (N)."""
    from . import uncertainty as unc

    return unc.at(rung.run.history, "force", reduction)


def rung_differences(report: CaseReport, entries, case, target: float, h0: float, spread,
                     reference) -> list[str]:
    """The FEM's ladder rungs against each other at `target`, with the remesh-path spread as
    the last row in the same units (force relative to the own run's)."""
    from . import uncertainty as unc
    from .reference import shipped_for

    runs = [(e, r) for e, r in runs_of(entries, case)
            if e["study"] in ("ladder", "default", "coarse")]
    fem = [r for _, r in runs if r.completed and r.solver == "fem"]
    if not fem:
        return []
    shipped, _ = shipped_for(case, min(fem, key=lambda r: r.spacing))
    rows = unc.fem_differences(unc.ladder_rungs(runs, shipped)["fem"], target, h0)
    own = force_at(reference, target) if reference is not None else math.nan
    s = spread.scalars
    rows.append(dict(rungs="remesh path, coarse rung (spread)",
                     coarse_spacing=reference.spacing if reference else math.nan,
                     fine_spacing=reference.spacing if reference else math.nan,
                     force_rel=s.get("force", math.nan) / abs(own),
                     width_change_over_h0=s.get("width_change", math.nan) / h0,
                     height_change_over_h0=s.get("height_change", math.nan) / h0,
                     bulge_max_over_h0=spread.bulge(h0), eqps_max=s.get("eqps_max", math.nan),
                     eqps_rel_l2=spread.field, outline_hausdorff_m=spread.outline))
    report.tables["fem_differences"] = table = pd.DataFrame(rows)
    return [f"<h3>FEM against FEM at reduction {target:g}</h3><p>Each FEM rung against the "
            "next finer one (coarser - finer; force relative to the finer rung's, lengths over "
            "h0, eqps field rel_l2 against the finer rung, outline Hausdorff in m), and the "
            "remesh-path spread at the coarse rung in the same units (scalars max - min, "
            "distances the largest pairwise).</p>" + table_html(table)]


def remesh_section(report: CaseReport, entries, case) -> None:
    """Every FEM run of the case that remeshed: the force and eqps integral across its
    remeshes and the folds its fallback closed (`remesh_record`). The default run's three
    are checks: a reference whose remeshes move the answer cannot judge SPH."""
    from . import remesh_record as rr

    labels = {}  # one row per run folder: a run shared by several studies lists their labels
    for e, run in runs_of(entries, case, solver="fem"):
        if run.summary.get("remeshes"):
            labels.setdefault(run.directory, (run, []))[1].append(e["label"])
    rows = [rr.record_row(" / ".join(names), run.summary, run.directory)
            for run, names in labels.values()]
    if not rows:
        return
    report.tables["fem_remeshes"] = table = pd.DataFrame(rows)
    default = next((r for r in rows if "default" in r["run"].split(" / ")), None)
    if default is not None:
        report.checks += remesh_checks(case, default)
    text = ("<p>Each FEM run that remeshed: the largest relative change of the die force and "
            "of the eqps integral across one remesh at the same die positions "
            f"(<code>{rr.LOG_FILE}</code>), and the folds the remesh closed because "
            "self-contact had not kept them apart (laps: material covered twice dropped, or "
            "a void filled; their area in m<sup>2</sup>).</p>")
    report.sections.append(("FEM remeshes", text + table_html(table)))


def remesh_checks(case: str, row: dict) -> list[Check]:
    from . import remesh_record as rr

    laps = (f"{row['laps_closed']} laps over {row['remeshes']} remeshes, "
            f"{row['lap_area_m2']:.3g} m^2; self-contact "
            + (f"active in {row['self_contact_increments']} increments"
               if row["self_contact_on"] else "off"))
    return [Check(case, "[default] fem force across each remesh",
                  f"max_abs relative ({rr.LOG_FILE})", rr.FORCE_ACROSS_REMESH,
                  row["force_change_max"], f"{row['remeshes']} remeshes"),
            Check(case, "[default] fem eqps integral across each remesh",
                  f"max_abs relative ({rr.LOG_FILE})", rr.EQPS_INTEGRAL_ACROSS_REMESH,
                  row["eqps_integral_change_max"], f"{row['remeshes']} remeshes"),
            Check(case, "[default] fem laps closed at remeshes", "folds not held by self-contact",
                  0.0, float(row["laps_closed"]), laps)]


def uncertainty_section(report: CaseReport, entries, case) -> None:
    """The reference's own uncertainty (verification/uncertainty.py): per compared quantity
    SPH - FEM beside each solver's band (uncertainty.csv, coarse_uncertainty.csv), and each
    SPH-vs-FEM check's `reference_band`."""
    from . import uncertainty as unc
    from .reference import shipped_for

    runs = [(e, r) for e, r in runs_of(entries, case)
            if e["study"] in ("ladder", "default", "coarse")]
    fem = [r for _, r in runs if r.completed and r.solver == "fem"]
    if not fem:
        return
    shipped, note = shipped_for(case, min(fem, key=lambda r: r.spacing))
    ladders = unc.ladder_rungs(runs, shipped)
    parts = [f"<p>{html.escape(note)} FEM rungs: "
             f"{', '.join(f'{g.spacing:g} m' for g in ladders['fem'])}; SPH rungs: "
             f"{', '.join(f'{g.spacing:g} m' for g in ladders['sph']) or 'none'}. Scalars get "
             "the grid convergence index where the three finest rungs converge monotonically "
             "(gci3, Fs 1.25; two rungs: gci2, Fs 3, assumed order 1), else the spread of the "
             "rungs; field and outline distances get the distance between the two finest rungs "
             "(spread). Each band is that of the compared rung's value.</p>"]
    if report.perturbation is not None:
        parts.append(f"<p>At reduction {report.perturbation.reduction:g} the FEM's band also "
                     "holds its remesh-path spread, measured at the coarse rung (method "
                     f"<code>...{unc.PERTURBED}</code>; see FEM-to-FEM differences): the "
                     "band of a scalar plus its max - min over the perturbed runs, of a "
                     "distance plus their largest pairwise distance.</p>")
    for study in ("default", "coarse"):
        pair = pair_of(entries, case, study)
        if not pair or not all(r.completed for r in pair):
            continue
        prefix = "" if study == "default" else "coarse_"
        rungs = tuple(unc.rung_of(r, ladders) for r in pair)
        h0, start = sph_h0(pair[0]), pair[0].case["compare"]["force_from_reduction"]
        snaps = [s["reduction"] for s in pair[0].summary.get("snapshots", []) if s["reduction"] > 0]
        fields = report.tables.get(f"{prefix}fields")
        measured = ({} if fields is None or "hausdorff_spacings" not in fields else {
            r: (e, d) for r, e, d in zip(fields["reduction"], fields["eqps_rel_l2"],
                                         fields["hausdorff_spacings"], strict=True)})
        rows = (unc.scalar_rows(rungs, ladders, h0, snaps, start, report.perturbation)
                + unc.distance_rows(rungs, ladders, snaps, measured, report.perturbation)
                + [unc.force_curve_row(rungs, ladders, start)])
        unc.attach(report.checks, f"[{study}]", rows, rungs, ladders, h0, start,
                   report.perturbation)
        table = pd.DataFrame(rows, columns=unc.COLUMNS)
        report.tables[f"{prefix}uncertainty"] = table
        parts.append(f"<h3>{study} rung</h3>" + table_html(table))
    banded = [c for c in report.checks if math.isfinite(c.reference_band)]
    if banded:
        parts.append("<h3>Checks against the reference's uncertainty</h3>" + table_html(
            pd.DataFrame([dict(check=c.name, norm=c.norm, measured=c.measured,
                               reference_band=c.reference_band,
                               sampling_floor=c.sampling_floor, attribution=c.attribution)
                          for c in banded])))
    report.sections.append(("Reference uncertainty", "".join(parts)))


def stability_section(report: CaseReport, entries, case) -> None:
    from .case import load_case
    from .studies import stability_variants

    runs = runs_of(entries, case, study="stability")
    if not runs:
        return
    variants = {v.name: v for v, _ in stability_variants(load_case(case))}
    rows = []
    for e, run in runs:
        name = dict(map(tuple, e.get("meta", []))).get("variant")
        variant = variants.get(name)
        if variant is None:
            report.checks.append(Check(case, f"[stability] {name} ({e['solver']})", "known variant",
                                       0.0, math.inf, f"{run.directory}: no stability variant "
                                       f"{name!r} in this case (known: {', '.join(variants)})"))
            continue
        s = run.summary
        history = run.history if (run.directory / "history.csv").exists() else pd.DataFrame()
        energy = float(np.abs(history["energy_error"]).max()) if len(history) else math.nan
        check = stability_check(case, variant, e["solver"], s, energy)
        rows.append(dict(variant=variant.name, solver=e["solver"],
                         description=variant.description, criterion=variant.criterion,
                         status=run_state(s), reason=s.get("reason", "")[:160],
                         energy_error=energy,
                         max_penetration=s.get("max_penetration", math.nan),
                         area_drift=area_drift(run) if len(history) else math.nan,
                         cutbacks=s.get("cutbacks", ""), remeshes=s.get("remeshes", ""),
                         result="green" if check.passed else "red"))
        report.checks.append(check)
    table = pd.DataFrame(rows)
    report.tables["stability"] = table
    report.sections.append(("Stability on stiff and extreme cases", table_html(table)))


STABILITY_ENERGY_TOLERANCE = 0.05  # max |energy error| of a variant that must complete


def stability_check(case: str, variant, solver: str, summary: dict, energy: float) -> Check:
    """A variant judged on its energy error measures that error (infinite where the run did
    not complete), so its shortfall band is in the energy error's units; the others are a
    verdict, 0 (green) or 1 (red)."""
    ok = stability_verdict(variant, summary, energy)
    name = f"[stability] {variant.name} ({solver})"
    why = "" if ok or summary.get("status") == "completed" else (
        f"{run_state(summary)}: {summary.get('reason', '')[:160]}")
    if variant.expect == "complete" and variant.name != "very_coarse":
        measured = energy if summary.get("status") == "completed" else math.inf
        return Check(case, name, "max |energy error| of a completed run",
                     STABILITY_ENERGY_TOLERANCE, measured, why)
    return Check(case, name, variant.criterion, 0.5, 0.0 if ok else 1.0, why)


def stability_verdict(variant, summary: dict, energy: float) -> bool:
    """Whether a variant's run meets its criterion. A completed run must have a finite energy
    error (a NaN or infinite one is garbage, whatever else its criterion says)."""
    status = summary.get("status")
    if variant.expect == "refused":
        return status == "refused" and "bound" in summary.get("reason", "")
    finite = math.isfinite(energy)
    if variant.expect == "flagged":
        return status == "completed" and finite and summary.get("quasi_static") is False
    if variant.name == "very_coarse":
        return (status == "failed" or (status == "completed" and finite)) and (
            "internal error" not in summary.get("reason", ""))
    return status == "completed" and finite and energy <= STABILITY_ENERGY_TOLERANCE


# --------------------------------------------------------------------------- html


STYLE = """<style>body{font-family:sans-serif;max-width:1200px;margin:auto;padding:1em}
table{border-collapse:collapse;font-size:0.85em}td,th{border:1px solid #bbb;padding:3px 6px}
.pass{background:#c8f0c8}.fail{background:#f4c0c0}code{background:#eee}</style>"""


def table_html(table: pd.DataFrame) -> str:
    def colour(v):
        return {"green": "pass", "red": "fail"}.get(v, "")

    html_table = table.to_html(index=False, float_format=lambda v: f"{v:.4g}", na_rep="",
                               border=0, escape=True)
    for word in ("green", "red"):
        html_table = html_table.replace(f"<td>{word}</td>",
                                        f'<td class="{colour(word)}">{word}</td>')
    return html_table


def checks_html(checks) -> str:
    def floor(c) -> str:
        return f"{c.sampling_floor:.3g}" if math.isfinite(c.sampling_floor) else ""

    rows = "".join(
        f'<tr class="{"pass" if c.passed else "fail"}"><td>{html.escape(c.case)}</td>'
        f"<td>{html.escape(c.name)}</td><td>{html.escape(c.norm)}</td><td>{c.tolerance:.4g}</td>"
        f"<td>{c.measured:.4g}</td><td>{floor(c)}</td><td>{'pass' if c.passed else 'FAIL'}</td>"
        f"<td>{html.escape(c.note)}</td></tr>" for c in checks)
    return ("<table><tr><th>case</th><th>check</th><th>norm</th><th>tolerance</th>"
            "<th>measured</th><th>sampling floor</th><th>result</th><th>note</th></tr>"
            f"{rows}</table>")


def write_case_html(report: CaseReport, out: Path, runs=()) -> None:
    from .rundir import atomic_write

    for name, table in report.tables.items():
        atomic_write(out / f"{name}.csv", table.to_csv(index=False))
    body = [f"<h1>{html.escape(report.name)}</h1>", "<h2>Checks</h2>", checks_html(report.checks)]
    for title, content in report.sections:
        body.append(f"<h2>{html.escape(title)}</h2>{content}")
    body.append("<h2>Assumptions of this case</h2>" + case_assumptions(report.name, runs))
    body.append(environment_html(report.environment))
    atomic_write(out / "index.html", f"<!doctype html><meta charset=utf-8>{STYLE}"
                 f"<title>{html.escape(report.name)}</title>" + "\n".join(body))


def run_overrides(entry: dict, run) -> list[str]:
    """The `--set` overrides a run was made with: its summary's record, else the index's."""
    recorded = run.summary.get("overrides")
    return list(recorded if recorded is not None else entry.get("sets", []))


def case_assumptions(name: str, runs=()) -> str:
    """What the runs used: each run's overrides, then the resolved case (every key, defaults
    filled in) of the runs compared, read from their run folders. Without runs, the case
    file."""
    from .case import find_case_file

    rows = [dict(solver=e["solver"], label=e["label"], study=e["study"],
                 status=run_state(run.summary),
                 overrides=" ".join(run_overrides(e, run)) or "(none)")
            for e, run in runs]
    shown = [(e, run) for e, run in runs if e["study"] == "default"] or [
        (e, run) for e, run in runs if e["study"] == "coarse"]
    texts: dict[str, list[str]] = {}
    for e, run in shown:
        path = run.directory / "resolved_case.toml"
        if path.exists():
            texts.setdefault(path.read_text(), []).append(f"{e['solver'].upper()} {e['label']}")
    if not rows or not texts:
        try:
            text = find_case_file(name).read_text()
        except Exception:  # a user's case file may have moved since the run
            text = "(case file not found)"
        return f"<p>The case file (no run folder to read):</p><pre>{html.escape(text)}</pre>"
    parts = ["<p>The <code>--set</code> overrides of each run (over the case file):</p>",
             table_html(pd.DataFrame(rows))]
    for text, users in texts.items():
        parts.append(f"<h3>Resolved case of the {', '.join(users)} run(s)</h3>"
                     f"<pre>{html.escape(text)}</pre>")
    return "".join(parts)


def environment_html(runs) -> str:
    """Footer: the package versions and thread counts the runs were made with."""
    versions, threads = {}, {}
    for run in runs:
        try:
            summary = run.summary
        except (OSError, ValueError):
            continue
        for package, version in (summary.get("versions") or {}).items():
            versions.setdefault(package, set()).add(str(version or "absent"))
        count = summary.get("numba_threads", summary.get("threads"))
        if count is not None:
            threads.setdefault(summary.get("solver", "?"), set()).add(str(count))
    if not versions and not threads:
        return ""
    listed = ", ".join(f"{p} {' / '.join(sorted(v))}" for p, v in sorted(versions.items()))
    counted = "; ".join(f"{s.upper()} {' / '.join(sorted(c))}" for s, c in sorted(threads.items()))
    return (f"<hr><footer><p>Package versions of the runs: {html.escape(listed)}.</p>"
            f"<p>Threads per run: {html.escape(counted)}.</p></footer>")


def write_summary_html(reports_list, reports: Path, entries=()) -> None:
    """reports/index.html (every check, the sweep's run time), summary.csv, run_times.csv."""
    from .rundir import atomic_write
    from .runner import usable_cores
    from .runtimes import run_time_html, run_time_table

    times = run_time_table(entries)
    checks = [c for r in reports_list for c in r.checks]
    failed = [c for c in checks if not c.passed]
    links = " ".join(f'<a href="{report_folder(r.name)}/index.html">{r.name}</a>'
                     for r in reports_list)
    body = (f"<h1>SPH / FEM verification</h1><p>{len(checks) - len(failed)} of {len(checks)} "
            f"checks pass. Cases: {links}</p>{checks_html(checks)}"
            + run_time_html(times, usable_cores())
            + environment_html([run for r in reports_list for run in r.environment]))
    atomic_write(reports / "index.html",
                 f"<!doctype html><meta charset=utf-8>{STYLE}<title>verification</title>{body}")
    atomic_write(reports / "summary.csv", pd.DataFrame(
        [dict(case=c.case, check=c.name, norm=c.norm, tolerance=c.tolerance,
              measured=c.measured, passed=c.passed, note=c.note) for c in checks]
    ).to_csv(index=False))
    atomic_write(reports / "run_times.csv", times.to_csv(index=False))
