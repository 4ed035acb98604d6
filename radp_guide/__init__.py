"""radp_guide: composable differentiable guidance constraints and the guidance step.

Depends on torch (and pytorch-kinematics / python-fcl for the arm); never imports radp_core or radp_bench.
"""

from radp_guide.recipe import (
    ArmConfig,
    AvoidConfig,
    JointConfig,
    RepelConfig,
    SceneAvoidance,
    ShieldConfig,
    SightConfig,
    SmoothConfig,
    headline_avoidance,
)
from radp_guide.scene import ArmLinearization, SphereScene
from radp_guide.shield import SafetyFilter
from radp_guide.step import GuidanceStepConfig, StepResult, guidance_step
from radp_guide.terms import (  # the terms, by concern: algebra, geometry, obstacles, motion, targets
    AccelLimit,
    ArmRepel,
    IntegrateDeltas,
    JointLimits,
    Leading,
    LinearizedArm,
    MatchPrefix,
    Repel,
    RepelBoxes,
    RepelCapsules,
    RepelPath,
    RepelPoints,
    RepelSwept,
    Scaled,
    ServoModel,
    SpeedLimit,
    Spheres,
    Sum,
    Term,
    Through,
    Tiled,
    Waypoint,
    WorkspaceBox,
    dls_gains,
    motion_dof_gains,
    prefix_weights,
)


def __getattr__(name):  # FK pulls in pytorch-kinematics and MetaWorld's assets: import it on first use
    if name in ("ForwardKinematics", "JointCollision", "LinkSpheres", "sawyer_chain"):
        from radp_guide import kinematics

        return getattr(kinematics, name)
    raise AttributeError(name)


__all__ = [
    "ArmConfig", "ArmLinearization", "AvoidConfig", "JointConfig", "RepelConfig", "SceneAvoidance", "ShieldConfig",
    "SightConfig", "SmoothConfig", "SphereScene", "headline_avoidance",
    "AccelLimit", "ArmRepel", "LinearizedArm", "dls_gains", "motion_dof_gains",
    "ForwardKinematics", "GuidanceStepConfig", "JointCollision", "JointLimits", "LinkSpheres", "MatchPrefix", "Repel",
    "RepelPath", "RepelPoints", "RepelBoxes", "RepelCapsules", "IntegrateDeltas", "Leading",
    "RepelSwept",
    "SafetyFilter", "Scaled", "ServoModel",
    "Spheres", "SpeedLimit", "StepResult", "Sum", "Term", "Through", "Tiled", "Waypoint", "WorkspaceBox",
    "guidance_step", "prefix_weights", "sawyer_chain",
]
