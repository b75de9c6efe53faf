"""GaussianWAM: training-time 3D Gaussian distillation for World-Action Models."""

__version__ = "0.1.0"
