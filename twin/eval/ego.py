"""``twin eval ego``: ego speed and yaw rate from the images against KITTI odometry poses
(implemented beside the motion evaluation, :mod:`twin.eval.motion`)."""

from .motion import EGO_HELP as HELP
from .motion import add_ego_arguments as add_arguments
from .motion import run_ego as run

__all__ = ["HELP", "add_arguments", "run"]
