"""The reproduction runner: outputs, caching, parallel and Dask backends giving the same tables."""

import json
from pathlib import Path

import pandas as pd
import torch
import pytest

from torchcal.cli import main
from torchcal.reproduce import Experiment, Mode, increasing, load_experiments, run_experiments

EXP_DIR = Path(__file__).resolve().parents[1] / "experiments"


def test_every_paper_analysis_has_an_experiment():
    names = {e.name for e in load_experiments(EXP_DIR)}
    assert names == {"identifiability_table", "fig06_regions", "fig07_volumes", "fig08_points", "fig09_repeats",
                     "fig10_repeatability", "fig11_eval_volumes", "fig12_14_optimized", "robot_ur10_points", "nongeometric",
                     "real_ur10", "real_tiago", "design_puma", "design_ur10", "real_ur10_hybrid", "real_mukca",
                     "thermal_campaign"}
    with pytest.raises(ValueError, match="unknown experiment"):
        load_experiments(EXP_DIR, ["fig99"])


def test_outputs_cache_and_report(tmp_path, capsys):
    args = ["reproduce", "--only", "identifiability_table,fig11_eval_volumes", "--trials", "2", "--out", str(tmp_path),
            "--experiments", str(EXP_DIR)]
    assert main(args) == 0
    for name in ("identifiability_table", "fig11_eval_volumes"):
        d = tmp_path / name
        assert (d / "results.csv").is_file() and (d / "config.json").is_file()
        assert json.loads((d / "config.json").read_text())["mode"]["trials"] == 2
    assert (tmp_path / "fig11_eval_volumes" / "figure.png").stat().st_size > 10_000
    report = (tmp_path / "REPORT.md").read_text()
    assert "| claim | paper | torchcal | verdict | why |" in report and "p_z3" in report
    table = pd.read_csv(tmp_path / "fig11_eval_volumes" / "results.csv")
    assert {"trial", "model", "eval_region", "metric", "value", "cond_scaled", "status"} <= set(table.columns)
    assert set(table.eval_region) == {"EV1", "EV2", "EV3", "EV4"}
    capsys.readouterr()
    exps = load_experiments(EXP_DIR, ["fig11_eval_volumes"])
    again = run_experiments(exps, tmp_path, mode=Mode(trials=2), progress=False)
    assert again["fig11_eval_volumes"]["cached"]
    forced = run_experiments(exps, tmp_path, mode=Mode(trials=2), force=True, progress=False)
    assert not forced["fig11_eval_volumes"]["cached"]
    cached = again["fig11_eval_volumes"]["frame"].drop(columns="wall_time_s")
    pd.testing.assert_frame_equal(forced["fig11_eval_volumes"]["frame"].drop(columns="wall_time_s"), cached,
                                  check_dtype=False)


def _frame(res, name):
    return res[name]["frame"].drop(columns="wall_time_s").reset_index(drop=True)


def test_same_table_for_any_n_jobs_and_on_dask(tmp_path):
    exps = load_experiments(EXP_DIR, ["fig06_regions"])
    one = run_experiments(exps, tmp_path / "a", mode=Mode(trials=2), n_jobs=1, progress=False)
    two = run_experiments(exps, tmp_path / "b", mode=Mode(trials=2), n_jobs=2, progress=False)
    pd.testing.assert_frame_equal(_frame(one, "fig06_regions"), _frame(two, "fig06_regions"))
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster:
        dask = run_experiments(exps, tmp_path / "c", mode=Mode(trials=2), backend="dask", scheduler=cluster.scheduler_address,
                               progress=False)
    pd.testing.assert_frame_equal(_frame(one, "fig06_regions"), _frame(dask, "fig06_regions"))


def test_a_failing_experiment_leaves_no_complete_looking_result(tmp_path):
    def broken_figure(frame):
        raise RuntimeError("figure failed")

    good = load_experiments(EXP_DIR, ["identifiability_table"])[0]
    bad = Experiment("broken", "broken", good.conditions, figure=broken_figure)
    with pytest.raises(RuntimeError, match="figure failed"):
        run_experiments([bad], tmp_path, mode=Mode(trials=1), progress=False)
    assert not (tmp_path / "broken").exists()


def test_trend_check():
    assert increasing([1.0, 1.1, 1.05, 2.0, 3.0])
    assert not increasing([3.0, 2.0, 1.0])
    assert not increasing([1.0])


def test_notebook_is_stored_without_outputs():
    nb = json.loads((Path(__file__).resolve().parents[1] / "notebooks" / "quickstart.ipynb").read_text())
    assert all(not c.get("outputs") for c in nb["cells"] if c["cell_type"] == "code")


def test_results_csv_is_byte_identical_across_forced_runs(tmp_path):
    exps = load_experiments(EXP_DIR, ["fig11_eval_volumes"])
    run_experiments(exps, tmp_path, mode=Mode(trials=1), force=True, progress=False)
    first = (tmp_path / "fig11_eval_volumes" / "results.csv").read_bytes()
    res = run_experiments(exps, tmp_path, mode=Mode(trials=1), force=True, progress=False)
    assert (tmp_path / "fig11_eval_volumes" / "results.csv").read_bytes() == first
    assert "wall_time_s" in res["fig11_eval_volumes"]["frame"]  # still in the table returned
    timings = pd.read_csv(tmp_path / "fig11_eval_volumes" / "timings.csv")
    assert len(timings) == 1 and timings.wall_time_s[0] > 0


def test_real_data_files_are_read_once_per_file_version(tmp_path):
    """The conditions share one read of a data file; an edited file (size / mtime) is read again."""
    import os

    from torchcal.readers import read_measurements
    from torchcal.reproduce import _read_cached

    src = Path(__file__).resolve().parents[1] / "data/real/tiago_mocap/qualisys_2021-11-30_static_postures.csv"
    f = tmp_path / "postures.csv"
    f.write_bytes(src.read_bytes())
    spec = f"mocap:{f}"
    a = _read_cached(spec)
    assert _read_cached(spec) is a
    assert torch.equal(a.points, read_measurements(spec).points)
    lines = src.read_text().splitlines(keepends=True)
    f.write_text("".join(lines[:-1]))  # one sample fewer
    st = f.stat()
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    b = _read_cached(spec)
    assert b is not a and len(b) == len(a) - 1


def test_a_folder_stamp_changes_when_a_file_inside_is_edited(tmp_path):
    """The per-process caches key a mukca: unit folder by its files, not by the folder's own mtime."""
    import os

    from torchcal.reproduce import _file_stamp

    (tmp_path / "front").mkdir()
    f = tmp_path / "front" / "hole_1.csv"
    f.write_text("a\n")
    before = _file_stamp(f"mukca:{tmp_path}")
    os.utime(tmp_path, ns=(1, 1))
    f.write_text("ab\n")
    os.utime(tmp_path, ns=(1, 1))  # the folder's own stamp as it was
    assert _file_stamp(f"mukca:{tmp_path}") != before
    assert _file_stamp(f"mukca:{tmp_path / 'missing'}") == ()
