"""Real UR10 calibration: torchcal's ``calibrate`` against a SciPy ``least_squares`` loop on the same model.

Data: IPA UR10 Series C (random poses, laser-tracker probe frames), split in half with
``torch.randperm(len(C), generator=torch.Generator().manual_seed(0))``: 1,387 training poses, the
rest held out. Model: ``"geometric"`` -- the UR10 DH chain between the instrument frame and the
probe frame, reduced to its identifiable set (30 parameters), registration included.

The competitor is what a researcher would write: the same pose residual in numpy (elementary by
elementary over ``cal.model.wrapped``: instrument link + UR10 DH chain + probe link), position
``p - p_meas`` and ``rotation_weight * vee(skew(R R_meas^T))`` exactly as ``torchcal.model``, the
same 30 parameters (``cal.params``), the same start (zero errors about the closed-form
registration), solved by ``scipy.optimize.least_squares`` with ``method="lm"`` / ``"trf"``, finite
differences or an analytic Jacobian, ``x_scale="jac"``. Printed: times (torchcal ``calibrate``,
which also registers and reduces the model, and its ``identify`` step alone), ratios, and the
held-out mean position error of every solution (they must agree to ~1e-6 mm).

Run: python benchmarks/bench_real_ur10.py [--repeats 3] [--threads N]
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import least_squares as scipy_lsq

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine, median_time, table  # noqa: E402
from bench_calibration import NumpyModel  # noqa: E402

import torchcal.identifiability as identifiability_module  # noqa: E402
from torchcal.builders import load_robot  # noqa: E402
from torchcal.calibrate import calibrate, joint_readings, measured_tensor  # noqa: E402
from torchcal.evaluate import evaluate  # noqa: E402
from torchcal.identify import identify  # noqa: E402
from torchcal.readers import read_measurements  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ROBOT = f"dh:{ROOT / 'data/real/ipa_ur10/ur10_cb3_dh.json'}"
DATA = f"ipa:{ROOT / 'data/real/ipa_ur10/Series_C/measurements_random_poses.csv'}"


class NumpyPoseModel(NumpyModel):
    """The wrapped chain in numpy (elementary values and frame updates of ``bench_calibration``'s
    ``NumpyModel``): the pose residual of ``torchcal.model`` and its analytic Jacobian w.r.t. the chosen
    error parameters."""

    def __init__(self, chain, params, rotation_weight):
        super().__init__(chain, params)
        self.idx = self.err_index
        self.w = rotation_weight
        missing = set(params) - {e.error for e in self.els}
        assert not missing, f"parameters not on the chain: {missing}"

    def frames(self, q, x, keep=False):
        n = q.shape[0]
        R, p = np.broadcast_to(np.eye(3), (n, 3, 3)).copy(), np.zeros((n, 3))
        before = []
        for e, v in zip(self.els, self._values(q, x)):
            if keep:
                before.append((e, R, p))
            R, p = self._apply(R, p, e, v)
        return R, p, before

    @staticmethod
    def _vee_skew(D):
        return 0.5 * np.stack([D[:, 2, 1] - D[:, 1, 2], D[:, 0, 2] - D[:, 2, 0], D[:, 1, 0] - D[:, 0, 1]], -1)

    def residual(self, q, x, T_meas):
        R, p, _ = self.frames(q, x)
        D = R @ T_meas[:, :3, :3].transpose(0, 2, 1)
        return np.concatenate([p - T_meas[:, :3, 3], self.w * self._vee_skew(D)], -1).reshape(-1)

    def jacobian(self, q, x, T_meas):
        R, p, before = self.frames(q, x, keep=True)
        D = R @ T_meas[:, :3, :3].transpose(0, 2, 1)
        J = np.zeros((q.shape[0], 6, len(self.idx)))
        for e, Rk, pk in before:
            c = self.idx.get(e.error)
            if c is None:
                continue
            axis = Rk[:, :, e.axis]
            if e.is_rotation:  # dR = [axis]x R dv, so dD = [axis]x D dv
                J[:, :3, c] = np.cross(axis, p - pk)
                W = np.zeros((q.shape[0], 3, 3))
                W[:, 0, 1], W[:, 0, 2], W[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
                W[:, 1, 0], W[:, 2, 0], W[:, 2, 1] = axis[:, 2], -axis[:, 1], axis[:, 0]
                J[:, 3:, c] = self.w * self._vee_skew(W @ D)
            else:
                J[:, :3, c] = axis
        return J.reshape(-1, len(self.idx))

    def position_error(self, q, x, T_meas):
        return np.linalg.norm(self.frames(q, x)[1] - T_meas[:, :3, 3], axis=-1)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    chain = load_robot(ROBOT, with_tool=False)
    data = read_measurements(DATA)
    perm = torch.randperm(len(data), generator=torch.Generator().manual_seed(0))
    h = (len(data) + 1) // 2  # 1,387 of 2,773 for training
    train, test = data.subset(perm[:h]), data.subset(perm[h:])

    def cold_calibrate():  # every timed call reduces the model afresh (no reduction memo from the last call)
        getattr(identifiability_module, "_REDUCTIONS", {}).clear()
        return calibrate(chain, train, "geometric")

    cal = cold_calibrate()
    t_cal = median_time(cold_calibrate, repeats=a.repeats, warmup=0)
    m = cal.model
    q_tr, meas_tr = joint_readings(chain, train), measured_tensor(train)
    t_id = median_time(lambda: identify(m, q_tr, meas_tr, cal.params, scaling="jac", max_iter=100, return_jac=True),
                       repeats=a.repeats, warmup=1)
    held_tc = evaluate(cal, test).summary()["position_mean_mm"]
    # the same solve on the autograd pose Jacobian: what the twist kernel (the default for poses) gains
    fit_ag = identify(m, q_tr, meas_tr, cal.params, scaling="jac", max_iter=100, return_jac=True, jacobian="autograd")
    t_id_ag = median_time(lambda: identify(m, q_tr, meas_tr, cal.params, scaling="jac", max_iter=100, return_jac=True,
                                           jacobian="autograd"), repeats=a.repeats, warmup=1)

    assert tuple(m.names) == tuple(m.wrapped.error_names), "pose model without markers: names are the chain's"
    npm = NumpyPoseModel(m.wrapped, cal.params, m.setup.rotation_weight)
    qn, Tn = q_tr.numpy(), meas_tr.numpy()
    qt, Tt = joint_readings(chain, test).numpy(), measured_tensor(test).numpy()
    x_tc = cal.x[[m.names.index(n) for n in cal.params]].numpy()
    # the two residuals agree at torchcal's solution
    r_tc = m.residual(q_tr[None], cal.x[None], meas_tr[None])[0].numpy()
    r_np = npm.residual(qn, x_tc, Tn)
    res_diff = float(np.abs(r_tc - r_np).max())
    held_np_at_tc = float(npm.position_error(qt, x_tc, Tt).mean()) * 1e3

    P = len(cal.params)
    rows = [("torchcal calibrate (registration + reduction + LM)", f"{t_cal:.3f}", "1.0", "-",
             int(cal.fit.solver.n_iter[0]), f"{held_tc:.6f}", "-"),
            ("torchcal identify (LM only)", f"{t_id:.3f}", "-", "1.0", int(cal.fit.solver.n_iter[0]), f"{held_tc:.6f}",
             "-"),
            ("torchcal identify, autograd Jacobian", f"{t_id_ag:.3f}", "-", f"{t_id_ag / t_id:.3g}",
             int(fit_ag.solver.n_iter[0]), "-", "-")]
    x0 = np.zeros(P)
    for method in ("lm", "trf"):
        for use_jac in (False, True):
            kw = dict(jac=lambda x: npm.jacobian(qn, x, Tn)) if use_jac else {}
            run = lambda: scipy_lsq(lambda x: npm.residual(qn, x, Tn), x0, method=method, x_scale="jac",  # noqa: E731
                                    ftol=1e-12, xtol=1e-12, gtol=1e-12, **kw)
            sol = run()
            t = median_time(run, repeats=a.repeats, warmup=0)
            held = float(npm.position_error(qt, sol.x, Tt).mean()) * 1e3
            rows.append((f"scipy {method}, {'analytic Jacobian' if use_jac else 'finite differences'}", f"{t:.3f}",
                         f"{t / t_cal:.3g}", f"{t / t_id:.3g}", sol.nfev, f"{held:.6f}", f"{abs(held - held_tc):.1e}"))
    print(f"real UR10, Series C half split: {len(train)} training / {len(test)} held-out poses, 'geometric' model, "
          f"{P} parameters; medians of {a.repeats} ({machine()})")
    print(table(rows, ["method", "s", "/ torchcal calibrate", "/ torchcal identify", "iterations / nfev",
                       "held-out mean mm", "|diff| mm"]))
    print(f"numpy residual vs torchcal residual at torchcal's solution: max |diff| {res_diff:.1e} (SI); held-out mean "
          f"by the numpy model {held_np_at_tc:.6f} mm")


if __name__ == "__main__":
    main()
