"""The sweep runner: identical runs are made once, finished runs are never made again."""

import pytest

from verification import runner
from verification.runner import RunSpec


def test_specs_that_resolve_to_the_same_case_run_once(tmp_path, monkeypatch):
    made = []

    def fake_pending(todo, results, environment, client, workers, progress):
        for spec, directory, _ in todo:
            made.append(directory)
            results[spec] = dict(status="completed")

    monkeypatch.setattr(runner, "run_pending", fake_pending)
    sets = ("sph.spacing=0.002",)
    coarse = RunSpec("homogeneous_compression", "sph", sets, "coarse", "coarse")
    rung = RunSpec("homogeneous_compression", "sph", sets, "ladder2", "ladder")
    other = RunSpec("homogeneous_compression", "sph", ("sph.spacing=0.003",), "ladder3", "ladder")
    results = runner.run_all([coarse, rung, other], tmp_path, progress=False)
    assert len(made) == 2
    assert results[coarse]["directory"] == results[rung]["directory"]
    assert results[other]["directory"] != results[coarse]["directory"]
    assert results[rung]["status"] == "completed"


def test_every_fem_run_of_verify_is_one_the_fem_accepts():
    """The FEM has rigid dies only: a case with elastic particle dies is compared against the
    FEM with those dies rigid, and `fem_reference.check` accepts every FEM run of the sweep."""
    import fem_reference
    from verification.case import load_case
    from verification.studies import specs_for
    from verification.verify import shipped_cases

    seen_elastic = False
    for name in shipped_cases():
        seen_elastic |= any(d["model"] == "elastic"
                            for d in load_case(name).resolved["dies"])
        for spec in specs_for(name, quick=False):
            if spec.solver != "fem":
                continue
            case = load_case(spec.case, list(spec.sets))
            assert all(d["model"] == "rigid" for d in case.resolved["dies"]), spec
            fem_reference.check(case.problem())
    assert seen_elastic, "no shipped case has elastic dies: this test checks nothing"


def test_report_names_dies_the_solvers_model_differently():
    from verification.report import die_model_note

    sph = dict(dies=[dict(name="upper", model="elastic"), dict(name="lower", model="rigid")])
    fem = dict(dies=[dict(name="upper", model="rigid"), dict(name="lower", model="rigid")])
    assert "upper" in die_model_note(sph, fem) and "lower" not in die_model_note(sph, fem)
    assert die_model_note(fem, fem) == ""


def test_failing_checks_say_whether_they_are_known_shortfalls():
    """By name and within its band: known. By name but outside the band, or not listed: NOT
    known. Passing while listed: a stale entry."""
    from verification import report

    known = {("disk", "[coarse] force"): report.Shortfall(
        "disk", "[coarse] force", "the plate contact is stiff", 0.2, (0.18, 0.22)),
        ("disk", "[coarse] eqps"): report.Shortfall("disk", "[coarse] eqps", "edges", 0.35,
                                                    (0.32, 0.39))}
    inside = report.Check("disk", "[coarse] force", "max_abs relative", 0.1, 0.21)
    outside = report.Check("disk", "[coarse] force", "max_abs relative", 0.1, 0.30)
    nan = report.Check("disk", "[coarse] force", "max_abs relative", 0.1, float("nan"))
    unknown = report.Check("disk", "[coarse] bulge", "max_abs / h0", 0.04, 0.05, "detail")
    stale = report.Check("disk", "[coarse] eqps", "rel_l2", 0.3, 0.1)
    fine = report.Check("disk", "[coarse] outline", "hausdorff / spacing", 2.0, 0.5)
    checks = [inside, outside, nan, unknown, stale, fine]
    report.explain_failures(checks, known)
    assert inside.note == "known shortfall: the plate contact is stiff"
    assert outside.note.startswith("NOT a known shortfall: 0.3 lies outside the band [0.18, "
                                   "0.22]") and "stiff" in outside.note
    assert nan.note.startswith("NOT a known shortfall: nan lies outside")
    assert unknown.note == "NOT a known shortfall; detail"
    assert "stale entry" in stale.note and fine.note == ""
    states = [report.shortfall_state(c, known.get((c.case, c.name))) for c in checks]
    assert states == ["known", "outside band", "outside band", "unknown", "stale", ""]


def test_verify_counts_shortfalls_and_names_stale_entries(monkeypatch):
    from verification import report
    from verification.verify import shortfall_lines

    known = {("disk", "a"): report.Shortfall("disk", "a", "why", 0.2, (0.18, 0.22)),
             ("disk", "b"): report.Shortfall("disk", "b", "why", 0.2, (0.18, 0.22)),
             ("disk", "c"): report.Shortfall("disk", "c", "why", 0.2, (0.18, 0.22))}
    monkeypatch.setattr(report, "known_shortfalls", lambda path=None: known)
    checks = [report.Check("disk", "a", "n", 0.1, 0.2), report.Check("disk", "b", "n", 0.1, 0.5),
              report.Check("disk", "c", "n", 0.1, 0.05), report.Check("disk", "d", "n", 0.1, 1)]
    first, stale = shortfall_lines(checks)
    assert first == ("3 failing: 1 known shortfalls within their band, 2 NOT known shortfalls "
                     "(1 of them outside their band)")
    assert stale.startswith("stale shortfall entry: disk / c passes")


def test_the_shortfalls_file_reads_and_each_value_lies_in_its_band():
    from verification import report

    known = report.known_shortfalls()
    assert known
    for (case, check), entry in known.items():
        assert case and check.startswith("[") and entry.reason
        assert entry.band[0] <= entry.measured <= entry.band[1]


BAD_SHORTFALLS = [
    ("measured = 0.2\n", "", "shortfall 1 (disk / [coarse] force): measured: missing"),
    ("band = [0.18, 0.22]\n", "band = [0.22, 0.18]\n",
     "shortfall 1 (disk / [coarse] force): band = [0.22, 0.18]: must be [lo, hi]"),
    ("band = [0.18, 0.22]\n", "band = [0.18]\n", "band = [0.18]: must be [lo, hi]"),
    ("measured = 0.2\n", "measured = 0.3\n", "measured = 0.3: outside its own band"),
    ("measured = 0.2\n", 'measured = "20 %"\n', "measured = '20 %': must be a finite number"),
    ("measured = 0.2\n", "measured = nan\n", "measured = nan: must be a finite number"),
    ("reason = \"stiff\"\n", "reason = \"stiff\"\nmeasured_at = 1\n",
     "measured_at = 1: unknown key"),
    ("reason = \"stiff\"\n", "reason = \"\"\n", "reason = '': must be a non-empty string"),
]


@pytest.mark.parametrize("old, new, message", BAD_SHORTFALLS)
def test_a_malformed_shortfalls_file_names_file_entry_and_key(tmp_path, old, new, message):
    from verification import report

    good = ('[[shortfall]]\ncase = "disk"\ncheck = "[coarse] force"\nmeasured = 0.2\n'
            'band = [0.18, 0.22]\nreason = "stiff"\n')
    path = tmp_path / "shortfalls.toml"
    path.write_text(good)
    assert report.known_shortfalls(path)[("disk", "[coarse] force")].measured == 0.2
    assert old in good
    path.write_text(good.replace(old, new))
    with pytest.raises(report.ReportInputError) as caught:
        report.known_shortfalls(path)
    assert str(caught.value).startswith(f"{path}: ") and message in str(caught.value)
    path.write_text(good + good)
    with pytest.raises(report.ReportInputError, match="shortfall 2 .*the same case and check"):
        report.known_shortfalls(path)


def test_quick_set_leaves_out_the_cases_that_say_so():
    """`verify --quick` runs the coarse rung of each case with `[compare] quick = true`; a case
    with quick = false (die_forging, disk_compression_paper) only when the user names it."""
    from verification.studies import specs_for

    assert specs_for("die_forging", quick=True) == []
    assert specs_for("disk_compression_paper", quick=True) == []
    named = specs_for("die_forging", quick=True, named=True)
    assert sorted(s.solver for s in named) == ["fem", "sph"]
    assert all(s.label == "coarse" for s in named)
    assert sorted(s.solver for s in specs_for("disk_compression", quick=True)) == ["fem", "sph"]


def test_full_set_leaves_out_the_cases_that_say_so():
    """`verify` without case names runs every case with `[compare] full = true`
    (disk_compression_paper says false: its default SPH rung at the paper's 1 m/s takes about
    an hour); naming the case runs its whole set."""
    from verification.studies import specs_for

    assert specs_for("disk_compression_paper", quick=False) == []
    named = specs_for("disk_compression_paper", quick=False, named=True)
    assert {s.study for s in named} >= {"coarse", "default"}
    assert specs_for("disk_compression", quick=False)


def test_runs_sharing_the_machine_get_their_share_of_fem_threads(tmp_path, monkeypatch):
    """A local sweep of n workers gives each FEM run the cores divided by n, unless the user's
    environment sets FEM_NUM_THREADS; execute puts the sweep's thread settings into the run's
    process environment, whatever the worker's own say."""
    import subprocess

    seen = []

    def fake_run(command, **kwargs):
        seen.append(kwargs["env"].get("FEM_NUM_THREADS"))
        return subprocess.CompletedProcess(command, 0, "", "")

    monkeypatch.setattr(subprocess, "run", fake_run)
    monkeypatch.setattr(runner, "usable_cores", lambda: 4)
    spec = RunSpec("homogeneous_compression", "fem", (), "coarse", "coarse")
    monkeypatch.delenv("FEM_NUM_THREADS", raising=False)
    shared = runner.local_environment(workers=4)
    alone = runner.local_environment(workers=1)
    monkeypatch.setenv("FEM_NUM_THREADS", "2")
    user = runner.local_environment(workers=4)
    for name, environment in (("a", shared), ("b", alone), ("c", user)):
        runner.execute(spec, str(tmp_path / name), environment)
    numba_threads = dict(shared.threads)["NUMBA_NUM_THREADS"]
    assert seen == ["1", str(min(4, numba_threads)), str(min(2, numba_threads))]


def environment_with(monkeypatch, **versions):
    real = runner.package_versions()
    monkeypatch.setattr(runner, "package_versions", lambda: dict(real, **versions))
    return runner.local_environment(workers=1)


def test_the_cache_key_follows_package_versions(tmp_path, monkeypatch):
    """A run made with other numpy, gmsh or pypardiso (or one that was missing) is not reused:
    the run folder's key changes with each version."""
    spec = RunSpec("homogeneous_compression", "fem", (), "coarse", "coarse")
    base = spec.directory(tmp_path, environment_with(monkeypatch))
    assert spec.directory(tmp_path, environment_with(monkeypatch)) == base
    seen = {base}
    for package, version in (("numpy", "0.0.1"), ("gmsh", "0.0.1"), ("pypardiso", None),
                             ("scikit-fem", "0.0.1"), ("numba", "0.0.1")):
        other = spec.directory(tmp_path, environment_with(monkeypatch, **{package: version}))
        assert other.parent == base.parent and other not in seen, package
        seen.add(other)


def test_a_solver_only_package_keys_that_solver_alone(tmp_path, monkeypatch):
    """shapely (the SPH lattice's cell clipping) is in the SPH runs' key and not in the FEM's:
    another shapely reruns the SPH and keeps the FEM runs."""
    sph = RunSpec("homogeneous_compression", "sph", (), "coarse", "coarse")
    fem = RunSpec("homogeneous_compression", "fem", (), "coarse", "coarse")
    base = environment_with(monkeypatch)
    other = environment_with(monkeypatch, shapely="0.0.1")
    assert sph.directory(tmp_path, other) != sph.directory(tmp_path, base)
    assert fem.directory(tmp_path, other) == fem.directory(tmp_path, base)


def test_the_cache_key_follows_the_thread_counts(tmp_path, monkeypatch):
    """FEM_NUM_THREADS (as execute will set it) and numba's thread count are in the key of the
    runs whose numbers depend on them: an FEM run's key changes with both, an SPH run's with
    numba's only."""
    fem = RunSpec("homogeneous_compression", "fem", (), "coarse", "coarse")
    sph = RunSpec("homogeneous_compression", "sph", (), "coarse", "coarse")
    here = runner.probe()
    monkeypatch.delenv("FEM_NUM_THREADS", raising=False)

    def planned(numba_threads=4, cores=4, per_host=1, env=()):
        found = dict(here, numba_threads=numba_threads, cores=cores,
                     env={**here["env"], "FEM_NUM_THREADS": None, **dict(env)})
        return runner.plan_environment({"w": found}, {here["host"]: per_host})

    base = planned()
    assert dict(base.threads)["FEM_NUM_THREADS"] == 4
    for other in (planned(per_host=2), planned(env={"FEM_NUM_THREADS": "1"}),
                  planned(numba_threads=2)):
        assert fem.key(other) != fem.key(base)
    assert sph.key(planned(per_host=2)) == sph.key(base)
    assert sph.key(planned(numba_threads=2)) != sph.key(base)


def test_workers_that_disagree_are_refused():
    """One sweep, one environment: workers with other package versions or thread settings
    raise, naming both workers; a run on a worker with other code than the client's is not
    started."""
    here = runner.probe()
    other = dict(here, versions=dict(here["versions"], numpy="0.0.1"))
    with pytest.raises(runner.EnvironmentMismatch, match="workers a and b differ in versions"):
        runner.plan_environment({"a": here, "b": other}, {here["host"]: 2})
    environment = runner.plan_environment({"a": here}, {here["host"]: 1})
    moved = dict(here, code=dict(here["code"], sph="0123456789abcdef"))
    assert "0123456789abcdef" in environment.mismatch(moved, "sph")
    assert environment.mismatch(moved, "fem") == ""
    spec = RunSpec("homogeneous_compression", "sph", (), "coarse", "coarse")
    bad = runner.RunEnvironment(tuple(sorted(dict(environment.code, sph="x").items())),
                                environment.versions, environment.threads)
    summary = runner.execute(spec, "/nonexistent/run", bad)
    assert summary["status"] == "error" and "code version" in summary["reason"]


def test_the_sweep_starts_with_its_longest_runs(tmp_path):
    """Longest expected first: in the full sweep of the shipped cases, from an empty run root,
    the forging's default FEM run (the longest; it ended a sweep alone when its guess was the
    disk's) comes first and its 1.5x-coarser rung before the disk's default FEM run. A run
    already timed under the root (any code version) is expected to take that time."""
    import json

    from verification.studies import specs_for
    from verification.verify import shipped_cases

    specs = [s for name in shipped_cases() for s in specs_for(name, quick=False)]
    ranked = sorted(specs, key=lambda s: -runner.expected_cost(s, tmp_path))
    assert (ranked[0].case, ranked[0].solver, ranked[0].label) == ("die_forging", "fem",
                                                                   "default")
    position = {(s.case, s.solver, s.label): i for i, s in enumerate(ranked)}
    assert position[("die_forging", "fem", "ladder1.5")] < position[
        ("disk_compression", "fem", "default")]
    disk = next(s for s in specs if (s.case, s.solver, s.label)
                == ("disk_compression", "fem", "default"))
    timed = tmp_path / "disk_compression" / "fem" / "default-0123456789ab"
    timed.mkdir(parents=True)
    (timed / "summary.json").write_text(json.dumps(dict(status="completed", wall_time_s=5000.0)))
    assert runner.expected_cost(disk, tmp_path) == 5000.0


def dead_pid() -> int:
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    return int(done.stdout)


def fabricated_run(directory, pid, host=None, heartbeat=None, checkpoint=False):
    """A run folder as a killed run leaves it: summary.json says "running"."""
    import json
    import socket
    import time

    directory.mkdir(parents=True)
    (directory / "summary.json").write_text(json.dumps(dict(
        status="running", reason="", solver="sph", pid=pid, host=host or socket.gethostname(),
        heartbeat=time.time() if heartbeat is None else heartbeat)))
    if checkpoint:
        (directory / "checkpoint.npz").write_bytes(b"")


def test_an_interrupted_run_is_resumed_or_rerun_and_a_live_one_left_alone(tmp_path,
                                                                           monkeypatch):
    """A "running" summary whose owner is gone is interrupted: resumed when it has a
    checkpoint, else made again. One whose owner lives (here, or on another host with a fresh
    heartbeat) is not started a second time, and verify lists it."""
    import os
    import time

    from verification.verify import index_entries, unfinished

    started = {}

    def fake_pending(todo, results, environment, client, workers, progress):
        for spec, _, resume in todo:
            started[spec.label] = resume
            results[spec] = dict(status="completed")

    monkeypatch.setattr(runner, "run_pending", fake_pending)
    environment = runner.local_environment()
    monkeypatch.setattr(runner, "local_environment", lambda workers=None: environment)
    specs = {label: RunSpec("homogeneous_compression", "sph", (f"sph.cfl={cfl}",), label)
             for label, cfl in (("killed_with_checkpoint", 0.1), ("killed", 0.11),
                                ("alive_here", 0.12), ("alive_elsewhere", 0.13),
                                ("silent_elsewhere", 0.14))}
    folder = {label: spec.directory(tmp_path, environment) for label, spec in specs.items()}
    fabricated_run(folder["killed_with_checkpoint"], dead_pid(), checkpoint=True)
    fabricated_run(folder["killed"], dead_pid())
    fabricated_run(folder["alive_here"], os.getpid(), checkpoint=True)
    fabricated_run(folder["alive_elsewhere"], 1, host="elsewhere.invalid")
    fabricated_run(folder["silent_elsewhere"], 1, host="elsewhere.invalid",
                   heartbeat=time.time() - 2 * 3600)
    results = runner.run_all(list(specs.values()), tmp_path, progress=False)
    assert started == {"killed_with_checkpoint": True, "killed": False,
                       "silent_elsewhere": False}
    for label in ("alive_here", "alive_elsewhere"):
        assert results[specs[label]]["status"] == "running"
        assert "being made by pid" in results[specs[label]]["reason"]
    lines = unfinished(list(specs.values()), results)
    assert sorted(line.split()[0] for line in lines) == ["running", "running"]
    states = {e["label"]: e["status"] for e in index_entries(list(specs.values()), tmp_path,
                                                             results)}
    assert states["alive_here"] == "running" and states["killed"] == "completed"


def test_a_run_process_killed_mid_run_reads_interrupted(tmp_path, monkeypatch):
    """execute reports a run whose process died leaving a "running" summary as interrupted
    (verify prints it so), not as an error."""
    import subprocess

    from verification.verify import unfinished

    spec = RunSpec("homogeneous_compression", "sph", (), "coarse", "coarse")
    directory = tmp_path / "run"
    gone = dead_pid()

    def killed(command, **kwargs):
        fabricated_run(directory, gone)
        return subprocess.CompletedProcess(command, -9, "", "")

    monkeypatch.setattr(subprocess, "run", killed)
    summary = runner.execute(spec, str(directory), runner.local_environment())
    assert summary["status"] == "interrupted" and "exit -9" in summary["reason"]
    line, = unfinished([spec], {spec: dict(summary, directory=str(directory))})
    assert line.startswith("interrupted homogeneous_compression/sph/coarse")


def test_a_case_given_by_path_runs_under_the_root(tmp_path, monkeypatch):
    """`verify /abs/my_block.toml` and `verify cases/my_block.toml` put their runs in
    ROOT/my_block/, not in a folder named after the path; a shipped case given by its path
    shares the folder of its name."""
    import shutil

    from verification.case import find_case_file

    cases = tmp_path / "cases"
    cases.mkdir()
    shutil.copy(find_case_file("homogeneous_compression"), cases / "my_block.toml")
    monkeypatch.chdir(tmp_path)
    root = tmp_path / "runs"
    environment = runner.local_environment()
    folders = set()
    for case in (str(cases / "my_block.toml"), "cases/my_block.toml"):
        directory = RunSpec(case, "sph", (), "coarse", "coarse").directory(root, environment)
        assert directory.parent == root / "my_block" / "sph", case
        folders.add(directory)
    assert len(folders) == 1, "the same case file under two names is one run"
    shipped = str(find_case_file("homogeneous_compression"))
    assert RunSpec(shipped, "fem").directory(root, environment).parent == (
        root / "homogeneous_compression" / "fem")

    made = []

    def fake_pending(todo, results, *args):
        for spec, directory, _ in todo:
            made.append(directory)
            results[spec] = dict(status="completed")

    monkeypatch.setattr(runner, "run_pending", fake_pending)
    monkeypatch.setattr(runner, "local_environment", lambda workers=None: environment)
    runner.run_all([RunSpec(str(cases / "my_block.toml"), "sph")], "runs", progress=False)
    assert made and made[0].is_absolute() and made[0].is_relative_to(root / "my_block")


def test_a_refused_run_folder_is_left_alone_and_not_cached(tmp_path):
    """A cache folder holding a file no run wrote is refused by `run --out`: the sweep reports
    an error (run again next time), writes no summary there and keeps the file."""
    spec = RunSpec("homogeneous_compression", "fem", (), "coarse", "coarse")
    directory = tmp_path / "run"
    directory.mkdir()
    (directory / "notes.txt").write_text("mine")
    summary = runner.execute(spec, str(directory), runner.local_environment())
    assert summary["status"] == "error" and "--force" in summary["reason"]
    assert summary["status"] not in runner.FINISHED
    assert sorted(p.name for p in directory.iterdir()) == ["notes.txt"]
    assert (directory / "notes.txt").read_text() == "mine"


def finished_run(directory, status, reason, checkpoint=False):
    import json

    directory.mkdir(parents=True)
    (directory / "summary.json").write_text(json.dumps(dict(status=status, reason=reason,
                                                            solver="fem")))
    if checkpoint:
        (directory / "checkpoint.npz").write_bytes(b"")


def test_a_failed_run_is_cached_until_its_code_environment_or_case_changes(tmp_path,
                                                                           monkeypatch):
    """A failed run is final under its key, reason kept: the same code, packages, threads
    and case do not run it again. Another FEM code version, numpy version, thread count or
    case is another key, so the sweep runs it afresh. A run stopped by Ctrl-C (recorded as
    failed, "interrupted by the user") is not a result: it is resumed from its checkpoint."""
    started = []

    def fake_pending(todo, results, environment, client, workers, progress):
        for spec, directory, resume in todo:
            started.append((spec.label, directory, resume))
            results[spec] = dict(status="completed")

    monkeypatch.setattr(runner, "run_pending", fake_pending)
    base = runner.local_environment(workers=1)
    spec = RunSpec("homogeneous_compression", "fem", (), "coarse", "coarse")
    finished_run(spec.directory(tmp_path, base), "failed", "fem: no mesh could go on")

    def sweep(environment, *specs):
        monkeypatch.setattr(runner, "local_environment", lambda workers=None: environment)
        started.clear()
        return runner.run_all(list(specs), tmp_path, progress=False)

    again = sweep(base, spec)
    assert started == [] and again[spec]["status"] == "failed"
    assert again[spec]["reason"] == "fem: no mesh could go on"
    code = dict(base.code, fem="0123456789abcdef")
    versions = dict(base.versions, numpy="0.0.1")
    threads = dict(base.threads, FEM_NUM_THREADS=int(dict(base.threads)["FEM_NUM_THREADS"]) + 1)
    changed = [runner.RunEnvironment(tuple(sorted(code.items())), base.versions, base.threads),
               runner.RunEnvironment(base.code, tuple(sorted(versions.items())), base.threads),
               runner.RunEnvironment(base.code, base.versions, tuple(sorted(threads.items())))]
    for environment in changed:
        sweep(environment, spec)
        assert [(label, resume) for label, _, resume in started] == [("coarse", False)]
        assert started[0][1] != spec.directory(tmp_path, base)
    other_case = RunSpec("homogeneous_compression", "fem", ("contact.friction=0.1",), "coarse",
                         "coarse")
    sweep(base, other_case)
    assert [label for label, _, _ in started] == ["coarse"]

    stopped = RunSpec("homogeneous_compression", "fem", ("contact.friction=0.2",), "stopped",
                      "coarse")
    finished_run(stopped.directory(tmp_path, base), "failed", runner.USER_INTERRUPT_REASON,
                 checkpoint=True)
    sweep(base, spec, stopped)
    assert [(label, resume) for label, _, resume in started] == [("stopped", True)]
