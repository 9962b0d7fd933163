"""The cameras of a posed scene: one COLMAP camera model shared by N posed views.

Conventions (the one place rawtool spells them; `rawtool.io.colmap` reads and writes COLMAP
models and LLFF files into and out of this type, the stages after `poses` read it from
`poses/cameras.json`):

- `c2w` is N×4×4 float64 camera-to-world in **OpenCV/COLMAP camera axes**: +x right, +y down,
  +z forward (the viewing direction). Its columns are the camera's x, y, z axes and its centre
  in world coordinates (the world frame is COLMAP's, or the dataset's).
- Intrinsics are in pixels of a `width`×`height` image whose pixel (row j, column i) has its
  centre at (u, v) = (i + 0.5, j + 0.5), COLMAP's convention. A camera point (x, y, z) lands at
  u = fx·x_d + cx, v = fy·y_d + cy, where (x_d, y_d) is (x/z, y/z) through the model's
  distortion (OpenCV's radial k1, k2 and tangential p1, p2 terms; `nerf.rays.distort`).
- `params` are the model's parameters in COLMAP's order (`MODEL_PARAMS`, COLMAP's
  `src/colmap/sensor/models.h`, pycolmap's `Camera.params_info`). Everything else (fx, fy, cx,
  cy, the four distortion terms, zero where the model lacks them) is derived from them.
- `names` are view names: file stems (`view_000`), one per pose.

`poses/cameras.json` holds `camera` (`camera_json`: `model, width, height, fx, fy, cx, cy, k1,
k2, p1, p2`) and `views` (`name`, `file`, `c2w` each), with provenance keys the `poses` stage
adds; `from_json` / `to_json` read and write those two keys. No torch here: `rawtool poses` and
`bounds` start without it. `to_nerf` builds the NeRF backend's tensor cameras (importing it).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from rawtool.errors import RawtoolError

# COLMAP's parameter order per camera model (the models one shared camera can be exported in).
MODEL_PARAMS = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
}
CAMERA_MODELS = tuple(MODEL_PARAMS)
DISTORTION = ("k1", "k2", "p1", "p2")
# The cameras.json key of each COLMAP parameter name (the others are spelled alike): one focal
# length `f` is written as fx and fy, SIMPLE_RADIAL's `k` as k1.
JSON_KEYS = {"f": ("fx", "fy"), "k": ("k1",)}
CAMERA_KEYS = ("fx", "fy", "cx", "cy") + DISTORTION
# The model that holds a one-focal-length model with fx ≠ fy (see `Cameras.scaled`).
TWO_FOCAL = {"SIMPLE_PINHOLE": "PINHOLE", "SIMPLE_RADIAL": "OPENCV", "RADIAL": "OPENCV"}


@dataclass(frozen=True, eq=False)
class Cameras:
    """N posed views of one COLMAP camera (see the module's conventions)."""

    model: str
    width: int
    height: int
    params: tuple  # the model's parameters, COLMAP order (MODEL_PARAMS[model])
    c2w: np.ndarray  # N×4×4 float64, OpenCV/COLMAP axes
    names: tuple  # N view names

    def __post_init__(self):
        if self.model not in MODEL_PARAMS:
            raise RawtoolError(f"camera model {self.model} is not supported; use one of {', '.join(CAMERA_MODELS)}")
        params = tuple(float(p) for p in np.asarray(self.params, dtype=np.float64).ravel())
        if len(params) != len(MODEL_PARAMS[self.model]):
            raise RawtoolError(
                f"camera model {self.model} has {len(MODEL_PARAMS[self.model])} parameters "
                f"({', '.join(MODEL_PARAMS[self.model])}), got {len(params)}"
            )
        c2w = np.array(self.c2w, dtype=np.float64).reshape(-1, 4, 4)
        names = tuple(str(n) for n in self.names)
        if len(names) != len(c2w):
            raise RawtoolError(f"{len(c2w)} camera poses but {len(names)} view names")
        c2w.setflags(write=False)
        for key, value in (
            ("width", int(self.width)),
            ("height", int(self.height)),
            ("params", params),
            ("c2w", c2w),
            ("names", names),
        ):
            object.__setattr__(self, key, value)

    def __len__(self) -> int:
        return len(self.names)

    # -- the model's parameters ------------------------------------------------------------------

    def term(self, key: str) -> float:
        """One of fx, fy, cx, cy, k1, k2, p1, p2 (pixels; 0 for a term the model lacks)."""
        for name, value in zip(MODEL_PARAMS[self.model], self.params):
            if key in JSON_KEYS.get(name, (name,)):
                return value
        if key not in DISTORTION:
            raise KeyError(key)
        return 0.0

    fx = property(lambda self: self.term("fx"))
    fy = property(lambda self: self.term("fy"))
    cx = property(lambda self: self.term("cx"))
    cy = property(lambda self: self.term("cy"))

    @property
    def intrinsics(self) -> tuple:
        """(fx, fy, cx, cy) in pixels."""
        return tuple(self.term(k) for k in ("fx", "fy", "cx", "cy"))

    @property
    def distortion(self) -> tuple:
        """(k1, k2, p1, p2), zero-filled for terms the model lacks."""
        return tuple(self.term(k) for k in DISTORTION)

    @classmethod
    def from_terms(cls, model: str, width: int, height: int, terms: Mapping, c2w, names) -> Cameras:
        """The cameras of `model` whose parameters are the `terms` (a dict with the keys of
        CAMERA_KEYS, or at least those the model has), e.g. a cameras.json `camera`."""
        if model not in MODEL_PARAMS:
            raise RawtoolError(f"camera model {model} is not supported; use one of {', '.join(CAMERA_MODELS)}")
        params = [float(terms[JSON_KEYS.get(name, (name,))[0]]) for name in MODEL_PARAMS[model]]
        return cls(model, width, height, tuple(params), c2w, names)

    def scaled(self, width: int, height: int) -> Cameras:
        """The same views in images resampled to `width`×`height` (a binned raw frame, a
        downscaled JPEG): fx, cx scale by width / self.width, fy, cy by height / self.height
        (pixel edges at 0 and at the image size stay put); distortion, on normalised
        coordinates, is unchanged. A model with one focal length becomes PINHOLE (no distortion)
        or OPENCV where the two scales differ, so that nothing is rounded."""
        sx, sy = width / self.width, height / self.height
        terms = {
            "fx": self.fx * sx,
            "fy": self.fy * sy,
            "cx": self.cx * sx,
            "cy": self.cy * sy,
            **dict(zip(DISTORTION, self.distortion)),
        }
        model = TWO_FOCAL.get(self.model, self.model) if sx != sy else self.model
        return Cameras.from_terms(model, width, height, terms, self.c2w, self.names)

    def renamed(self, names: Sequence[str]) -> Cameras:
        """The same cameras with other view names (one per view)."""
        return Cameras(self.model, self.width, self.height, self.params, self.c2w, tuple(names))

    def select(self, names: Sequence[str]) -> Cameras:
        """The views `names`, in that order."""
        index = {n: i for i, n in enumerate(self.names)}
        missing = [n for n in names if n not in index]
        if missing:
            raise RawtoolError(f"no posed view named {missing[0]!r}")
        idx = [index[n] for n in names]
        return Cameras(self.model, self.width, self.height, self.params, self.c2w[idx].reshape(-1, 4, 4), tuple(names))

    # -- poses/cameras.json ------------------------------------------------------------------------

    def camera_json(self) -> dict:
        """The shared camera as cameras.json writes it: model, width, height, fx, fy, cx, cy,
        k1, k2, p1, p2 (pixels, zeros for terms the model lacks)."""
        return {
            "model": self.model,
            "width": self.width,
            "height": self.height,
            **{k: self.term(k) for k in CAMERA_KEYS},
        }

    def to_json(self, files: Mapping[str, str] | None = None) -> dict:
        """The `camera` and `views` of cameras.json (views: `name`, `file` when `files` maps
        the name to a scene-relative path, `c2w`)."""
        views = [
            {"name": n, **({"file": files[n]} if files is not None else {}), "c2w": m.tolist()}
            for n, m in zip(self.names, self.c2w)
        ]
        return {"camera": self.camera_json(), "views": views}

    @classmethod
    def from_json(cls, obj: Mapping, source="cameras.json") -> Cameras:
        """The cameras of a cameras.json dict (its `camera` and `views`); `source` names the
        file in errors."""
        try:
            cam, views = obj["camera"], obj["views"]
            return cls.from_terms(
                cam["model"],
                cam["width"],
                cam["height"],
                cam,
                [v["c2w"] for v in views] or np.zeros((0, 4, 4)),
                [v["name"] for v in views],
            )
        except (KeyError, TypeError, ValueError) as e:
            raise RawtoolError(
                f"{source}: malformed camera or views ({type(e).__name__}: {e}); rerun `rawtool poses --force`"
            ) from e

    @classmethod
    def from_synth_views(cls, views: Sequence[Mapping]) -> Cameras:
        """The true cameras of the `views` of `synth/gt/cameras.json` (each with a `name` and a
        `camera`: c2w, fx, fy, cx, cy, width, height; pinhole cameras sharing their intrinsics)."""
        cams = [v["camera"] for v in views]
        first = cams[0]
        shared = ("fx", "fy", "cx", "cy", "width", "height")
        for v, c in zip(views, cams):
            if any(c[k] != first[k] for k in shared):
                raise RawtoolError(
                    f"synth cameras.json: view {v['name']} has other intrinsics than "
                    f"{views[0]['name']}; one shared camera expected"
                )
        return cls.from_terms(
            "PINHOLE", first["width"], first["height"], first, [c["c2w"] for c in cams], [v["name"] for v in views]
        )

    # -- the NeRF backend ------------------------------------------------------------------------

    def to_nerf(self):
        """`nerf.rays.Cameras` (float32 tensors: c2w, intrinsics fx fy cx cy, distortion k1 k2
        p1 p2 per view) at this image size. Imports torch."""
        from nerf.rays import make_cameras

        n = len(self)
        return make_cameras(
            self.c2w, np.tile(self.intrinsics, (n, 1)), self.width, self.height, np.tile(self.distortion, (n, 1))
        )
