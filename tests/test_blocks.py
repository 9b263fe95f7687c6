"""A model as parameter blocks (torchcal.terms.ParameterBlock, torchcal.blocks): every parameter in exactly one
block, the blocks' nominal values against the DH table read as plain JSON, units, roles, and RESULT.json's block
names."""

from __future__ import annotations

import json
import math

import pandas as pd
import pytest
import torch

import torchcal as tc
from torchcal.blocks import ElementaryErrors, MarkerPoints
from torchcal.cli import main
from torchcal.measurement_setup import MeasurementSetup
from torchcal.model import CalibrationModel
from torchcal.nongeometric import GravityCompliance
from torchcal.terms import ParameterBlock
from torchcal.thermal import ThermalGrowth

DH_FILE = "data/real/ipa_ur10/ur10_cb3_dh.json"


@pytest.fixture(scope="module")
def ur10():
    return tc.load_robot(f"dh:{DH_FILE}", with_tool=False)


def _frame(x, y, z):
    T = torch.eye(4, dtype=torch.float64)
    T[:3, 3] = torch.tensor([x, y, z], dtype=torch.float64)
    return T


def _models(ur10):
    markers = torch.tensor([[0.0, 0.0, 0.1], [0.05, 0.0, 0.1], [0.0, 0.05, 0.1]], dtype=torch.float64)
    return {
        "point": CalibrationModel(ur10, MeasurementSetup("point", instrument=_frame(1, 2, 0.5),
                                                         tool=torch.tensor([[0.0, 0.0, 0.1]], dtype=torch.float64))),
        "pose": CalibrationModel(ur10, MeasurementSetup("pose", instrument=_frame(1, 2, 0.5),
                                                        tool=torch.eye(4, dtype=torch.float64))),
        "markers": CalibrationModel(ur10, MeasurementSetup("markers", instrument=_frame(1, 2, 0.5), tool=markers),
                                    (GravityCompliance(ur10), ThermalGrowth(ur10))),
    }


@pytest.mark.parametrize("kind", ["point", "pose", "markers"])
def test_every_parameter_lies_in_exactly_one_block_in_the_models_order(ur10, kind):
    m = _models(ur10)[kind]
    assert all(isinstance(b, ParameterBlock) for b in m.blocks)
    instrument = tuple(f"instrument.{a}" for a in ("x", "y", "z", "rx", "ry", "rz"))
    tool = {"point": ("tool.x", "tool.y", "tool.z"),
            "pose": tuple(f"tool.{a}" for a in ("x", "y", "z", "rx", "ry", "rz")),
            "markers": tuple(f"marker{k}.{a}" for k in (1, 2, 3) for a in "xyz")}[kind]
    # the DH file's errors (base frame, 4 per joint with Hayati's beta at the parallel joints 2 and 3), written out
    dh = ("base.x", "base.y", "base.z", "base.yaw", "base.pitch", "base.roll", "dtheta1", "dd1", "da1", "dalpha1",
          "dtheta2", "da2", "dalpha2", "dbeta2", "dtheta3", "da3", "dalpha3", "dbeta3") + tuple(
        f"d{p}{j}" for j in (4, 5, 6) for p in ("theta", "d", "a", "alpha"))
    terms = ()
    if kind == "markers":
        terms = GravityCompliance(ur10).names + ("thermal.alpha",)
    assert m.names == instrument + dh + tool + terms
    assert m.setup_names == instrument + tool
    assert all(m.block_of(n) is b for b in m.blocks for n in b.names)
    labels = [b.label for b in m.blocks]
    assert labels[:3] == ["instrument", "geometry", "tool"] if kind != "markers" else labels[:3] == [
        "instrument", "geometry", "markers"]
    # the instrument block is the instrument link's six errors, the geometry the chain's own names
    assert m.blocks[0].names == tuple(f"instrument.{a}" for a in ("x", "y", "z", "rx", "ry", "rz"))
    assert m.blocks[1].names == ur10.error_names


def test_the_blocks_nominal_values_are_the_dh_tables(ur10):
    """The geometric block's nominal value of each DH error is the table's entry (read here as JSON): d1 = 0.1273 m,
    a2 = -0.612 m, alpha1 = pi/2; the instrument block's translation nominal is the frame's."""
    rows = json.load(open(DH_FILE))["rows"]
    m = _models(ur10)["point"]
    geo = m.blocks[1]
    nominal = dict(zip(geo.names, geo.nominal().tolist()))
    assert nominal["dd1"] == rows[0][1] and nominal["da2"] == rows[1][2] and nominal["da3"] == rows[2][2]
    assert math.isclose(nominal["dalpha1"], rows[0][3]) and nominal["dd4"] == rows[3][1]
    inst = dict(zip(m.blocks[0].names, m.blocks[0].nominal().tolist()))
    assert (inst["instrument.x"], inst["instrument.y"], inst["instrument.z"]) == (1.0, 2.0, 0.5)
    units = dict(zip(geo.names, geo.units))
    assert units["dd1"] == "m" and units["dalpha1"] == "rad" and units["dtheta2"] == "rad"


def test_marker_and_term_blocks(ur10):
    m = _models(ur10)["markers"]
    mk = next(b for b in m.blocks if isinstance(b, MarkerPoints))
    assert mk.names == tuple(f"marker{k}.{a}" for k in (1, 2, 3) for a in "xyz")
    assert mk.nominal().tolist() == [0.0, 0.0, 0.1, 0.05, 0.0, 0.1, 0.0, 0.05, 0.1]
    th = m.block_of("thermal.alpha")
    assert isinstance(th, ThermalGrowth) and th.units == ("1/K",) and th.role == "term"
    assert th.context_keys == ("temperature",) and not th.exportable
    assert m.param_units[m.names.index("thermal.alpha")] == "1/K"
    geo = [b for b in m.blocks if isinstance(b, ElementaryErrors)]
    assert all(b.exportable for b in geo) and mk.exportable  # export_urdf writes the frames and marker links


def test_a_chain_with_its_own_tool_link_puts_it_in_the_tool_block():
    ur = tc.load_robot(f"dh:{DH_FILE}")  # with the DH file's tool link: tool.x .y .z
    m = CalibrationModel(ur, MeasurementSetup("point", instrument=_frame(0, 0, 0)))
    tool = m.block_of("tool.x")
    assert tool.label == "tool" and tool.names == ("tool.x", "tool.y", "tool.z") and tool.role == "setup"
    assert "tool.x" in m.setup_names and "tool.x" not in m.blocks[1].names


def test_result_json_names_each_parameters_block(tmp_path, ur10):
    """A noise-free point calibration through the command line: every parameter of RESULT.json names its block."""
    g = torch.Generator().manual_seed(3)
    q = tc.random_configurations(ur10, 40, g)
    truth = 3e-4 * torch.randn(ur10.n_params, generator=g, dtype=torch.float64)
    tool = torch.tensor([[0.06, 0.0, 0.05]], dtype=torch.float64)
    seen = CalibrationModel(ur10, MeasurementSetup("point", tool=tool))
    meas = seen.predict(q, seen.vector(dict(zip(ur10.error_names, truth.tolist()))))[:, 0]
    table = pd.DataFrame(torch.rad2deg(q).numpy(), columns=[f"q{j + 1}_deg" for j in range(6)])
    table[["x_mm", "y_mm", "z_mm"]] = (meas * 1e3).numpy()
    table.to_csv(tmp_path / "meas.csv", index=False)
    rc = main(["calibrate", "--robot", f"dh:{DH_FILE}", "--marker-mm", "60,0,50", "--data", str(tmp_path / "meas.csv"),
               "--out", str(tmp_path / "r.json")])
    assert rc == 0
    params = json.loads((tmp_path / "r.json").read_text())["params"]
    blocks = {p["name"]: p["block"] for p in params}
    assert set(blocks.values()) <= {"geometry", "tool", "instrument"}
    assert all(blocks[n] == "tool" for n in blocks if n.startswith("tool."))
    assert all(blocks[n] == "geometry" for n in blocks if n.startswith("d"))
