"""Start-up and campaign-path cost (issue 16): lazy imports, one intra-op thread, the same numbers."""

import json
import subprocess
import sys

import pytest
import torch

HEAVY = ("pandas", "seaborn", "matplotlib", "scipy", "pytorch_kinematics", "sympy")


def _modules_after(code: str) -> dict:
    """``{name: imported?}`` for :data:`HEAVY` and torch after running ``code`` in a fresh interpreter."""
    probe = (f"{code}\nimport json, sys\n"
             f"print(json.dumps({{m: m in sys.modules for m in {list(HEAVY) + ['torch']!r}}}))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_importing_the_cli_loads_neither_torch_nor_the_heavy_libraries():
    loaded = _modules_after("import torchcal.cli")
    assert not any(loaded.values()), {k: v for k, v in loaded.items() if v}


@pytest.mark.parametrize("argv", [["--help"], ["campaign", "--help"], ["fk", "--help"]])
def test_help_loads_neither_torch_nor_the_heavy_libraries(argv):
    loaded = _modules_after(f"from torchcal.cli import main\ntry:\n    main({argv!r})\nexcept SystemExit:\n    pass")
    assert not any(loaded.values()), {k: v for k, v in loaded.items() if v}


def test_the_campaign_modules_import_no_plotting_scipy_or_pandas():
    loaded = _modules_after("import torchcal.campaign, torchcal.plan, torchcal.scenario, torchcal.simulate")
    assert loaded["torch"]
    assert not any(loaded[m] for m in HEAVY if m != "sympy"), loaded


def test_a_campaign_run_uses_pandas_only_among_the_heavy_libraries():
    loaded = _modules_after("import io, contextlib\nfrom torchcal.cli import main\n"
                            "with contextlib.redirect_stdout(io.StringIO()):\n"
                            "    assert main(['campaign', '--trials', '2', '--eval', 'E2']) == 0")
    assert loaded["pandas"]
    assert not any(loaded[m] for m in ("seaborn", "matplotlib", "scipy", "pytorch_kinematics")), loaded


@pytest.fixture(scope="module")
def scenario():
    from torchcal.scenario import load_scenario

    return load_scenario()


def test_run_campaign_restores_the_thread_count_and_its_numbers_do_not_depend_on_it(scenario, monkeypatch):
    import torchcal.campaign as campaign_module
    from torchcal.campaign import run_campaign
    from torchcal.scenario import CampaignConfig

    cfg = CampaignConfig(trials=3, eval_regions=("E2",))
    seen, identify = [], campaign_module.identify_with_terms

    def spy(*args, **kwargs):  # the thread count the campaign's solve runs on
        seen.append(torch.get_num_threads())
        return identify(*args, **kwargs)

    monkeypatch.setattr(campaign_module, "identify_with_terms", spy)
    n = torch.get_num_threads()
    torch.set_num_threads(3)  # more than one thread whatever the machine or OMP_NUM_THREADS: a real check
    try:
        a = run_campaign(scenario, cfg)
        assert seen == [1] and torch.get_num_threads() == 3
        with monkeypatch.context() as mp:  # restored when the campaign fails half-way, too
            mp.setattr(campaign_module, "_draw_trials", lambda *args, **kwargs: (_ for _ in ()).throw(RuntimeError("x")))
            with pytest.raises(RuntimeError):
                run_campaign(scenario, cfg)
        assert torch.get_num_threads() == 3
        torch.set_num_threads(1)
        b = run_campaign(scenario, cfg)
        assert seen == [1, 1] and torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(n)
    # both solved on one thread, in one batch layout: the same arithmetic, to the bit
    assert a.frame.equals(b.frame) and torch.equal(a.estimates, b.estimates) and a.cond_plan == b.cond_plan
    assert a.prediction.equals(b.prediction)


def test_campaign_plans_are_the_plans_planned_one_by_one(scenario, monkeypatch):
    from torchcal.campaign import campaign_plans
    from torchcal.plan import clear_plan_cache, plan_poses
    from torchcal.scenario import CampaignConfig, load_scenario

    monkeypatch.setenv("TORCHCAL_CACHE", "off")  # "one by one" must plan again, not read the disk

    sc = load_scenario()  # a fresh scenario: its own plan cache is empty
    clear_plan_cache()
    plan, evals = campaign_plans(sc, CampaignConfig(meas_region="S3", meas_volume="V1", seed=4))
    clear_plan_cache()
    for p in [plan, *evals.values()]:
        alone = plan_poses(sc.chain(), p.box, p.n, seed=p.seed, layers=sc.layers)
        assert torch.equal(p.q, alone.q) and torch.equal(p.points, alone.points)
    again, _ = campaign_plans(sc, CampaignConfig(meas_region="S3", meas_volume="V1", seed=4))
    assert again is plan  # the scenario's cache
