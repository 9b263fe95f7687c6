from pathlib import Path

import pytest
import torch

import torchcal as tc

REAL = Path(__file__).resolve().parents[1] / "data" / "real"

EPS = torch.finfo(torch.float64).eps
FTOL = 1e-10  # torchcal.solve.least_squares' default ftol (and xtol), what identify stops on unless told


@pytest.fixture(scope="session")
def chain():
    return tc.puma560()


@pytest.fixture(scope="session")
def true_errors(chain):
    return chain.errors_from_dict(tc.true_errors_si())


@pytest.fixture(scope="session")
def ur10():
    """The UR10 of the real laser-tracker data (its DH table), without a tool link."""
    return tc.load_robot(f"dh:{REAL / 'ipa_ur10' / 'ur10_cb3_dh.json'}", with_tool=False)


@pytest.fixture(scope="session")
def tiago():
    """The TIAGo of the real motion-capture data, to the link that carries the marker body."""
    return tc.load_robot(f"urdf:{REAL / 'tiago_mocap' / 'tiago_48_hey5.urdf'}", tip="wrist_ft_tool_link",
                         with_tool=False)


def random_q(chain, n, seed=0):
    """Joint angles uniform inside the joint limits, rad, shape (n, 6)."""
    g = torch.Generator().manual_seed(seed)
    lim = chain.limits_tensor()
    return lim[:, 0] + (lim[:, 1] - lim[:, 0]) * torch.rand(n, chain.n_joints, generator=g, dtype=torch.float64)


# ---- comparing fits of one problem computed two ways (issue 20 item 5) -----------------------------
# Another batch layout, BLAS blocking, thread count, CPU capability (ATEN_CPU_CAPABILITY) or Jacobian
# kernel rounds differently. What is drawn or chosen (data, seeds, plans, rows, names) must still be the
# same to the bit; fitted numbers agree only to what the problem and the solver's stopping test define,
# and iteration counts and statuses may differ (a stop decided at rounding level: 4 vs 7 iterations).

def scaled(fit) -> torch.Tensor:
    """``(B, P)``: an IdentificationResult's parameters in its scaled units (one unit moves a
    measurement by at most 1 mm)."""
    return fit.x / fit.scale


def step_tol(fit, c: float = 1e3) -> torch.Tensor:
    """``(B,)`` scaled units: how far apart (largest component) the same fixed sequence of solver steps
    -- no stopping test decided (``ftol=xtol=gtol=0``, ``max_iter`` a few), each step's decrease far
    above the cost's rounding -- may land when rounded differently: a least-squares solve moves
    its result by ``eps * cond`` relative (cond: the scaled condition number, ``fit.cond_scaled``),
    ``c`` (1000) covers the few steps and the accumulation of ``J^T J`` over the rows (measured:
    up to 10 on AVX512 / AVX2 / default, 1 or 2 threads); ``|z|`` counts at least one unit (a
    problem that stays at zero). A batch that mixes or reorders problems moves them by their whole
    difference, ~1e11 times more."""
    return c * EPS * fit.cond_scaled * (1 + scaled(fit).abs().amax(-1))


def converged_tol(fit, ftol: float = FTOL, xtol: float = FTOL) -> torch.Tensor:
    """``(B,)`` scaled units (2-norm): how far apart two *converged* solutions of one problem may lie
    when rounded differently. A solve stops when an accepted step lowered the cost by at most
    ``ftol * cost`` (or a step became shorter than ``xtol |z|``, or the cost's rounding hides the
    decrease, ~1e-12 relative here, below ftol); in the Gauss-Newton regime such a point lies within
    ``|J dz| <= sqrt(2 ftol cost)``, i.e. ``sqrt(2 ftol cost) / s_min``, of the minimum (``s_min``:
    the smallest singular value of the scaled Jacobian, mm per unit). Twice that for two solutions,
    plus :func:`step_tol`. For 5e-5 m noise on 32 poses that is ~1e-5 units (~10 nm) against the
    ~1e-9 measured; problems swapped or mixed in a batch differ by whole units."""
    cost_mm2 = fit.cost * 1e6  # the solver's units: residuals in mm, singular values in mm per unit
    s_min = fit.solver.singular_values[:, 0] / fit.cond_scaled
    z = scaled(fit).norm(dim=-1)
    return 2 * ((2 * ftol * cost_mm2).sqrt() / s_min + xtol * (xtol + z)) + step_tol(fit)


def assert_same_fit(a, b, i=slice(None), j=slice(None), *, converged: bool = True):
    """Problems ``i`` of fit ``a`` and ``j`` of fit ``b`` (IdentificationResults of the same problems)
    agree in scaled parameters to :func:`converged_tol` (``converged``) or :func:`step_tol` (a fixed
    sequence of steps), and converged costs to ``3 ftol`` relative (each within ``ftol * cost`` of the
    minimum; the cost's rounding, ~1e-12 relative for 50 um residuals of 1 m positions, is below)."""
    za, zb = scaled(a)[i], scaled(b)[j]
    if converged:
        d, tol = (za - zb).norm(dim=-1), torch.maximum(converged_tol(a)[i], converged_tol(b)[j])
        torch.testing.assert_close(a.cost[i], b.cost[j], rtol=3 * FTOL, atol=0)
    else:
        d, tol = (za - zb).abs().amax(-1), torch.maximum(step_tol(a)[i], step_tol(b)[j])
    assert bool((d <= tol).all()), f"scaled parameters differ by {d.tolist()}, tolerance {tol.tolist()}"


def assert_steps_above_rounding(fit, rel: float = 1e-9):
    """The premise of a fixed-step comparison: every step of ``fit`` (run with ``history=True``)
    lowered the cost by more than ``rel`` of it, far above the cost's rounding (~1e-12 relative), so
    no step's acceptance was decided at rounding level."""
    h = fit.solver.cost_history
    dec = (h[:, :-1] - h[:, 1:]) / h[:, :-1]
    dec = dec[torch.isfinite(dec)]
    assert bool((dec > rel).all()), f"a step at the rounding floor: relative decreases {dec.tolist()}"


def fitted_rtol(n_points, n_params, ftol: float = FTOL):
    """Relative tolerance of a calibrated (converged) model's errors at evaluation poses, computed two
    ways: each fit stops within ``|J dz| <= sqrt(2 ftol cost)`` of its minimum, i.e. ``sqrt(ftol)`` of
    the residual, while the noise moves the fit by ``sqrt(P / 3N)`` of a residual (the calibrated
    error itself); two fits: ``2 sqrt(ftol 3N / P)`` of the calibrated error, ~4e-5 for the PUMA's 27
    parameters from 32 points (measured: 2e-8). Another draw of the data moves it by ~10 %."""
    return 2 * (ftol * 3 * n_points / n_params) ** 0.5


def frames_agree(a, b, fitted=("after_mean", "after_max", "after_rms")):
    """Two long-format campaign frames of the same trials: every column but the fitted ones the same to
    the bit (trials, seeds, models, sizes, and the before / floor metrics, which depend on the draws
    alone), the fitted metrics (``value`` of ``fitted``) to :func:`fitted_rtol`, every problem
    converged in both; ``n_iter``, ``status`` (beyond success) and ``cond_scaled`` are not compared
    (decided or computed at rounding level)."""
    import pandas as pd

    a, b = a.reset_index(drop=True), b.reset_index(drop=True)
    assert len(a) == len(b) > 0
    assert (a.status > 0).all() and (b.status > 0).all()
    keep = [c for c in a.columns if c not in ("value", "n_iter", "status", "cond_scaled")]
    pd.testing.assert_frame_equal(a[keep], b[keep], check_exact=True)
    fit = a.metric.isin(fitted).to_numpy()
    va, vb = a.value.to_numpy(), b.value.to_numpy()
    assert (va[~fit] == vb[~fit]).all(), "a metric that depends on the draws alone differs"
    rtol = fitted_rtol(a.n_points.to_numpy()[fit], a.n_params.to_numpy()[fit])
    d = abs(va[fit] - vb[fit]) / abs(vb[fit])
    assert (d <= rtol).all(), f"calibrated errors differ by {d.max():.2e} relative, tolerance {rtol.min():.2e}"


@pytest.fixture(autouse=True)
def _thread_count_restored():
    """Every test leaves torch's intra-op thread count as it found it: one that set a single thread and
    kept it ran every later module on one thread (and made their thread checks vacuous)."""
    n = torch.get_num_threads()
    yield
    now = torch.get_num_threads()
    if now != n:
        torch.set_num_threads(n)
        pytest.fail(f"the test left torch's thread count at {now} (it found {n}); restore it")


@pytest.fixture(scope="session", autouse=True)
def _private_disk_cache(tmp_path_factory):
    """Tests (and the commands they start) keep their disk cache in a folder of their own, never in
    the user's ~/.cache; a test of the cache itself points TORCHCAL_CACHE elsewhere."""
    import os

    old = os.environ.get("TORCHCAL_CACHE")
    os.environ["TORCHCAL_CACHE"] = str(tmp_path_factory.mktemp("torchcal_cache"))
    yield
    if old is None:
        os.environ.pop("TORCHCAL_CACHE", None)
    else:
        os.environ["TORCHCAL_CACHE"] = old
