"""The sweep runner: identical runs are made once, finished runs are never made again."""

from verification import runner
from verification.runner import RunSpec


def test_specs_that_resolve_to_the_same_case_run_once(tmp_path, monkeypatch):
    made = []

    def fake_pending(todo, results, scheduler, workers, progress):
        for spec, directory in todo:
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
