from .configuration_gaussianwam_cosmos import GaussianWamCosmosConfig

__all__ = ["GaussianWamCosmosConfig"]
