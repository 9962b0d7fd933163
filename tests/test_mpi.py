"""Synthetic defocus (Algorithm 1) against direct per-pixel formulas."""

import numpy as np
import pytest
import torch

from nerf.mpi import defocus, disc_kernel, fft_convolve, focus_index, plane_depths, translate_bilinear


def random_mpi(n=5, h=12, w=14, seed=0):
    g = torch.Generator().manual_seed(seed)
    colour = torch.rand((n, h, w, 3), generator=g) * 4  # HDR
    alpha = torch.rand((n, h, w), generator=g) * 0.8
    alpha[0] = 1.0  # an opaque back plane
    return colour, alpha


def reference_defocus(colour, alpha, i_focus, delta_r, delta_d):
    """Algorithm 1 pixel by pixel: direct convolution sums and explicit bilinear taps."""
    c, a = colour.double().numpy(), alpha.double().numpy()
    n, h, w = a.shape
    out = np.zeros((h, w, 3))
    for i in range(n):
        k = disc_kernel(delta_r * abs(i - i_focus)).double().numpy()
        r = k.shape[0] // 2
        rgba = np.concatenate([c[i] * a[i][..., None], a[i][..., None]], -1)

        def blurred(y, x):
            if not (0 <= y < h and 0 <= x < w):
                return np.zeros(4)
            acc = np.zeros(4)
            for ky in range(-r, r + 1):
                for kx in range(-r, r + 1):
                    if 0 <= y - ky < h and 0 <= x - kx < w:
                        acc += k[ky + r, kx + r] * rgba[y - ky, x - kx]
            return acc

        dx, dy = delta_d[0] * i, delta_d[1] * i
        layer = np.zeros((h, w, 4))
        for y in range(h):
            for x in range(w):
                sx, sy = x - dx, y - dy
                x0, y0 = int(np.floor(sx)), int(np.floor(sy))
                fx, fy = sx - x0, sy - y0
                layer[y, x] = (
                    (1 - fx) * (1 - fy) * blurred(y0, x0)
                    + fx * (1 - fy) * blurred(y0, x0 + 1)
                    + (1 - fx) * fy * blurred(y0 + 1, x0)
                    + fx * fy * blurred(y0 + 1, x0 + 1)
                )
        out = layer[..., :3] + (1 - layer[..., 3:]) * out
    return out


@pytest.mark.parametrize(
    "i_focus,delta_r,delta_d", [(2, 1.3, (0.0, 0.0)), (0.5, 0.8, (0.7, -0.4)), (4, 0.0, (1.0, 0.0))]
)
def test_defocus_matches_per_pixel_reference(i_focus, delta_r, delta_d):
    colour, alpha = random_mpi()
    got = defocus(colour, alpha, i_focus, delta_r, delta_d).numpy()
    np.testing.assert_allclose(got, reference_defocus(colour, alpha, i_focus, delta_r, delta_d), atol=2e-4)


def test_zero_aperture_and_shift_is_over_compositing():
    colour, alpha = random_mpi(seed=1)
    over = torch.zeros(colour.shape[1:])
    for i in range(colour.shape[0]):
        over = colour[i] * alpha[i][..., None] + (1 - alpha[i][..., None]) * over
    torch.testing.assert_close(defocus(colour, alpha, 2, 0.0), over)


def test_in_focus_plane_stays_sharp():
    colour, alpha = random_mpi(seed=2)
    alpha[3] = 1.0  # an opaque in-focus plane hides everything behind it
    alpha[4] = 0.0
    out = defocus(colour, alpha, i_focus=3, delta_r=2.0)
    torch.testing.assert_close(out, colour[3])
    # and the blurred result differs from it when the focus is elsewhere
    assert (defocus(colour, alpha, i_focus=0, delta_r=2.0) - colour[3]).abs().max() > 0.1


def test_blur_conserves_energy():
    colour = torch.zeros((2, 40, 40, 3))
    alpha = torch.zeros((2, 40, 40))
    colour[1, 18:22, 17:23] = torch.tensor([5.0, 1.0, 0.25])
    alpha[1, 18:22, 17:23] = 0.6
    for r in (0.0, 1.0, 3.7, 7.0):
        out = defocus(colour, alpha, i_focus=0, delta_r=r)
        assert float(out.sum()) == pytest.approx(float((colour[1] * alpha[1][..., None]).sum()), rel=1e-5)
        k = disc_kernel(r)
        assert float(k.sum()) == pytest.approx(1.0) and torch.equal(k, k.flip(0)) and torch.equal(k, k.T)


def test_disc_kernel_area_and_convolution():
    for r in (2.0, 5.5):
        k = disc_kernel(r)
        support = float((k > 0).sum())
        assert abs(support - np.pi * r * r) < 2 * np.pi * r + 4  # area within one ring
    g = torch.Generator().manual_seed(3)
    img = torch.rand((2, 9, 11), generator=g)
    k = torch.rand((5, 3), generator=g)
    direct = torch.zeros_like(img)
    for y in range(9):
        for x in range(11):
            for ky in range(-2, 3):
                for kx in range(-1, 2):
                    if 0 <= y - ky < 9 and 0 <= x - kx < 11:
                        direct[:, y, x] += k[ky + 2, kx + 1] * img[:, y - ky, x - kx]
    torch.testing.assert_close(fft_convolve(img, k), direct, atol=1e-5, rtol=1e-5)


def test_translation():
    img = torch.arange(30, dtype=torch.float32).reshape(1, 5, 6)
    shifted = translate_bilinear(img, (2, 1))
    assert torch.equal(shifted[:, 1:, 2:], img[:, :-1, :-2]) and shifted[:, 0].abs().sum() == 0
    ramp = torch.arange(8, dtype=torch.float32).expand(1, 4, 8)
    half = translate_bilinear(ramp, (0.25, 0))
    torch.testing.assert_close(half[0, :, 1:], ramp[0, :, 1:] - 0.25)  # bilinear is exact on ramps


def test_planes_linear_in_disparity():
    d = plane_depths(1.0, 10.0, 4)
    assert d[0] == pytest.approx(10.0) and d[-1] == pytest.approx(1.0)
    disp = 1 / d
    assert torch.allclose(disp[1:] - disp[:-1], (disp[1] - disp[0]).expand(3))
    assert focus_index(float(d[2]), 1.0, 10.0, 4) == pytest.approx(2.0)


# -- baking an MPI from a radiance field -------------------------------------------------------

from nerf.mpi import bake_mpi, over_composite, slab_disparities, u_at_depth  # noqa: E402
from nerf.rays import make_cameras, ndc_space_for  # noqa: E402
from nerf.render import compositing_weights  # noqa: E402
from nerf.views import view_rays  # noqa: E402

NEAR, FAR = 2.0, 8.0


def reference_camera(w=16, h=12):
    cams = make_cameras(np.eye(4)[None], [[20.0, 20.0, w / 2, h / 2]], w, h)
    return cams, ndc_space_for(cams, NEAR, FAR)


def ndc_u(space, z):
    """u of reference depth z in NDC, analytically: s = 1 - near/z, linear in u."""
    s0, s1 = space.s_range
    return (1 - space.near / z - s0) / (s1 - s0)


def test_u_at_depth_inverts_the_space_depth():
    cams, space = reference_camera()
    o, d = view_rays(cams, 0)
    rays = space.prepare(o, d)
    z = torch.linspace(NEAR, FAR, 7).expand(len(o), 7).contiguous()
    torch.testing.assert_close(u_at_depth(space, rays, z), ndc_u(space, z), atol=1e-6, rtol=0)


def test_over_compositing_the_baked_planes_is_the_volume_render():
    cams, space = reference_camera()
    o, d = view_rays(cams, 0)

    def density(p):
        return 3.0 * (1 + torch.sin(3 * p[:, 0] + 2 * p[:, 1] + 5 * p[:, 2]))

    def colour(p, dirs):
        return torch.stack([1 + p[:, 0] ** 2, 2 + p[:, 2], torch.exp(p[:, 1])], -1)

    n, k = 6, 3
    c, a = bake_mpi(space, density, colour, o, d, NEAR, FAR, n, k)
    assert c.shape == (n, len(o), 3) and a.shape == (n, len(o))
    # Direct reference: the same n·k intervals (analytic NDC u of the slab edges), composited at once.
    z = 1 / slab_disparities(NEAR, FAR, n, k).flip(0)
    u = ndc_u(space, z.float()).expand(len(o), -1)
    rays = space.prepare(o, d)
    mid = 0.5 * (u[:, 1:] + u[:, :-1])
    p = space.points(rays, mid)
    sigma = density(p.reshape(-1, 3)).reshape(len(o), -1)
    w = compositing_weights(sigma, space.lengths(rays, u[:, :-1], u[:, 1:]))
    expected = (w[..., None] * colour(p.reshape(-1, 3), None).reshape(len(o), -1, 3)).sum(1)
    got = over_composite(c[:, :, None], a[:, :, None])[:, 0]
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-5)


def test_an_opaque_wall_lands_on_its_plane_and_stays_sharp_in_focus():
    cams, space = reference_camera(24, 18)
    o, d = view_rays(cams, 0)
    n = 8
    wall = n - 1 - 3  # the wall's plane index, counted from the back
    z_wall = float(plane_depths(NEAR, FAR, n)[wall])

    def density(p):
        z = space.depth(None, (p[:, 2] + 1) / 2)
        return torch.where(z >= z_wall, 1e6, 0.0)

    def colour(p, dirs):  # NDC x, y are constant along a reference-camera ray: a texture on the wall
        return torch.stack([1.5 + torch.sin(9 * p[:, 0]), 2 + torch.cos(7 * p[:, 1]), 0.5 + 0 * p[:, 0]], -1)

    c, a = bake_mpi(space, density, colour, o, d, NEAR, FAR, n, 4)
    c, a = c.reshape(n, 18, 24, 3), a.reshape(n, 18, 24)
    assert torch.all(a[wall] == 1) and torch.all(a[wall + 1 :] == 0)
    sharp = over_composite(c, a)
    torch.testing.assert_close(sharp, c[wall])
    torch.testing.assert_close(defocus(c, a, wall, 2.0), sharp)  # in focus: unchanged by any aperture
    assert (defocus(c, a, n - 1, 2.0) - sharp).abs().max() > 0.1  # out of focus: blurred
