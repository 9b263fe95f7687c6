import math

import torch

import torchcal as tc
from torchcal.simulate import simulate


def test_trial_t_is_the_same_whatever_the_number_of_trials(chain, true_errors):
    q = tc.random_configurations(chain, 16, torch.Generator().manual_seed(1))
    js = [math.radians(0.007)] * 6
    a = simulate(chain, q, true_errors, joint_std=js, trials=2, seed=4)
    b = simulate(chain, q, true_errors, joint_std=js, trials=5, seed=4)
    assert torch.equal(a, b[:2])
    assert not torch.equal(b[0], b[1])


def test_simulated_noise_has_the_stated_size(chain, true_errors):
    # instrument noise only: per-axis SD R / sqrt(3) (eqs. 37-40), checked over 200 trials x 64 points
    q = tc.random_configurations(chain, 64, torch.Generator().manual_seed(2))
    R = 1e-4
    y = simulate(chain, q, true_errors, joint_std=0.0, repeatability=R, trials=200, seed=0)
    exact = tc.tcp_position(chain, q, true_errors)
    sd = float((y - exact).std())
    n = y.numel()
    assert abs(sd / (R / math.sqrt(3)) - 1) < 4 / math.sqrt(2 * n)  # 4 sigma of the SD estimate
