"""nerf.exposure: shutter scaling and the learned per-channel correction, against direct
formulas, including a 1000× shutter ratio through the reweighted loss."""

import math

import torch

from nerf.exposure import ExposureCorrection, expose, shutter_scaling
from nerf.losses import reweighted_l2


def test_shutter_scaling_is_the_ratio():
    rgb = torch.rand(4, 3)
    ratio = torch.tensor([1.0, 0.5, 0.25, 1e-3])
    torch.testing.assert_close(shutter_scaling(rgb, ratio), rgb * ratio[:, None])


def test_correction_gains_and_reference():
    corr = ExposureCorrection(3, reference=0)
    with torch.no_grad():
        corr.offset.copy_(torch.tensor([[0.5, 0.5, 0.5], [-0.11, -0.07, -0.25], [0.1, 0.2, 0.3]]))
    gains = corr.gains()
    torch.testing.assert_close(gains[0], torch.ones(3))
    torch.testing.assert_close(gains[1], torch.tensor([0.89, 0.93, 0.75]))
    rgb = torch.rand(5, 3)
    ratio = torch.tensor([1.0, 0.25, 0.25, 1.0, 0.5])
    shutter = torch.tensor([0, 1, 1, 0, 2])
    torch.testing.assert_close(expose(rgb, ratio, shutter, corr), rgb * ratio[:, None] * gains[shutter])
    torch.testing.assert_close(expose(rgb, ratio), rgb * ratio[:, None])


def test_reference_offset_gets_no_effect_and_others_learn():
    corr = ExposureCorrection(2, reference=1)
    rgb = torch.rand(6, 3)
    shutter = torch.tensor([0, 1, 0, 1, 0, 1])
    out = expose(rgb, torch.ones(6), shutter, corr)
    (out - 2 * rgb).square().sum().backward()
    assert float(corr.offset.grad[1].abs().max()) == 0 and float(corr.offset.grad[0].abs().max()) > 0


def test_shutter_ratio_1000_through_the_reweighted_loss_is_finite():
    corr = ExposureCorrection(2, reference=0)
    rgb = torch.full((8, 3), 0.3, requires_grad=True)
    ratio = torch.tensor([1.0, 1e-3] * 4)
    shutter = torch.tensor([0, 1] * 4)
    pred = expose(rgb, ratio, shutter, corr)
    target = pred.detach() * 1.1 + torch.tensor([0.0, 1e-4] * 4)[:, None]
    loss = reweighted_l2(pred, target, torch.ones(8, 3))
    loss.backward()
    assert math.isfinite(float(loss.detach()))
    assert bool(torch.isfinite(rgb.grad).all()) and bool(torch.isfinite(corr.offset.grad).all())
