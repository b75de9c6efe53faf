import pytest

from lerobot_gaussianwam.config_errors import ConfigError
from lerobot_gaussianwam.gaussian_field.config import FitOptimConfig, TeacherConfig


def test_defaults_are_the_papers_values():
    config = TeacherConfig()
    assert (config.grid_size, config.feature_dim, config.optim.steps, config.tau_alpha) == (14, 64, 50, 1e-4)
    assert config.optim.optimize_features is False and config.compile is False


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"grid_size": 0}, "grid_size must be >= 1"),
        ({"init_opacity": 1.0}, r"init_opacity must be in \(0, 1\)"),
        ({"tau_alpha": -1.0}, r"tau_alpha must be in \[0, 1\)"),
        ({"optim": FitOptimConfig(steps=-1)}, "optim.steps must be >= 0"),
        ({"init_scale": 0.0}, "init_scale must be positive"),
    ],
)
def test_bad_values_are_refused(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        TeacherConfig(**kwargs)
