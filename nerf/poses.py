"""Pose arithmetic shared by the NeRF backend and rawtool's torch-free stages.

Array-agnostic: a function takes numpy arrays or torch tensors and returns the same kind, dtype
and device, and this module imports neither, so `rawtool.geometry` (and with it `rawtool
bounds`, which starts without torch) uses the same code as `nerf.rays`. Conventions as
`nerf.rays`: `c2w` is (N, 4, 4) camera-to-world in OpenCV/COLMAP axes (+x right, +y down, +z
forward; columns the camera's axes and centre).
"""


def _normalised(v):
    return v / ((v * v).sum() ** 0.5)


def _cross(a, b):
    """a × b of two 3-vectors (numpy and torch index alike; `torch.cross` and `np.cross` differ)."""
    return a[[1, 2, 0]] * b[[2, 0, 1]] - a[[2, 0, 1]] * b[[1, 2, 0]]


def average_pose(c2w):
    """The mean camera (LLFF's `poses_avg`, in OpenCV axes): the mean centre, the mean forward
    axis, the right axis perpendicular to it and to the mean down axis, and down completing
    the right-handed frame. (N, 4, 4) → (4, 4), of `c2w`'s kind, dtype and device."""
    forward = _normalised(c2w[:, :3, 2].sum(0))
    right = _normalised(_cross(c2w[:, :3, 1].sum(0), forward))
    pose = c2w[0] * 0
    pose[:3, 0], pose[:3, 1], pose[:3, 2] = right, _cross(forward, right), forward
    pose[:3, 3] = c2w[:, :3, 3].mean(0)
    pose[3, 3] = 1
    return pose
