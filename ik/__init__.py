"""CCD inverse kinematics for the legs of generated transitions (numpy; the sweeps compiled
with the ``jit`` extra, :mod:`dmin.ik.fast_ccd`).

``ccd`` solves chains toward world targets; ``contacts`` flags planted feet; ``fix_legs`` is the
step the service and the benchmark run on a generated transition.
"""

from dmin.ik.ccd import ccd
from dmin.ik.contacts import CONTACT_SPEED, FOOT_HEIGHT, TOE_HEIGHT, contacts, horizontal_speed
from dmin.ik.fix import BANDAI_LEGS, LegChains, fix_legs, joint_positions

__all__ = [
    "BANDAI_LEGS",
    "CONTACT_SPEED",
    "FOOT_HEIGHT",
    "TOE_HEIGHT",
    "LegChains",
    "ccd",
    "contacts",
    "fix_legs",
    "horizontal_speed",
    "joint_positions",
]
