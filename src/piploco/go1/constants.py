"""Go1 constants: joint order, nominal pose, limits and control gains.

Numbers come from `go1_facts.json` (Unitree's published model data) and HIMLoco's simulation
defaults (its Go1 config). Joint order everywhere in piploco is the MJCF order: FR, FL, RR, RL legs,
each (hip, thigh, calf).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

FACTS_PATH = Path(__file__).with_name("go1_facts.json")
FACTS: dict = json.loads(FACTS_PATH.read_text())

LEGS = ("FR", "FL", "RR", "RL")
JOINT_NAMES = tuple(j["name"] for j in FACTS["joints"] if j["type"] == "hinge")
NUM_JOINTS = len(JOINT_NAMES)  # 12
FOOT_GEOMS = LEGS  # foot sphere geoms are named after their leg
FOOT_RADIUS = float(FACTS["foot_sphere"]["radius"])

JOINT_RANGE = np.array([j["range"] for j in FACTS["joints"] if j["type"] == "hinge"], np.float32)
TORQUE_LIMIT = np.array([FACTS["actuator_torque_limits"][n][1] for n in JOINT_NAMES], np.float32)

# HIMLoco nominal pose (hip, thigh, calf); left hips +0.1 move the foot outward.
_NOMINAL_LEG = {
    "FR": (-0.1, 0.8, -1.5),
    "FL": (0.1, 0.8, -1.5),
    "RR": (-0.1, 1.0, -1.5),
    "RL": (0.1, 1.0, -1.5),
}
NOMINAL_Q = np.array([v for leg in LEGS for v in _NOMINAL_LEG[leg]], np.float32)
START_HEIGHT = 0.42
TRUNK_BOX_HALF = (0.125, 0.098, 0.058)
"""Half sizes (m) of the trunk's collision box: the `full` model's trunk geom and the `trunk` termination's proxy."""
TOTAL_MASS = float(FACTS["total_mass"])

# The barrier reward's 'data' bounds of q - q_nominal, fitted from a trained policy's walking by
# experiments/fit_barrier_bounds.py (the file records the command and checkpoint).
BARRIER_BOUNDS_PATH = Path(__file__).with_name("barrier_bounds.json")
_BARRIER_FIT: dict = json.loads(BARRIER_BOUNDS_PATH.read_text())
BARRIER_DATA_BOUNDS = (np.array(_BARRIER_FIT["low"], np.float32), np.array(_BARRIER_FIT["high"], np.float32))
