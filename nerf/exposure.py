"""Exposure: the shutter-ratio scaling and RawNeRF's learned per-channel correction (main
text §4.2, supplement §4.4).

Conventions: the field renders colour at the exposure of the longest shutter (the
reference). Image i has `ratio` r_i = t_i / t_max ≤ 1 and a `shutter` index into the
scene's distinct shutter speeds, the reference's index being `reference`. Colours are
(B, 3) linear, `ratio`/`shutter` (B,) per ray.
"""

import torch


def shutter_scaling(rgb, ratio):
    """rgb · t_i / t_max: the official code's fixed scaling (`rgb *= shutter / slowest`)."""
    return rgb * ratio[:, None]


class ExposureCorrection(torch.nn.Module):
    """Learned per-channel gains 1 + δ_s, one triple per distinct shutter speed s, zero
    initialised, with δ fixed to 0 for the reference shutter (the official code's
    `rgb *= 1 + offset[idx]`). Used only for scenes with more than one shutter speed."""

    def __init__(self, n_shutters: int, reference: int):
        super().__init__()
        self.offset = torch.nn.Parameter(torch.zeros(n_shutters, 3))
        learned = torch.ones(n_shutters, 1)
        learned[reference] = 0
        self.register_buffer("learned", learned)

    def gains(self):
        """(n_shutters, 3) per-channel gains; the reference row is exactly 1."""
        return 1 + self.offset * self.learned

    def forward(self, rgb, shutter):
        return rgb * self.gains()[shutter]


def expose(rgb, ratio, shutter=None, correction: ExposureCorrection | None = None):
    """The colour image i records: shutter scaling, then the learned correction when there
    is one and `shutter` is given (None: the reference's calibration, e.g. to render the
    clean scene at another exposure)."""
    rgb = shutter_scaling(rgb, ratio)
    return rgb if correction is None or shutter is None else correction(rgb, shutter)
