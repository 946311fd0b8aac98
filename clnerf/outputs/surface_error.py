"""How far an exported mesh is from the built-in scene's true surfaces,
which are known analytically (:mod:`clnerf.data.builtin`).

- accuracy: the distance of each mesh vertex to the true surfaces, exact
  (:func:`clnerf.data.builtin.surface_distance`);
- completeness: the distance of each true surface point seen by a training
  camera (area-uniform samples, :func:`clnerf.data.builtin.seen_from`) to
  the mesh, taken as the nearest of a dense area-uniform sample of the mesh.

Both as mean and 95th percentile, as fractions of the scene box diagonal;
together they are a Chamfer distance.
"""

from __future__ import annotations

import numpy as np

from ..data import builtin
from ..data.dataset import holdout_indices

TRUE_SAMPLES = 200_000  # true surface points, before the unseen ones are dropped
MESH_SAMPLES = 1_000_000  # points sampled on the mesh for the completeness


def builtin_surface_error(vertices: np.ndarray, faces: np.ndarray, seed: int,
                          true_samples: int = TRUE_SAMPLES,
                          mesh_samples: int = MESH_SAMPLES) -> dict:
    """Accuracy and completeness (see the module docstring) of the mesh
    (vertices float [V, 3], faces int [F, 3]) of the built-in scene of
    ``seed``: {"accuracy": {"mean", "p95"}, "completeness": {...},
    "diagonal": world units}."""
    import trimesh
    from scipy.spatial import cKDTree

    solids = builtin.still_life(np.random.default_rng(seed))
    diagonal = float(np.sqrt(3) * 2 * builtin.HALF_SIZE)
    rng = np.random.default_rng(seed)
    to_truth = builtin.surface_distance(solids, vertices.T.astype(np.float32))
    truth = builtin.surface_samples(solids, true_samples, rng)
    train = holdout_indices(builtin.NUM_VIEWS, "the built-in scene")["train"]
    poses = builtin.hemisphere_cameras(builtin.NUM_VIEWS, builtin.CAMERA_DISTANCE)[train]
    focal = builtin.focal_from_angle(builtin.CAMERA_ANGLE, builtin.IMAGE_SIZE)
    truth = truth[:, builtin.seen_from(solids, truth, poses, focal, builtin.IMAGE_SIZE)]
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    on_mesh, _ = trimesh.sample.sample_surface(mesh, mesh_samples, seed=seed)
    to_mesh, _ = cKDTree(on_mesh).query(truth.T)
    return {"accuracy": summary(to_truth, diagonal), "completeness": summary(to_mesh, diagonal),
            "diagonal": diagonal, "true_points": int(truth.shape[1])}


def summary(distances: np.ndarray, diagonal: float) -> dict:
    return {"mean": float(np.mean(distances)) / diagonal,
            "p95": float(np.percentile(distances, 95)) / diagonal}
