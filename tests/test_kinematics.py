import contextlib

import mujoco
import numpy as np
import pytest
import torch

from radp_guide import JointCollision, Repel, Spheres
from radp_guide.kinematics import SAWYER_FRAMES, ForwardKinematics, sawyer_chain, sawyer_mjcf


@pytest.fixture(scope="module")
def mj():
    xml, folder = sawyer_mjcf()
    with contextlib.chdir(folder):
        model = mujoco.MjModel.from_xml_string(xml)
    return model, mujoco.MjData(model)


def test_fk_matches_mujoco_body_positions_float64(mj):
    model, data = mj
    fk = ForwardKinematics(sawyer_chain(torch.float64))
    rng = np.random.default_rng(0)
    jids = [model.joint(n).id for n in fk.joints]
    lo, hi = model.jnt_range[jids, 0], model.jnt_range[jids, 1]
    qs = rng.uniform(lo, hi, size=(5, 7))
    pos = fk.positions(torch.tensor(qs).view(5, 1, 7), SAWYER_FRAMES)
    for i, q in enumerate(qs):
        data.qpos[:] = 0
        data.qpos[[model.jnt_qposadr[j] for j in jids]] = q
        mujoco.mj_kinematics(model, data)
        for f, name in enumerate(SAWYER_FRAMES):
            np.testing.assert_allclose(pos[i, 0, f].numpy(), data.body(name).xpos, atol=1e-6, rtol=0)


def test_fk_gradcheck_and_through_combinator():
    fk = ForwardKinematics(sawyer_chain(torch.float64))
    q = (torch.rand(1, 2, 7, dtype=torch.float64) * 0.5).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: fk(x), (q,), eps=1e-6, atol=1e-5)
    hand = fk(q.detach())[0, 0]
    repel = Repel(Spheres((hand + torch.tensor([0.03, 0.0, 0.0], dtype=torch.float64)).unsqueeze(0),
                          torch.tensor([0.05], dtype=torch.float64)), margin=0.05).through(fk)
    assert repel.dim == 7
    assert float(repel(q.detach())) > 0
    assert torch.autograd.gradcheck(lambda x: repel(x), (q,), eps=1e-6, atol=1e-5)
    with pytest.raises(ValueError, match=r"D=7"):
        repel(torch.zeros(1, 2, 3, dtype=torch.float64))


def test_joint_collision_penalises_any_link_and_is_differentiable():
    fk = ForwardKinematics(sawyer_chain(torch.float64))
    q = torch.zeros(1, 1, 7, dtype=torch.float64)
    elbow = fk.positions(q, ("right_l3",))[0, 0, 0]
    near = JointCollision(Spheres(elbow.unsqueeze(0), torch.tensor([0.05], dtype=torch.float64)), fk=fk)
    far = JointCollision(Spheres(torch.tensor([[2.0, 2.0, 2.0]], dtype=torch.float64),
                                 torch.tensor([0.05], dtype=torch.float64)), fk=fk)
    assert float(near(q)) > 0 and float(far(q)) == 0
    qq = (torch.rand(1, 2, 7, dtype=torch.float64) * 0.3).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: near(x), (qq,), eps=1e-6, atol=1e-5)
    with pytest.raises(ValueError, match="not a frame"):
        ForwardKinematics(sawyer_chain(torch.float64), link="gripper")
