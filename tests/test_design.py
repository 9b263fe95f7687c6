"""Optimal experiment design (torchcal.design): greedy D step against brute force, exchange monotone,
determinism, and the ``design`` command on the PUMA, a URDF robot and a real data file."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from torchcal.cli import main
from torchcal.design import criterion_values, draw_candidates, select_from_blocks, select_poses
from torchcal.plan import one_thread

UR10_DH = "data/real/ipa_ur10/ur10_cb3_dh.json"
SERIES_C = "data/real/ipa_ur10/Series_C/measurements_random_poses.csv"


@pytest.fixture(autouse=True)
def _one_thread():
    with one_thread():
        yield


@pytest.fixture(scope="module")
def root():
    from torchcal.reproduce import repository_root

    return repository_root()


def _blocks(N=40, r=3, P=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(N, r, P, generator=g, dtype=torch.float64)


def _ridge(Js):
    # the documented ridge: 1e-9 * trace(sum over all candidates of J^T J) / P
    return 1e-9 * float((Js ** 2).sum()) / Js.shape[-1]


def test_greedy_d_step_matches_brute_force():
    Js = _blocks()
    k = 8
    d = select_from_blocks(Js, k, criterion="d", exchange=False)
    J = Js.numpy()
    P = J.shape[-1]
    A = _ridge(Js) * np.eye(P)
    chosen = []
    for step in range(k):
        best, best_val = None, -np.inf
        for c in range(J.shape[0]):
            if c in chosen:
                continue
            sign, ld = np.linalg.slogdet(A + J[c].T @ J[c])
            assert sign > 0
            if ld > best_val + 1e-12:
                best, best_val = c, ld
        chosen.append(best)
        A = A + J[best].T @ J[best]
        assert d.indices[step] == best, f"step {step}: picked {d.indices[step]}, brute force {best}"
        if (step + 1) * 3 >= P:  # full rank: the ridge is negligible in the value
            assert d.greedy_history[step] == pytest.approx(np.linalg.slogdet(A - _ridge(Js) * np.eye(P))[1], abs=1e-6)


@pytest.mark.parametrize("criterion", ["d", "o1", "o4", "cond", "test"])
def test_exchange_never_lowers_the_criterion(criterion):
    Js = _blocks(N=60, r=3, P=8, seed=1)
    d = select_from_blocks(Js, 6, criterion=criterion, test_blocks=Js[:20])
    h = np.array(d.history)
    assert np.all(np.diff(h) > 0) or len(h) == 1
    assert d.value >= d.greedy_value
    assert d.history[0] == d.greedy_value
    assert len(set(d.indices)) == 6
    # the reported value is the criterion of the reported selection
    idx = list(d.indices)
    A = torch.einsum("nrp,nrq->pq", Js[idx], Js[idx]) + d.ridge * torch.eye(8, dtype=torch.float64)
    G = torch.einsum("nrp,nrq->pq", Js[:20], Js[:20]) / 20
    assert float(criterion_values(A, 6, criterion, G)) == pytest.approx(d.value, rel=1e-9)


def test_d_exchange_improves_over_greedy_on_a_case_where_greedy_is_suboptimal():
    Js = _blocks(N=200, r=3, P=12, seed=3)
    d = select_from_blocks(Js, 6, criterion="d")
    assert d.value >= d.greedy_value
    assert d.value > d.random_value + 2 * d.random_sd


def test_deterministic_and_chunk_independent():
    Js = _blocks(N=120, r=3, P=9, seed=2)
    for criterion in ("d", "o4", "test"):
        a = select_from_blocks(Js, 10, criterion=criterion, test_blocks=Js, seed=5)
        b = select_from_blocks(Js, 10, criterion=criterion, test_blocks=Js, seed=5)
        c = select_from_blocks(Js, 10, criterion=criterion, test_blocks=Js, seed=5, chunk=7)
        assert a.indices == b.indices == c.indices
        assert a.random_value == b.random_value
        assert a.value == pytest.approx(c.value, rel=1e-12)


def test_pose_and_marker_setups():
    from torchcal.measurement_setup import MeasurementSetup
    from torchcal.model import CalibrationModel
    from torchcal.robots import puma560

    chain = puma560(tool="flange")
    q = draw_candidates(chain, 100, seed=0)
    for setup in (MeasurementSetup("pose", torch.eye(4, dtype=torch.float64), torch.eye(4, dtype=torch.float64)),
                  MeasurementSetup("markers", None, torch.tensor([[0.05, 0, 0.1], [-0.05, 0.02, 0.1]],
                                                                  dtype=torch.float64))):
        from torchcal.identifiability import identifiable_parameters

        m = CalibrationModel(chain, setup)
        params = identifiable_parameters(m, n_poses=48).kept
        d = select_poses(m, q, 12, criterion="d", params=params)
        assert len(d.indices) == 12 and d.value >= d.random_value


def test_puma_30_of_1000_against_the_random_baseline():
    import time

    import torchcal as tc

    chain = tc.load_scenario().chain()
    q = draw_candidates(chain, 1000, seed=0)
    params = tc.puma560_params("position")
    t0 = time.perf_counter()
    d = select_poses(chain, q, 30, params=params, criterion="d")
    seconds = time.perf_counter() - t0
    assert d.value > d.random_value
    # not a speed test (benchmarks/bench_design.py measures that; ~2 s on 2 idle cores, 3-4 s on a
    # loaded one): a bound 30 times the target, which only a pathological slowdown (a per-candidate
    # loop, a recomputed factorisation per step) crosses, never a busy machine
    assert seconds < 60


def test_draw_candidates_in_box():
    import torchcal as tc
    from torchcal.kinematics import tcp_position

    sc = tc.load_scenario()
    chain = sc.chain()
    box = sc.measurement_box("S2")
    q = draw_candidates(chain, 40, seed=1, box=box, inside=True)
    p = tcp_position(chain, q)
    lo, hi = torch.tensor(box.lo), torch.tensor(box.hi)
    assert q.shape == (40, 6)
    assert bool(((p >= lo - 1e-6) & (p <= hi + 1e-6)).all())


# ---- command line --------------------------------------------------------------------------------
def test_cli_puma_drawn(tmp_path, capsys):
    out = tmp_path / "poses.csv"
    rc = main(["design", "--candidates", "200", "--select", "30", "--out", str(out), "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    assert res["k"] == 30 and len(res["rows"]) == 30 and res["value"] >= res["random_value"]
    import pandas as pd

    df = pd.read_csv(out)
    assert list(df.columns) == ["row"] + [f"q{j}_deg" for j in range(1, 7)]
    assert df.row.tolist() == res["rows"]


def test_cli_out_not_writable(tmp_path, capsys):
    rc = main(["design", "--candidates", "50", "--select", "5", "--out", str(tmp_path / "missing" / "p.csv")])
    assert rc == 2
    assert "--out" in capsys.readouterr().err


def test_cli_urdf_robot(tmp_path, capsys):
    import glob
    import sys
    from pathlib import Path

    urdfs = sorted(glob.glob(f"{sys.prefix}/**/ur10*.urdf", recursive=True))
    if urdfs:
        urdf, tip = urdfs[0], "tool0"
        if "tool0" not in Path(urdf).read_text():
            urdf = None
    else:
        urdf = None
    if urdf is None:
        import torchcal

        urdf, tip = str(Path(torchcal.__file__).parent / "data" / "puma560_paper.urdf"), "tool"
    out = tmp_path / "u.csv"
    rc = main(["design", "--robot", f"urdf:{urdf}", "--tip", tip, "--marker-mm", "0,0,100", "--candidates", "100",
               "--select", "15", "--criterion", "d", "--out", str(out), "--json"])
    assert rc == 0, capsys.readouterr().err
    res = json.loads(capsys.readouterr().out)
    assert len(res["rows"]) == 15 and out.is_file()


def test_cli_dh_robot_test_criterion(tmp_path, capsys, root):
    out = tmp_path / "d.csv"
    rc = main(["design", "--robot", f"dh:{root / UR10_DH}", "--marker-mm", "0,0,100", "--candidates", "150",
               "--select", "15", "--criterion", "test", "--out", str(out), "--json"])
    assert rc == 0, capsys.readouterr().err
    res = json.loads(capsys.readouterr().out)
    assert res["value"] >= res["random_value"]


def test_cli_real_file_feeds_calibrate(tmp_path, capsys, root):
    from torchcal.cli import main as cli_main
    from torchcal.readers import read_ipa, write_ipa

    data = read_ipa(root / SERIES_C)
    sub = data.subset(list(range(200)))
    sub = dataclasses.replace(sub, meta={**sub.meta, "goal": data.meta["goal"][:200]})
    cand = tmp_path / "cand" / "c200.csv"
    cand.parent.mkdir()
    write_ipa(sub, cand)
    sel_dir = tmp_path / "sel"
    sel_dir.mkdir()
    out = sel_dir / "poses.csv"
    rc = main(["design", "--robot", f"dh:{root / UR10_DH}", "--candidates", f"ipa:{cand}", "--select", "30",
               "--out", str(out), "--json"])
    assert rc == 0, capsys.readouterr().err
    res = json.loads(capsys.readouterr().out)
    assert (sel_dir / "Trafo_TM_F_init.txt").is_file()
    sel = read_ipa(out)
    assert len(sel) == 30
    # the selected rows, in order, are exactly those rows of the candidates' file
    rows = res["rows"]
    assert torch.allclose(sel.q, sub.q[[r - 1 for r in rows]], atol=1e-9)
    assert res["value"] >= res["random_value"]
    cal_out = tmp_path / "cal.json"
    rc = cli_main(["calibrate", "--robot", f"dh:{root / UR10_DH}", "--data", f"ipa:{out}", "--out", str(cal_out)])
    assert rc == 0, capsys.readouterr().err  # a converged calibration from the 30 designed poses
    # the geometric model leaves ~0.5 mm on Series C (0.37 mm on these 30 poses), the registration alone ~1 mm
    assert json.loads(cal_out.read_text())["rms_residual_mm"] < 1.0


def test_a_registered_criterion_selects_by_its_own_rule():
    """A new criterion is one function: A-optimality (-trace A^-1) registered by name selects, by the generic
    greedy + exchange, a design whose trace of the inverse beats the median random subset's by far."""
    from torchcal.design import CRITERION_FUNCTIONS, register_criterion

    register_criterion("a_test", lambda A, m, G: -torch.diagonal(torch.linalg.inv(A), dim1=-2, dim2=-1).sum(-1))
    try:
        g = torch.Generator().manual_seed(5)
        Js = torch.randn(60, 3, 4, generator=g, dtype=torch.float64)
        d = select_from_blocks(Js, 6, criterion="a_test", n_random=16)
        A = (Js[list(d.indices)].mT @ Js[list(d.indices)]).sum(0)
        ours = float(torch.linalg.inv(A).diagonal().sum())
        rand = [float(torch.linalg.inv((Js[i].mT @ Js[i]).sum(0)).diagonal().sum())
                for i in (torch.randperm(60, generator=g)[:6] for _ in range(16))]
        assert ours < 0.7 * sorted(rand)[8]
    finally:
        CRITERION_FUNCTIONS.pop("a_test")
