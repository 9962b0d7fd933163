"""Whole views from a trained model: every pixel centre of one camera, rendered in chunks.

Conventions as `nerf.rays`: `cameras` holds N cameras of one size; views are H×W×3.
"""

import torch

from nerf.rays import pixel_centres, pixel_rays


def view_rays(cameras, index: int):
    """World rays (origins, dirs), each H·W×3, through the pixel centres of camera `index`."""
    hw = cameras.height * cameras.width
    image, u, v = pixel_centres(cameras, torch.arange(hw) + index * hw)
    return pixel_rays(cameras, image, u, v)


def render_view(model, cameras, index: int, ratio=None, shutter=None, chunk: int = 8192, outputs=("rgb",)):
    """Render camera `index`: H×W×3 float32 numpy colour (or a dict of `outputs` when several),
    at the exposure `ratio`/`shutter` of that view (None: the reference exposure)."""
    origins, dirs = view_rays(cameras, index)
    n = len(origins)
    r = None if ratio is None else torch.full((n,), float(ratio))
    s = None if shutter is None else torch.full((n,), int(shutter), dtype=torch.long)
    out = model.render_chunks(origins, dirs, r, s, chunk=chunk)
    shaped = {k: out[k].reshape(cameras.height, cameras.width, -1).squeeze(-1).cpu().numpy() for k in outputs}
    return shaped["rgb"] if outputs == ("rgb",) else shaped
