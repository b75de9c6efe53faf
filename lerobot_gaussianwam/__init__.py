"""GaussianWAM: training-time 3D Gaussian distillation for World-Action Models."""

__version__ = "0.1.0"

from . import policies  # noqa: E402,F401  (registers the policy types with LeRobot)
from . import envs  # noqa: E402,F401  (LIBERO offline set-up, --env.type=libero_perturbed)
