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


def test_plan_is_reproducible(scenario, monkeypatch):
    # computed twice from scratch (neither cache may serve the second: the in-process one cleared,
    # the disk one off), and against an independent expectation: the pose policy written as a plain
    # loop over seeds and redraw rounds (tests/test_plan_fast.py)
    from torchcal.plan import _plan_puma, clear_plan_cache

    from .test_plan_fast import _ref_plan

    monkeypatch.setenv("TORCHCAL_CACHE", "off")
    chain, box = scenario.chain(), scenario.measurement_box("S2", "V3")
    plans = []
    for _ in range(2):
        clear_plan_cache()
        plans.append(plan_poses(chain, box, 24, seed=5, layers=scenario.layers))
    a, b = plans
    assert torch.equal(a.q, b.q) and torch.equal(a.points, b.points)
    pts = box_surface_points(box, 24, scenario.layers)
    q_ref, found, which, redraw = _ref_plan(chain, pts, 5)
    assert torch.equal(a.points, pts) and bool(found.all())
    q, _, which_, redraw_ = _plan_puma(chain, pts, 5, 20)
    assert torch.equal(a.q, q) and torch.equal(which_, which) and torch.equal(redraw_, redraw)  # the same choices
    assert torch.equal(a.q[:, 3:], q_ref[:, 3:])  # the wrist angles: the same draws from the same stream
    # the arm angles, Newton-solved to a 1e-12 m residual by another loop: rad per m ~ 1, so 1e-12 rad
    assert float((a.q - q_ref).abs().max()) <= 1e-12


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


# ---- several plans in one batch, the per-process plan cache (issue 16) ------------------------
from torchcal.plan import (_batch_stop, _plan_puma, _seed_runs, _seed_runs_many, _pick, _validate,  # noqa: E402
                           clear_plan_cache, plan_many)


def _campaign_requests(scenario, m=32):
    """Boxes of the default campaign (measurement S2V1, evaluation E1..E3) with distinct seeds."""
    boxes = [scenario.measurement_box("S2", "V1")] + [scenario.evaluation_box(r) for r in ("E1", "E2", "E3")]
    return [(box, m, 11 + k) for k, box in enumerate(boxes)]


def test_plan_many_gives_each_plan_to_the_bit(scenario):
    chain = scenario.chain()
    reqs = _campaign_requests(scenario) + [(scenario.measurement_box("S1", "V1"), 13, 3)]  # 13: ragged batch rows
    clear_plan_cache()
    together = plan_many(chain, reqs, layers=scenario.layers)
    for (box, m, seed), plan in zip(reqs, together):
        q, found, _, _ = _plan_puma(chain, box_surface_points(box, m, scenario.layers), seed, 20)  # alone, uncached
        assert bool(found.all())
        assert torch.equal(plan.q, q), f"{box.name}: plan_many differs from the plan solved alone"
        assert plan.box == box and plan.seed == seed and plan.n == m


def test_seed_runs_of_several_requests_equal_each_alone(scenario):
    chain = scenario.chain()
    g = torch.Generator().manual_seed(4)
    reqs = [(box_surface_points(box, m, scenario.layers), draw_wrist_angles(m, g))
            for box, m, _ in _campaign_requests(scenario, 7)]
    for many, (pts, wrist) in zip(_seed_runs_many(chain, reqs), reqs):
        alone = _seed_runs(chain, pts, wrist)
        assert torch.equal(many.q_end, alone.q_end) and torch.equal(many.ok_end, alone.ok_end)
        steps = alone.qs.shape[0]  # the joint batch may run longer: the lone run's iterates are its prefix
        assert torch.equal(many.qs[:steps], alone.qs) and torch.equal(many.rn[:alone.rn.shape[0]], alone.rn)


def _pick_loop(chain, runs):
    """The seed loop of the pose policy, one validation per seed (the reference for the scheduled pick)."""
    S, m = runs.ok_end.shape
    best = torch.full((m, chain.n_joints), float("nan"), dtype=torch.float64)
    found = torch.zeros(m, dtype=torch.bool)
    which = torch.full((m,), -1, dtype=torch.long)
    for s in range(S):
        todo = (~found).nonzero()[:, 0]
        if len(todo) == 0:
            break
        t = _batch_stop(runs.rn[:, s, todo])
        q = runs.qs[t, s, todo].clone()
        ok = _validate(chain, q, runs.pts[todo])
        best[todo[ok]], found[todo[ok]], which[todo[ok]] = q[ok], True, s
    return best, found, which


@pytest.mark.parametrize("region, seed", [("S1", 0), ("S2", 5), ("S3", 9)])
def test_scheduled_pick_equals_the_seed_loop(scenario, region, seed):
    chain = scenario.chain()
    pts = box_surface_points(scenario.measurement_box(region, "V1"), 24, scenario.layers)
    runs = _seed_runs(chain, pts, draw_wrist_angles(24, torch.Generator().manual_seed(seed)))
    for got, want in zip(_pick(chain, runs), _pick_loop(chain, runs)):
        assert torch.equal(got.nan_to_num(7.0), want.nan_to_num(7.0))


def test_plans_are_cached_by_their_configuration_and_returned_as_copies(scenario, monkeypatch):
    monkeypatch.setenv("TORCHCAL_CACHE", "off")  # after clear_plan_cache a plan is planned again
    chain = scenario.chain()
    box = scenario.measurement_box("S2", "V1")
    clear_plan_cache()
    a = plan_poses(chain, box, 16, seed=2)
    a.q.add_(1.0)  # a caller modifying its plan must not change the next one
    b = plan_poses(chain, box, 16, seed=2)
    assert torch.equal(b.q + 1.0, a.q)
    clear_plan_cache()
    assert torch.equal(plan_poses(chain, box, 16, seed=2).q, b.q)
    assert not torch.equal(plan_poses(chain, box, 16, seed=3).q, b.q)  # another seed, another plan
    assert plan_poses(chain, box, 16, seed=2, layers=2).points.shape == (16, 3)
    assert not torch.equal(plan_poses(chain, box, 16, seed=2, layers=2).points, b.points)


def test_the_plan_cache_tells_chains_apart_by_value(scenario):
    chain = scenario.chain()
    box = scenario.measurement_box("S2", "V1")
    links = list(chain.links)
    e = links[-1].elementaries
    moved = tc.Chain(tuple(links[:-1]) + (tc.Link(links[-1].name, tuple(
        tc.Elementary(x.kind, x.nominal + (0.01 if x.joint is None and x.nominal != 0 else 0.0), x.joint, x.error,
                      x.direction) for x in e)),), joint_limits=chain.joint_limits, name=chain.name)
    clear_plan_cache()
    a = plan_poses(chain, box, 8, seed=1)
    b = plan_poses(moved, box, 8, seed=1)  # same name, other tool: planned anew, reaches the points
    assert not torch.equal(a.q, b.q)
    assert float((tc.tcp_position(moved, b.q) - b.points).norm(dim=-1).max()) < 1e-9


@pytest.fixture
def disk_planned(tmp_path, monkeypatch):
    """A disk cache in ``tmp_path``, an empty in-process cache, the PUMA and its S2V1 box."""
    import torchcal.plan as plan_module

    monkeypatch.setenv("TORCHCAL_CACHE", str(tmp_path))
    plan_module.clear_plan_cache()
    return plan_module, tc.puma560(), tc.load_scenario().measurement_box("S2", "V1")


def test_plans_are_read_back_from_the_disk_cache_by_a_later_process(disk_planned, tmp_path, monkeypatch):
    plan_module, chain, box = disk_planned
    first = tc.plan_poses(chain, box, 12, seed=3)
    assert len(list((tmp_path / "plans").glob("*.pt"))) == 1
    # a "later process": nothing in memory, and planning would fail -- the plan must come from disk
    plan_module.clear_plan_cache()

    def no_planning(*args, **kwargs):
        raise AssertionError("planned again instead of reading the disk cache")

    monkeypatch.setattr(plan_module, "_run_policies", no_planning)
    again = tc.plan_poses(chain, box, 12, seed=3)
    assert torch.equal(again.q, first.q) and torch.equal(again.points, first.points)
    # another configuration is not served from that entry
    plan_module.clear_plan_cache()
    with pytest.raises(AssertionError, match="planned again"):
        tc.plan_poses(chain, box, 12, seed=4)


def test_a_plan_on_disk_is_served_only_under_the_cpu_capability_that_computed_it(disk_planned, monkeypatch):
    # another capability (AVX2 / AVX512 / DEFAULT) rounds the same code differently: its plan is its own
    import torchcal.disk_cache as disk_cache

    plan_module, chain, box = disk_planned
    first = tc.plan_poses(chain, box, 12, seed=3)

    def no_planning(*args, **kwargs):
        raise AssertionError("planned again instead of reading the disk cache")

    monkeypatch.setattr(plan_module, "_run_policies", no_planning)
    plan_module.clear_plan_cache()
    assert torch.equal(tc.plan_poses(chain, box, 12, seed=3).q, first.q)  # the same capability: read back
    cpu = disk_cache.torch.backends.cpu
    for other in (lambda mp: mp.setattr(cpu, "get_cpu_capability", lambda: "ANOTHER"),
                  lambda mp: mp.setenv("ATEN_CPU_CAPABILITY", "another")):  # the capability asked for is part of it
        with monkeypatch.context() as mp:
            other(mp)
            plan_module.clear_plan_cache()
            with pytest.raises(AssertionError, match="planned again"):
                tc.plan_poses(chain, box, 12, seed=3)


def test_an_unreadable_disk_entry_is_recomputed_and_the_cache_can_be_switched_off(disk_planned, tmp_path,
                                                                                  monkeypatch):
    plan_module, chain, box = disk_planned
    first = tc.plan_poses(chain, box, 10, seed=5)
    (entry,) = (tmp_path / "plans").glob("*.pt")
    entry.write_bytes(b"not a tensor file")
    plan_module.clear_plan_cache()
    assert torch.equal(tc.plan_poses(chain, box, 10, seed=5).q, first.q)  # recomputed, the same plan
    monkeypatch.setenv("TORCHCAL_CACHE", "off")
    plan_module.clear_plan_cache()
    tc.plan_poses(chain, box, 10, seed=6)
    assert len(list((tmp_path / "plans").glob("*.pt"))) == 1  # nothing written with the cache off


def test_a_cache_that_cannot_be_written_loses_nothing(disk_planned, tmp_path, monkeypatch):
    # a full or read-only disk makes torch.save raise RuntimeError: the plan is still returned
    import torchcal.disk_cache as disk_cache

    plan_module, chain, box = disk_planned

    def full_disk(obj, f, *args, **kwargs):
        raise RuntimeError("unexpected pos 704 vs 598")

    monkeypatch.setattr(disk_cache.torch, "save", full_disk)
    plan = tc.plan_poses(chain, box, 8, seed=7)
    assert plan.q.shape == (8, 6)
    assert list((tmp_path / "plans").glob("*")) == []  # no entry, no temporary file left


def test_boxes_and_chains_built_with_lists_plan_and_cache(scenario):
    chain = scenario.chain()
    listed = tc.Chain(list(chain.links), [list(l) for l in chain.joint_limits], name=chain.name)
    box = scenario.measurement_box("S2", "V1")
    as_lists = Box(list(box.lo), list(box.hi), box.name)
    assert listed == chain and hash(listed) == hash(chain) and as_lists == box
    assert torch.equal(plan_poses(listed, as_lists, 8, seed=1).q, plan_poses(chain, box, 8, seed=1).q)
