"""The hybrid calibration's learned-term selection: batched training against plain autograd + ``torch.optim.Adam``.

Part 1 (the kernel): the learned candidates of the UR10 Series C half-split selection (2 kinds x 2 sizes
x 3 weight decays x 5 folds = 60 networks on the linearised residual the chosen physical model leaves)
trained two ways in one process:

* reference -- what a researcher would write, and what torchcal did before issue 23: one autograd
  graph and one ``torch.optim.Adam`` (with ``CosineAnnealingLR``) per (kind, size), float64, the
  fold x weight-decay members of it batched by ``torch.baddbmm``, 400 steps, one start per network;
* torchcal -- :func:`torchcal.nets.train_linearised`: the members of one size in one stack, hand-written
  backpropagation with samples on the last axis and activations overwritten in place, float32, each
  member stopping when its loss stops falling; ``--restarts`` starts per network raced (the default of
  ``calibrate``: 4, the best after 50 steps goes on).

Printed: wall time of each, the ratio, and the training loss of each member relative to the reference's.

Part 2 (what a user waits for): ``calibrate(..., "hybrid")`` on the UR10 Series C half (1,387 poses),
the whole of Series C (2,773) and the TIAGo (motion capture, 4 markers), wall time against the issue's
15 s target, with the selection and the held-out mean position error.

Run: python benchmarks/bench_hybrid.py [--part kernel|calibrate|both] [--restarts 4]
"""

import argparse
import math
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine, table  # noqa: E402

from torchcal.builders import load_robot  # noqa: E402
from torchcal.calibrate import calibrate, joint_readings, measured_tensor, register  # noqa: E402
from torchcal.evaluate import evaluate  # noqa: E402
from torchcal.identifiability import reduction_of  # noqa: E402
from torchcal.identify import identify  # noqa: E402
from torchcal.learned import (NET_GRID, OUT_SCALE, RACE, _standardised, gravity_features, linearize,  # noqa: E402
                              periodic_joints, physical_candidates)
from torchcal.model import CalibrationModel  # noqa: E402
from torchcal.nets import init_mlp, train_linearised  # noqa: E402
from torchcal.readers import read_measurements  # noqa: E402
from torchcal.util import kfold  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
UR10 = f"dh:{ROOT / 'data/real/ipa_ur10/ur10_cb3_dh.json'}"
UR10_C = f"ipa:{ROOT / 'data/real/ipa_ur10/Series_C/measurements_random_poses.csv'}"
TIAGO = f"urdf:{ROOT / 'data/real/tiago_mocap/tiago_48_hey5.urdf'}"
TIAGO_TRAIN = f"mocap:{ROOT / 'data/real/tiago_mocap/qualisys_2021-11-30_static_postures.csv'}"
TIAGO_TEST = f"mocap:{ROOT / 'data/real/tiago_mocap/qualisys_2021-11-26_static_postures.csv'}"
TARGET_S = 15.0
GRID = NET_GRID  # the selection's candidates

def reference_train(X, A, r, w, hidden, wd, *, steps=400, seed=0, lr=2e-2):
    """Plain autograd + torch.optim.Adam, float64: the members of one (kind, size) in one graph."""
    G, N, F = X.shape
    gen = torch.Generator().manual_seed(seed)
    W = [torch.randn(G, F, hidden, generator=gen, dtype=X.dtype) / math.sqrt(F),
         torch.randn(G, hidden, hidden, generator=gen, dtype=X.dtype) / math.sqrt(hidden),
         torch.zeros(G, hidden, A.shape[-1], dtype=X.dtype)]
    b = [torch.zeros(G, 1, hidden, dtype=X.dtype), torch.zeros(G, 1, hidden, dtype=X.dtype),
         torch.zeros(G, 1, A.shape[-1], dtype=X.dtype)]
    for t in W + b:
        t.requires_grad_(True)
    opt = torch.optim.Adam(W + b, lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    wn = w / w.sum(-1, keepdim=True)

    def loss_fn():
        h = X
        for i in range(3):
            h = torch.baddbmm(b[i], h, W[i])
            if i < 2:
                h = torch.tanh(h)
        res = r + (A @ h[..., None])[..., 0]
        return (res.pow(2).sum(-1) * wn).sum(-1) + wd * sum((t * t).sum((1, 2)) for t in W)

    for _ in range(steps):
        opt.zero_grad()
        loss_fn().sum().backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        return loss_fn()


def ur10_half():
    chain = load_robot(UR10, with_tool=False)
    data = read_measurements(UR10_C)
    perm = torch.randperm(len(data), generator=torch.Generator().manual_seed(0))
    cut = int(round(0.5 * len(data)))
    return chain, data, data.subset(perm[:cut]), data.subset(perm[cut:])


def kernel(restarts: int):
    """Part 1: the 60 candidate networks of the UR10 half-split selection, trained both ways."""
    chain, _, train, _ = ur10_half()
    setup = register(chain, train)
    q = joint_readings(chain, train)
    meas = measured_tensor(train)
    m = CalibrationModel(chain, setup, physical_candidates(chain, ("gravity",), q)["gravity"])
    params = reduction_of(m).kept
    folds = 5
    N = q.shape[0]
    W = torch.ones(folds, N, dtype=q.dtype)
    for k, (_, t) in enumerate(kfold(N, folds, 0)):
        W[k, t] = 0.0
    fit = identify(m, q.expand(folds, *q.shape).contiguous(), meas.expand((folds,) + meas.shape).contiguous(),
                   params, scaling="jac", sample_weights=W)
    X = _standardised(gravity_features(chain, q, trig_joints=periodic_joints(chain, q)), W)
    wds = torch.tensor(GRID["weight_decay"], dtype=q.dtype)
    Gw = len(wds)
    rows, ref_losses, new_losses = [], [], []
    t_ref = t_new = 0.0
    for kind in GRID["kinds"]:
        r, A = linearize(m, q, fit.errors, meas, kind)
        A = A * OUT_SCALE[kind]
        for hidden in GRID["hidden"]:
            Xg, Ag, rg, wg = (t.repeat_interleave(Gw, 0) for t in (X, A, r, W))
            wdg = wds.repeat(folds)
            t0 = time.perf_counter()
            ref = reference_train(Xg, Ag, rg, wg, hidden, wdg)
            t_ref += time.perf_counter() - t0
            G = Xg.shape[0]
            seeds = [1000 * g + s for g in range(G) for s in range(restarts)]
            rep = lambda t: t.repeat_interleave(restarts, 0)
            t0 = time.perf_counter()
            out = train_linearised(rep(Xg), rep(Ag), rep(rg), rep(wg), init_mlp(X.shape[-1], hidden, A.shape[-1], seeds),
                                   rep(wdg), groups=torch.arange(G).repeat_interleave(restarts),
                                   race=RACE if restarts > 1 else None)
            t_new += time.perf_counter() - t0
            # the survivors' objective, evaluated in float64 as the reference's
            keep = torch.nonzero(out.survived)[:, 0]
            net = out.net.select(keep)
            wn = wg / wg.sum(-1, keepdim=True)
            res = rg + (Ag @ net(Xg)[..., None])[..., 0]
            new = (res.pow(2).sum(-1) * wn).sum(-1) + wdg * sum((t * t).sum((1, 2)) for t in net.weights)
            ref_losses.append(ref)
            new_losses.append(new)
            rows.append([kind, hidden, G, f"{float((new / ref - 1).median()):+.2%}",
                         f"{float((new / ref - 1).min()):+.1%} .. {float((new / ref - 1).max()):+.1%}",
                         f"{float(out.steps[keep].float().mean()):.0f}"])
    print(f"Part 1: the 60 candidate networks of the UR10 half-split selection ({machine()})")
    print(table(rows, ["kind", "hidden", "members", "loss vs reference (median)", "range", "mean steps"]))
    print(f"reference (autograd + torch.optim.Adam, float64, 1 start): {t_ref:.2f} s")
    print(f"torchcal.nets.train_linearised ({restarts} start(s){', raced' if restarts > 1 else ''}): {t_new:.2f} s"
          f"   ratio {t_ref / t_new:.1f}x")


def calibrate_cases():
    """Part 2: calibrate(..., "hybrid") wall time on the real data sets."""
    chain, data, train, test = ur10_half()
    tiago = load_robot(TIAGO, tip="wrist_ft_tool_link", with_tool=False)
    cases = [("UR10 Series C half", chain, train, test), ("UR10 Series C whole", chain, data, None),
             ("TIAGo 2021-11-30 (4 markers)", tiago, read_measurements(TIAGO_TRAIN), read_measurements(TIAGO_TEST))]
    rows = []
    for name, ch, tr, te in cases:
        t0 = time.perf_counter()
        cal = calibrate(ch, tr, "hybrid")
        dt = time.perf_counter() - t0
        sel = cal.selection
        learned = sel["learned"]
        kept = sel["physical"] + ("" if not learned else f" + {learned['kind']} net {learned['hidden']}, wd {learned['weight_decay']:g}")
        held = "-" if te is None else f"{evaluate(cal, te).summary()['position_mean_mm']:.4f}"
        rows.append([name, len(tr), f"{dt:.1f}", f"<= {TARGET_S:g}", "met" if dt <= TARGET_S else "MISSED", kept, held])
    print(f"Part 2: calibrate(..., 'hybrid') ({machine()})")
    print(table(rows, ["data", "poses", "wall s", "target", "verdict", "selected", "held-out mean mm"]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--part", choices=("kernel", "calibrate", "both"), default="both")
    ap.add_argument("--restarts", type=int, default=4)
    args = ap.parse_args(argv)
    if args.part in ("kernel", "both"):
        kernel(args.restarts)
    if args.part in ("calibrate", "both"):
        calibrate_cases()
    return 0


if __name__ == "__main__":
    sys.exit(main())
