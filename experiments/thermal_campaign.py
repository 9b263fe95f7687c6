"""Beyond the paper: a UR10 that warms up while it is measured. Its links grow with the temperature
(dL = alpha L0 dT, aluminium's alpha = 23e-6 / K), the measured poses follow a warm-up of dT kelvin, the
held-out poses sit at temperatures spread over the same range; the identifiable geometric set is identified
without and with the thermal term (torchcal.thermal), which the simulator drives with the same temperatures."""

import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import main, paired_gain, standard_error  # noqa: E402

from torchcal.plotting import accuracy_figure  # noqa: E402
from torchcal.reproduce import Claim, Experiment, ThermalCondition  # noqa: E402

d = math.radians
UR10_DH = ((0, 0.1273, 0, d(90)), (0, 0, -0.612, 0), (0, 0, -0.5723, 0), (0, 0.163941, 0, d(90)),
           (0, 0.1157, 0, d(-90)), (0, 0.0922, 0, 0))
ALPHA = 23e-6  # 1/K, aluminium
DELTA_T = (2.0, 5.0, 10.0)  # K


def conditions(mode):
    return [ThermalCondition({"robot": "ur10"}, UR10_DH, tool=(0.06, 0.0, 0.05), delta_t=dt, alpha=ALPHA,
                             trials=mode.n_trials) for dt in DELTA_T]


def claims(frame):
    top = max(DELTA_T)
    alpha = frame[(frame.metric == "thermal.alpha") & (frame.delta_t_K == top)].value
    se = standard_error(alpha)
    acc = frame[frame.metric == "after_mean"].groupby(["delta_t_K", "model"]).value.mean()
    floor = frame[frame.metric == "floor_mean"].groupby("delta_t_K").value.mean()
    text = "; ".join(f"{dt:g} K: {acc[dt, 'geometric']:.3f} -> {acc[dt, 'geometric+thermal']:.3f} (floor "
                     f"{floor[dt]:.3f})" for dt in DELTA_T)
    gain, gain_se = paired_gain(frame, "geometric+thermal", "geometric", delta_t_K=top)
    return [
        Claim(f"the thermal term recovers the links' expansion coefficient ({top:g} K warm-up)",
              f"(beyond the paper) the simulated truth: alpha = {ALPHA:.3g} / K (aluminium)",
              f"alpha {float(alpha.mean()):.3g} +- {se:.2g} / K over {len(alpha)} trials",
              abs(float(alpha.mean()) - ALPHA) < 3 * se),
        Claim("identifying thermal growth with the geometry pays on held-out poses at other temperatures",
              "(beyond the paper) dL = alpha L0 dT: 23e-6 / K grows a 1.3 m reach by 30 um per kelvin",
              f"held-out mean error mm, geometric -> geometric+thermal -- {text}; gain at {top:g} K {gain:.3f} +- "
              f"{gain_se:.3f} ({'above' if gain > 2 * gain_se else 'within'} 2 standard errors of the paired "
              "per-trial differences)", None,
              "no peer figure to compare with (verdict n/a); the geometric "
              "model absorbs the mean growth, so the gain grows with the temperature span. On the real UR10 files "
              "(0.4 K span) the term does not pay (README, Extending torchcal)"),
    ]


def figure(frame):
    return accuracy_figure(frame, "delta_t_K", hue="model", xlabel="warm-up during the measurements, K",
                           title="UR10 warming up: held-out error")


EXPERIMENT = Experiment("thermal_campaign", "Beyond the paper: thermal growth of the links in a campaign", conditions,
                        figure, claims,
                        notes="A configuration of torchcal.campaign.run_model_campaign: 60 random poses measured "
                              "during a warm-up T_i = 20 + dT (1 - exp(-3 i / 59)) deg C, 64 held-out poses at "
                              "temperatures spread over [20, 20 + dT]; joint noise 0.002 deg, R = 0.05 mm; results "
                              "in the one schema (metric, value, unit), the fitted alpha in 1/K.")

if __name__ == "__main__":
    main(EXPERIMENT)
