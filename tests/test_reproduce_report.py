"""The reproduction runner's bookkeeping on small, fast experiments: REPORT.md built from the output
folder, the code fingerprint in the cache key, timing columns kept out of results.csv, and a
clear error for an output path that cannot hold results."""

import json
import os
import re
from pathlib import Path

import pandas as pd
import pytest

import torchcal.reproduce as rp
from torchcal.cli import main
from torchcal.reproduce import Mode, load_experiments, run_experiments

SCRIPT = '''
import time
from dataclasses import dataclass

import pandas as pd

from torchcal.reproduce import Claim, Experiment


@dataclass(frozen=True)
class Fake:
    labels: dict
    n: int

    def to_dict(self):
        return {{"kind": "fake", "labels": self.labels, "n": self.n}}

    def run(self):
        df = pd.DataFrame({{"trial": range(self.n), "metric": "after_mean",
                           "value": [0.1 * (i + 1) for i in range(self.n)]}})
        for k, v in self.labels.items():
            df[k] = v
        df["wall_time_s"] = time.perf_counter()
        df["fit_s"] = [time.perf_counter() for _ in range(self.n)]
        return df, None


def conditions(mode):
    return [Fake({{"cond": c}}, mode.n_trials) for c in ("x", "y")]


def claims(frame):
    return [Claim("{name} mean", "paper", "{name}=%.4f" % frame.value.mean(), True)]


EXPERIMENT = Experiment("{name}", "Title {name}", conditions, claims=claims)
'''


@pytest.fixture()
def exp_dir(tmp_path):
    d = tmp_path / "experiments"
    d.mkdir()
    for name in ("alpha", "beta"):
        (d / f"{name}.py").write_text(SCRIPT.format(name=name))
    return d


def _cli(exp_dir, out, *extra):
    return main(["reproduce", "--experiments", str(exp_dir), "--out", str(out), *extra])


def _report_is_true_to_the_folders(out):
    """Every experiment REPORT.md names has its results.csv, with the row count it states."""
    report = out / "REPORT.md"
    if not report.exists():
        return True
    for name, rows in re.findall(r"Results: `([^/`]+)/results.csv` \((\d+) rows\)", report.read_text()):
        f = out / name / "results.csv"
        if not f.is_file() or len(pd.read_csv(f)) != int(rows):
            return False
    return True


def test_only_keeps_the_other_experiments_with_their_own_mode(exp_dir, tmp_path, capsys):
    out = tmp_path / "out"
    assert _cli(exp_dir, out, "--trials", "2") == 0
    # beta's claim must come from what its folder holds: edit its results.csv
    f = out / "beta" / "results.csv"
    t = pd.read_csv(f)
    t["value"] = 7.0
    t.to_csv(f, index=False)
    assert _cli(exp_dir, out, "--only", "alpha", "--trials", "3") == 0
    capsys.readouterr()
    report = (out / "REPORT.md").read_text()
    assert "| alpha mean | paper | alpha=0.2000 | agrees |" in report  # 3 trials: mean of 0.1, 0.2, 0.3
    assert "| beta mean | paper | beta=7.0000 | agrees |" in report  # recomputed from results.csv
    alpha, beta = report.split("## Title alpha")[1].split("## Title beta")
    assert "quick, 3 Monte Carlo trials" in alpha and "quick, 2 Monte Carlo trials" in beta
    assert "Mode: differs between experiments" in report
    assert "`beta/results.csv` (4 rows), from an earlier run" in beta
    assert json.loads((out / "beta" / "config.json").read_text())["mode"]["trials"] == 2


def test_report_lists_only_valid_folders(exp_dir, tmp_path, capsys):
    out = tmp_path / "out"
    assert _cli(exp_dir, out, "--trials", "2") == 0
    (out / "beta" / "config.json").write_text("{not json")
    (out / "stray").mkdir()
    (out / "stray" / "notes.txt").write_text("not an experiment")
    assert _cli(exp_dir, out, "--only", "alpha", "--trials", "2") == 0
    capsys.readouterr()
    report = (out / "REPORT.md").read_text()
    assert "Title alpha" in report and "beta" not in report and "stray" not in report
    assert not list(out.glob(".REPORT-*"))  # the temporary report file is gone


def test_interrupted_run_leaves_no_report_of_results_that_are_gone(exp_dir, tmp_path, monkeypatch):
    out = tmp_path / "out"
    exps = load_experiments(exp_dir)
    run_experiments(exps, out, mode=Mode(trials=2), progress=False)
    real_replace = os.replace

    def interrupted(src, dst):  # the run is killed while moving alpha's new folder into place
        if Path(dst) == out / "alpha" and Path(src).name.startswith(".alpha-") and "-old-" not in Path(src).name:
            raise KeyboardInterrupt
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_experiments(exps, out, mode=Mode(trials=3), progress=False)
    monkeypatch.setattr(os, "replace", real_replace)
    assert _report_is_true_to_the_folders(out)
    assert (out / "alpha" / "results.csv").is_file()  # the old results are put back
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporary folder left
    # the next run rebuilds the report from the folders
    run_experiments(exps[:1], out, mode=Mode(trials=2), progress=False)
    report = (out / "REPORT.md").read_text()
    assert "Title alpha" in report and "Title beta" in report and _report_is_true_to_the_folders(out)


def test_report_is_replaced_atomically(exp_dir, tmp_path, monkeypatch):
    out = tmp_path / "out"
    exps = load_experiments(exp_dir)
    run_experiments(exps, out, mode=Mode(trials=2), progress=False)
    before = (out / "REPORT.md").read_text()
    real_replace = os.replace

    def full_disk(src, dst):
        if Path(dst).name == "REPORT.md":
            raise OSError(28, "No space left on device")
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", full_disk)
    with pytest.raises(OSError, match="No space"):
        run_experiments(exps, out, mode=Mode(trials=2), progress=False)  # cached: only the report is written
    assert (out / "REPORT.md").read_text() == before
    assert not list(out.glob(".REPORT-*"))


def test_code_fingerprint_is_part_of_the_cache_key(exp_dir, tmp_path, monkeypatch):
    out = tmp_path / "out"
    exps = load_experiments(exp_dir, ["alpha"])
    assert not run_experiments(exps, out, mode=Mode(trials=2), progress=False)["alpha"]["cached"]
    assert run_experiments(exps, out, mode=Mode(trials=2), progress=False)["alpha"]["cached"]
    real = rp.code_fingerprint
    monkeypatch.setattr(rp, "code_fingerprint", lambda e: "edited" + real(e))
    assert not run_experiments(exps, out, mode=Mode(trials=2), progress=False)["alpha"]["cached"]
    assert run_experiments(exps, out, mode=Mode(trials=2), progress=False)["alpha"]["cached"]
    monkeypatch.setattr(rp, "code_fingerprint", real)
    assert not run_experiments(exps, out, mode=Mode(trials=2), progress=False)["alpha"]["cached"]
    # an edit to the experiment's own script, in the same process
    script = exp_dir / "alpha.py"
    script.write_text(script.read_text() + "\n# edited\n")
    assert not run_experiments(exps, out, mode=Mode(trials=2), progress=False)["alpha"]["cached"]


def test_code_fingerprint_covers_library_data_and_script(exp_dir):
    e = load_experiments(exp_dir, ["alpha"])[0]
    fp = rp.code_fingerprint(e)
    assert re.fullmatch(r"[0-9a-f]{64}", fp) and rp.code_fingerprint(e) == fp
    assert rp.code_fingerprint(load_experiments(exp_dir, ["beta"])[0]) != fp  # another script
    assert str((exp_dir / "alpha.py").resolve()) in rp._experiment_sources(e)


def test_results_csv_is_the_same_on_every_run_and_timings_go_apart(exp_dir, tmp_path):
    out = tmp_path / "out"
    exps = load_experiments(exp_dir, ["alpha"])
    run_experiments(exps, out, mode=Mode(trials=2), progress=False, force=True)
    a = (out / "alpha" / "results.csv").read_bytes()
    second = run_experiments(exps, out, mode=Mode(trials=2), progress=False, force=True)
    assert (out / "alpha" / "results.csv").read_bytes() == a
    cols = pd.read_csv(out / "alpha" / "results.csv").columns
    assert not [c for c in cols if c.endswith("_s") or c == "seconds"]
    t = pd.read_csv(out / "alpha" / "timings.csv")
    assert t.condition.tolist() == [0, 1] and t.rows.tolist() == [2, 2]
    assert {"wall_time_s", "fit_s", "condition_s"} <= set(t.columns)
    frame = second["alpha"]["frame"]
    assert t.fit_s.tolist() == pytest.approx(frame.groupby("cond", sort=False).fit_s.sum().tolist())
    # a cache hit gives the in-memory table back, timing columns restored from timings.csv
    cached = run_experiments(exps, out, mode=Mode(trials=2), progress=False)["alpha"]
    assert cached["cached"] and list(cached["frame"].columns) == list(frame.columns)
    pd.testing.assert_frame_equal(cached["frame"].drop(columns=["wall_time_s", "fit_s"]),
                                  frame.drop(columns=["wall_time_s", "fit_s"]), check_dtype=False)


def test_out_that_is_a_file_is_refused_before_computing(tmp_path):
    calls = []

    def conditions(mode):
        calls.append(mode)
        return []

    exp = rp.Experiment("nothing", "nothing", conditions)
    f = tmp_path / "results"
    f.write_text("a file")
    with pytest.raises(NotADirectoryError, match=r"--out.*results'?: is a file; give a folder") as err:
        run_experiments([exp], f, progress=False)
    assert isinstance(err.value, ValueError) and str(f) in str(err.value)
    with pytest.raises(NotADirectoryError, match="is a file, not a folder"):
        run_experiments([exp], f / "sub", progress=False)
    assert calls == [] and f.read_text() == "a file"


def test_unwritable_out_is_refused_before_computing(tmp_path, monkeypatch):
    calls = []

    def conditions(mode):
        calls.append(mode)
        return []

    exp = rp.Experiment("nothing", "nothing", conditions)

    def denied(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(rp.tempfile, "mkstemp", denied)
    with pytest.raises(PermissionError, match=r"--out.*not writable \(Permission denied\)") as err:
        run_experiments([exp], tmp_path / "ro", progress=False)
    assert isinstance(err.value, ValueError) and str(tmp_path / "ro") in str(err.value)
    assert calls == []


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="needs POSIX permissions and a non-root user")
def test_read_only_folder_is_refused(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        with pytest.raises(rp.OutputNotWritableError, match="not writable"):
            run_experiments([], ro, progress=False)
    finally:
        ro.chmod(0o700)
