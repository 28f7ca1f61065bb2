import csv
import subprocess
import sys
from pathlib import Path

import pytest

from app.cli import main
from app.experiments.sweep import run_experiment
from app.experiments.tasks import (
    CSV_HEADER,
    ExperimentSpec,
    missing_tasks,
    task_path,
    task_work,
)


def _spec(**kw):
    base = dict(domains=("mountain_car",), selectors=("random", "qbd", "ebc"), n_queries=3,
                runs=2, seed=5, eval_every=1)
    base.update(kw)
    return ExperimentSpec(**base)


def test_same_seed_same_csv_and_resume(tmp_path):
    spec = _spec()
    a = run_experiment(tmp_path / "a", spec, progress=False).read_text()
    rows = list(csv.DictReader(a.splitlines()))
    assert tuple(rows[0]) == CSV_HEADER
    assert len(rows) == 3 * 2 * 4  # selectors x runs x evaluation points 0..3
    assert {r["n_queries"] for r in rows} == {"0", "1", "2", "3"}
    # normalised score is (R - R_uniform) / (R_target - R_uniform)
    import json

    ref = json.loads((tmp_path / "a" / "reference.json").read_text())["mountain_car"]
    r = rows[5]
    expected = (float(r["map_return"]) - ref["uniform"]) / (ref["target"] - ref["uniform"])
    assert float(r["normalized_score"]) == pytest.approx(expected, rel=1e-4)
    assert (tmp_path / "a" / "curves.png").stat().st_size > 1000
    summary = (tmp_path / "a" / "summary.md").read_text()
    assert "| ebc | 2 |" in summary and "AUC" in summary
    # a fresh directory with the same seed reproduces the CSV byte for byte, also with 2 jobs
    b = run_experiment(tmp_path / "b", spec, jobs=2, progress=False).read_text()
    assert a == b
    # a half-done directory resumes: drop one finished task, rerun, same result
    (tmp_path / "a" / "runs" / "mountain_car" / "qbd-1.csv").unlink()
    assert run_experiment(tmp_path / "a", spec, progress=False).read_text() == a
    # and scripts/reproduce_task.py recomputes one task of the folder to the same rows
    assert ExperimentSpec.from_dict(json.loads((tmp_path / "a" / "experiment.json").read_text())) == spec
    script = [sys.executable, str(Path(__file__).resolve().parents[2] / "scripts" / "reproduce_task.py"),
              str(tmp_path / "a"), "mountain_car"]
    done = subprocess.run([*script, "ebc", "1"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and done.stdout.strip() == "identical", done.stdout + done.stderr
    (tmp_path / "a" / "runs" / "mountain_car" / "ebc-1.csv").write_text("mountain_car,ebc,1,0,0,0\n")
    done = subprocess.run([*script, "ebc", "1"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 1 and "DIFFERENT" in done.stdout


def test_area_under_curve_closed_form():
    import numpy as np

    from app.experiments.report import area_under_curve

    # a straight line from 0 to 1 over [0, 10] has mean height 0.5
    assert area_under_curve(np.array([0, 5, 10]), np.array([0.0, 0.5, 1.0])) == pytest.approx(0.5)


def test_different_experiment_in_same_dir_refused(tmp_path):
    run_experiment(tmp_path, _spec(selectors=("random",), runs=1, n_queries=1), progress=False)
    with pytest.raises(ValueError, match="holds a different experiment"):
        run_experiment(tmp_path, _spec(selectors=("random",), runs=1, n_queries=2), progress=False)


def test_learner_settings_are_recorded_and_change_the_learner(tmp_path):
    import json

    from app.experiments.tasks import run_task

    spec = _spec(selectors=("ebc",), runs=1, n_queries=2)
    raw = _spec(selectors=("ebc",), runs=1, n_queries=2, settings={"scaled_distance": False})
    assert run_task("mountain_car", "ebc", 0, raw) != run_task("mountain_car", "ebc", 0, spec)
    args = ["experiment", "--domain", "mountain_car", "--selectors", "ebc", "--queries", "1",
            "--runs", "1", "--no-progress", "--out", str(tmp_path)]
    assert main([*args, "--set", "scaled_distance=false"]) == 0
    meta = json.loads((tmp_path / "experiment.json").read_text())
    assert meta["settings"] == {"scaled_distance": False}
    with pytest.raises(SystemExit):  # the same folder without the setting is another experiment
        main(args)


@pytest.mark.parametrize("setting, message", [
    ("n_chainz=4", "unknown learner setting 'n_chainz'"),
    ("n_chains=two", "value of 'n_chains' is not a number or true/false: 'two'"),
    ("scaled_distance=1", "learner setting 'scaled_distance' must be bool, got 1"),
    ("sigma_r=-1", "learner setting 'sigma_r' must lie in [0.001, 1000], got -1"),
])
def test_bad_learner_setting_refused_before_work(tmp_path, setting, message):
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "app.cli", "experiment", "--domain", "mountain_car",
                           "--set", setting, "--out", str(out)], capture_output=True, text=True)
    assert proc.returncode == 2 and message in proc.stderr, proc.stderr
    assert not out.exists()


def test_a_folder_whose_experiment_json_lacks_a_field_resumes(tmp_path):
    import json

    spec = _spec(selectors=("random",), runs=1, n_queries=1)
    run_experiment(tmp_path, spec, progress=False)
    meta = tmp_path / "experiment.json"
    old = json.loads(meta.read_text())
    del old["settings"]
    meta.write_text(json.dumps(old))
    run_experiment(tmp_path, spec, progress=False)  # no "holds a different experiment"


@pytest.mark.parametrize("args, message", [
    (["--domain", "moon"], "unknown domain 'moon'"),
    (["--domain", "mountain_car", "--selectors", "random,best"], "unknown selector 'best'"),
    (["--domain", "mountain_car", "--queries", "0"], "--queries: must be >= 1, got 0"),
    (["--domain", "mountain_car", "--runs", "-2"], "--runs: must be >= 1, got -2"),
    (["--domain", "mountain_car", "--jobs", "x"], "--jobs: must be an integer, got 'x'"),
    (["--domain", "mountain_car", "--noise", "sloppy"], "unknown expert noise 'sloppy'"),
    (["--domain", "mountain_car", "--noise", "mistake:0.7"],
     "the share of answers flipped must be in [0, 0.5], got 0.7"),
    (["--domain", "mountain_car", "--noise", "probit:x"], "'x' is not a number"),
    (["--domain", "mountain_car", "--noise", "skip:0.1"], "expert noise 'skip' takes no parameter"),
    (["--domain", "mountain_car", "--noise", "probit,probit"], "listed twice"),
])
def test_bad_arguments_are_refused_before_work(tmp_path, args, message):
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "app.cli", "experiment", *args, "--out", str(out)],
                          capture_output=True, text=True)
    assert proc.returncode == 2 and message in proc.stderr
    assert not out.exists()


def test_unwritable_out_refused(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(SystemExit) as exc:
        main(["experiment", "--domain", "mountain_car", "--out", str(blocker / "sub")])
    assert exc.value.code == 2
    assert "is not writable" in capsys.readouterr().err


def test_a_noise_sweep_is_one_experiment_per_preset_with_every_arm_in_one_table(tmp_path):
    """``--noise a,b``: each preset is the experiment ``--noise a`` alone would be (the same
    rows), and the sweep's CSV, summary and per-domain figures hold every arm."""
    import json

    from app.experiments.sweep import noise_dir

    args = ["experiment", "--domain", "mountain_car", "--selectors", "ebc", "--queries", "2",
            "--runs", "2", "--eval-every", "1", "--no-progress", "--set", "n_particles=8"]
    assert main([*args, "--noise", "probit,mistake:0.5", "--out", str(tmp_path / "sweep")]) == 0
    assert main([*args, "--noise", "mistake:0.5", "--out", str(tmp_path / "alone")]) == 0
    sweep = tmp_path / "sweep"
    alone = (tmp_path / "alone" / "curves.csv").read_text()
    assert (noise_dir(sweep, "mistake:0.5") / "curves.csv").read_text() == alone
    rows = list(csv.DictReader((sweep / "curves.csv").read_text().splitlines()))
    assert tuple(rows[0]) == (*CSV_HEADER, "noise")
    assert {r["noise"] for r in rows} == {"probit", "mistake:0.5"} and len(rows) == 2 * 2 * 3
    flipped = [{k: v for k, v in r.items() if k != "noise"} for r in rows
               if r["noise"] == "mistake:0.5"]
    assert flipped == list(csv.DictReader(alone.splitlines()))
    summary = (sweep / "summary.md").read_text()
    assert "| ebc, probit | 2 |" in summary and "| ebc, mistake:0.5 | 2 |" in summary
    assert (sweep / "curves-mountain_car.png").stat().st_size > 1000
    assert json.loads((sweep / "experiment.json").read_text())["noise"] == "probit,mistake:0.5"
    # the sweep's folder resumes as itself, and refuses another list of presets
    assert main([*args, "--noise", "probit,mistake:0.5", "--out", str(sweep)]) == 0
    with pytest.raises(SystemExit):
        main([*args, "--noise", "probit,mistake:0.4", "--out", str(sweep)])


def test_the_dearest_tasks_start_first_and_none_is_lost(tmp_path):
    spec = _spec(domains=("mountain_car", "bicycle"), selectors=("random", "bald"), runs=3,
                 n_queries=10)
    todo = missing_tasks(tmp_path, spec)
    everything = [(d, s, r) for d in spec.domains for r in range(3) for s in spec.selectors]
    assert sorted(todo) == sorted(everything)
    # Bicycle's runs (K = 300, SMC over fresh rollouts) before any Mountain Car one, and
    # BALD's 100 candidates before Random's none; among equals the spec's own order
    assert todo[:6] == [("bicycle", "bald", r) for r in range(3)] + [
        ("bicycle", "random", r) for r in range(3)]
    assert [t[0] for t in todo[6:]] == ["mountain_car"] * 6
    assert task_work("bicycle", "random", spec) > 10 * task_work("mountain_car", "bald", spec)
    # the estimate follows the learner settings: twice the particles, more work
    assert task_work("mountain_car", "ebc", _spec(settings={"n_particles": 96})) > task_work(
        "mountain_car", "ebc", _spec())
    # a finished task is not run again
    path = task_path(tmp_path, "bicycle", "bald", 1)
    path.parent.mkdir(parents=True)
    path.write_text("")
    assert ("bicycle", "bald", 1) not in missing_tasks(tmp_path, spec)
    assert len(missing_tasks(tmp_path, spec)) == 11
    # settings that build no learner do not stop the schedule: the task reports them itself
    bogus = _spec(settings={"bogus": 1})
    assert missing_tasks(tmp_path / "bogus", bogus) == [
        (d, s, r) for d in bogus.domains for r in range(bogus.runs) for s in bogus.selectors]


def test_a_folder_restored_from_its_curves_resumes_to_the_rows_of_one_run(tmp_path):
    """scripts/restore_experiment.py writes a committed curves.csv back as task files: the
    experiment then runs only the tasks it lacks (here a third run) and ends with the rows a
    3-run experiment writes from scratch. A clashing task file or a foreign CSV is refused."""
    script = [sys.executable,
              str(Path(__file__).resolve().parents[2] / "scripts" / "restore_experiment.py")]
    two = run_experiment(tmp_path / "two", _spec(selectors=("ebc",)), progress=False)
    done = subprocess.run([*script, str(two), str(tmp_path / "moved")], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0 and "2 task files written" in done.stdout, done.stderr
    restored = task_path(tmp_path / "moved", "mountain_car", "ebc", 0)
    stamp = restored.stat().st_mtime_ns
    three = _spec(selectors=("ebc",), runs=3)
    assert len(missing_tasks(tmp_path / "moved", three)) == 1
    resumed = run_experiment(tmp_path / "moved", three, progress=False).read_text()
    assert resumed == run_experiment(tmp_path / "fresh", three, progress=False).read_text()
    assert restored.stat().st_mtime_ns == stamp
    restored.write_text("mountain_car,ebc,0,0,1,1\n")
    done = subprocess.run([*script, str(two), str(tmp_path / "moved")], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 2 and "differ" in done.stderr
    assert restored.read_text() == "mountain_car,ebc,0,0,1,1\n"
    (tmp_path / "other.csv").write_text("a,b\n1,2\n")
    done = subprocess.run([*script, str(tmp_path / "other.csv"), str(tmp_path / "x")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "not an experiment's curves.csv" in done.stderr
