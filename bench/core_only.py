"""Run a script or module with the Gaussian core importable where lerobot is not installed.

    python bench/core_only.py SCRIPT [ARGS ...]
    python bench/core_only.py -m MODULE [ARGS ...]

``import lerobot_gaussianwam`` registers the plugin's LeRobot policies and so imports
lerobot (and through it av, datasets, diffusers); the Gaussian core under it
(``gaussian_field``, ``config_errors``) needs only PyTorch. GPU images often hold PyTorch
and little else: this makes ``lerobot_gaussianwam`` a bare package (its ``__init__`` not
run) so that the renderer's checks and benchmarks run there with only gsplat added
(bench/cuda_check.sh).
"""

import runpy
import sys
import types
from pathlib import Path

package = types.ModuleType("lerobot_gaussianwam")
package.__path__ = [str(Path(__file__).resolve().parents[1] / "lerobot_gaussianwam")]
sys.modules["lerobot_gaussianwam"] = package

if len(sys.argv) > 2 and sys.argv[1] == "-m":
    sys.argv = sys.argv[2:]
    runpy.run_module(sys.argv[0], run_name="__main__", alter_sys=True)
elif len(sys.argv) > 1:
    sys.argv = sys.argv[1:]
    sys.path.insert(0, str(Path(sys.argv[0]).resolve().parent))
    runpy.run_path(sys.argv[0], run_name="__main__")
else:
    sys.exit(__doc__)
