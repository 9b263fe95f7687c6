import pytest
import torch

import torchcal as tc


@pytest.fixture(scope="session")
def chain():
    return tc.puma560()


@pytest.fixture(scope="session")
def true_errors(chain):
    return chain.errors_from_dict(tc.true_errors_si())


def random_q(chain, n, seed=0):
    """Joint angles uniform inside the joint limits, rad, shape (n, 6)."""
    g = torch.Generator().manual_seed(seed)
    lim = chain.limits_tensor()
    return lim[:, 0] + (lim[:, 1] - lim[:, 0]) * torch.rand(n, chain.n_joints, generator=g, dtype=torch.float64)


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
