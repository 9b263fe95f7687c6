"""Measurement plans: box layout and IK against the scenario's stated rules."""

import math

import pytest
import torch

import torchcal as tc
from torchcal.errors import UnreachableError
from torchcal.plan import Box, box_surface_points, draw_wrist_angles, plan_poses
from torchcal.scenario import load_scenario


@pytest.fixture(scope="module")
def scenario():
    return load_scenario()


@pytest.mark.parametrize("m, counts", [(10, [3, 2, 3, 2]), (32, [8, 8, 8, 8]), (34, [9, 8, 9, 8]), (35, [9, 9, 9, 8])])
def test_points_lie_on_the_lateral_surface_in_equidistant_layers(m, counts):
    box = Box((0.0, 1.0, 2.0), (0.4, 1.2, 2.3), "b")
    p = box_surface_points(box, m)
    assert p.shape == (m, 3)
    on_x = torch.isclose(p[:, 0], torch.tensor(0.0, dtype=p.dtype)) | torch.isclose(p[:, 0], torch.tensor(0.4, dtype=p.dtype))
    on_y = torch.isclose(p[:, 1], torch.tensor(1.0, dtype=p.dtype)) | torch.isclose(p[:, 1], torch.tensor(1.2, dtype=p.dtype))
    assert bool((on_x | on_y).all())
    assert bool(((p[:, 0] >= -1e-15) & (p[:, 0] <= 0.4 + 1e-15) & (p[:, 1] >= 1 - 1e-15) & (p[:, 1] <= 1.2 + 1e-15)).all())
    layers = torch.tensor([2.0, 2.1, 2.2, 2.3], dtype=p.dtype)
    idx = (p[:, 2:3] - layers).abs().argmin(-1)
    assert torch.allclose(p[:, 2], layers[idx], atol=1e-12)
    assert [int((idx == k).sum()) for k in range(4)] == counts


def test_first_point_and_spacing_follow_the_layout():
    box = Box((0.0, 0.0, 0.0), (0.3, 0.1, 0.3))
    p = box_surface_points(box, 8, layers=2)  # 4 a layer, perimeter 0.8, spacing 0.2
    expect0 = [(0.0, 0.0), (0.2, 0.0), (0.3, 0.1), (0.1, 0.1)]  # counter-clockwise from (xmin, ymin)
    expect1 = [(0.1, 0.0), (0.3, 0.0), (0.2, 0.1), (0.0, 0.1)]  # shifted by half a spacing
    torch.testing.assert_close(p[:4, :2], torch.tensor(expect0, dtype=p.dtype))
    torch.testing.assert_close(p[4:, :2], torch.tensor(expect1, dtype=p.dtype))


def test_wrist_draw_follows_the_pose_policy():
    w = torch.rad2deg(draw_wrist_angles(20000, torch.Generator().manual_seed(0)))
    assert float(w[:, 0].min()) >= -90 and float(w[:, 0].max()) <= 90
    assert float(w[:, 1].abs().min()) >= 20 and float(w[:, 1].abs().max()) <= 90
    assert abs(float((w[:, 1] > 0).double().mean()) - 0.5) < 0.02  # 4 sigma of a fair sign
    assert float(w[:, 2].min()) >= -180 and float(w[:, 2].max()) <= 180


@pytest.mark.parametrize("region", ["S1", "S2", "S3", "E1", "E2", "E3"])
def test_every_ik_solution_reaches_its_point_inside_the_limits(scenario, region):
    chain = scenario.chain()
    box = scenario.measurement_box(region) if region.startswith("S") else scenario.evaluation_box(region)
    plan = plan_poses(chain, box, 32, seed=3)
    assert float((tc.tcp_position(chain, plan.q) - plan.points).norm(dim=-1).max()) < 1e-9
    lim = chain.limits_tensor()
    assert bool(((plan.q >= lim[:, 0]) & (plan.q <= lim[:, 1])).all())
    assert plan.q.shape == (32, 6)


def test_plan_is_reproducible(scenario):
    chain = scenario.chain()
    a = plan_poses(chain, scenario.measurement_box("S2", "V3"), 24, seed=5)
    b = plan_poses(chain, scenario.measurement_box("S2", "V3"), 24, seed=5)
    assert torch.equal(a.q, b.q)


def test_unreachable_points_are_named(scenario):
    far = Box.from_mm([1500, 1700, -100, 100, 300, 500], "far")
    with pytest.raises(UnreachableError, match=r"32 of 32 points on box 'far'.*#0 \(1500.0, -100.0, 300.0\) mm"):
        plan_poses(scenario.chain(), far, 32, max_redraws=1)


def test_bad_boxes():
    with pytest.raises(ValueError, match="xmin must be < xmax"):
        Box.from_mm([200, -200, 0, 100, 0, 100], "S9")
    with pytest.raises(ValueError, match="needs"):
        Box.from_mm([0, 1, 2], "short")
    with pytest.raises(ValueError, match="factor must be > 0"):
        Box((0, 0, 0), (1, 1, 1)).scaled(0.0)


def test_plan_poses_works_for_a_seven_joint_chain():
    # issue 11, bug 6: tc.plan_poses looked generic but raised IndexError on a 7-joint chain
    import math

    from torchcal.builders import dh_chain

    d = math.radians
    panda_like = dh_chain([(0, 0.333, 0, d(-90)), (0, 0, 0, d(90)), (0, 0.316, 0.0825, d(90)), (0, 0, -0.0825, d(-90)),
                           (0, 0.384, 0, d(90)), (0, 0, 0.088, d(90)), (0, 0.107, 0, 0)], tool=(0.05, 0, 0.1),
                          name="seven")
    box = tc.Box.from_mm([300, 500, -150, 150, 300, 600], "front")
    plan = tc.plan_poses(panda_like, box, 12, seed=3)
    assert plan.q.shape == (12, 7)
    assert float((tc.tcp_position(panda_like, plan.q) - plan.points).norm(dim=-1).max()) < 1e-9
