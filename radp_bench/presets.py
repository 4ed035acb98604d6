"""The published settings as library functions of public parts (as optax's ``adamw`` chains public transforms).

Each returns the :class:`~radp_bench.methods.MethodConfig` of one method on one headline; ``radp eval --preset
NAME`` (:data:`PRESETS`, :func:`radp_bench.evaluate.preset`) runs both methods with their own. The numbers behind
each are in docs/results.md, with the commands that measured them.
"""

from __future__ import annotations

from dataclasses import replace

from radp_bench.guides import GraspConfig, GuideSpec
from radp_bench.methods import MethodConfig, RealtimeConfig
from radp_bench.perception import PerceptionConfig
from radp_core import SamplerConfig, StallConfig
from radp_guide import GuidanceStepConfig, JointConfig, SightConfig, headline_avoidance

__all__ = ["radp_scene", "radp_scene_realtime", "guided_dp_scene", "radp_pick", "radp_pick_wall", "guided_dp_pick",
           "radp_press", "guided_dp_press", "perceived", "radp_franka", "guided_dp_franka",
           "radp_franka_pick", "guided_dp_franka_pick", "PRESETS"]


def radp_scene() -> MethodConfig:
    """RA-DP on the Sawyer's scenes (``reach-v3``; the seventh test run, scene-v2 94.5 % strict): the headline
    avoidance with lanes of 0.3 s, a Polyak step of eta 0.25 capped at 0.3, and a slew limit of 2 cm per tick.
    Since issue #30's static-clutter work the arm term charges only beyond what the arm costs at the goal
    (``ArmConfig(beyond_goal=True)``: static-v2 validation 92.0 % against 87.3 % on 150 seeds, docs/results.md),
    and an environment whose commands stalled while its guide charges gets a step cap of 2 instead of 0.3
    (:class:`~radp_core.queue.StallConfig`: static-v2 validation 97.3 % against 92.0 %, same 150 seeds)."""
    avoid = headline_avoidance(lane=0.3)
    avoid = replace(avoid, arm=replace(avoid.arm, beyond_goal=True))
    return MethodConfig(guide=GuideSpec(avoid=avoid),
                        sampler=SamplerConfig(step=GuidanceStepConfig(eta=0.25, max_norm=0.3), max_action_change=0.02,
                                              stall=StallConfig()))


def radp_scene_realtime() -> MethodConfig:
    """RA-DP on the Sawyer's scenes when the world does not wait (issue #27's rerun, docs/results.md "Real time"):
    :func:`radp_scene` with the guidance gradient taken w.r.t. the predicted clean actions (``gradient="x0"``: no
    backward pass through the network, so a call takes ~60 % of the time and its measured delay stays at d = 2 on
    the 2-core CPU where the network gradient's is d = 3) and each call conditioned on the state predicted for
    the tick its first action executes (``RealtimeConfig(predict_state=True)``), at least 2 ticks ahead
    (``min_delay=2``: a plan back sooner is held until then; below d = 2 the policy conditioned on the measured
    tcp, which the safety filter held in front of a sphere, and stalled there in 5 % of validation episodes).
    ``compile="auto"``: a robot's batch-1 tick (and ``--run.latency measured``'s batch-1 calibration) runs
    compiled where a C++ compiler exists, 2.4x faster than eager; the evaluation's batch of 50 stays eager, where
    compiling does not pay, so its episodes are unchanged. No stall cap (``stall=None``): the x0 step stays below
    the cap, so the 150 static-v2 validation episodes at d = 2 came out the same with it."""
    base = radp_scene()
    return replace(base, sampler=replace(base.sampler, gradient="x0", compile="auto", stall=None),
                   realtime=RealtimeConfig(predict_state=True, min_delay=2))


def guided_dp_scene() -> MethodConfig:
    """Guided-DP on the Sawyer's scenes (the seventh test run, scene-v2 98.0 % strict): the same avoidance with
    lanes of 0.6 s and a Polyak step of eta 0.5 (chosen on validation for Guided-DP)."""
    return MethodConfig(guide=GuideSpec(avoid=headline_avoidance(lane=0.6)),
                        sampler=SamplerConfig(step=GuidanceStepConfig(eta=0.5)))


def radp_pick() -> MethodConfig:
    """RA-DP on the grasp-and-lift (``mw-pick-place-obstacles``, issue #30): :func:`radp_scene`'s avoidance (the
    task perceives the obstacles from depth) without its slew limit. MetaWorld's actions are position deltas and a
    gripper command in [-1, 1], not tcp targets in metres. A limit of 0.02 per tick on that action vector stops the
    gripper from closing in time: obstacle-free validation gave 14 % with it and 94 % without (docs/results.md).
    Chosen on validation (``mixed``, seeds 0-49): a Polyak step of eta 1 capped at 1 (strict 40 % against 28 % at
    0.25 / 0.3 and 20 % at 3 / 3), and the safety filter without smoothing (its low-pass of 0.92 held the hand back
    from the grasp: 6 %; without it 40 %). Then, on validation by kind (static, moving, appear, vanish; seeds 0-49
    each; docs/notebook.md "The grasp is the policy's"): the gripper's body points (the task's), the grasp left
    to the policy (:class:`~radp_bench.guides.GraspConfig`), a repulsion margin of 2.5 cm and a filter margin of
    0: mean strict 38.5 % -> 80.5 %. No stall cap: MetaWorld's delta actions do not measure motion as tcp targets
    do (:class:`~radp_core.queue.StallConfig`). No line of sight (``sight=None``): it was chosen when the delta
    guide had none."""
    base = radp_scene()
    avoid = replace(base.guide.avoid, repel=replace(base.guide.avoid.repel, margin=0.025), sight=None,
                    shield=replace(base.guide.avoid.shield, smoothing=0.0, margin=0.0))
    return replace(base, guide=replace(base.guide, avoid=avoid, grasp=GraspConfig()),
                   sampler=replace(base.sampler, max_action_change=None, stall=None,
                                   step=replace(base.sampler.step, eta=1.0, max_norm=1.0)))


def radp_pick_wall() -> MethodConfig:
    """RA-DP on MetaWorld's pick-place-wall (``pick-place-wall-v3``): :func:`radp_pick`, and when the world does not
    wait each call conditioned on the state predicted for the tick its first action executes
    (``RealtimeConfig(predict_state=True)``, through the delta tasks' ``predict_obs``). Validation seeds 50-149 at
    d = 2: 100 % against 96 %, where a gripped puck stalled in front of the wall (docs/notebook.md "pick-place-wall's
    real-time stall"). The real-time config acts only under a latency: with the simulator waiting this is
    :func:`radp_pick`."""
    return replace(radp_pick(), realtime=RealtimeConfig(predict_state=True))


def guided_dp_pick() -> MethodConfig:
    """Guided-DP on the grasp-and-lift: RA-DP's guide (:func:`radp_pick`: body points, repulsion margin, safety
    filter, grasp handling), so both methods get the same guidance, with Guided-DP's own step from the scenes
    (:func:`guided_dp_scene`: eta 0.5, no slew limit)."""
    return replace(guided_dp_scene(), guide=radp_pick().guide)


def radp_press() -> MethodConfig:
    """RA-DP on a MetaWorld press task with a wall (``button-press-wall-v3``, issue #30): :func:`radp_pick`'s setting
    without its grasp handling (nothing is grasped), with the line of sight from the planned hand positions to the
    goal (:class:`~radp_guide.recipe.SightConfig`, the scenes' default): validation seeds 0-49, 94 % strict against
    78 % without it (the hand stalled in front of the wall; docs/notebook.md "The line of sight frees the button
    press")."""
    base = radp_pick()
    avoid = replace(base.guide.avoid, sight=SightConfig())
    return replace(base, guide=replace(base.guide, grasp=None, avoid=avoid))


def guided_dp_press() -> MethodConfig:
    """Guided-DP on the press task: :func:`radp_press`'s guide with Guided-DP's own step (:func:`guided_dp_pick`)."""
    return replace(guided_dp_pick(), guide=radp_press().guide)


def perceived(setting: MethodConfig, perception: PerceptionConfig | None = None) -> MethodConfig:
    """``setting`` with its obstacles perceived from depth (:class:`~radp_bench.perception.PerceptionConfig`, its
    defaults unless given) instead of read from the environment: the guide and the safety filter take the seen
    points as small spheres; no oracle centre, radius or velocity is read (issue #30)."""
    return replace(setting, guide=replace(setting.guide, perception=perception or PerceptionConfig()))


def _franka() -> MethodConfig:
    return MethodConfig(guide=GuideSpec(avoid=None, joint=JointConfig(margin=0.03, swept=6, lead=8, servo="add"),
                                        level_weight="none"),
                        sampler=SamplerConfig(step=GuidanceStepConfig(eta=5.0), gradient="x0"))


def radp_franka() -> MethodConfig:
    """RA-DP on the Panda in joint space (``franka-reach``, the third run: static 93 %, moving 90 % strict): the
    joint-space guide with swept segments, a lead of 8 steps and the servo model added, x0 gradients, eta 5."""
    return _franka()


def guided_dp_franka() -> MethodConfig:
    """Guided-DP on the Panda: the same setting (static 98 %, moving 92 % strict in the third run)."""
    return _franka()


def _franka_pick(eta: float) -> MethodConfig:
    from radp_bench.envs.franka_pick import FRANKA_PICK_PERCEPTION

    base = _franka()
    return replace(base, guide=replace(base.guide, perception=FRANKA_PICK_PERCEPTION,
                                       grasp=GraspConfig(zone=None, anchor=True)),
                   sampler=replace(base.sampler, step=replace(base.sampler.step, eta=eta)))


def radp_franka_pick() -> MethodConfig:
    """RA-DP on the Panda's grasp-and-lift (``franka-pick``): :func:`radp_franka`'s joint-space setting on the
    obstacles' points as the task's two depth cameras see them
    (:data:`~radp_bench.envs.franka_pick.FRANKA_PICK_PERCEPTION`), the held cube guided as a sphere of the hand
    while it is carried, each collision pair charged only beyond its cost at the grasp's (then the goal's)
    configuration (``GraspConfig(zone=None, anchor=True)``), eta 2.5. Validation seeds 0-49 of the grasp-feasible
    draw: 60 % strict with ``mixed`` obstacles (48 % with the setting untuned; docs/notebook.md, "The Franka's
    grasp-and-lift, guided")."""
    return _franka_pick(2.5)


def guided_dp_franka_pick() -> MethodConfig:
    """Guided-DP on the Panda's grasp-and-lift: the same guide, eta 5 (validation seeds 0-49: 78 % strict with
    ``mixed`` obstacles)."""
    return _franka_pick(5.0)


#: name -> (task, obstacle kinds, {checkpoint kind: the method setting}) of each published headline; the
#: ``reach-wall`` ones are the scene settings unchanged, their obstacles perceived (MetaWorld's wall, issue #30);
#: ``pick-place-wall`` is the grasp-and-lift's setting on MetaWorld's wall; ``button-press-wall`` the same without
#: the grasp, with the line of sight
PRESETS = {
    "scene-v2": ("reach-v3", ("scene-v2",), {"radp": radp_scene, "dp": guided_dp_scene}),
    "presets-v2": ("reach-v3", ("none", "static-v2", "dynamic-v2", "oncoming-v2"),
                   {"radp": radp_scene, "dp": guided_dp_scene}),
    "scene-v2-realtime": ("reach-v3", ("scene-v2", "moving-v2"), {"radp": radp_scene_realtime, "dp": guided_dp_scene}),
    "pick-place": ("mw-pick-place-obstacles", ("none", "mixed"), {"radp": radp_pick, "dp": guided_dp_pick}),
    "pick-place-wall": ("pick-place-wall-v3", ("wall",), {"radp": radp_pick_wall, "dp": guided_dp_pick}),
    "button-press-wall": ("button-press-wall-v3", ("wall",), {"radp": radp_press, "dp": guided_dp_press}),
    "reach-wall": ("reach-wall-v3", ("wall",), {"radp": lambda: perceived(radp_scene()),
                                                "dp": lambda: perceived(guided_dp_scene())}),
    "reach-wall-realtime": ("reach-wall-v3", ("wall",), {"radp": lambda: perceived(radp_scene_realtime()),
                                                         "dp": lambda: perceived(guided_dp_scene())}),
    "franka": ("franka-reach", ("static", "moving"), {"radp": radp_franka, "dp": guided_dp_franka}),
    "franka-pick": ("franka-pick", ("none", "mixed"), {"radp": radp_franka_pick, "dp": guided_dp_franka_pick}),
}
