"""Activations and the colour head shared by the fields.

Conventions: `raw` are unactivated network outputs; densities σ ≥ 0 are per unit length of
the ray space (`rays`); colours are linear (N, 3). View directions `dirs` (N, 3) are world
directions, normalised here.
"""

import math

import torch

# exp(x - 5), RawNeRF's colour activation (official code); x is clamped at COLOUR_MAX_LOG.
COLOUR_SHIFT = -5.0
COLOUR_MAX_LOG = 30.0


def density_activation(raw, shift: float, scale: float):
    """σ = scale · softplus(raw + shift) (TensoRF's activation; the negative shift starts
    the field nearly transparent). Finite and smooth for any finite raw."""
    return scale * torch.nn.functional.softplus(raw + shift)


def hdr_colour(raw, shift: float = COLOUR_SHIFT):
    """Linear HDR colour exp(raw + shift), unbounded above in practice (the official RawNeRF
    code's exp(x - 5)); raw is clamped at COLOUR_MAX_LOG so the colour stays finite."""
    return torch.exp(raw.clamp(max=COLOUR_MAX_LOG) + shift)


def ldr_colour(raw, shift: float = 0.0):
    """sRGB colour in [0, 1] for the LDR baseline: sigmoid(raw + shift) (NeRF's sigmoid)."""
    return torch.sigmoid(raw + shift)


COLOUR_ACTIVATIONS = {"exp": hdr_colour, "sigmoid": ldr_colour}


def sh_basis(dirs, degree: int):
    """Real spherical harmonics up to `degree` (0, 1 or 2) of unit directions: (N, (degree+1)²)."""
    c0 = 0.5 / math.sqrt(math.pi)
    out = [torch.full_like(dirs[:, :1], c0)]
    if degree >= 1:
        c1 = math.sqrt(3 / (4 * math.pi))
        x, y, z = dirs.unbind(-1)
        out += [(-c1 * y)[:, None], (c1 * z)[:, None], (-c1 * x)[:, None]]
    if degree >= 2:
        c2 = [1.0925484305920792, 0.31539156525252005, 0.5462742152960396]
        out += [
            (c2[0] * x * y)[:, None],
            (-c2[0] * y * z)[:, None],
            (c2[1] * (3 * z * z - 1))[:, None],
            (-c2[0] * x * z)[:, None],
            (c2[2] * (x * x - y * y))[:, None],
        ]
    return torch.cat(out, -1)


def seeded_linear(n_in: int, n_out: int, generator=None) -> torch.nn.Linear:
    """nn.Linear with torch's default initialisation drawn from `generator` (reproducible runs)."""
    layer = torch.nn.Linear(n_in, n_out)
    bound = 1 / math.sqrt(n_in)
    with torch.no_grad():
        torch.nn.init.uniform_(layer.weight, -bound, bound, generator=generator)
        torch.nn.init.uniform_(layer.bias, -bound, bound, generator=generator)
    return layer


def colour_shift_for(mean_colour: float, activation: str) -> float:
    """The activation shift that makes raw = 0 render `mean_colour` (the data's mean level):
    log(mean) for exp (5 → -log mean in the official exp(x - 5)), logit(mean) for sigmoid."""
    m = min(max(float(mean_colour), 1e-6), 1 - 1e-6)
    return math.log(m) if activation == "exp" else math.log(m / (1 - m))


class ColourHead(torch.nn.Module):
    """Features → linear map to per-channel SH coefficients → view-dependent colour
    (TensoRF's 'SH' appearance basis); degree 0 is view-independent. The activation's
    `shift` is a buffer (saved with the model), set from the data by `colour_shift_for`."""

    def __init__(self, features: int, sh_degree: int = 0, activation: str = "exp", generator=None):
        super().__init__()
        self.sh_degree = sh_degree
        self.activation = COLOUR_ACTIVATIONS[activation]
        self.basis = seeded_linear(features, 3 * (sh_degree + 1) ** 2, generator)
        self.register_buffer("shift", torch.tensor(COLOUR_SHIFT if activation == "exp" else 0.0))

    def forward(self, features, dirs):
        coeffs = self.basis(features).reshape(len(features), 3, (self.sh_degree + 1) ** 2)
        if self.sh_degree == 0:
            raw = coeffs[..., 0]
        else:
            sh = sh_basis(torch.nn.functional.normalize(dirs, dim=-1), self.sh_degree)
            raw = (coeffs * sh[:, None, :]).sum(-1)
        return self.activation(raw, self.shift)
