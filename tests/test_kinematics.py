"""Forward kinematics (pipelines.geometry.kinematics) against pytorch-kinematics, the oracle, and analytic cases."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import pytorch_kinematics as pk
import torch
from conftest import SAMPLE
from test_dataset import ASSEMBLY

from pipelines.geometry.hand_model import UrdfHand
from pipelines.geometry.kinematics import joint_motion
from pipelines.synthetic.dexterous import dexterous_hand_urdf

HANDS = {
    "sample": SAMPLE / "hand" / "hand.urdf",
    "rm75-inspire-right": ASSEMBLY / "rm75_inspire_right_hand.urdf",
    "rm75-inspire-left": ASSEMBLY / "rm75_inspire_left_hand.urdf",
}


def _hand(name: str, tmp_path: Path) -> Path:
    if name == "dexterous":
        path = tmp_path / "dexterous.urdf"
        path.write_text(dexterous_hand_urdf())
        return path
    if not HANDS[name].is_file():
        pytest.skip("../shared assets absent")
    return HANDS[name]


@pytest.mark.parametrize("name", ["sample", "dexterous", "rm75-inspire-right", "rm75-inspire-left"])
def test_link_poses_match_pytorch_kinematics(name: str, tmp_path: Path) -> None:
    path = _hand(name, tmp_path)
    hand = UrdfHand(path)
    chain = pk.build_chain_from_urdf(path.read_bytes()).to(dtype=torch.float64)
    assert hand.chain_joints == chain.get_joint_parameter_names()  # the same column order
    q = np.random.default_rng(3).uniform(-1.5, 1.5, (7, len(hand.actuated)))
    poses = hand.link_poses(hand.actuated, q, hand.link_names)
    ref = chain.forward_kinematics(torch.as_tensor(hand.joint_values(hand.actuated, q)))
    for k, link in enumerate(hand.link_names):
        # pytorch-kinematics parses origins in float32: agreement to its precision
        np.testing.assert_allclose(poses[:, k], ref[link].get_matrix().numpy(), atol=2e-6)


def test_joint_motion_is_the_rotation_or_translation_it_names() -> None:
    axis = np.array([[0.0, 0.0, 1.0], [0.0, 0.6, 0.8], [1.0, 0.0, 0.0]])
    M = joint_motion(axis, np.array([1, 2, 0]), np.array([[np.pi / 2, 0.5, 7.0]]))[0]
    np.testing.assert_allclose(M[0, :3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)  # z by 90 degrees
    np.testing.assert_allclose(M[1], np.r_[np.c_[np.eye(3), [0, 0.3, 0.4]], [[0, 0, 0, 1]]], atol=1e-15)
    np.testing.assert_array_equal(M[2], np.eye(4))  # fixed: the value is ignored
    rot = joint_motion(np.array([[0.0, 0.6, 0.8]]), np.array([1]), np.array([[0.7]]))[0, 0, :3, :3]
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-15)
    np.testing.assert_allclose(rot @ [0.0, 0.6, 0.8], [0.0, 0.6, 0.8], atol=1e-15)  # the axis stays put
