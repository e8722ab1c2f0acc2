"""Rigid transforms: SE(3) inversion, Euler angles and axis-angle ↔ rotation matrices.

Angles are radians about the camera axes (x right, y down, z forward). The Euler convention is
``R = Rx(rx) · Ry(ry) · Rz(rz)`` for a vector ``(rx, ry, rz)``: ``rx`` is pitch, ``ry`` yaw and
``rz`` roll of a forward-looking camera. The pose network's 6-vectors are
``(tx, ty, tz, r1, r2, r3)`` with the rotation part in one of the two parameterisations
(docs/design.md: model); :func:`pose_vector_to_matrix` turns them into ``[R | t]``.
"""

from __future__ import annotations

import torch

from depthformer.geometry.precision import full_precision, small_matmul

ROTATIONS = ("euler", "axis_angle")


@full_precision
def invert_se3(T: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms ``[R | t] → [Rᵀ | −Rᵀ t]``.

    Args:
        T: (..., 4, 4) rigid transforms.

    Returns:
        (..., 4, 4) inverses, exact for rigid inputs (no general matrix inverse).
    """
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"T: expected shape (..., 4, 4), got {tuple(T.shape)}")
    R_inv = T[..., :3, :3].transpose(-1, -2)
    t_inv = -small_matmul(R_inv, T[..., :3, 3:])
    out = torch.zeros_like(T)
    out[..., :3, :3] = R_inv
    out[..., :3, 3:] = t_inv
    out[..., 3, 3] = 1.0
    return out


def _axis_rotation(angle: torch.Tensor, axis: int) -> torch.Tensor:
    """(..., 3, 3) rotation by ``angle`` (...) radians about coordinate axis 0, 1 or 2."""
    c, s = torch.cos(angle), torch.sin(angle)
    one, zero = torch.ones_like(angle), torch.zeros_like(angle)
    if axis == 0:
        rows = [one, zero, zero, zero, c, -s, zero, s, c]
    elif axis == 1:
        rows = [c, zero, s, zero, one, zero, -s, zero, c]
    else:
        rows = [c, -s, zero, s, c, zero, zero, zero, one]
    return torch.stack(rows, dim=-1).reshape(*angle.shape, 3, 3)


@full_precision
def euler_to_matrix(angles: torch.Tensor) -> torch.Tensor:
    """Rotation matrices from Euler angles.

    Args:
        angles: (..., 3) ``(rx, ry, rz)`` in radians.

    Returns:
        (..., 3, 3) ``Rx(rx) @ Ry(ry) @ Rz(rz)``.
    """
    rx, ry, rz = (_axis_rotation(angles[..., i], i) for i in range(3))
    return small_matmul(small_matmul(rx, ry), rz)


def matrix_to_euler(R: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`euler_to_matrix` for ``|ry| < π/2``.

    Args:
        R: (..., 3, 3) rotation matrices.

    Returns:
        (..., 3) ``(rx, ry, rz)`` in radians.
    """
    # R = Rx Ry Rz: R[0,2] = sin ry, R[1,2] = -sin rx cos ry, R[2,2] = cos rx cos ry,
    # R[0,1] = -cos ry sin rz, R[0,0] = cos ry cos rz.
    ry = torch.asin(R[..., 0, 2].clamp(-1.0, 1.0))
    rx = torch.atan2(-R[..., 1, 2], R[..., 2, 2])
    rz = torch.atan2(-R[..., 0, 1], R[..., 0, 0])
    return torch.stack([rx, ry, rz], dim=-1)


def _skew(v: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) cross-product matrices of (..., 3) vectors."""
    x, y, z = v.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*v.shape, 3)


@full_precision
def axis_angle_to_matrix(rotvec: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula, smooth through zero.

    Args:
        rotvec: (..., 3) axis times angle in radians.

    Returns:
        (..., 3, 3) rotation matrices ``I + a [v]× + b [v]×²`` with ``a = sin θ / θ`` and
        ``b = (1 − cos θ) / θ²``, using Taylor series for small ``θ``.
    """
    theta2 = (rotvec * rotvec).sum(-1, keepdim=True)[..., None]  # (..., 1, 1)
    small = theta2 < 1e-8
    safe2 = torch.where(small, torch.ones_like(theta2), theta2)
    theta = safe2.sqrt()
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / safe2)
    K = _skew(rotvec)
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device).expand_as(K)
    return eye + a * K + b * small_matmul(K, K)


def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`axis_angle_to_matrix` for angles below π.

    Args:
        R: (..., 3, 3) rotation matrices.

    Returns:
        (..., 3) rotation vectors in radians.
    """
    cos = ((R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0) / 2.0).clamp(-1.0, 1.0)
    theta = torch.acos(cos)
    axis = torch.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], dim=-1
    )  # = 2 sin θ · axis
    sin = torch.sin(theta)
    small = sin.abs() < 1e-6
    scale = torch.where(small, 0.5 + theta**2 / 12.0, theta / (2.0 * torch.where(small, torch.ones_like(sin), sin)))
    return axis * scale[..., None]


@full_precision
def pose_vector_to_matrix(vec: torch.Tensor, rotation: str = "euler") -> torch.Tensor:
    """Rigid transforms from 6-DoF vectors.

    Args:
        vec: (..., 6) ``(tx, ty, tz)`` in metres then the rotation 3-vector in radians.
        rotation: ``"euler"`` (see :func:`euler_to_matrix`) or ``"axis_angle"``.

    Returns:
        (..., 4, 4) transforms ``[R | t]``.
    """
    if vec.shape[-1] != 6:
        raise ValueError(f"vec: expected shape (..., 6), got {tuple(vec.shape)}")
    if rotation == "euler":
        R = euler_to_matrix(vec[..., 3:])
    elif rotation == "axis_angle":
        R = axis_angle_to_matrix(vec[..., 3:])
    else:
        raise ValueError(f"rotation: expected one of {ROTATIONS}, got {rotation!r}")
    top = torch.cat([R, vec[..., :3, None]], dim=-1)  # (..., 3, 4)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)
