"""The detour waypoint beside a still sphere in the way (issue #30's static clutter): when it is on, where it is,
which side it keeps, and that its term pulls the plan there."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from radp_guide import AvoidConfig, DetourConfig, SceneAvoidance, SphereScene, headline_avoidance

GOAL = np.array([[0.0, 0.4, 0.0]])
DEFAULT = DetourConfig()


def _avoidance(centers, radii, velocities=None, detour=DEFAULT):
    config = replace(headline_avoidance(), arm=None, detour=detour)
    c = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    v = np.zeros_like(c) if velocities is None else np.asarray(velocities, dtype=np.float64).reshape(-1, 3)
    scenes = [SphereScene(c, np.asarray(radii, dtype=np.float64), v)]
    return SceneAvoidance(config, scenes, dt=0.0125, max_speed=1.0), scenes


def _waypoint(av, scenes, ee):
    av.update(scenes, np.asarray(ee, dtype=np.float64).reshape(1, 3), GOAL)
    return av._detour.points[0, 0].double().numpy(), bool(av._detour.active[0, 0])


def test_a_sphere_on_the_way_gets_a_waypoint_on_its_orbit_on_the_end_effectors_side():
    av, scenes = _avoidance([[0.0, 0.2, 0.0]], [0.05])
    via, on = _waypoint(av, scenes, [0.04, 0.0, 0.0])  # 4 cm to +x of the way through the centre
    assert on
    assert np.linalg.norm(via - [0.0, 0.2, 0.0]) == pytest.approx(0.05 + 0.06, abs=1e-6)  # radius + clearance
    assert via[0] > 0.05 and abs(via[2]) < 1e-9  # on the +x side, where the end-effector already is
    # ahead of the end-effector's bearing from the centre, towards the goal
    bearing = np.array([0.04, -0.2, 0.0]) / np.linalg.norm([0.04, -0.2, 0.0])
    assert (via - [0.0, 0.2, 0.0]) @ [0.0, 1.0, 0.0] > 0.11 * bearing @ [0.0, 1.0, 0.0]


def test_head_on_the_side_is_kept_while_the_same_sphere_blocks():
    av, scenes = _avoidance([[0.0, 0.2, 0.0]], [0.05])
    first, _ = _waypoint(av, scenes, [0.0, 0.0, 0.0])  # exactly head-on, nothing kept: over the top
    assert first[2] > 0.01 and abs(first[0]) < 1e-6
    side, _ = _waypoint(av, scenes, [0.05, 0.02, 0.0])  # a clear offset to +x: that side
    assert side[0] > 0.05
    # nearly head-on again, now slightly to -x and below: the +x side kept for this sphere holds
    again, on = _waypoint(av, scenes, [-0.003, 0.03, -0.002])
    assert on and again[0] > 0.05
    # a new guide keeps nothing: the same position, head-on, goes over the top
    av2, scenes2 = _avoidance([[0.0, 0.2, 0.0]], [0.05])
    fresh, _ = _waypoint(av2, scenes2, [-0.003, 0.03, -0.002])
    assert fresh[2] > 0.05 and abs(fresh[0]) < 0.02


@pytest.mark.parametrize("case, centers, radii, velocities", [
    ("beside the way", [[0.2, 0.2, 0.0]], [0.05], None),
    ("behind the end-effector", [[0.0, -0.2, 0.0]], [0.05], None),
    ("beyond the goal", [[0.0, 0.7, 0.0]], [0.05], None),
    ("moving", [[0.0, 0.2, 0.0]], [0.05], [[0.3, 0.0, 0.0]]),
])
def test_no_waypoint_where_no_still_sphere_blocks(case, centers, radii, velocities):
    av, scenes = _avoidance(centers, radii, velocities)
    _, on = _waypoint(av, scenes, [0.0, 0.0, 0.0])
    assert not on, case
    plan = torch.zeros(1, 16, 3)
    assert float(av._detour(plan)) == 0.0


def test_the_nearest_of_two_blocking_spheres_gets_it_and_padding_never_does():
    av, scenes = _avoidance([[0.0, 0.3, 0.0], [0.0, 0.15, 0.01]], [0.04, 0.04])
    via, on = _waypoint(av, scenes, [0.0, 0.0, 0.0])
    assert on and np.linalg.norm(via - [0.0, 0.15, 0.01]) == pytest.approx(0.10, abs=1e-6)


def test_its_term_pulls_the_plan_towards_the_waypoint():
    av, scenes = _avoidance([[0.0, 0.2, 0.0]], [0.05])
    via, _ = _waypoint(av, scenes, [0.04, 0.0, 0.0])
    plan = torch.linspace(0, 1, 16)[:, None] * torch.tensor([0.0, 0.4, 0.0])  # straight through the sphere
    plan = plan[None].clone().requires_grad_(True)
    (g,) = torch.autograd.grad(av._detour(plan).sum(), plan)
    h = int(torch.linalg.norm(plan[0].detach() - torch.tensor(via, dtype=torch.float32), dim=-1).argmin())
    step = -g[0, h].double().numpy()  # descent moves the nearest planned point ...
    to_via = via - plan[0, h].detach().double().numpy()
    assert step @ to_via / (np.linalg.norm(step) * np.linalg.norm(to_via)) > 0.99  # ... straight at the waypoint
    # and with the waypoint reached (within tol) the term costs nothing
    reached = plan.detach().clone()
    reached[0, h] = torch.tensor(via, dtype=torch.float32)
    assert float(av._detour(reached)) == pytest.approx(0.0, abs=1e-6)


def test_off_by_default_and_bad_values_are_named():
    assert AvoidConfig().detour is None and headline_avoidance().detour is None
    av, _ = _avoidance([[0.0, 0.2, 0.0]], [0.05], detour=None)
    assert av._detour is None and "detour" not in {leaf.name for leaf in av.term.leaves()}
    for kw, match in [({"clearance": 0.0}, "DetourConfig.clearance"), ({"weight": -1.0}, "DetourConfig.weight"),
                      ({"tol": -0.01}, "DetourConfig.tol"), ({"still_speed": 0.0}, "DetourConfig.still_speed")]:
        with pytest.raises(ValueError, match=match):
            DetourConfig(**kw)
    with pytest.raises(ValueError, match="AvoidConfig.detour must be a DetourConfig"):
        AvoidConfig(detour={"weight": 1.0})
