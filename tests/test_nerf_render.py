"""nerf.render: weights against eq. 9 in float64, opacity and depth, and numerical stability.

Stability cases (every output and every gradient with respect to σ must be finite):

| case                              | σ            | Δ          | expected                                  |
|-----------------------------------|--------------|------------|-------------------------------------------|
| stiff density                     | up to 1e8    | 1e-3       | first dense sample takes weight 1         |
| zero-length intervals             | random       | 0          | weights 0, opacity 0, depth at far (1)    |
| huge intervals                    | random > 0   | 1e6        | first sample opaque (weight 1)            |
| all-empty ray                     | 0            | random     | colour 0, opacity 0, depth 1              |
| all-opaque ray                    | 1e8          | random     | weight 1 on sample 0, exactly 0 after it  |
| mixed: 1e8 density, 1e6 length    | 1e8          | 1e6        | as all-opaque (τ clamped at TAU_MAX)      |
"""

import numpy as np
import pytest
import torch

from nerf.render import TAU_MAX, composite, compositing_weights, log_transmittance


def reference_weights(sigma, delta):
    """Eq. 9 in float64, literally: (1 - exp(-Δσ)) exp(-Σ_{j<i} Δ_j σ_j)."""
    tau = sigma.double() * delta.double()
    before = torch.cumsum(tau, -1) - tau
    return (1 - torch.exp(-tau)) * torch.exp(-before)


def intervals(n_rays, n_samples):
    edges = torch.sort(torch.rand(n_rays, n_samples + 1), -1).values
    return edges[:, :-1], edges[:, 1:]


def test_weights_match_eq9_and_opacity_is_their_sum():
    torch.manual_seed(0)
    sigma = torch.rand(64, 32) * 20
    u0, u1 = intervals(64, 32)
    delta = u1 - u0
    w = compositing_weights(sigma, delta)
    torch.testing.assert_close(w.double(), reference_weights(sigma, delta), rtol=1e-5, atol=1e-7)
    out = composite(w, torch.rand(64, 32, 3), u0, u1, sigma, delta)
    torch.testing.assert_close(out.opacity, w.sum(-1), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(
        out.opacity.double(), 1 - torch.exp(-(sigma.double() * delta).sum(-1)), rtol=1e-5, atol=1e-7
    )


def test_log_transmittance_is_an_exclusive_sum():
    tau = torch.tensor([[1.0, 2.0, 3.0]])
    torch.testing.assert_close(log_transmittance(tau), torch.tensor([[0.0, -1.0, -3.0]]))


def test_depth_of_a_single_opaque_interval_is_its_midpoint():
    u0 = torch.tensor([[0.1, 0.4, 0.6]])
    u1 = torch.tensor([[0.2, 0.5, 0.7]])
    sigma = torch.tensor([[0.0, 1e8, 5.0]])
    delta = u1 - u0
    out = composite(compositing_weights(sigma, delta), torch.ones(1, 3, 3), u0, u1, sigma, delta)
    torch.testing.assert_close(out.depth, torch.tensor([0.45]))
    torch.testing.assert_close(out.rgb, torch.ones(1, 3))


CASES = {
    "stiff density": (lambda: torch.logspace(-2, 8, 16).expand(4, 16).clone(), lambda: torch.full((4, 16), 1e-3)),
    "zero-length intervals": (lambda: torch.rand(4, 16) * 100, lambda: torch.zeros(4, 16)),
    "huge intervals": (lambda: torch.rand(4, 16) + 0.1, lambda: torch.full((4, 16), 1e6)),
    "all-empty ray": (lambda: torch.zeros(4, 16), lambda: torch.rand(4, 16)),
    "all-opaque ray": (lambda: torch.full((4, 16), 1e8), lambda: torch.rand(4, 16) + 0.01),
    "1e8 density, 1e6 length": (lambda: torch.full((4, 16), 1e8), lambda: torch.full((4, 16), 1e6)),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_stability(case):
    make_sigma, make_delta = CASES[case]
    sigma = make_sigma().requires_grad_()
    delta = make_delta()
    u0 = torch.cumsum(torch.cat([torch.zeros(4, 1), torch.full((4, 15), 1 / 16)], -1), -1)
    u1 = u0 + 1 / 16
    rgb = torch.rand(4, 16, 3, requires_grad=True)
    w = compositing_weights(sigma, delta)
    out = composite(w, rgb, u0, u1, sigma, delta)
    w_value = w.detach()
    loss = out.rgb.sum() + out.opacity.sum() + out.depth.sum() + w.square().sum()
    loss.backward()
    for t in (w, out.rgb, out.opacity, out.depth, sigma.grad, rgb.grad):
        assert bool(torch.isfinite(t).all()), case
    assert bool((w_value >= 0).all()) and bool((out.opacity <= 1 + 1e-6).all())
    if case in ("zero-length intervals", "all-empty ray"):
        assert float(out.opacity.detach().abs().max()) == 0 and bool((out.depth == 1).all())
        assert float(out.rgb.detach().abs().max()) == 0
    if case in ("all-opaque ray", "huge intervals", "1e8 density, 1e6 length"):
        np.testing.assert_allclose(w_value[:, 0].numpy(), 1.0, rtol=0, atol=1e-6)
        assert float(w_value[:, 1:].abs().max()) < 1e-6
    if case == "stiff density":  # τ passes 1 at sample 11 of 16; nothing is left for the last 5
        assert float(w_value.sum(-1).min()) > 1 - 1e-6
        assert float(w_value[:, -5:].max()) < 1e-20


def test_opacity_clamp_is_exact():
    tau = torch.tensor([[TAU_MAX * 10]])
    w = compositing_weights(tau, torch.ones(1, 1))
    assert float(w) == 1.0


def test_inference_renders_what_the_training_forward_renders():
    """`render_chunks` (inference mode: the fused `trilinear` lookups, one density pass) against
    `render_rays` on the same rays: to float rounding with gradients off (the CSR lookups), and
    with gradients on (the training forward, whose second density pass skips the samples light
    reaches with transmittance < TRANSMITTANCE_THRESHOLD, judged at the coarse samples) to a few
    times that threshold. A 360° model with
    importance samples, occupancy culling, opaque and empty regions."""
    from nerf.fields import make_field
    from nerf.model import TRANSMITTANCE_THRESHOLD, RadianceModel
    from nerf.rays import ContractedSpace
    from nerf.sampling import OccupancyGrid

    g = torch.Generator().manual_seed(4)
    field = make_field((24, 20, 16), density="grid", colour="grid", colour_components=3, generator=g)
    with torch.no_grad():
        field.density_encoder.table.copy_(8 * torch.randn(field.density_encoder.table.shape, generator=g) - 6)
    space = ContractedSpace(torch.zeros(3), 1.0, 0.2, 50.0)
    model = RadianceModel(space, field, OccupancyGrid((16, 16, 16)), None, 48, 16)
    assert model.update_occupancy(g) < 0.9  # culling on
    origins = 0.3 * torch.randn(3000, 3, generator=g)
    dirs = torch.randn(3000, 3, generator=g)
    out = model.render_chunks(origins, dirs, chunk=1024)
    with torch.no_grad():
        eager = model.render_rays(origins, dirs)
    forward = model.render_rays(origins, dirs)
    assert forward.rgb.requires_grad and 0.1 < float((out["opacity"] > 0.99).float().mean()) < 0.9
    for key in ("rgb", "opacity", "depth"):
        torch.testing.assert_close(out[key], getattr(eager, key), rtol=1e-5, atol=1e-6)
        tol = 3 * TRANSMITTANCE_THRESHOLD * float(out[key].abs().max()) + 1e-6
        torch.testing.assert_close(out[key], getattr(forward, key).detach(), rtol=0, atol=tol)


def test_an_image_renders_the_field_as_it_is_after_a_training_step():
    """Nothing that rendering derives from the field outlives a training step: after a fused
    Adam step (which updates the tables in place without bumping their version counters, so
    a cache keyed on them goes stale) `render_image` shows the updated field, as the eager
    no-gradient forward does."""
    from nerf.fields import make_field
    from nerf.model import RadianceModel
    from nerf.rays import Cameras, ContractedSpace
    from nerf.sampling import OccupancyGrid
    from nerf.views import render_image, view_rays

    g = torch.Generator().manual_seed(5)
    field = make_field((16, 16, 16), density="grid", colour="grid", colour_components=3, generator=g)
    with torch.no_grad():
        field.density_encoder.table.copy_(4 * torch.randn(field.density_encoder.table.shape, generator=g))
    model = RadianceModel(ContractedSpace(torch.zeros(3), 1.0, 0.2, 50.0), field, OccupancyGrid((8, 8, 8)), None, 32)
    c2w = torch.eye(4)[None].clone()
    c2w[0, :3, 3] = torch.tensor([0.0, 0.0, -1.5])
    cams = Cameras(c2w, torch.tensor([[20.0, 20.0, 12.0, 10.0]]), torch.zeros(1, 4), 24, 20)
    origins, dirs = view_rays(cams, 0, torch.arange(24 * 20))
    adam = torch.optim.Adam(field.parameters(), lr=0.5, fused=True)
    for _ in range(2):
        before = render_image(model, cams, 0)["rgb"]
        with torch.no_grad():
            eager = model.render_rays(origins, dirs).rgb.reshape(20, 24, 3).numpy()
        np.testing.assert_allclose(before, eager, rtol=1e-5, atol=1e-6)
        model.render_rays(origins, dirs).rgb.sum().backward()
        adam.step()
        adam.zero_grad()
    assert float(np.abs(render_image(model, cams, 0)["rgb"] - before).max()) > 1e-3  # the step changed the image
