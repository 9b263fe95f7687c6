"""Identifiability of the standard S2 plan (32 points): rank, condition numbers, weakest
parameters and the pruning sequence, for 27 / 30 / 24 parameters and both readings of eq. 25."""

from torchcal.reproduce import Claim, Experiment, IdentifiabilityCondition


def conditions(mode):
    return [IdentifiabilityCondition({"n_params_set": {"position": 27, "pose": 30, "flange": 24}[d]}, eq25=e, data=d)
            for e in ("z", "y") for d in ("position", "pose", "flange")]


def claims(frame):
    z = frame[(frame.eq25 == "z") & (frame.data == "position")].iloc[0]
    y = frame[(frame.eq25 == "y") & (frame.data == "position")].iloc[0]
    return [
        Claim("27 parameters, 32 points: rank and scaled condition", "rank 27, cond > 1e6",
              f"eq25 z: rank {z['rank']}, cond {z.cond_scaled:.3g}; eq25 y: rank {y['rank']}, cond {y.cond_scaled:.3g} "
              f"({y.cond_scaled_over_rank:.3g} over its rank; exact dependency {y.dependencies or 'none'})",
              bool(z["rank"] == 27 and z.cond_scaled > 1e6),
              "the faithful eq. 25 'z' model has no near-dependency; read literally ('y'), dpz5 moves along the "
              "joint-6 axis like dpzt: an exact dependency, i.e. the paper's 'rank 27, cond > 1e6' is what a "
              "numerically rounded exact dependency looks like"),
        Claim("redundant parameter and cond after pruning", "p_z3 redundant; cond 60 after removing it",
              f"z: weakest {z.weakest.split()[0]}, pruning {z.pruning or 'none (cond < 100)'}; "
              f"y: pruning {y.pruning}",
              False, "dpz3 (offset along the parallel joint-2/3 axes) is well observed in eqs. 20-26 as written; "
              "the dependent pair is dpz5/dpzt (literal eq. 25), the weakest direction otherwise the base roll dab"),
    ]


EXPERIMENT = Experiment("identifiability_table", "Identifiability of the S2 plan", conditions, claims=claims,
                        notes="Scaled = model-based extreme-value scaling (eqs. 31-33) over 20000 random poses.")

if __name__ == "__main__":
    from torchcal.reproduce import Mode, run_experiments

    run_experiments([EXPERIMENT], mode=Mode(quick=True))
