"""``device`` means one thing everywhere: strings, torch devices and Warp devices, through ``mgwarp.warp_device``."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import warp as wp

import mgwarp
from mgwarp.ik import IKSolver
from mgwarp.kinematics import Kinematics


def _forms(device: str) -> list:
    return [device, torch.device(device), wp.get_device(device)]


def test_warp_device_accepts_strings_torch_and_warp_devices(device):
    for form in _forms(device):
        assert mgwarp.warp_device(form) == device, form
    if device == "cuda:0":
        assert mgwarp.warp_device(torch.device("cuda")) == "cuda:0"


def test_warp_device_names_an_unknown_device():
    with pytest.raises(ValueError, match="device 'tpu:3' is not available here"):
        mgwarp.warp_device("tpu:3")
    if not wp.is_cuda_available():
        with pytest.raises(ValueError, match="device 'cuda:0' is not available here"):
            mgwarp.warp_device(torch.device("cuda:0"))


def test_public_classes_take_every_device_form(robot, skin, device):
    """Robot, Skin, Kinematics and IKSolver built from each form of one device give the same device and results."""
    q = robot.sample_q(2, seed=1)
    ref = Kinematics(robot, skin, device=device).points(q)
    for form in _forms(device):
        assert str(robot.model(form).device) == device
        assert str(skin.arrays(form)[0].device) == device
        kin = Kinematics(robot, skin, device=form)
        assert kin.device == device
        np.testing.assert_array_equal(kin.points(q), ref)
        assert str(IKSolver(robot, skin, [0], batch=2, device=form).device) == device
