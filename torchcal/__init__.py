"""torchcal: differentiable, batched robot kinematic calibration in PyTorch.

Model -> plan -> simulate -> identify -> evaluate::

    import torchcal as tc
    scenario = tc.load_scenario()                       # the paper's PUMA-560 standard scenario
    result = tc.run_campaign(scenario, tc.CampaignConfig(meas_region="S2", trials=100))
    result.summary()                                    # accuracy before / after / floor, mm
"""

from .builders import dh_chain, export_urdf, load_robot, urdf_chain
from .campaign import CampaignResult, run_campaign, run_robot_campaign, summarize
from .identifiability import column_scale, extreme_scaling, identifiability, identifiable_parameters
from .identify import IdentificationResult, identify
from .jacobian import pose_jacobian, position_jacobian, tcp_and_jacobian
from .kinematics import Chain, Elementary, Link, forward_kinematics, link_frames, random_configurations, tcp_position
from .measurement_setup import MeasurementSetup
from .measurements import Measurements
from .model import CalibrationModel, as_model
from .plan import Box, Plan, box_surface_points, plan_poses
from .robots import PUMA560_ERROR_NAMES, load_scenario_json, puma560, puma560_params, true_errors_si
from .scenario import CampaignConfig, Scenario, load_scenario, parse_model
from .solve import SolverResult, Status, least_squares

__version__ = "0.1.0"
