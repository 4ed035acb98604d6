"""All guidance terms in one namespace (kept for ``from radp_guide.terms import ...``).

The code lives by concern: the algebra in :mod:`radp_guide.algebra`, spheres and distances in
:mod:`radp_guide.geometry`, obstacle terms in :mod:`radp_guide.obstacles`, speed and acceleration limits in
:mod:`radp_guide.motion`, waypoints, the workspace box and the prefix match in :mod:`radp_guide.targets`,
whole-arm repulsion in :mod:`radp_guide.arm`, point sets, boxes and capsules in :mod:`radp_guide.shapes`.
"""

from radp_guide.algebra import Scaled, Sum, Term, Through, Tiled, Weight
from radp_guide.arm import ArmRepel, LinearizedArm, dls_gains, motion_dof_gains
from radp_guide.geometry import Spheres
from radp_guide.motion import AccelLimit, IntegrateDeltas, Leading, ServoModel, SpeedLimit
from radp_guide.obstacles import Repel, RepelPath, RepelSwept, SphereCost
from radp_guide.shapes import RepelBoxes, RepelCapsules, RepelPoints
from radp_guide.targets import JointLimits, MatchPrefix, Waypoint, WorkspaceBox, prefix_weights

__all__ = [
    "Term", "Sum", "Scaled", "Spheres", "SphereCost", "Repel", "RepelPath", "RepelSwept", "Waypoint", "SpeedLimit",
    "AccelLimit", "WorkspaceBox", "Through", "Weight", "ArmRepel", "LinearizedArm", "dls_gains", "Tiled",
    "motion_dof_gains", "JointLimits", "MatchPrefix", "prefix_weights", "ServoModel", "RepelPoints", "RepelBoxes",
    "RepelCapsules",
    "IntegrateDeltas",
    "Leading",
]
