"""nerf.fields: interpolation against `grid_sample`, its backward against autograd, the
compiled scatter against eager, coarse-to-fine resampling, encoders and the field."""

import math

import pytest
import torch
import torch.nn.functional as F

from nerf.fields import ENCODERS, make_encoder, make_field
from nerf.fields.heads import COLOUR_MAX_LOG, colour_shift_for, hdr_colour, sh_basis
from nerf.fields.interp import (
    interpolate,
    line_lookup,
    plane_lookup,
    resample_plane,
    resample_volume,
    splat,
    splat_eager,
    trilinear,
    trilinear_eager,
    volume_lookup,
    volume_lookup_eager,
)


def test_plane_lookup_matches_grid_sample():
    torch.manual_seed(0)
    na, nb, c = 7, 5, 3
    image = torch.randn(1, c, nb, na)  # grid_sample: x indexes width (a), y height (b)
    table = image[0].reshape(c, -1).T.contiguous()
    xy = torch.rand(200, 2) * 2 - 1
    index, weight = plane_lookup(xy[:, 0], xy[:, 1], na, nb)
    expected = F.grid_sample(image, xy.view(1, -1, 1, 2), align_corners=True).view(c, -1).T
    torch.testing.assert_close(interpolate(table, index, weight), expected, rtol=1e-5, atol=1e-5)


def test_volume_lookup_matches_grid_sample():
    torch.manual_seed(1)
    res, c = (4, 6, 5), 2
    volume = torch.randn(1, c, *res)  # (X, Y, Z) storage; grid_sample's (x, y, z) index (W, H, D) = (Z, Y, X)
    table = volume[0].reshape(c, -1).T.contiguous()
    p = torch.rand(300, 3) * 2 - 1
    expected = F.grid_sample(volume, p.flip(-1).view(1, -1, 1, 1, 3), align_corners=True).view(c, -1).T
    for lookup in (volume_lookup, volume_lookup_eager):  # compiled (where a compiler is) and eager
        index, weight = lookup(p, res)
        torch.testing.assert_close(interpolate(table, index, weight), expected, rtol=1e-5, atol=1e-5)


def test_lookups_clamp_points_outside_and_weights_sum_to_one():
    x = torch.tensor([-3.0, -1.0, 0.3, 1.0, 2.0])
    index, weight = line_lookup(x, 5)
    assert int(index.min()) >= 0 and int(index.max()) <= 4
    torch.testing.assert_close(weight.sum(-1), torch.ones(5))


def test_backward_matches_autograd_of_a_gather():
    torch.manual_seed(2)
    table = torch.randn(40, 6, requires_grad=True)
    index = torch.randint(0, 40, (500, 4))
    weight = torch.rand(500, 4)
    grad = torch.randn(500, 6)
    interpolate(table, index, weight).backward(grad)
    ours = table.grad.clone()
    table.grad = None
    (table[index] * weight[..., None]).sum(1).backward(grad)
    torch.testing.assert_close(ours, table.grad, rtol=1e-5, atol=1e-5)


def test_compiled_splat_equals_eager():
    torch.manual_seed(3)
    grad, weight = torch.randn(1000, 5), torch.rand(1000, 8)
    index = torch.randint(0, 77, (1000, 8))
    torch.testing.assert_close(
        splat(grad, weight, index, 77), splat_eager(grad, weight, index, 77), rtol=1e-5, atol=1e-5
    )


def test_fused_trilinear_equals_the_csr_lookup():
    """`trilinear` (compiled and eager), used without gradients, against `interpolate` of
    `volume_lookup`, points outside the cube (clamped) included; the grid field picks it in
    inference mode only."""
    torch.manual_seed(4)
    res = (5, 7, 4)
    for channels in (1, 3):
        table = torch.randn(math.prod(res), channels)
        p = torch.rand(2000, 3) * 2.4 - 1.2
        expected = interpolate(table, *volume_lookup(p, res))
        torch.testing.assert_close(trilinear_eager(table, p, *res), expected, rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(trilinear(table, p, *res), expected, rtol=1e-6, atol=1e-6)
    grid = make_encoder("grid", res, 3)
    with torch.inference_mode():
        fused = grid(p)
    torch.testing.assert_close(fused, grid(p).detach(), rtol=1e-6, atol=1e-6)


def test_a_compiled_loop_over_a_grid_does_not_compile_again_when_it_grows():
    """A render loop that traces the grid in (as `model.midpoint_density` does) compiles once
    for every resolution: the vertex counts reach it as a tensor, not as constants, and the
    table's shape is dynamic; its values stay the eager lookup's after each growth."""
    import torch._dynamo.utils as dynamo_utils

    from nerf.compiled import CpuCompiled

    def render_loop(points, field):
        return field.density(points)

    density = CpuCompiled(render_loop)
    density.enabled = True  # whatever NERF_COMPILE says (tests that spawn processes turn it off)
    field = make_field((6, 5, 4), density="grid", colour="grid", colour_components=3)
    p = torch.rand(500, 3) * 2 - 1
    compiles = []
    for res in [(6, 5, 4), (11, 9, 7), (20, 17, 13)]:
        field.grow(res)
        with torch.inference_mode():
            fused = density(p, field)
        compiles.append(sum(m.co_name == "render_loop" for m in dynamo_utils.get_compilation_metrics()))
        with torch.no_grad():
            torch.testing.assert_close(fused, field.density(p), rtol=1e-5, atol=1e-5)
    if not density.enabled:
        pytest.skip("no C++ compiler here: the eager path ran")
    assert compiles == [1, 1, 1], compiles


def test_resampling_is_exact_for_linear_functions():
    a, b = torch.meshgrid(torch.linspace(-1, 1, 5), torch.linspace(-1, 1, 4), indexing="ij")
    plane = (2 * a + 3 * b + 1).T.reshape(-1, 1)  # row i_b * n_a + i_a
    bigger = resample_plane(plane, (5, 4), (9, 7))
    a9, b7 = torch.meshgrid(torch.linspace(-1, 1, 9), torch.linspace(-1, 1, 7), indexing="ij")
    torch.testing.assert_close(bigger, (2 * a9 + 3 * b7 + 1).T.reshape(-1, 1), rtol=1e-5, atol=1e-5)
    x, y, z = torch.meshgrid(*(torch.linspace(-1, 1, n) for n in (3, 4, 5)), indexing="ij")
    vol = (x - 2 * y + 0.5 * z).reshape(-1, 1)
    x2, y2, z2 = torch.meshgrid(*(torch.linspace(-1, 1, n) for n in (5, 7, 9)), indexing="ij")
    torch.testing.assert_close(
        resample_volume(vol, (3, 4, 5), (5, 7, 9)), (x2 - 2 * y2 + 0.5 * z2).reshape(-1, 1), rtol=1e-5, atol=1e-5
    )


@pytest.mark.parametrize("name", sorted(ENCODERS))
def test_encoders_grow_and_keep_smooth_content(name):
    g = torch.Generator().manual_seed(0)
    small = {"grid": (8, 6, 4), "pyramid": (8, 6, 4), "vm": (8, 6, 4), "hash": (16, 16, 16)}[name]
    options = {"log2_table": 10, "levels": 4, "base_resolution": 4} if name == "hash" else {}
    enc = make_encoder(name, small, 3, g, **options)
    p = torch.rand(64, 3) * 2 - 1
    before = enc(p).detach()
    enc.grow(tuple(2 * r for r in small))
    after = enc(p).detach()
    assert after.shape == before.shape == (64, enc.out_features)
    if name == "hash":
        torch.testing.assert_close(after, before)
    else:  # bilinear upsampling of a random table keeps interpolated values close
        assert float((after - before).abs().mean()) < 0.5 * float(before.abs().mean())


@pytest.mark.parametrize("components", [1, 3])
@pytest.mark.parametrize("name", sorted(ENCODERS))
def test_grown_tables_are_row_major(name, components):
    """A one-channel table resampled through a transpose keeps the transpose's strides (1, M)
    under `.contiguous()`, and MKL's sparse product then copies it on every lookup."""
    small = {"hash": (16, 16, 16)}.get(name, (8, 6, 4))
    options = {"log2_table": 10, "levels": 4, "base_resolution": 4} if name == "hash" else {}
    enc = make_encoder(name, small, components, torch.Generator().manual_seed(0), **options)
    enc.grow(tuple(2 * r for r in small))
    for p in enc.parameters():
        assert p.stride() == (p.shape[1], 1) if p.dim() == 2 else p.is_contiguous()


def test_pyramid_is_the_sum_of_its_levels_as_single_grids():
    g = torch.Generator().manual_seed(0)
    pyramid = make_encoder("pyramid", (17, 9, 6), 3, g, levels=3)
    torch.nn.init.normal_(pyramid.table, generator=g)
    assert pyramid.level_shapes == [(17, 9, 6), (8, 4, 3), (4, 2, 2)]
    p = torch.rand(200, 3, generator=g) * 2.4 - 1.2  # some outside the cube: clamped
    expected = torch.zeros(200, 3)
    for offset, shape in pyramid.volumes:
        grid = make_encoder("grid", shape, 3, g)
        n = shape[0] * shape[1] * shape[2]
        with torch.no_grad():
            grid.table.copy_(pyramid.table[offset : offset + n])
        expected += grid(p)
    torch.testing.assert_close(pyramid(p), expected.detach())
    assert pyramid.volumes[-1][0] + 4 * 2 * 2 == pyramid.table.shape[0]


def test_field_outputs_are_finite_and_positive():
    field = make_field((16, 12, 8), generator=torch.Generator().manual_seed(0), colour_components=4)
    p = torch.rand(100, 3) * 2 - 1
    d = torch.randn(100, 3)
    sigma, rgb = field.density(p), field.colour(p, d)
    assert sigma.shape == (100,) and rgb.shape == (100, 3)
    assert bool((sigma >= 0).all()) and bool((rgb > 0).all()) and bool(torch.isfinite(rgb).all())
    assert set(field.parameter_groups()) == {"density", "grid", "net"}
    field.grow((32, 24, 16))
    assert field.resolution == (32, 24, 16) and field.density_encoder.resolution == (16, 12, 8)
    assert field.density(torch.zeros(0, 3)).shape == (0,) and field.colour(
        torch.zeros(0, 3), torch.zeros(0, 3)
    ).shape == (0, 3)


def test_hdr_colour_is_unbounded_above_but_finite():
    raw = torch.tensor([0.0, 10.0, 1e6], requires_grad=True)
    c = hdr_colour(raw)
    assert (
        float(c[1].detach()) > 100
        and math.isfinite(float(c[2].detach()))
        and float(c[2].detach()) == pytest.approx(math.exp(COLOUR_MAX_LOG - 5))
    )
    c.sum().backward()
    assert bool(torch.isfinite(raw.grad).all())
    assert math.isclose(math.exp(colour_shift_for(0.07, "exp")), 0.07, rel_tol=1e-9)
    assert math.isclose(torch.sigmoid(torch.tensor(colour_shift_for(0.3, "sigmoid"))).item(), 0.3, rel_tol=1e-6)


def test_sh_basis_is_orthonormal_on_the_sphere():
    torch.manual_seed(4)
    d = F.normalize(torch.randn(200000, 3, dtype=torch.float64), dim=-1)
    basis = sh_basis(d, 2)
    gram = basis.T @ basis * (4 * math.pi / len(d))
    torch.testing.assert_close(gram, torch.eye(9, dtype=torch.float64), rtol=0, atol=0.03)
