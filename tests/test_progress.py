"""Progress where a user waits (issue 23 item 5): ``reproduce`` off a terminal says which experiment runs
and how long each took; ``progress=False`` is silent."""

from pathlib import Path

from torchcal.reproduce import Mode, load_experiments, run_experiments

EXP_DIR = Path(__file__).resolve().parents[1] / "experiments"


def test_reproduce_prints_one_line_per_experiment_start_and_end_off_a_terminal(tmp_path, capsys):
    exps = load_experiments(EXP_DIR, ["identifiability_table"])
    run_experiments(exps, tmp_path, mode=Mode(trials=2))  # pytest's stderr is not a terminal
    err = capsys.readouterr().err
    assert "[1/1] identifiability_table: running" in err
    assert "[1/1] identifiability_table: " in err and " s so far)" in err
    run_experiments(exps, tmp_path, mode=Mode(trials=2))
    assert "[1/1] identifiability_table: cached in" in capsys.readouterr().err
    run_experiments(exps, tmp_path, mode=Mode(trials=2), progress=False, force=True)
    assert capsys.readouterr().err == ""
