"""Whole views from a trained model: every pixel centre of one camera, rendered in chunks.

Conventions as `nerf.rays`: `cameras` holds N cameras of one size; views are H×W×3 (colour)
or H×W (opacity, depth). Rays are generated chunk by chunk, so memory beyond the output
images is bounded by `chunk` at any image size. `depth` from `render_image` is in the ray
space's own units (`space.depth`: reference-camera z-depth in NDC, distance along the ray
for contracted 360° scenes); `render_view` keeps the model's normalised ray parameter u.
"""

import torch

from nerf.rays import Cameras, pixel_centres, pixel_rays


def view_rays(cameras, index: int, pixels=None):
    """World rays (origins, dirs), each P×3, through the pixel centres of camera `index`
    (`pixels`: flat row-major pixel indices; default all H·W)."""
    hw = cameras.height * cameras.width
    if pixels is None:
        pixels = torch.arange(hw)
    image, u, v = pixel_centres(cameras, pixels + index * hw)
    return pixel_rays(cameras, image, u, v)


def resize_cameras(cameras: Cameras, width: int, height: int) -> Cameras:
    """The same cameras at another image size (intrinsics scaled; distortion unchanged)."""
    sx, sy = width / cameras.width, height / cameras.height
    intrinsics = cameras.intrinsics * torch.tensor([sx, sy, sx, sy])
    return Cameras(cameras.c2w, intrinsics, cameras.distortion, int(width), int(height))


def render_image(
    model, cameras, index: int, ratio=None, shutter=None, chunk: int = 8192, depth_in_u: bool = False
) -> dict:
    """Render camera `index` chunk by chunk: dict of float32 numpy `rgb` H×W×3, `opacity`
    H×W and `depth` H×W (space units, or u with `depth_in_u`), at the exposure
    `ratio`/`shutter` (None: the reference exposure)."""
    h, w = cameras.height, cameras.width
    rgb = torch.empty(h * w, 3)
    opacity = torch.empty(h * w)
    depth = torch.empty(h * w)
    for start in range(0, h * w, chunk):
        pixels = torch.arange(start, min(start + chunk, h * w))
        origins, dirs = view_rays(cameras, index, pixels)
        n = len(pixels)
        r = None if ratio is None else torch.full((n,), float(ratio))
        s = None if shutter is None else torch.full((n,), int(shutter), dtype=torch.long)
        out = model.render_chunks(origins, dirs, r, s, chunk=chunk)
        rgb[pixels], opacity[pixels] = out["rgb"].cpu(), out["opacity"].cpu()
        u = out["depth"].cpu()
        if not depth_in_u:
            with torch.no_grad():
                u = model.space.depth(model.space.prepare(origins, dirs), u)
        depth[pixels] = u
    return {
        "rgb": rgb.reshape(h, w, 3).numpy(),
        "opacity": opacity.reshape(h, w).numpy(),
        "depth": depth.reshape(h, w).numpy(),
    }


def render_view(model, cameras, index: int, ratio=None, shutter=None, chunk: int = 8192, outputs=("rgb",)):
    """Render camera `index`: H×W×3 float32 numpy colour (or a dict of `outputs` when several),
    at the exposure `ratio`/`shutter` of that view (None: the reference exposure)."""
    shaped = render_image(model, cameras, index, ratio, shutter, chunk, depth_in_u=True)
    return shaped["rgb"] if outputs == ("rgb",) else {k: shaped[k] for k in outputs}
