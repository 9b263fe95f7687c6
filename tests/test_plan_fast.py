"""The batched pose policy gives the plan of a plain loop over seeds and redraw rounds."""

import math

import pytest
import torch

from torchcal.errors import UnreachableError
from torchcal import _kernels as kernels
from torchcal.plan import (_SEEDS_DEG, Box, _plan_puma, solve_pose_policy, box_surface_points, draw_wrist_angles,
                           plan_poses)
from torchcal.scenario import load_scenario


# ---- reference: the pose policy as a straightforward loop (seeds one by one, rounds one by one) ----
def _ref_ik(chain, targets, q, iters=30, tol=1e-12, damping=1e-9):
    q = q.clone()
    for _ in range(iters):
        Rs, ps, (_, p) = kernels.elementary_frames(chain, q, None)
        cols = []
        for j in range(3):
            k = next(i for i, e in enumerate(chain.elementaries) if e.joint == j)
            e = chain.elementaries[k]
            cols.append(torch.linalg.cross(Rs[k][:, :, e.axis] * e.direction, p - ps[k]))
        J = torch.stack(cols, -1)
        r = targets - p
        if float(r.norm(dim=-1).max()) < tol:
            break
        A = J.transpose(-1, -2) @ J + damping * torch.eye(3, dtype=q.dtype)
        dq = torch.linalg.solve(A, J.transpose(-1, -2) @ r[..., None])[..., 0]
        q[:, :3] = q[:, :3] + dq.clamp(-0.5, 0.5)
    return q, (targets - kernels.tcp(chain, q, None)).norm(dim=-1)


def _ref_valid(chain, q, pts):
    lim = chain.limits_tensor()
    q[:, :3] = torch.atan2(torch.sin(q[:, :3]), torch.cos(q[:, :3]))
    for j in (1, 2):
        for shift in (2 * math.pi, -2 * math.pi):
            moved = q[:, j] + shift
            outside = (q[:, j] < lim[j, 0]) | (q[:, j] > lim[j, 1])
            q[:, j] = torch.where(outside & (moved >= lim[j, 0]) & (moved <= lim[j, 1]), moved, q[:, j])
    _, ps, _ = kernels.elementary_frames(chain, q, None)
    ends, k = [], 0
    for link in chain.links:
        k += len(link.elementaries)
        ends.append(k)
    shoulder, elbow, wrist = ps[ends[1]], ps[ends[2]], ps[ends[4]]
    q1 = q[:, 0] + chain.elementaries[[e.joint for e in chain.elementaries].index(0)].nominal
    fwd = torch.stack([torch.cos(q1), torch.sin(q1), torch.zeros_like(q1)], -1)
    h = lambda v: (v * fwd).sum(-1)  # noqa: E731
    up = h(elbow - shoulder) * (wrist - shoulder)[:, 2] - (elbow - shoulder)[:, 2] * h(wrist - shoulder) < 0
    inside = ((q >= lim[:, 0]) & (q <= lim[:, 1])).all(-1)
    return up & (h(pts - shoulder) > 0) & inside


def _ref_solve(chain, pts, wrist):
    m = pts.shape[0]
    r_xy = pts[:, :2].norm(dim=-1).clamp_min(1e-9)
    q1 = torch.atan2(pts[:, 1], pts[:, 0]) - torch.acos((0.149 / r_xy).clamp(-1, 1))
    best = torch.full((m, 6), float("nan"), dtype=torch.float64)
    found = torch.zeros(m, dtype=torch.bool)
    which = torch.full((m,), -1, dtype=torch.long)
    for s, (q2, q3) in enumerate(_SEEDS_DEG):
        todo = (~found).nonzero()[:, 0]
        if len(todo) == 0:
            break
        arm = torch.deg2rad(torch.tensor([[q2, q3]], dtype=torch.float64)).expand(len(todo), 2)
        q0 = torch.cat([q1[todo, None], arm, wrist[todo]], -1)
        q, res = _ref_ik(chain, pts[todo], q0)
        ok = (res < 1e-9) & _ref_valid(chain, q, pts[todo])
        best[todo[ok]], found[todo[ok]], which[todo[ok]] = q[ok], True, s
    return best, found, which


def _ref_plan(chain, pts, seed, max_redraws=20):
    g = torch.Generator().manual_seed(seed)
    wrist = draw_wrist_angles(pts.shape[0], g)
    q, found, which = _ref_solve(chain, pts, wrist)
    redraw = torch.zeros(pts.shape[0], dtype=torch.long)
    for r in range(max_redraws):
        if bool(found.all()):
            break
        miss = (~found).nonzero()[:, 0]
        wrist[miss] = draw_wrist_angles(len(miss), g)
        q[miss], found[miss], which[miss] = _ref_solve(chain, pts[miss], wrist[miss])
        redraw[miss] = r + 1
    return q, found, which, redraw


@pytest.fixture(scope="module")
def scenario():
    return load_scenario()


@pytest.mark.parametrize("region", ["S1", "S2", "S3"])
@pytest.mark.parametrize("seed", [0, 1, 7])
def test_plan_equals_the_plain_loop(scenario, region, seed):
    chain = scenario.chain()
    box = scenario.measurement_box(region, "V1")
    pts = box_surface_points(box, 32, scenario.layers)
    q_ref, f_ref, w_ref, r_ref = _ref_plan(chain, pts, seed)
    q, found, which, redraw = _plan_puma(chain, pts, seed, 20)
    assert torch.equal(found, f_ref) and bool(found.all())
    assert torch.equal(which, w_ref), "accepted elbow-up seed differs"
    assert torch.equal(redraw, r_ref), "accepted wrist redraw differs"
    assert torch.equal(q[:, 3:], q_ref[:, 3:])  # the wrist angles: same draws from the same stream
    assert float((q - q_ref).abs().max()) <= 1e-12
    plan = plan_poses(chain, box, 32, seed=seed, layers=scenario.layers)
    assert torch.equal(plan.q, q) and torch.equal(plan.points, pts)


def test_plan_equals_the_plain_loop_on_a_larger_box(scenario):
    chain = scenario.chain()
    box = scenario.measurement_box("S2", "V3")
    pts = box_surface_points(box, 24, scenario.layers)
    q_ref, f_ref, w_ref, r_ref = _ref_plan(chain, pts, 5)
    q, found, which, redraw = _plan_puma(chain, pts, 5, 20)
    assert torch.equal(found, f_ref) and torch.equal(which, w_ref) and torch.equal(redraw, r_ref)
    assert float((q[found] - q_ref[found]).abs().max()) <= 1e-12


def test_solve_points_equals_the_seed_loop(scenario):
    chain = scenario.chain()
    pts = box_surface_points(scenario.measurement_box("S1", "V1"), 40, scenario.layers)
    wrist = draw_wrist_angles(40, torch.Generator().manual_seed(11))
    q_ref, f_ref, _ = _ref_solve(chain, pts, wrist)
    q, found = solve_pose_policy(chain, pts, wrist)
    assert torch.equal(found, f_ref) and not bool(found.all())  # some draws need a redraw
    assert float((q[found] - q_ref[found]).abs().max()) <= 1e-12
    assert bool(q[~found].isnan().all())


def test_plan_runs_on_one_thread_and_restores_the_thread_count(scenario, monkeypatch):
    import torchcal.plan as plan_module

    monkeypatch.setenv("TORCHCAL_CACHE", "off")  # plan for real: neither cache may serve it
    plan_module.clear_plan_cache()
    seen, solve = [], plan_module._run_policies

    def spy(*args, **kwargs):
        seen.append(torch.get_num_threads())
        if len(seen) > 1:
            raise RuntimeError("planning failed half-way")
        return solve(*args, **kwargs)

    monkeypatch.setattr(plan_module, "_run_policies", spy)
    n = torch.get_num_threads()
    torch.set_num_threads(3)  # more than one thread whatever the machine or OMP_NUM_THREADS: a real check
    try:
        plan_poses(scenario.chain(), scenario.measurement_box("S2", "V1"), 8)
        assert seen == [1] and torch.get_num_threads() == 3
        with pytest.raises(RuntimeError, match="half-way"):  # restored when planning fails, too
            plan_poses(scenario.chain(), scenario.measurement_box("S2", "V1"), 8, seed=1)
        assert seen == [1, 1] and torch.get_num_threads() == 3
    finally:
        torch.set_num_threads(n)


def test_unreachable_points_still_raise_naming_them(scenario):
    chain = scenario.chain()
    far = Box.from_mm([1500, 1700, -100, 100, 300, 500], "far")
    with pytest.raises(UnreachableError, match=r"32 of 32 points on box 'far'.*#0 \(1500.0, -100.0, 300.0\) mm"):
        plan_poses(chain, far, 32, max_redraws=3)
    # a box straddling the reach: only the far points are named, with the same redraw budget
    part = Box.from_mm([600, 1400, -100, 100, 300, 500], "part")
    pts = box_surface_points(part, 16)
    _, f_ref, _, _ = _ref_plan(chain, pts, 0, max_redraws=2)
    assert not bool(f_ref.all())
    bad = (~f_ref).nonzero()[:, 0].tolist()
    with pytest.raises(UnreachableError, match=rf"{len(bad)} of 16 points on box 'part'") as err:
        plan_poses(chain, part, 16, max_redraws=2)
    listed = [int(s.split(" ")[0]) for s in str(err.value).split("#")[1:]]
    assert listed == bad[:10]
