"""The robot zoo (issue 20, items 1 and 2): public serial robots calibrated against an independent truth.

Every case of :data:`tests.zoo_support.CASES` (UR3 / UR5 / UR10, Panda, xArm7, Baxter, Kinova Jaco 2,
Unitree Z1, TALOS arm, TIAGo, PR2, SO-101 of example-robot-data, and two DH tables) is simulated with
perturbed joint origins, joint zero offsets, an unknown marker error and instrument noise; the truth
is a float64 forward kinematics of the perturbed URDF written by the test (no torchcal inside),
checked against pytorch-kinematics. Each case is calibrated through the API and the CLI and must

* reach the complete model's identifiable count (``4 R + 2 P + 3`` for a marker point), rank = size;
* come within 1.3x of the noise floor on 200 held-out poses (the floor: the same procedure with
  the true URDF as the nominal model, on the same noisy points);
* give the same predictions through the CLI (``--predict-out``) as through the API;
* write a calibrated URDF (``export_urdf`` / ``--urdf-out``) whose read-back by another forward
  kinematics equals the calibrated model's prediction.

``pytest -m slow tests/test_zoo.py`` runs the long variants (256 poses and the CLI for every robot,
marker bodies). ``python -m tests.zoo_support --cli`` prints the table.
"""

from __future__ import annotations

import pytest
import torch

from torchcal.calibrate import register
from torchcal.identifiability import identifiable_parameters
from torchcal.measurement_setup import MeasurementSetup
from torchcal.model import CalibrationModel

from . import zoo_support as zoo
from .zoo_support import MM, TARGET

# Known misses of the 1.3x target, each a strict xfail (it fails loudly once it passes).
KNOWN_MISSES = {
}
# Fixed (the on-axis marker): wrist_3_joint.ry and .q have Jacobian columns of norm 9e-12 (a lever of 6e-13 m
# from the URDF's rounded rpy -1.57079632679); the reduction took them for unit columns and dropped tool.x.
# identifiable_parameters now treats a column below rtol x the largest as zero (and rtol is 1e-4, which also
# fixes the SO-101, whose rounded angles left dependent columns 1e-6..3e-5 apart).

# pytorch-kinematics 0.10 stores every parsed origin in float32 (to(dtype=float64) converts the rounded
# numbers): on the nominal URDFs of the zoo it agrees with the float64 FK to 1.6e-7 m in position and
# 4.3e-7 in the rotation matrix (Kinova, SO-101: many angles of pi), 2e-8..7e-8 m on the others
PK_POSITION_TOL = 5e-7   # m
PK_ROTATION_TOL = 1e-6
# the calibrated URDF read by pytorch-kinematics: float32 origins 2-3 m out (the instrument frame)
# and along the chain give 2e-4..6e-4 mm
PK_ROUND_TRIP_TOL_MM = 2e-3
ROUND_TRIP_TOL_MM = 1e-6  # the plain float64 FK


@pytest.fixture(autouse=True)
def _one_thread():
    from torchcal.plan import one_thread

    with one_thread():
        yield


def _skip_without_erd(case):
    if not case.is_dh and zoo.erd_robots() is None:
        pytest.skip("example-robot-data is not installed (pip install example-robot-data)")


def _cases(cases, known=KNOWN_MISSES):
    return [pytest.param(c, id=c.name, marks=[pytest.mark.xfail(strict=True, reason=known[c.name])]
                         if c.name in known else []) for c in cases]


URDF_CASES = [c for c in zoo.CASES if not c.is_dh]


@pytest.fixture(scope="module")
def zoo_runs(tmp_path_factory):
    """One run per case (API, export, CLI), shared by the tests of that case."""
    cache = {}

    def get(case):
        if case.name not in cache:
            _skip_without_erd(case)
            cache[case.name] = zoo.run_case(case, tmp_path_factory.mktemp(case.name), cli=case.cli)
            print("\n" + zoo.format_row(cache[case.name][0]))
        return cache[case.name]

    return get


# ----------------------------------------------------------------------------------------------
# the independent truth
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("case", _cases(URDF_CASES, {}))
def test_plain_fk_agrees_with_pytorch_kinematics(case):
    _skip_without_erd(case)
    pytest.importorskip("pytorch_kinematics")
    sim = zoo.simulate(case)
    for text, fk in ((sim.text, sim.nominal_fk), (sim.true_text, sim.truth)):
        pk_chain = zoo.pk_serial(text, case.tip, fk.root_link)
        assert pk_chain.get_joint_parameter_names() == fk.movable
        q = sim.q_held_true[:100]
        T, Tpk = fk.T(q), pk_chain.forward_kinematics(q).get_matrix()
        assert float((T[:, :3, 3] - Tpk[:, :3, 3]).abs().max()) < PK_POSITION_TOL
        assert float((T[:, :3, :3] - Tpk[:, :3, :3]).abs().max()) < PK_ROTATION_TOL
    # the truth is not the nominal robot: its origins moved by ~0.5 mm / 0.05 deg
    d = (sim.truth.T(sim.q_held_true)[:, :3, 3] - sim.nominal_fk.T(sim.q_held_true)[:, :3, 3]).norm(dim=-1)
    assert 0.2 * MM < float(d.mean()) < 10 * MM


@pytest.mark.parametrize("case", _cases([c for c in zoo.CASES if c.is_dh], {}))
def test_plain_dh_matches_the_table(case):
    # the DH truth's own FK against torchcal's reading of the same table (nominal): a check of the
    # test's DH code; the truth then adds a rigid error after every link
    from torchcal.builders import dh_chain
    from torchcal.kinematics import forward_kinematics

    sim = zoo.simulate(case)
    cfg = sim.dh_cfg
    ch = dh_chain(cfg["rows"], joint_types=cfg.get("joint_types"), tool=None, limits=cfg.get("limits"))
    q = sim.q_held_true[:50]
    assert float((forward_kinematics(ch, q) - sim.nominal_fk.T(q)).abs().max()) < 1e-12
    floor = zoo.dh_floor_chain(sim)
    assert float((forward_kinematics(floor, q) - sim.truth.T(q)).abs().max()) < 1e-12


# ----------------------------------------------------------------------------------------------
# the zoo: accuracy against the floor, CLI = API, the calibrated URDF
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("case", _cases(zoo.CASES))
def test_zoo_reaches_the_noise_floor(case, zoo_runs):
    row, det = zoo_runs(case)
    sim, cal = det["sim"], det["cal"]
    assert cal.success, row.status
    assert row.kept == row.rank == zoo.expected_parameters(sim), row.kept_names
    assert row.before_mean > 20 * row.floor_mean  # the perturbation is far above the noise
    # the floor is a floor: the true model's fit equals the linearised minimum-norm fit over all its
    # parameters (no reduction, no solver) to 10 % (measured 0.95-1.01)
    assert abs(row.floor_mean / row.floor_lin_mean - 1) < 0.1, zoo.format_row(row)
    assert row.after_mean <= TARGET * row.floor_mean, zoo.format_row(row)


@pytest.mark.parametrize("case", _cases(zoo.CASES, {}))
def test_zoo_cli_equals_api(case, zoo_runs):
    if not case.cli:
        pytest.skip("the CLI of this robot runs in the slow variant")
    row, det = zoo_runs(case)
    c, cal = det["cli"], det["cal"]
    assert c["rc"] == 0, c["stderr"]
    res = c["result"]
    assert res["n_params"] == len(cal.params) and [p["name"] for p in res["params"]] == list(cal.params)
    # --predict-out: x_mm,y_mm,z_mm in the instrument frame, the API's prediction
    assert row.predict_out <= 1e-6, row.predict_out
    assert abs(row.cli_after_mean - row.after_mean) <= 1e-6


@pytest.mark.parametrize("case", _cases(zoo.CASES, {}))
def test_zoo_calibrated_urdf_round_trip(case, zoo_runs):
    row, det = zoo_runs(case)
    sim, cal = det["sim"], det["cal"]
    assert "export_error" not in det, det.get("export_error")
    text, info = det["export"]
    assert not info.get("legacy"), "export_urdf must return the calibrated URDF object (issue 20 contract)"
    assert info["not_exported"] == []
    if not case.is_dh:  # a DH table's URDF is a robot of its own (base -> joints -> flange)
        assert info["base_link"] == sim.nominal_fk.root_link
    assert len(info["tool_links"]) == 1 and info["instrument_link"] is not None
    # the instrument link is a fixed child of the root link
    fk_inst = zoo.PlainFK(text, info["instrument_link"], info["base_link"])
    assert fk_inst.movable == [] and len(fk_inst.joints) == 1
    # inv(FK(instrument_link)) FK(tool_link)[:3, 3] is the calibrated model's prediction
    assert row.urdf_plain <= ROUND_TRIP_TOL_MM, row.urdf_plain
    assert row.urdf_pk <= PK_ROUND_TRIP_TOL_MM, row.urdf_pk
    # the exported URDF is the nominal one with its origins corrected: the same chain, joint names, limits
    fk_tool = zoo.PlainFK(text, info["tool_links"][0], info["base_link"])
    assert fk_tool.movable == sim.joint_names
    assert torch.equal(fk_tool.limits, sim.nominal_fk.limits)
    if not case.cli:
        return
    c = det["cli"]
    res_urdf = c["result"]["urdf"]
    assert set(res_urdf) >= {"path", "tool_links", "instrument_link", "base_link", "not_exported"}
    assert res_urdf["tool_links"] == info["tool_links"] and res_urdf["instrument_link"] == info["instrument_link"]
    assert res_urdf["base_link"] == info["base_link"] and res_urdf["not_exported"] == []
    assert row.cli_urdf <= ROUND_TRIP_TOL_MM, row.cli_urdf


# ----------------------------------------------------------------------------------------------
# issue 20 item 1: the identifiable set is chosen on the model with the tool point the user gave
# ----------------------------------------------------------------------------------------------
def _given_tool_checks(case, tmp_path, marker_mm, true_offsets_mm, noise_seeds=(None, 7, 8)):
    """Calibrate ``case`` with the given marker on several draws -- the true marker ``given + offset``
    and another noise draw each, so registration's tool estimate moves by millimetres -- the kept set
    must be the one computed on the model with the given tool point, the same for every draw, and each
    draw within 1.3x of its floor."""
    _skip_without_erd(case)
    given = torch.tensor(marker_mm, dtype=torch.float64)[None] * MM
    kept, rows, estimates = set(), [], []
    for k, (off, seed) in enumerate(zip(true_offsets_mm, noise_seeds)):
        true = given + torch.tensor(off, dtype=torch.float64) * MM
        row, det = zoo.run_case(case, tmp_path / f"draw{k}", cli=False, marker_mm=marker_mm, marker_true=true,
                                noise_seed=seed)
        cal = det["cal"]
        # the model is built on the given point; registration's estimate only starts its errors
        assert torch.equal(cal.model.setup.tool, given), (cal.model.setup.tool, given)
        setup = MeasurementSetup("point", cal.model.setup.instrument, given)
        ref = identifiable_parameters(CalibrationModel(det["chain"], setup))
        assert tuple(cal.params) == ref.kept
        kept.add(tuple(cal.params))
        rows.append(row)
        estimates.append(register(det["chain"], det["sim"].train, tool0=given).tool[0])
        assert row.after_mean <= TARGET * row.floor_mean, zoo.format_row(row)
    assert len(kept) == 1  # deterministic: neither the noise nor the true tool chooses the parameters
    # the draws did move registration's estimate (the start of the tool errors) by more than 0.5 mm
    assert float(torch.stack(estimates).std(0).norm()) > 0.5 * MM or len(estimates) < 2
    print("\n" + "\n".join(zoo.format_row(r) for r in rows))
    return rows


NEAR_AXIS_OFFSETS_MM = ((0.5, 0.3, 0.2), (-0.8, 0.4, -0.3), (0.1, -0.9, 0.5))


@pytest.mark.parametrize("marker_mm", [pytest.param((0.6, 0.0, 120.0), id="0.6mm_off_axis"),
                                       pytest.param((0.0, 0.0, 120.0), id="on_axis")])
def test_tool_point_close_to_the_last_axis(tmp_path, marker_mm):
    # the UR5's tool0 z axis is its last joint's axis: the marker the user gives lies 0.6 mm from it
    # (or on it), the true marker up to 1 mm away -- registration's estimate is then 0.1-1.5 mm from
    # the axis, and a reduction on it would keep or drop the wrist's tilts by chance
    _given_tool_checks(zoo.CASE_BY_NAME["ur5_near_axis"], tmp_path, marker_mm, NEAR_AXIS_OFFSETS_MM)


def test_registration_tool_estimate_differs_from_the_given_one(tmp_path):
    # the user's marker is 4-6 mm off (a mis-measured tool); registration finds about the true one
    case = zoo.CASE_BY_NAME["panda"]
    rows = _given_tool_checks(case, tmp_path, case.marker_mm, ((3.0, -2.0, 4.0), (-4.0, 1.0, 3.0), (2.0, 5.0, -2.0)))
    assert all(r.before_mean > 20 * r.floor_mean for r in rows)


# ----------------------------------------------------------------------------------------------
# long variants
# ----------------------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("case", _cases(zoo.CASES))
def test_zoo_256_poses_through_the_cli(case, tmp_path):
    _skip_without_erd(case)
    row, det = zoo.run_case(case, tmp_path, cli=True, n_train=256)
    print("\n" + zoo.format_row(row))
    assert det["cli"]["rc"] == 0, det["cli"]["stderr"]
    assert row.predict_out <= 1e-6
    if not case.is_dh:
        assert row.cli_urdf <= ROUND_TRIP_TOL_MM
    assert row.kept == row.rank == zoo.expected_parameters(det["sim"])
    assert row.after_mean <= TARGET * row.floor_mean, zoo.format_row(row)


BODY_MM = ((0.0, 0.0, 0.0), (60.0, 0.0, 0.0), (0.0, 50.0, 20.0))  # added to the case's marker point


@pytest.mark.slow
@pytest.mark.parametrize("case", _cases(zoo.CASES))
def test_zoo_marker_body(case, tmp_path):
    # three markers of one rigid body (a motion-capture target): 4 R + 2 P + 9 parameters
    _skip_without_erd(case)
    body = (torch.tensor(case.marker_mm, dtype=torch.float64) + torch.tensor(BODY_MM, dtype=torch.float64)).tolist()
    row, det = zoo.run_case(case, tmp_path, cli=False, marker_mm=body)
    print("\n" + zoo.format_row(row))
    assert row.kept == row.rank == zoo.expected_parameters(det["sim"])
    if not case.is_dh:
        text, info = det["export"]
        assert len(info["tool_links"]) == 3
        assert row.urdf_plain <= ROUND_TRIP_TOL_MM
    assert row.after_mean <= TARGET * row.floor_mean, zoo.format_row(row)
