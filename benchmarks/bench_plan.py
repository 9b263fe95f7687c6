"""Measurement planning: the batched pose policy of ``torchcal.plan`` against the original loop.

The original implementation (kept below as ``_old_*``, verbatim apart from bookkeeping of the
accepted seed and redraw) solves the PUMA's position IK one elbow-up seed at a time (a Python
loop over the seven seeds, each a 30-step batched Newton solve on the points still missing) and
one wrist-redraw round at a time. ``torchcal.plan.plan_poses`` solves all seeds of all points
in one Newton batch, and solves the redraw rounds ahead speculatively in one more batch; the
wrist draws come from the same generator in the same order. This script times both in one
process (interleaved, medians), checks that they give the same plan (same accepted seed and
redraw round per point, q to 1e-12 rad), and times ``plan_poses_generic`` on a UR10 DH chain
against the original Newton loop. The new code runs its tiny batched ops on one intra-op thread
(``torchcal.plan.one_thread``); the column "original 1 thread" runs the old loop the same way,
so it isolates the gain of the batching from that of avoiding thread stalls on a busy machine.

A campaign needs several plans (the measurement box and every evaluation box):
``torchcal.plan.plan_many`` runs their pose-policy rounds in lockstep, one Newton batch per round
for all of them; the second table times the default campaign's four plans that way against one
``plan_poses`` call each and the original loop, checks the plans are the same to the bit, and
times a repeated request (the per-process plan cache). Every torchcal timing clears that cache
first, so it measures planning.

Run: python benchmarks/bench_plan.py [--m 32] [--repeats 7]
"""

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine, table  # noqa: E402

import torchcal as tc  # noqa: E402
from torchcal.builders import dh_chain  # noqa: E402
from torchcal import _kernels as kernels  # noqa: E402
from torchcal.campaign import campaign_plans  # noqa: E402
from torchcal.plan import (_SEEDS_DEG, Box, _plan_puma, box_surface_points, clear_plan_cache,  # noqa: E402
                           draw_wrist_angles, one_thread, plan_many, plan_poses, plan_poses_generic)
from torchcal.scenario import CampaignConfig  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


# ---- the original algorithm (torchcal.plan before the batching) ------------------------------
def _old_joint_jacobian(chain, q, joints):
    Rs, ps, (_, p) = kernels.elementary_frames(chain, q, None)
    cols = []
    for j in joints:
        k = next(i for i, e in enumerate(chain.elementaries) if e.joint == j)
        e = chain.elementaries[k]
        axis = Rs[k][..., :, e.axis] * e.direction
        cols.append(torch.linalg.cross(axis, p - ps[k]) if e.is_rotation else axis)
    return p, torch.stack(cols, -1)


def _old_solve_position_ik(chain, targets, q_init, joints=(0, 1, 2), *, iters=50, tol=1e-12, damping=1e-9):
    q = q_init.clone()
    js = list(joints)
    for _ in range(iters):
        p, J = _old_joint_jacobian(chain, q, js)
        r = targets - p
        if float(r.norm(dim=-1).max()) < tol:
            break
        A = J.transpose(-1, -2) @ J + damping * torch.eye(len(js), dtype=q.dtype)
        dq = torch.linalg.solve(A, (J.transpose(-1, -2) @ r[..., None]))[..., 0]
        q[:, js] = q[:, js] + dq.clamp(-0.5, 0.5)
    p = kernels.tcp(chain, q, None)
    return q, (targets - p).norm(dim=-1)


def _old_arm_checks(chain, q, targets):
    Rs, ps, _ = kernels.elementary_frames(chain, q, None)
    ends = []
    k = 0
    for link in chain.links:
        k += len(link.elementaries)
        ends.append(ps[k] if k < len(ps) else None)
    shoulder, elbow, wrist = ends[1], ends[2], ends[4]
    q1 = q[:, 0] + chain.elementaries[[e.joint for e in chain.elementaries].index(0)].nominal
    fwd = torch.stack([torch.cos(q1), torch.sin(q1), torch.zeros_like(q1)], -1)
    h = lambda v: (v * fwd).sum(-1)  # noqa: E731
    se = (h(elbow - shoulder), (elbow - shoulder)[:, 2])
    sw = (h(wrist - shoulder), (wrist - shoulder)[:, 2])
    return se[0] * sw[1] - se[1] * sw[0] < 0, h(targets - shoulder) > 0


def _old_solve_points(chain, pts, wrist):
    m = pts.shape[0]
    lim = chain.limits_tensor()
    d = 0.149
    r_xy = pts[:, :2].norm(dim=-1).clamp_min(1e-9)
    q1 = torch.atan2(pts[:, 1], pts[:, 0]) - torch.acos((d / r_xy).clamp(-1, 1))
    best = torch.full((m, chain.n_joints), float("nan"), dtype=torch.float64)
    found = torch.zeros(m, dtype=torch.bool)
    which = torch.full((m,), -1, dtype=torch.long)
    for s, (q2, q3) in enumerate(_SEEDS_DEG):
        todo = (~found).nonzero()[:, 0]
        if len(todo) == 0:
            break
        n = len(todo)
        q0 = torch.cat([q1[todo, None], torch.deg2rad(torch.tensor([[q2, q3]], dtype=torch.float64)).expand(n, 2),
                        wrist[todo]], -1)
        q, res = _old_solve_position_ik(chain, pts[todo], q0, iters=30)
        q[:, :3] = torch.atan2(torch.sin(q[:, :3]), torch.cos(q[:, :3]))
        for j in (1, 2):
            for shift in (2 * math.pi, -2 * math.pi):
                moved = q[:, j] + shift
                outside = (q[:, j] < lim[j, 0]) | (q[:, j] > lim[j, 1])
                q[:, j] = torch.where(outside & (moved >= lim[j, 0]) & (moved <= lim[j, 1]), moved, q[:, j])
        up, facing = _old_arm_checks(chain, q, pts[todo])
        inside = ((q >= lim[:, 0]) & (q <= lim[:, 1])).all(-1)
        ok = (res < 1e-9) & up & facing & inside
        best[todo[ok]] = q[ok]
        found[todo[ok]] = True
        which[todo[ok]] = s
    return best, found, which


def old_plan(chain, pts, seed=0, max_redraws=20):
    """The original ``plan_poses`` loop on the PUMA: (q, found, seed index, redraw round)."""
    m = pts.shape[0]
    g = torch.Generator().manual_seed(seed)
    wrist = draw_wrist_angles(m, g)
    q, found, which = _old_solve_points(chain, pts, wrist)
    redraw = torch.zeros(m, dtype=torch.long)
    for r in range(max_redraws):
        if bool(found.all()):
            break
        miss = (~found).nonzero()[:, 0]
        wrist[miss] = draw_wrist_angles(len(miss), g)
        q_new, f_new, w_new = _old_solve_points(chain, pts[miss], wrist[miss])
        q[miss], found[miss], which[miss] = q_new, f_new, w_new
        redraw[miss] = r + 1
    return q, found, which, redraw


def old_generic(chain, targets, seed=0, restarts=16, iters=60):
    """The original ``plan_poses_generic`` (same algorithm, the original Newton loop)."""
    m = targets.shape[0]
    lim = chain.limits_tensor()
    g = torch.Generator().manual_seed(seed)
    q0 = lim[:, 0] + (lim[:, 1] - lim[:, 0]) * torch.rand(restarts, m, chain.n_joints, generator=g, dtype=torch.float64)
    q0 = 0.5 * (lim[:, 0] + lim[:, 1]) + 0.8 * (q0 - 0.5 * (lim[:, 0] + lim[:, 1]))
    flat = q0.reshape(-1, chain.n_joints)
    tgt = targets.expand(restarts, m, 3).reshape(-1, 3)
    q, res = _old_solve_position_ik(chain, tgt, flat, joints=range(chain.n_joints), iters=iters, damping=1e-6)
    inside = ((q >= lim[:, 0]) & (q <= lim[:, 1])).all(-1)
    ok = ((res < 1e-9) & inside).reshape(restarts, m)
    first = torch.where(ok.any(0), ok.to(torch.int8).argmax(0), torch.zeros(m, dtype=torch.long))
    assert bool(ok.any(0).all())
    return q.reshape(restarts, m, -1)[first, torch.arange(m)]


def old_plan_1(chain, pts, seed=0):
    """The original loop on one intra-op thread (what the new code runs on): isolates the batching gain."""
    with one_thread():
        return old_plan(chain, pts, seed)


def ur10_chain():
    table_ = json.loads((ROOT / "data/real/ipa_ur10/ur10_cb3_dh.json").read_text())
    return dh_chain(table_["rows"], convention=table_["convention"], name="ur10")


UR10_BOX = Box((0.45, -0.35, 0.1), (0.85, 0.35, 0.6), "UR10 front")


def uncached(fn):
    """``fn`` with the per-process plan cache cleared before every call (times planning, not the cache)."""
    def run():
        clear_plan_cache()
        return fn()
    return run


def campaign_requests(sc, cfg):
    """The ``(box, m, seed)`` of a campaign's plans, the measurement box first (as ``campaign_plans``
    derives them), checked against ``campaign_plans`` itself."""
    plan, evals = campaign_plans(sc, cfg)
    reqs = [(plan.box, plan.n, plan.seed)] + [(ep.box, ep.n, ep.seed) for ep in evals.values()]
    return reqs, [plan.q] + [ep.q for ep in evals.values()]


def campaign_rows(sc, chain, repeats):
    """Rows of the campaign-plans table: the default campaign's plans planned together, one by one, and
    by the original loop; whether they are the same to the bit; a repeated (cached) request."""
    cfg = CampaignConfig(trials=1)
    reqs, q_campaign = campaign_requests(sc, cfg)
    clear_plan_cache()
    together = [p.q for p in plan_many(chain, reqs, layers=sc.layers)]
    clear_plan_cache()
    alone = [plan_poses(chain, box, m, seed=seed, layers=sc.layers).q for box, m, seed in reqs]
    originals = [old_plan(chain, box_surface_points(box, m, sc.layers), seed)[0] for box, m, seed in reqs]
    same = all(torch.equal(a, b) and torch.equal(a, c) for a, b, c in zip(together, alone, q_campaign))
    dq = max(float((a - o).abs().max()) for a, o in zip(together, originals))
    t_old, t_alone, t_many, t_hit = interleaved(
        [lambda: [old_plan(chain, box_surface_points(box, m, sc.layers), seed) for box, m, seed in reqs],
         uncached(lambda: [plan_poses(chain, box, m, seed=seed, layers=sc.layers) for box, m, seed in reqs]),
         uncached(lambda: plan_many(chain, reqs, layers=sc.layers)),
         lambda: plan_many(chain, reqs, layers=sc.layers)], repeats)
    names = " + ".join(f"{box.name} {m}" for box, m, _ in reqs)
    return [(names, f"{t_old:.3f}", f"{t_alone:.3f}", f"{t_many:.3f}", f"{t_old / t_many:.1f}",
             f"{t_alone / t_many:.1f}", f"{t_hit * 1e3:.2f}", "yes" if same else "NO", f"{dq:.1e}")]


def interleaved(fns, repeats):
    """Median seconds of every function, the runs interleaved (old, new, old, new, ...)."""
    for f in fns:
        f()
    times = [[] for _ in fns]
    for _ in range(repeats):
        for t, f in zip(times, fns):
            t0 = time.perf_counter()
            f()
            t.append(time.perf_counter() - t0)
    return [statistics.median(t) for t in times]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--m", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--seeds", type=int, nargs="*", default=[0])
    a = ap.parse_args()
    sc = tc.load_scenario()
    chain = sc.chain()
    rows = []
    for region in ("S1", "S2", "S3"):
        for seed in a.seeds:
            box = sc.measurement_box(region, "V1")
            pts = box_surface_points(box, a.m, sc.layers)
            q_old, f_old, w_old, r_old = old_plan(chain, pts, seed)
            q_new, f_new, w_new, r_new = _plan_puma(chain, pts, seed, 20)
            same_choice = torch.equal(f_old, f_new) and torch.equal(w_old, w_new) and torch.equal(r_old, r_new)
            dq = float((q_old - q_new).abs().max())
            t_old, t_old1, t_new = interleaved([lambda: old_plan(chain, pts, seed), lambda: old_plan_1(chain, pts, seed),
                                                uncached(lambda: plan_poses(chain, box, a.m, seed=seed,
                                                                            layers=sc.layers))], a.repeats)
            rows.append((f"PUMA {box.name} seed {seed}", f"{t_old:.3f}", f"{t_old1:.3f}", f"{t_new:.3f}",
                         f"{t_old / t_new:.1f}", f"{t_old1 / t_new:.1f}", "yes" if same_choice else "NO", f"{dq:.1e}",
                         int(r_old.max())))
    ur = ur10_chain()
    pts = box_surface_points(UR10_BOX, a.m)
    q = plan_poses_generic(ur, pts, seed=0)
    reach = float((tc.tcp_position(ur, q) - pts).norm(dim=-1).max())
    q_old = old_generic(ur, pts)
    t_gen_old, t_gen = interleaved([lambda: old_generic(ur, pts), lambda: plan_poses_generic(ur, pts, seed=0)],
                                   a.repeats)
    print(f"plan of {a.m} points, medians of {a.repeats} interleaved runs ({machine()})")
    print(table(rows, ["plan", "original s", "original 1 thread s", "torchcal s", "speed-up", "speed-up vs 1 thread",
                       "same seed+redraw", "max |dq| rad", "redraw rounds"]))
    print()
    print(f"the default campaign's plans (CampaignConfig(): measurement + evaluation boxes), medians of {a.repeats} "
          "interleaved runs")
    print(table(campaign_rows(sc, chain, a.repeats),
                ["plans", "original s", "plan_poses each s", "plan_many s", "speed-up", "vs plan_poses each",
                 "cached ms", "same bits", "max |dq| vs original rad"]))
    print()
    print(f"plan_poses_generic, UR10 DH chain, {a.m} points on {UR10_BOX.lo}-{UR10_BOX.hi} m, 16 batched restarts: "
          f"{t_gen:.3f} s (original {t_gen_old:.3f} s, {t_gen_old / t_gen:.1f}x), max TCP miss {reach:.1e} m, "
          f"max |q - original| {float((q - q_old).abs().max()):.1e} rad")


if __name__ == "__main__":
    main()
