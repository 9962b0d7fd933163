"""Pure-torch functions compiled into fused CPU loops by TorchInductor, eager elsewhere."""

import os

import torch


class CpuCompiled:
    """`fn` compiled by TorchInductor when its first argument is a CPU tensor (fused loops;
    dynamic shapes, parameters' included, so that a grown grid does not compile it again;
    compiled once per process); eager on other devices, and when compilation is
    unavailable (no C++ compiler) or disabled (`NERF_COMPILE=0`)."""

    def __init__(self, fn):
        self.fn, self.compiled = fn, None
        self.enabled = os.environ.get("NERF_COMPILE", "1") != "0"

    def __call__(self, *args):
        if not (self.enabled and args[0].device.type == "cpu"):
            return self.fn(*args)
        if self.compiled is None:
            self.compiled = torch.compile(self.fn, dynamic=True)
        try:
            with torch._dynamo.config.patch(force_parameter_static_shapes=False):  # grids grow
                return self.compiled(*args)
        except Exception:  # no C++ compiler, or an unsupported platform: stay correct, lose speed
            self.enabled = False
            return self.fn(*args)
