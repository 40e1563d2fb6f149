"""piploco: PIP-Loco (proprioceptive infinite-horizon planning for quadruped locomotion) in JAX."""

import os as _os

# Headless rendering (piploco.render): MuJoCo picks its GL backend when it is first imported.
if "MUJOCO_GL" not in _os.environ and not _os.environ.get("DISPLAY"):
    _os.environ["MUJOCO_GL"] = "egl"

__version__ = "0.1.0"
