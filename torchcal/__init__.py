"""torchcal: differentiable, batched robot kinematic calibration in PyTorch."""
from .kinematics import Chain, Elementary, Link, forward_kinematics, tcp_position, link_frames
from .robots import puma560, puma560_params, PUMA560_ERROR_NAMES, true_errors_si, load_scenario_json
from .jacobian import position_jacobian, pose_jacobian, tcp_and_jacobian

__version__ = "0.1.0"
