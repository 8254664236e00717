"""Camera geometry of VGGT-Omega: the 9-d pose encoding <-> extrinsics / intrinsics, and depth unprojection.

Pose encoding [..., 9] = [T (3), q (4, xyzw: scalar last), fov_h, fov_w]. `[R(q) | T]` is the
camera-from-world extrinsic (OpenCV camera: x right, y down, z forward), so T is not the camera centre;
an unnormalised q gives the rotation of q / |q|. fov_h / fov_w are the vertical / horizontal fields of view
in radians; fy = (H/2) / tan(fov_h/2), fx = (W/2) / tan(fov_w/2), principal point (W/2, H/2).

Unprojection follows the official demo: integer pixel coordinates (column x = 0..W-1, row y = 0..H-1, no
+0.5), p_cam = ((x - cx) / fx * d, (y - cy) / fy * d, d), p_world = R^T (p_cam - T).
"""

from __future__ import annotations

import torch
from torch import Tensor

POSE_ENCODING_DIM = 9  # translation (3) + quaternion (4) + fov_h, fov_w


def quaternion_to_rotation(quaternion: Tensor) -> Tensor:
    """[..., 4] quaternion (x, y, z, w) -> rotation [..., 3, 3]; q need not be normalised."""
    x, y, z, w = quaternion.unbind(-1)  # each [...]
    s = 2.0 / (quaternion * quaternion).sum(-1)  # [...]
    entries = (
        1 - s * (y * y + z * z),
        s * (x * y - z * w),
        s * (x * z + y * w),
        s * (x * y + z * w),
        1 - s * (x * x + z * z),
        s * (y * z - x * w),
        s * (x * z - y * w),
        s * (y * z + x * w),
        1 - s * (x * x + y * y),
    )
    return torch.stack(entries, dim=-1).unflatten(-1, (3, 3))  # [..., 3, 3]


def rotation_to_quaternion(rotation: Tensor) -> Tensor:
    """Rotation [..., 3, 3] -> unit quaternion [..., 4] (x, y, z, w) with w >= 0.

    Shepperd's method: of the four expressions for q_k * q built from the matrix, use the one whose q_k^2
    is largest (the best conditioned)."""
    if rotation.shape[-2:] != (3, 3):
        raise ValueError(f"expected rotations [..., 3, 3], got shape {tuple(rotation.shape)}")
    m = rotation
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]  # each [...]
    four_squares = torch.stack(  # (4x^2, 4y^2, 4z^2, 4w^2)
        [1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22, 1 + m00 + m11 + m22], dim=-1
    ).clamp_min(0.0)  # [..., 4]
    xy, xz, yz = (
        m[..., 1, 0] + m[..., 0, 1],
        m[..., 0, 2] + m[..., 2, 0],
        m[..., 2, 1] + m[..., 1, 2],
    )  # 4xy ...
    xw, yw, zw = (
        m[..., 2, 1] - m[..., 1, 2],
        m[..., 0, 2] - m[..., 2, 0],
        m[..., 1, 0] - m[..., 0, 1],
    )  # 4xw ...
    sq = four_squares.unbind(-1)
    candidates = torch.stack(  # row k = 4 q_k * (x, y, z, w)
        [
            torch.stack([sq[0], xy, xz, xw], dim=-1),
            torch.stack([xy, sq[1], yz, yw], dim=-1),
            torch.stack([xz, yz, sq[2], zw], dim=-1),
            torch.stack([xw, yw, zw, sq[3]], dim=-1),
        ],
        dim=-2,
    )  # [..., 4, 4]
    best = four_squares.argmax(dim=-1, keepdim=True)  # [..., 1]
    row = candidates.gather(-2, best[..., None].expand(*best.shape, 4)).squeeze(-2)  # [..., 4] = 4 q_k q
    quaternion = row / (2.0 * four_squares.gather(-1, best).sqrt())  # [..., 4] = sign(q_k) q
    return torch.where(quaternion[..., 3:] < 0, -quaternion, quaternion)  # [..., 4], w >= 0


def pose_encoding_to_camera(pose_encoding: Tensor, image_size: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """[..., 9] pose encoding, image (H, W) -> (extrinsics [..., 3, 4] camera-from-world, intrinsics
    [..., 3, 3]), in the encoding's dtype."""
    if pose_encoding.shape[-1] != POSE_ENCODING_DIM:
        raise ValueError(f"expected a pose encoding [..., 9], got shape {tuple(pose_encoding.shape)}")
    height, width = image_size
    translation = pose_encoding[..., :3]  # [..., 3]
    rotation = quaternion_to_rotation(pose_encoding[..., 3:7])  # [..., 3, 3]
    extrinsics = torch.cat([rotation, translation[..., None]], dim=-1)  # [..., 3, 4]
    fy = (height / 2.0) / torch.tan(pose_encoding[..., 7] / 2.0)  # [...]
    fx = (width / 2.0) / torch.tan(pose_encoding[..., 8] / 2.0)  # [...]
    zero, one = torch.zeros_like(fx), torch.ones_like(fx)
    cx, cy = torch.full_like(fx, width / 2), torch.full_like(fx, height / 2)
    entries = (fx, zero, cx, zero, fy, cy, zero, zero, one)
    intrinsics = torch.stack(entries, dim=-1).unflatten(-1, (3, 3))  # [..., 3, 3]
    return extrinsics, intrinsics


def camera_to_pose_encoding(extrinsics: Tensor, intrinsics: Tensor, image_size: tuple[int, int]) -> Tensor:
    """extrinsics [..., 3, 4] (or [..., 4, 4]) camera-from-world, intrinsics [..., 3, 3], image (H, W) ->
    pose encoding [..., 9] with a unit quaternion, w >= 0 (the inverse of `pose_encoding_to_camera`)."""
    if extrinsics.shape[-2:] not in ((3, 4), (4, 4)) or intrinsics.shape[-2:] != (3, 3):
        raise ValueError(
            f"expected extrinsics [..., 3, 4] and intrinsics [..., 3, 3], got {tuple(extrinsics.shape)} and "
            f"{tuple(intrinsics.shape)}"
        )
    height, width = image_size
    translation = extrinsics[..., :3, 3]  # [..., 3]
    quaternion = rotation_to_quaternion(extrinsics[..., :3, :3])  # [..., 4]
    fov_h = 2 * torch.atan((height / 2) / intrinsics[..., 1, 1])  # [...]
    fov_w = 2 * torch.atan((width / 2) / intrinsics[..., 0, 0])  # [...]
    return torch.cat([translation, quaternion, fov_h[..., None], fov_w[..., None]], dim=-1)  # [..., 9]


def depth_to_camera_points(depth: Tensor, intrinsics: Tensor) -> Tensor:
    """depth [..., H, W, 1] (the dense head's layout), intrinsics [..., 3, 3] -> camera-frame points
    [..., H, W, 3], in the dtype of the inputs' promotion."""
    if depth.dim() < 3 or depth.shape[-1] != 1:
        raise ValueError(f"expected depth [..., H, W, 1], got shape {tuple(depth.shape)}")
    d = depth[..., 0]  # [..., H, W]
    height, width = d.shape[-2:]
    dtype = torch.promote_types(d.dtype, intrinsics.dtype)
    rows = torch.arange(height, dtype=dtype, device=d.device)[:, None]  # [H, 1]
    cols = torch.arange(width, dtype=dtype, device=d.device)[None, :]  # [1, W]
    fx, fy = intrinsics[..., 0, 0, None, None], intrinsics[..., 1, 1, None, None]  # each [..., 1, 1]
    cx, cy = intrinsics[..., 0, 2, None, None], intrinsics[..., 1, 2, None, None]  # each [..., 1, 1]
    x_cam = (cols - cx) / fx * d  # [..., H, W]
    y_cam = (rows - cy) / fy * d  # [..., H, W]
    return torch.stack([x_cam, y_cam, d.to(x_cam.dtype)], dim=-1)  # [..., H, W, 3]


def depth_to_world_points(
    depth: Tensor,
    extrinsics: Tensor,
    intrinsics: Tensor,
    compute_dtype: torch.dtype = torch.float64,
) -> Tensor:
    """depth [..., H, W, 1], extrinsics [..., 3, 4] camera-from-world, intrinsics [..., 3, 3] -> world points
    [..., H, W, 3] in depth's dtype. Computed in `compute_dtype` (float64, as the official numpy demo)."""
    if extrinsics.shape[-2:] not in ((3, 4), (4, 4)):
        raise ValueError(f"expected extrinsics [..., 3, 4], got shape {tuple(extrinsics.shape)}")
    camera = depth_to_camera_points(depth.to(compute_dtype), intrinsics.to(compute_dtype))  # [..., H, W, 3]
    rotation = extrinsics[..., :3, :3].to(compute_dtype)  # [..., 3, 3]
    translation = extrinsics[..., :3, 3].to(compute_dtype)  # [..., 3]
    relative = camera - translation[..., None, None, :]  # [..., H, W, 3]
    world = relative @ rotation[..., None, :, :]  # [..., H, W, 3]: row vector v @ R = R^T v
    return world.to(depth.dtype)


def invert_rigid(transform: Tensor) -> Tensor:
    """[..., 4, 4] rigid transforms [R | t] -> their inverses [R^T | -R^T t] (exact for rotations)."""
    if transform.shape[-2:] != (4, 4):
        raise ValueError(f"expected rigid transforms [..., 4, 4], got shape {tuple(transform.shape)}")
    rotation_t = transform[..., :3, :3].transpose(-1, -2)  # [..., 3, 3]
    translation = -(rotation_t @ transform[..., :3, 3:])  # [..., 3, 1]
    top = torch.cat([rotation_t, translation], dim=-1)  # [..., 3, 4]
    return torch.cat([top, transform[..., 3:, :]], dim=-2)  # [..., 4, 4]


def relative_extrinsics(camera_to_world: Tensor) -> Tensor:
    """Camera-to-world poses [..., S, 4, 4] (OpenCV axes, any world frame) -> VGGT's extrinsics [..., S, 4, 4]:
    camera-from-world with the FIRST view's camera as the world, E_i = C_i^-1 C_0 (so E_0 = I). VGGT trains
    and predicts cameras in this frame."""
    if camera_to_world.dim() < 3 or camera_to_world.shape[-2:] != (4, 4):
        raise ValueError(f"expected camera-to-world poses [..., S, 4, 4], got {tuple(camera_to_world.shape)}")
    first = camera_to_world[..., :1, :, :]  # [..., 1, 4, 4]
    return invert_rigid(camera_to_world) @ first  # [..., S, 4, 4]


def rotation_angle_degrees(rotation: Tensor) -> Tensor:
    """[..., 3, 3] rotations -> their rotation angles in degrees, acos((trace - 1) / 2)."""
    trace = rotation.diagonal(dim1=-2, dim2=-1).sum(-1)  # [...]
    return torch.rad2deg(torch.acos(((trace - 1) / 2).clamp(-1.0, 1.0)))


def vector_angle_degrees(a: Tensor, b: Tensor) -> Tensor:
    """[..., 3] x [..., 3] -> the angle between the vectors in degrees (atan2 of |a x b| and a . b)."""
    return torch.rad2deg(torch.atan2(torch.linalg.cross(a, b).norm(dim=-1), (a * b).sum(-1)))


def camera_errors(
    pred_encoding: Tensor, true_encoding: Tensor, image_size: tuple[int, int]
) -> dict[str, Tensor]:
    """Camera errors of predicted vs true pose encodings [S, 9] of one timestep (the true one relative to its
    first view), for the pairs (first view, view i), i >= 1, as VGGT's relative pose metrics take them:

    - `rotation_deg` [S-1]: the angle of R_rel_pred R_rel_true^T, R_rel = R_i R_0^T;
    - `translation_deg` [S-1]: the angle between t_rel_pred and t_rel_true, t_rel = t_i - R_rel t_0 (the
      direction: VGGT's cameras are up to scale);
    - `fov_deg` [S, 2]: |fov_pred - fov_true| (vertical, horizontal) of every view."""
    if pred_encoding.shape != true_encoding.shape or pred_encoding.dim() != 2:
        raise ValueError(
            f"expected two pose encodings [S, 9], got {tuple(pred_encoding.shape)} and {tuple(true_encoding.shape)}"
        )
    relative = []
    for encoding in (pred_encoding, true_encoding):
        extrinsics, _ = pose_encoding_to_camera(encoding.double(), image_size)  # [S, 3, 4]
        rotation, translation = extrinsics[:, :, :3], extrinsics[:, :, 3]  # [S, 3, 3], [S, 3]
        rel_rotation = rotation[1:] @ rotation[0].T  # [S-1, 3, 3]
        rel_translation = translation[1:] - (rel_rotation @ translation[0])  # [S-1, 3]
        relative.append((rel_rotation, rel_translation))
    (pred_r, pred_t), (true_r, true_t) = relative
    fov = (pred_encoding[:, 7:] - true_encoding[:, 7:]).double().abs()  # [S, 2]
    return {
        "rotation_deg": rotation_angle_degrees(pred_r @ true_r.transpose(-1, -2)),
        "translation_deg": vector_angle_degrees(pred_t, true_t),
        "fov_deg": torch.rad2deg(fov),
    }
