"""Depth refinement of final poses: point-to-plane ICP of the observed cloud onto the model (the
``waldo-icp`` preset; BOP's depth-refinement track).

SAM-6D and WALDO report RGB-D results without it; BOP lists methods that refine their poses with
depth separately, and ``waldo-icp`` is that variant of ``waldo`` (``pipeline.depth_refinement``). Each
of the K final poses starts one ICP: the observed cloud (normalised units, downsampled to
``settings.icp_voxel``) against the object's whole reference cloud, in the stages of
``settings.icp_distances`` (``waldo.prior.FPFH_ICP_REGISTRATION``'s: 0.3 then 0.1 radius, the
``fpfh-icp`` baseline's tuned ICP). A pose ICP cannot attach to the surface (fitness 0) is kept as it was.
Deterministic: ICP draws nothing at random.
"""

from __future__ import annotations

import numpy as np

from waldo.descriptors import open3d_cloud, open3d_threads
from waldo.geometry import invert_rigid
from waldo.prior import FPFH_ICP_REGISTRATION, RegistrationSettings, point_to_plane_icp, reference_cloud

__all__ = ["icp_refine"]

ICP_ITERATIONS = 30


def icp_refine(
    R: np.ndarray,
    t: np.ndarray,
    obs_points: np.ndarray,
    obs_normals: np.ndarray,
    model_points: np.ndarray,
    model_normals: np.ndarray,
    settings: RegistrationSettings = FPFH_ICP_REGISTRATION,
) -> tuple[np.ndarray, np.ndarray]:
    """Poses (R (K, 3, 3), t (K, 3); p_obs = R p_model + t, normalised units) after point-to-plane
    ICP from each. obs_points / obs_normals: (N, 3) normalised observation frame; model_points /
    model_normals: the object's reference cloud (``waldo.prior.model_reference``; its Open3D cloud
    is cached by the array's identity)."""
    import open3d as o3d

    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if R.ndim != 3 or R.shape[1:] != (3, 3) or t.shape != (len(R), 3):
        raise ValueError(f"icp_refine: R must be (K, 3, 3) and t (K, 3); got {R.shape} and {t.shape}")
    R_out, t_out = R.copy(), t.copy()
    with open3d_threads(1), o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        source = open3d_cloud(obs_points, obs_normals, settings.icp_voxel, unit_normals=True)
        target = reference_cloud(model_points, model_normals)
        if len(source.points) < 3:
            return R_out, t_out
        for k in range(len(R)):
            # ICP registers observation -> model: start from the inverse of the model -> observation pose
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = invert_rigid(R[k], t[k])
            T, result = point_to_plane_icp(source, target, T, settings.icp_distances, ICP_ITERATIONS)
            if result.fitness <= 0.0:
                continue
            R_out[k], t_out[k] = invert_rigid(T[:3, :3], T[:3, 3])
    return R_out, t_out
