"""Entry point lerobot imports for the installed ``lerobot_policy_gaussianwam``
distribution; the code lives in ``lerobot_gaussianwam``."""

import lerobot_gaussianwam  # noqa: F401
