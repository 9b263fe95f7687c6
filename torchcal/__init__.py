"""torchcal: differentiable, batched robot kinematic calibration in PyTorch.

Model -> plan -> simulate -> identify -> evaluate::

    import torchcal as tc
    scenario = tc.load_scenario()                       # the paper's PUMA-560 standard scenario
    result = tc.run_campaign(scenario, tc.CampaignConfig(meas_region="S2", trials=100))
    result.summary()                                    # accuracy before / after / floor, mm

The names below are imported on first use (PEP 562), so ``python -m torchcal --help`` and the
command line start without loading torch until a command needs it.
"""

import sys
import types
from importlib import import_module

__version__ = "0.1.0"

_EXPORTS = {
    "builders": ("dh_chain", "export_urdf", "load_robot", "urdf_chain"),
    "campaign": ("CampaignResult", "run_campaign", "run_robot_campaign", "summarize"),
    "identifiability": ("column_scale", "extreme_scaling", "identifiability", "identifiable_parameters"),
    "identify": ("IdentificationResult", "identify"),
    "jacobian": ("pose_jacobian", "position_jacobian", "tcp_and_jacobian"),
    "kinematics": ("Chain", "Elementary", "Link", "forward_kinematics", "link_frames", "random_configurations",
                   "tcp_position"),
    "measurement_setup": ("MeasurementSetup",),
    "measurements": ("Measurements",),
    "model": ("CalibrationModel", "as_model"),
    "plan": ("Box", "Plan", "box_surface_points", "plan_poses"),
    "robots": ("PUMA560_ERROR_NAMES", "load_scenario_json", "puma560", "puma560_params", "true_errors_si"),
    "scenario": ("CampaignConfig", "Scenario", "load_scenario", "parse_model"),
    "solve": ("SolverResult", "Status", "least_squares"),
}
_WHERE = {name: module for module, names in _EXPORTS.items() for name in names}
__all__ = sorted(_WHERE)


def __getattr__(name):
    if name in _WHERE:
        value = getattr(import_module(f".{_WHERE[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'torchcal' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))


# ``identify`` and ``identifiability`` are both a function and the module that holds it; importing the
# module sets the package attribute to the module, so these two names resolve to the functions always
_SHADOWED = ("identify", "identifiability")


class _Package(types.ModuleType):
    def __getattribute__(self, name):
        if name in _SHADOWED:
            return getattr(import_module(f"{__name__}.{name}"), name)
        return super().__getattribute__(name)


sys.modules[__name__].__class__ = _Package
