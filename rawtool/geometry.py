"""Pure geometry for poses and bounds: similarity alignment, pose errors, depth bounds, layouts.

Conventions (every function here, no files, no state):
- `c2w` is an N×4×4 (or 4×4) float64 camera-to-world matrix in **OpenCV/COLMAP axes**: its
  columns are the camera's +x (right), +y (down), +z (forward, the viewing direction) and its
  centre, in world coordinates. `w2c` is its inverse. `R` are 3×3 rotations.
- `centres` are N×3 camera centres, `points` M×3 world points, `z` depths along a camera's
  +z axis (z-depth, the quantity LLFF's bounds and synth's depth maps hold).
- A similarity `(s, R, t)` maps x ↦ s·R·x + t.
- `average_pose` (the mean camera: forward-facing normalisation, the spiral) is `nerf.poses`'s,
  which runs on these numpy arrays as on the NeRF backend's tensors and imports no torch.
- LLFF (`poses_bounds.npy`) stores 3×5 blocks `[R | t | hwf]` whose rotation columns are
  [down, right, backwards]; nerfstudio and NeRF's Blender data use OpenGL axes
  [right, up, backwards]. The converters below are the only place these axes are spelled.
"""

from __future__ import annotations

import numpy as np

from nerf.poses import average_pose  # noqa: F401  (one average pose for numpy and torch; no torch import)

# Camera axes of other conventions, as columns expressed in OpenCV camera axes.
OPENCV_TO_LLFF = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # [y, x, -z]
OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0])  # [x, -y, -z]


# -- similarity alignment ----------------------------------------------------------------------


def umeyama_similarity(src, dst) -> tuple[float, np.ndarray, np.ndarray]:
    """The least-squares similarity (s, R, t) with dst ≈ s·R·src + t (Umeyama 1991, eqs. 40-42).

    `src`, `dst`: N×3 corresponding points (N ≥ 3, not all collinear). Returns the scale, the
    3×3 rotation (det +1, reflections excluded) and the translation.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError(f"need two N×3 arrays with N ≥ 3, got {src.shape} and {dst.shape}")
    mu_src, mu_dst = src.mean(0), dst.mean(0)
    a, b = src - mu_src, dst - mu_dst
    var_src = (a**2).sum() / len(src)
    if var_src <= 0:
        raise ValueError("source points coincide: no similarity is defined")
    cov = b.T @ a / len(src)
    u, d, vt = np.linalg.svd(cov)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0
    rot = u @ sign @ vt
    scale = float(np.trace(np.diag(d) @ sign) / var_src)
    return scale, rot, mu_dst - scale * rot @ mu_src


def transform_c2w(c2w, scale: float, rot, trans) -> np.ndarray:
    """Camera poses `c2w` (N×4×4) carried by the world similarity x ↦ s·R·x + t.

    Camera axes rotate by R (orthonormal, no scaling); centres map through the similarity.
    """
    c2w = np.asarray(c2w, dtype=np.float64)
    out = c2w.copy()
    out[..., :3, :3] = np.asarray(rot) @ c2w[..., :3, :3]
    out[..., :3, 3] = scale * c2w[..., :3, 3] @ np.asarray(rot).T + np.asarray(trans)
    return out


def rotation_angle_deg(r_a, r_b) -> np.ndarray:
    """Geodesic angle in degrees between rotations (…×3×3): the angle of r_aᵀ·r_b."""
    rel = np.swapaxes(np.asarray(r_a), -1, -2) @ np.asarray(r_b)
    cos = (np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    skew = rel - np.swapaxes(rel, -1, -2)  # 2 sin(θ) [axis]×: atan2 stays exact near 0°
    sin = np.linalg.norm(np.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], -1), axis=-1) / 2.0
    return np.degrees(np.arctan2(sin, cos))


def spread(centres) -> float:
    """The diameter of a set of points (N×3): the largest distance between two of them."""
    c = np.asarray(centres, dtype=np.float64)
    diff = c[:, None, :] - c[None, :, :]
    return float(np.sqrt((diff**2).sum(-1)).max())


def pose_errors(c2w_est, c2w_true) -> dict:
    """Errors of estimated poses against the truth after the best similarity alignment.

    The similarity (Umeyama) fixes COLMAP's arbitrary frame and scale. It is fitted on the
    camera centres and, so that the orientations count as much as the positions, on points one
    camera spread along each camera's three axes (their scale taken from a first fit on the
    centres alone: forward-facing centres are nearly coplanar and pin the rotation poorly).
    Returns a dict: `scale`, `rotation` (3×3 list), `translation` (list) of the alignment est →
    true; per camera `rotation_error_deg` and `position_error` (metres of the true frame);
    `spread` (diameter of the true centres).
    """
    c2w_est = np.asarray(c2w_est, dtype=np.float64)
    c2w_true = np.asarray(c2w_true, dtype=np.float64)
    scale, _, _ = umeyama_similarity(c2w_est[:, :3, 3], c2w_true[:, :3, 3])
    reach = spread(c2w_true[:, :3, 3])

    def axis_points(c2w, length):
        ends = c2w[:, None, :3, 3] + length * np.swapaxes(c2w[:, :3, :3], 1, 2)
        return np.concatenate([c2w[:, :3, 3], ends.reshape(-1, 3)])

    scale, rot, trans = umeyama_similarity(axis_points(c2w_est, reach / scale), axis_points(c2w_true, reach))
    aligned = transform_c2w(c2w_est, scale, rot, trans)
    return {
        "scale": scale,
        "rotation": rot.tolist(),
        "translation": trans.tolist(),
        "rotation_error_deg": rotation_angle_deg(aligned[:, :3, :3], c2w_true[:, :3, :3]),
        "position_error": np.linalg.norm(aligned[:, :3, 3] - c2w_true[:, :3, 3], axis=-1),
        "spread": spread(c2w_true[:, :3, 3]),
    }


# -- depths and bounds ---------------------------------------------------------------------------


def camera_depths(c2w, points) -> np.ndarray:
    """z-depths (M,) of world points (M×3) along the +z axis of one camera (4×4 c2w)."""
    c2w = np.asarray(c2w, dtype=np.float64)
    return (np.asarray(points, dtype=np.float64) - c2w[:3, 3]) @ c2w[:3, 2]


def depth_bounds(z, low: float = 0.1, high: float = 99.9, min_tail: int = 3) -> tuple[float, float]:
    """(near, far): the `low` and `high` percentiles of the depths `z` (LLFF's `imgs2poses`
    uses 0.1 and 99.9), each held back so that at least `min_tail` depths lie at or beyond it.

    On the few hundred points a small image sees, the 0.1 % tails are a single point, and one
    badly triangulated point sets the bound; LLFF's full-resolution reconstructions have
    thousands of points per image, whose 0.1 % tails hold several. `min_tail` = 1 gives the
    plain percentiles.
    """
    z = np.sort(np.asarray(z, dtype=np.float64).ravel())
    near, far = np.percentile(z, low), np.percentile(z, high)
    k = min(max(int(min_tail), 1), len(z))
    return float(max(near, z[k - 1])), float(min(far, z[-k]))


# -- camera layout and normalisation ---------------------------------------------------------------


def viewing_spread_deg(c2w) -> np.ndarray:
    """Per camera, the angle in degrees between its viewing direction and the mean direction."""
    forward = np.asarray(c2w, dtype=np.float64)[:, :3, 2]
    mean = forward.mean(0)
    norm = np.linalg.norm(mean)
    if norm < 1e-9:
        return np.full(len(forward), 180.0)
    return np.degrees(np.arccos(np.clip(forward @ (mean / norm), -1.0, 1.0)))


def detect_layout(c2w, max_forward_angle_deg: float = 45.0) -> tuple[str, float]:
    """'forward' (LLFF-style captures, NDC) or '360' (cameras around the scene, contracted),
    and the largest angle between a viewing direction and the mean one.

    Forward-facing captures look in nearly one direction (fern: about 10°); a ring of cameras
    around an object looks in all of them (up to 180°).
    """
    angle = float(viewing_spread_deg(c2w).max())
    return ("forward" if angle <= max_forward_angle_deg else "360"), angle


def focus_point(c2w) -> np.ndarray:
    """The point nearest (least squares) to every camera's optical axis (mip-NeRF 360's
    `focus_point_fn`): the centre of a 360° capture."""
    c2w = np.asarray(c2w, dtype=np.float64)
    d = c2w[:, :3, 2]
    o = c2w[:, :3, 3]
    m = np.eye(3) - d[:, :, None] * d[:, None, :]
    return np.linalg.solve(m.sum(0), (m @ o[:, :, None]).sum(0))[:, 0]


def normalisation(c2w, layout: str, near: float) -> dict:
    """The world → training-frame similarity for a layout, as the official code prepares it.

    forward: recentre on the average pose and scale by 1/(0.75·near) (multinerf's LLFF loader,
    so that the nearest geometry sits at depth ≥ 1/0.75 for NDC); 360: centre on the focus
    point and scale the farthest camera to radius 1 (mip-NeRF 360's contraction expects the
    cameras inside the unit ball). Returns {`layout`, `ndc`, `scale`, `world_to_normalised`}
    with a 4×4 matrix mapping world points to normalised ones.
    """
    c2w = np.asarray(c2w, dtype=np.float64)
    if layout == "forward":
        if not near > 0:
            raise ValueError(f"forward-facing normalisation needs a positive near bound, got {near}")
        scale = 1.0 / (0.75 * near)
        to_frame = np.linalg.inv(average_pose(c2w))
    elif layout == "360":
        centre = focus_point(c2w)
        radius = np.linalg.norm(c2w[:, :3, 3] - centre, axis=-1).max()
        scale = 1.0 / radius
        to_frame = np.eye(4)
        to_frame[:3, 3] = -centre
    else:
        raise ValueError(f"unknown layout {layout!r}")
    m = np.diag([scale, scale, scale, 1.0]) @ to_frame
    return {"layout": layout, "ndc": layout == "forward", "scale": float(scale), "world_to_normalised": m.tolist()}


# -- other conventions -----------------------------------------------------------------------------


def c2w_to_llff(c2w, height: int, width: int, focal: float) -> np.ndarray:
    """LLFF 3×5 blocks (N×3×5): rotation columns [down, right, backwards], centre, [h, w, f]."""
    c2w = np.asarray(c2w, dtype=np.float64)
    n = len(c2w)
    out = np.empty((n, 3, 5))
    out[:, :, :3] = c2w[:, :3, :3] @ OPENCV_TO_LLFF
    out[:, :, 3] = c2w[:, :3, 3]
    out[:, :, 4] = [height, width, focal]
    return out


def llff_to_c2w(blocks) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of `c2w_to_llff`: (N×4×4 c2w in OpenCV axes, N×3 hwf)."""
    blocks = np.asarray(blocks, dtype=np.float64).reshape(-1, 3, 5)
    c2w = np.tile(np.eye(4), (len(blocks), 1, 1))
    c2w[:, :3, :3] = blocks[:, :, :3] @ OPENCV_TO_LLFF.T
    c2w[:, :3, 3] = blocks[:, :, 3]
    return c2w, blocks[:, :, 4].copy()


def c2w_to_opengl(c2w) -> np.ndarray:
    """Camera-to-world with OpenGL camera axes [right, up, backwards] (nerfstudio, Blender)."""
    out = np.asarray(c2w, dtype=np.float64).copy()
    out[..., :3, :3] = out[..., :3, :3] @ OPENCV_TO_OPENGL
    return out


# -- camera paths for rendering --------------------------------------------------------------------


def look_at_c2w(centre, target, down) -> np.ndarray:
    """The 4×4 c2w (OpenCV axes) of a camera at `centre` looking at `target`, its +y axis as
    close to `down` as the viewing direction allows."""
    forward = np.asarray(target, np.float64) - np.asarray(centre, np.float64)
    forward /= np.linalg.norm(forward)
    right = np.cross(np.asarray(down, np.float64), forward)
    right /= np.linalg.norm(right)
    out = np.eye(4)
    out[:3, 0], out[:3, 1], out[:3, 2], out[:3, 3] = right, np.cross(forward, right), forward, centre
    return out


def spiral_focus_depth(near: float, far: float) -> float:
    """LLFF's focus depth of the spiral: 1/((1 - 0.75)/(0.9 near) + 0.75/(5 far)), a mean of
    the near and far bounds in disparity weighted towards the near one."""
    return 1.0 / (0.25 / (0.9 * near) + 0.75 / (5.0 * far))


def spiral_path(
    c2w, near: float, far: float, n_frames: int, rotations: float = 2.0, z_rate: float = 0.5, percentile: float = 90.0
) -> np.ndarray:
    """LLFF's `render_path_spiral` for forward-facing captures, in OpenCV axes (n_frames×4×4).

    Around the average pose: camera centres on a spiral (x, y, z) = r ⊙ (cos θ, sin θ,
    sin(z_rate θ)) in its frame, for θ over `rotations` turns, with radii r the `percentile`
    of the cameras' absolute offsets from the average centre along its axes; every camera
    looks at the point `spiral_focus_depth` ahead of the average pose.
    """
    c2w = np.asarray(c2w, dtype=np.float64)
    avg = average_pose(c2w)
    offsets = (c2w[:, :3, 3] - avg[:3, 3]) @ avg[:3, :3]
    radii = np.percentile(np.abs(offsets), percentile, axis=0)
    target = avg[:3, 3] + spiral_focus_depth(near, far) * avg[:3, 2]
    poses = []
    for theta in np.linspace(0.0, 2 * np.pi * rotations, n_frames, endpoint=False):
        local = radii * np.array([np.cos(theta), np.sin(theta), np.sin(z_rate * theta)])
        poses.append(look_at_c2w(avg[:3, 3] + avg[:3, :3] @ local, target, avg[:3, 1]))
    return np.stack(poses) if poses else np.zeros((0, 4, 4))


def ellipse_path(c2w, n_frames: int, percentile: float = 90.0) -> np.ndarray:
    """mip-NeRF 360's `generate_ellipse_path` for 360° captures (n_frames×4×4, OpenCV axes).

    Up is the cameras' mean up vector; the ellipse lies at the cameras' mean height over the
    focus point (`focus_point`), along the principal axes of the camera centres projected on
    the ground plane, with semi-axes their `percentile` absolute offsets; every camera looks at
    the focus point.
    """
    c2w = np.asarray(c2w, dtype=np.float64)
    down = c2w[:, :3, 1].mean(0)
    down /= np.linalg.norm(down)
    focus = focus_point(c2w)
    rel = c2w[:, :3, 3] - focus
    height = rel @ -down
    flat = rel + height[:, None] * down
    # Principal axes of the projected centres (the ground plane's two directions).
    _, _, vt = np.linalg.svd(flat - flat.mean(0), full_matrices=False)
    e1 = vt[0] - (vt[0] @ down) * down
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(-down, e1)
    a = np.percentile(np.abs(flat @ e1), percentile)
    b = np.percentile(np.abs(flat @ e2), percentile)
    lift = focus - height.mean() * down
    poses = []
    for theta in np.linspace(0.0, 2 * np.pi, n_frames, endpoint=False):
        centre = lift + a * np.cos(theta) * e1 + b * np.sin(theta) * e2
        poses.append(look_at_c2w(centre, focus, down))
    return np.stack(poses) if poses else np.zeros((0, 4, 4))
