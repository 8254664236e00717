"""Camera geometry of the shards (docs/format.md "Cameras"): the one convention, its checks, the conversions
from the sources' own conventions, and the projection that the tests and consumers share.

Convention: a pinhole camera per view and frame, OpenCV axes (x right, y down, z forward along the optical
axis). `intrinsics` [T, 4] = fx, fy, cx, cy in pixels of the **stored** image (upright, at the stored
resolution; pixel centres at integer coordinates, so the centre of a W-pixel row is (W - 1) / 2).
`extrinsics` [T, 4, 4] = camera-to-world: a world point X projects to u = fx * x / z + cx, v = fy * y / z + cy
with (x, y, z, 1) = inv(extrinsics) @ (X, 1).

The array shapes in the signatures below use T for frames and N for points.
"""

from __future__ import annotations

import numpy as np

# MuJoCo (and OpenGL) camera axes -> OpenCV's: MuJoCo's camera looks along its -z with +y up; OpenCV's along +z
# with +y down. Post-multiplying a MuJoCo camera-to-world rotation by this gives the OpenCV one.
OPENCV_FROM_MUJOCO = np.diag([1.0, -1.0, -1.0])
RIGID_TOL = 1e-4  # largest |R^T R - I| and |det R - 1| of a stored rotation (float32 sources included)


def mujoco_camera(
    fovy_deg: float | np.ndarray, xpos: np.ndarray, xmat: np.ndarray, height: int, width: int
) -> tuple[np.ndarray, np.ndarray]:
    """A MuJoCo camera as stored: (intrinsics float64 [T, 4], extrinsics float64 [T, 4, 4]) of the **upright**
    H x W image (MjSim.render's bottom-up rows flipped with img[::-1]).

    `fovy_deg`: the camera's vertical field of view (`model.cam_fovy`, degrees; one, or one per frame [T]);
    MuJoCo's frustum is symmetric
    about the image centre with square pixels, so fy = fx = H / (2 tan(fovy / 2)), cx = (W - 1) / 2,
    cy = (H - 1) / 2. `xpos` [T, 3] and `xmat` [T, 9] or [T, 3, 3] are `data.cam_xpos` / `data.cam_xmat`
    (the camera's axes as the columns of a world rotation) at each frame."""
    xpos = np.asarray(xpos, dtype=np.float64).reshape(-1, 3)  # [T, 3]
    rot = np.asarray(xmat, dtype=np.float64).reshape(-1, 3, 3)  # [T, 3, 3] MuJoCo camera -> world
    frames = xpos.shape[0]
    fovy = np.broadcast_to(np.asarray(fovy_deg, dtype=np.float64), (frames,))  # [T] degrees
    focal = height / (2.0 * np.tan(np.deg2rad(fovy) / 2.0))  # [T]
    intrinsics = np.stack(
        [focal, focal, np.full(frames, (width - 1) / 2.0), np.full(frames, (height - 1) / 2.0)], axis=1
    )  # [T, 4]
    extrinsics = np.tile(np.eye(4), (frames, 1, 1))  # [T, 4, 4]
    extrinsics[:, :3, :3] = rot @ OPENCV_FROM_MUJOCO  # OpenCV camera -> world
    extrinsics[:, :3, 3] = xpos
    return intrinsics, extrinsics


def scale_intrinsics(intrinsics: np.ndarray, size: tuple[int, int], new_size: tuple[int, int]) -> np.ndarray:
    """Intrinsics [..., 4] of an H x W image -> those of the same image resized to new H x W (a resize maps
    the image's edges onto the new edges: u' + 0.5 = (u + 0.5) * W' / W with pixel centres at integers)."""
    (height, width), (new_height, new_width) = size, new_size
    sx, sy = new_width / width, new_height / height
    out = np.array(intrinsics, dtype=np.float64)  # [..., 4]
    out[..., 0] *= sx
    out[..., 1] *= sy
    out[..., 2] = (out[..., 2] + 0.5) * sx - 0.5
    out[..., 3] = (out[..., 3] + 0.5) * sy - 0.5
    return out


def project(
    points: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World points [N, 3] through one frame's camera (intrinsics [4], camera-to-world [4, 4]) ->
    (pixel coordinates u, v [N, 2] of the stored image, depth along the optical axis z [N])."""
    fx, fy, cx, cy = np.asarray(intrinsics, dtype=np.float64)
    world_to_camera = np.linalg.inv(np.asarray(extrinsics, dtype=np.float64))  # [4, 4]
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)  # [N, 3]
    cam = points @ world_to_camera[:3, :3].T + world_to_camera[:3, 3]  # [N, 3] camera frame (OpenCV)
    z = cam[:, 2]  # [N]
    uv = np.stack([fx * cam[:, 0] / z + cx, fy * cam[:, 1] / z + cy], axis=1)  # [N, 2]
    return uv, z


def intrinsics_problem(intrinsics: np.ndarray, frames: int) -> str | None:
    """Why `intrinsics` is not a stored camera's [T, 4] fx, fy, cx, cy (None when it is)."""
    arr = np.asarray(intrinsics)
    if arr.shape != (frames, 4):
        return f"expected [T={frames}, 4] (fx, fy, cx, cy), got {list(arr.shape)}"
    if not np.issubdtype(arr.dtype, np.floating):
        return f"expected floating point values, got {arr.dtype}"
    bad = ~np.isfinite(arr)
    if bad.any():
        t, d = np.argwhere(bad)[0]
        return f"non-finite value {arr[t, d]} at step {t}, entry {d}"
    small = arr[:, :2] <= 0
    if small.any():
        t, d = np.argwhere(small)[0]
        return f"focal length {'fx' if d == 0 else 'fy'} = {arr[t, d]} at step {t} is not positive"
    return None


def extrinsics_problem(extrinsics: np.ndarray, frames: int) -> str | None:
    """Why `extrinsics` is not a stored camera's [T, 4, 4] rigid camera-to-world transform (None when it is):
    finite, an orthonormal rotation with determinant +1 (within RIGID_TOL), last row 0 0 0 1."""
    arr = np.asarray(extrinsics)
    if arr.shape != (frames, 4, 4):
        return f"expected [T={frames}, 4, 4] camera-to-world matrices, got {list(arr.shape)}"
    if not np.issubdtype(arr.dtype, np.floating):
        return f"expected floating point values, got {arr.dtype}"
    bad = ~np.isfinite(arr)
    if bad.any():
        t, i, j = np.argwhere(bad)[0]
        return f"non-finite value {arr[t, i, j]} at step {t}, entry [{i}, {j}]"
    last = np.abs(arr[:, 3, :] - [0.0, 0.0, 0.0, 1.0]).max(axis=1)  # [T]
    if (last > 1e-9).any():
        t = int(np.argmax(last))
        return f"last row {arr[t, 3].tolist()} at step {t} is not 0 0 0 1"
    rot = arr[:, :3, :3].astype(np.float64)  # [T, 3, 3]
    ortho = np.abs(np.swapaxes(rot, 1, 2) @ rot - np.eye(3)).max(axis=(1, 2))  # [T]
    if (ortho > RIGID_TOL).any():
        t = int(np.argmax(ortho))
        return f"rotation at step {t} is not orthonormal (max |R^T R - I| = {ortho[t]:.2e})"
    det = np.linalg.det(rot)  # [T]
    if (np.abs(det - 1.0) > RIGID_TOL).any():
        t = int(np.argmax(np.abs(det - 1.0)))
        return f"rotation at step {t} has determinant {det[t]:.6f} (a reflection, not a rotation)"
    return None


def timestamps_problem(timestamps: np.ndarray, frames: int) -> str | None:
    """Why `timestamps` is not a stored int64 [T] of strictly increasing nanoseconds (None when it is)."""
    arr = np.asarray(timestamps)
    if arr.shape != (frames,):
        return f"expected [T={frames}] nanoseconds, got {list(arr.shape)}"
    if arr.dtype != np.int64:
        return f"expected int64 nanoseconds, got {arr.dtype}"
    steps = np.diff(arr)
    if (steps <= 0).any():
        t = int(np.argmax(steps <= 0))
        return f"not strictly increasing: frame {t + 1} at {arr[t + 1]} ns after frame {t} at {arr[t]} ns"
    return None


def fixed_rate_timestamps(steps: np.ndarray, fps: float) -> np.ndarray:
    """int64 [T] frame times of recorded step indices `steps` [T] at a fixed control rate:
    round(k * 1e9 / fps) ns for step k."""
    return np.rint(np.asarray(steps, dtype=np.float64) * 1e9 / float(fps)).astype(np.int64)
