import pytest

from lerobot_gaussianwam.config_errors import ConfigError
from lerobot_gaussianwam.gaussian_field.config import (
    FitLossConfig,
    FitOptimConfig,
    GeometryMaskConfig,
    RenderConfig,
    FitConfig,
)


def test_defaults_are_the_papers_values():
    config = FitConfig()
    assert (config.grid_size, config.feature_dim, config.optim.steps, config.tau_alpha) == (14, 64, 50, 1e-4)
    assert config.optim.optimize_features is False and config.compile is False


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"grid_size": 0}, r"^grid_size must be an integer >= 1, got 0$"),
        ({"init_opacity": 1.0}, r"^init_opacity must be a finite number > 0 and < 1, got 1.0$"),
        ({"tau_alpha": -1.0}, r"^tau_alpha must be a finite number >= 0 and < 1, got -1.0$"),
        ({"init_scale": 0.0}, r"^init_scale must be a finite number > 0, got 0.0$"),
        ({"init_thickness": float("nan")}, r"^init_thickness must be a finite number > 0, got nan$"),
    ],
)
def test_bad_values_are_refused(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        FitConfig(**kwargs)


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: FitOptimConfig(steps=-1), r"^optim.steps must be an integer >= 0, got -1$"),
        (lambda: FitOptimConfig(lr_center=float("nan")), r"^optim.lr_center must be a finite number >= 0, got nan$"),
        (lambda: FitLossConfig(lambda_cov=float("inf")), r"^loss.lambda_cov must be a finite number >= 0, got inf$"),
        (
            lambda: GeometryMaskConfig(quantile=1.5),
            r"^geometry.quantile must be a finite number >= 0 and <= 1, got 1.5$",
        ),
        (lambda: GeometryMaskConfig(mode="median"), r"^geometry.mode must be 'absolute' or 'quantile', got 'median'$"),
        (lambda: RenderConfig(alpha_max=1.0), r"^render.alpha_max must be a finite number > 0 and < 1, got 1.0$"),
        (lambda: RenderConfig(near_plane=0.0), r"^render.near_plane must be a finite number > 0, got 0.0$"),
    ],
)
def test_bad_values_of_the_fit_are_refused(make, message):
    with pytest.raises(ConfigError, match=message):
        make()
