"""piploco: PIP-Loco (proprioceptive infinite-horizon planning for quadruped locomotion) in JAX."""

import ctypes.util as _cu
import os as _os

# Headless rendering (piploco.render): MuJoCo picks its GL backend when it is first imported.
# Choose EGL only where libEGL exists; importing mujoco with MUJOCO_GL=egl fails without it.
if "MUJOCO_GL" not in _os.environ and not _os.environ.get("DISPLAY") and _cu.find_library("EGL"):
    _os.environ["MUJOCO_GL"] = "egl"

__version__ = "0.1.0"
