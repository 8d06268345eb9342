"""Numpy pose math on camera-to-world 4x4 rigid transforms (metres, float64): the one place for it.

Quaternions are unit, w-first ``(w, x, y, z)``, canonical hemisphere ``w >= 0`` (docs/architecture.md).
Rotation conversions and Slerp go through scipy (``scipy.spatial.transform``, imported when used: it takes 0.5-2 s
to import, more than a `photoloc localize --map` answer may take); nothing here imports torch.
"""

from __future__ import annotations

import numpy as np

from photoloc.errors import DataError

__all__ = ["Posed", "interpolate_poses", "nearest_poses", "pose_error", "pose_from_position_quaternion",
           "pose_to_position_quaternion", "project_to_so3", "quaternion_from_rotation", "rotation_angle_deg",
           "rotation_from_quaternion"]


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Angles (degrees) between rotations ...x3x3 (broadcast), from the trace of Ra^T Rb projected onto SO(3).

    The projection matters for recorded rotations: 7-Scenes' KinectFusion poses are orthonormal to ~2e-4 only,
    and the raw trace would put a floor of ~1.4 deg under the angle between such a rotation and itself."""
    Ra, Rb = np.asarray(Ra, np.float64), np.asarray(Rb, np.float64)
    relative = np.swapaxes(Ra, -1, -2) @ Rb
    finite = np.isfinite(relative).all(axis=(-2, -1))  # a NaN pose (a frame never tracked) gives NaN, as before
    relative = project_to_so3(np.where(finite[..., None, None], relative, np.eye(3)))
    cos = (np.trace(relative, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.where(finite, np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))), np.nan)


def pose_error(estimate: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Errors between camera-to-world poses ...x4x4 (broadcast): (camera-centre distance m, rotation angle deg)."""
    estimate, reference = np.asarray(estimate, np.float64), np.asarray(reference, np.float64)
    translation = np.linalg.norm(estimate[..., :3, 3] - reference[..., :3, 3], axis=-1)
    return translation, rotation_angle_deg(estimate[..., :3, :3], reference[..., :3, :3])


def project_to_so3(R: np.ndarray) -> np.ndarray:
    """The nearest proper rotation (Frobenius norm, SVD) of each ...x3x3 matrix: recorded rotations are
    orthonormal only to ~1e-6, which evo and scipy may refuse."""
    U, _, Vt = np.linalg.svd(np.asarray(R, np.float64))
    d = np.sign(np.linalg.det(U @ Vt))
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    return U @ Vt


def quaternion_from_rotation(R: np.ndarray) -> np.ndarray:
    """3x3 rotation (or ...x3x3) -> unit quaternion (w, x, y, z), w >= 0 (w = 0: the first non-zero component
    > 0, as scipy's canonical form), float64. One matrix: evo's quaternion_from_matrix (numpy only); several:
    scipy (the same to 1e-15)."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape == (3, 3) and np.all(np.isfinite(R)):
        from evo.core.transformations import quaternion_from_matrix

        M = np.eye(4)
        M[:3, :3] = R
        q = quaternion_from_matrix(M)  # the nearest rotation's quaternion (eigenvector), w >= 0
        q = q / np.linalg.norm(q)
        if q[0] == 0.0:
            nonzero = np.flatnonzero(q[1:])
            if nonzero.size and q[1 + nonzero[0]] < 0:
                q = -q
        return q
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat(canonical=True, scalar_first=True)


def rotation_from_quaternion(q: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z) (normalised here; ...x4) -> 3x3 rotation matrix, float64 (scipy)."""
    q = np.asarray(q, dtype=np.float64)
    if not np.all(np.isfinite(q)) or np.any(np.linalg.norm(q, axis=-1) < 1e-12):
        raise DataError(f"quaternion must be finite and non-zero, got {q.tolist()}")
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(q, scalar_first=True).as_matrix()


def pose_to_position_quaternion(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-to-world 4x4 -> (position (3,) metres = camera centre in the world, quaternion (4,) w-first, w >= 0)."""
    pose = np.asarray(pose, dtype=np.float64)
    return pose[..., :3, 3].copy(), quaternion_from_rotation(pose[..., :3, :3])


def pose_from_position_quaternion(position: np.ndarray, quaternion: np.ndarray) -> np.ndarray:
    """(position (3,), quaternion (4,) w-first) -> camera-to-world 4x4 float64."""
    pose = np.eye(4)
    pose[:3, :3] = rotation_from_quaternion(quaternion)
    pose[:3, 3] = np.asarray(position, dtype=np.float64)
    return pose


def interpolate_poses(times: np.ndarray, poses: np.ndarray, query: np.ndarray, max_diff_s: float = np.inf
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Poses at `query` times (M, seconds) from a trajectory (times N increasing, Nx4x4 camera-to-world): position
    linear, rotation Slerp (scipy) between the two samples around each query time. Returns (ok M bool, Mx4x4
    poses): ok is False where the query lies outside the trajectory or a neighbouring sample is more than
    `max_diff_s` away (then the pose is NaN)."""
    from scipy.spatial.transform import Rotation, Slerp

    times = np.asarray(times, np.float64)
    poses = np.asarray(poses, np.float64)
    query = np.asarray(query, np.float64)
    out = np.full((len(query), 4, 4), np.nan)
    n = len(times)
    j = np.searchsorted(times, query, side="left")  # times[j-1] < q <= times[j]
    exact = (j < n) & (times[np.clip(j, 0, n - 1)] == query)
    j0 = np.where(exact, j, j - 1).clip(0, n - 1)
    j1 = np.clip(j, 0, n - 1)
    ok = exact | ((j >= 1) & (j < n))
    ok &= (query - times[j0] <= max_diff_s) & (times[j1] - query <= max_diff_s)
    if np.any(ok):
        rotations = Rotation.from_matrix(poses[:, :3, :3])
        a = np.where(ok, (query - times[j0]) / np.maximum(times[j1] - times[j0], 1e-12), 0.0)
        out[ok] = np.eye(4)
        if n == 1:
            out[ok, :3, :3] = rotations.as_matrix()[0]
        else:
            out[ok, :3, :3] = Slerp(times, rotations)(query[ok]).as_matrix()
        out[ok, :3, 3] = (1 - a[ok, None]) * poses[j0[ok], :3, 3] + a[ok, None] * poses[j1[ok], :3, 3]
    return ok, out


def nearest_poses(poses: np.ndarray, c2w: np.ndarray, k: int, max_angle_deg: float = 45.0) -> list[int]:
    """Indices of the k poses (Nx4x4) nearest `c2w` by camera position, among those looking within max_angle_deg
    of it (then the others, by position), ties by index."""
    poses = np.asarray(poses, np.float64)
    dist = np.linalg.norm(poses[:, :3, 3] - np.asarray(c2w, np.float64)[:3, 3], axis=1)
    angle = rotation_angle_deg(poses[:, :3, :3], np.asarray(c2w, np.float64)[None, :3, :3])
    dist = np.where(angle <= max_angle_deg, dist, dist + 1e3)
    return [int(i) for i in np.argsort(dist, kind="stable")[:k]]


class Posed:
    """What a record with a 4x4 float64 camera-to-world `pose` says of it: `position` (3,) float64 metres (the
    camera centre) and `quaternion` (w, x, y, z), w >= 0 (the camera-to-world rotation). Frame, LocalizeResult and
    TrackResult take it, so the two are computed in one place."""

    pose: np.ndarray

    @property
    def position(self) -> np.ndarray:
        return np.asarray(self.pose, np.float64)[:3, 3].copy()

    @property
    def quaternion(self) -> np.ndarray:
        return quaternion_from_rotation(np.asarray(self.pose, np.float64)[:3, :3])
