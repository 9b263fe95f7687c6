"""Batched TCP positions: torchcal against pytorch-kinematics (same chain, read from the shipped
URDF, float64) and a vectorised numpy standard-DH product. Run: python benchmarks/bench_fk.py"""

import sys
from importlib import resources
from pathlib import Path

import numpy as np
import pytorch_kinematics as pk
import torch

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine, median_time, table  # noqa: E402

import torchcal as tc  # noqa: E402

DH = np.array([  # offset, d, a, alpha (the scenario's PUMA in standard DH)
    (np.pi / 2, 0.67183, 0.0, np.pi / 2), (0.0, 0.0, 0.4318, 0.0), (0.0, 0.14909, 0.02032, -np.pi / 2),
    (0.0, 0.43307, 0.0, np.pi / 2), (0.0, 0.0, 0.0, -np.pi / 2), (0.0, 0.0, 0.0, 0.0)])
TOOL = np.array([0.05, 0.0, 0.15625, 1.0])


def numpy_dh(q):
    n = q.shape[0]
    T = np.broadcast_to(np.eye(4), (n, 4, 4))
    for i, (off, d, a, al) in enumerate(DH):
        th = q[:, i] + off
        c, s = np.cos(th), np.sin(th)
        ca, sa = np.cos(al), np.sin(al)
        A = np.zeros((n, 4, 4))
        A[:, 0, 0], A[:, 0, 1], A[:, 0, 2], A[:, 0, 3] = c, -s * ca, s * sa, a * c
        A[:, 1, 0], A[:, 1, 1], A[:, 1, 2], A[:, 1, 3] = s, c * ca, -c * sa, a * s
        A[:, 2, 1], A[:, 2, 2], A[:, 2, 3], A[:, 3, 3] = sa, ca, d, 1.0
        T = T @ A
    return T @ TOOL


def main():
    chain = tc.puma560()
    urdf = (resources.files("torchcal") / "data" / "puma560_paper.urdf").read_text()
    pchain = pk.build_serial_chain_from_urdf(urdf, "tool").to(dtype=torch.float64)
    rows = []
    for n in (1, 32, 1024, 32768):
        g = torch.Generator().manual_seed(n)
        q = torch.rand(n, 6, generator=g, dtype=torch.float64) * 4 - 2
        qn = q.numpy()
        reps = 50 if n < 10000 else 10
        t_tc = median_time(lambda: tc.tcp_position(chain, q), repeats=reps)
        t_pk = median_time(lambda: pchain.forward_kinematics(q).get_matrix()[:, :3, 3], repeats=reps)
        t_np = median_time(lambda: numpy_dh(qn), repeats=reps)
        diff = float((pchain.forward_kinematics(q).get_matrix()[:, :3, 3] - tc.tcp_position(chain, q)).abs().max())
        rows.append((n, f"{t_tc * 1e3:.3f}", f"{t_pk * 1e3:.3f}", f"{t_np * 1e3:.3f}",
                     f"{t_pk / t_tc:.2f}", f"{t_np / t_tc:.2f}", f"{diff:.1e}"))
    print(f"TCP forward kinematics, float64 ({machine()})")
    print(table(rows, ["poses", "torchcal ms", "pytorch-kinematics ms", "numpy DH ms",
                       "pk / torchcal", "numpy / torchcal", "max |pk - torchcal| m"]))


if __name__ == "__main__":
    main()
