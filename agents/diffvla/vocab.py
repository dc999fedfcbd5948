"""DiffVLA's trajectory vocabulary (k-means anchors) and the trajectory normalisation.

Both are fitted to simdrive's own training split (DiffusionDrive's constants were fitted to NAVSIM speeds)
and stored in the checkpoint.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from sklearn.cluster import KMeans


def fit_anchors(targets: np.ndarray, k: int = 32, seed: int = 0) -> np.ndarray:
    """K-means over the flattened (8 x 2) future (x, y) of `targets` (N, 8, >=2) -> (k, 8, 2) float32 anchors.

    Deterministic for a given seed (k-means++ init, n_init fixed to 4, single-threaded Lloyd is not needed:
    sklearn's result only depends on the seed). Anchors are sorted by their final x, then y, so that their order
    is reproducible and readable.
    """
    targets = np.asarray(targets, dtype=np.float64)
    if targets.ndim != 3 or targets.shape[2] < 2:
        raise ValueError(f"targets must be (N, poses, >=2), got {targets.shape}")
    n, poses = targets.shape[:2]
    if n < k:
        raise ValueError(f"need at least k={k} trajectories to fit anchors, got {n}")
    flat = targets[:, :, :2].reshape(n, poses * 2)
    km = KMeans(n_clusters=k, n_init=4, random_state=seed, max_iter=300)
    km.fit(flat)
    centres = km.cluster_centers_.reshape(k, poses, 2)
    order = np.lexsort((centres[:, -1, 1], centres[:, -1, 0]))
    return centres[order].astype(np.float32)


class TrajectoryNormaliser:
    """Per-coordinate affine maps of (x, y) into about [-1, 1], heading divided by a constant.

    normalised x = (x - x_offset) / x_scale, likewise y; heading / heading_scale. Fitted as the data's
    [min, max] range per coordinate, widened by `margin` (a fraction of the half range) on each side, so the
    training data lands in [-1/(1+margin), 1/(1+margin)] and the diffusion clamp to [-1, 1] leaves headroom.
    """

    def __init__(self, x_offset: float, x_scale: float, y_offset: float, y_scale: float,
                 heading_scale: float = math.pi / 2):
        if min(x_scale, y_scale, heading_scale) <= 0:
            raise ValueError("normaliser scales must be positive")
        self.x_offset, self.x_scale = float(x_offset), float(x_scale)
        self.y_offset, self.y_scale = float(y_offset), float(y_scale)
        self.heading_scale = float(heading_scale)

    @classmethod
    def fit(cls, targets: np.ndarray, margin: float = 0.1, heading_scale: float = math.pi / 2,
            min_half_range: float = 1.0) -> TrajectoryNormaliser:
        """Fit to (N, 8, >=2) trajectories in metres. `min_half_range` [m] keeps a degenerate (e.g. all-zero y)
        coordinate from blowing up."""
        targets = np.asarray(targets, dtype=np.float64)
        params = []
        for c in range(2):
            lo, hi = float(targets[..., c].min()), float(targets[..., c].max())
            half = max((hi - lo) / 2.0, min_half_range)
            params += [(hi + lo) / 2.0, half * (1.0 + margin)]
        return cls(*params, heading_scale=heading_scale)

    def _vectors(self, like: torch.Tensor, dims: int) -> tuple[torch.Tensor, torch.Tensor]:
        offset = torch.tensor([self.x_offset, self.y_offset, 0.0][:dims], dtype=like.dtype, device=like.device)
        scale = torch.tensor([self.x_scale, self.y_scale, self.heading_scale][:dims], dtype=like.dtype,
                             device=like.device)
        return offset, scale

    def normalise(self, poses: torch.Tensor) -> torch.Tensor:
        """(..., 2) (x, y) or (..., 3) (x, y, heading) in metres / radians -> normalised units."""
        dims = poses.shape[-1]
        if dims not in (2, 3):
            raise ValueError(f"last dimension must be 2 or 3, got {dims}")
        offset, scale = self._vectors(poses, dims)
        return (poses - offset) / scale

    def denormalise(self, poses: torch.Tensor) -> torch.Tensor:
        """Inverse of `normalise`."""
        dims = poses.shape[-1]
        if dims not in (2, 3):
            raise ValueError(f"last dimension must be 2 or 3, got {dims}")
        offset, scale = self._vectors(poses, dims)
        return poses * scale + offset

    def to_dict(self) -> dict:
        return {"x_offset": self.x_offset, "x_scale": self.x_scale, "y_offset": self.y_offset,
                "y_scale": self.y_scale, "heading_scale": self.heading_scale}

    @classmethod
    def from_dict(cls, values: dict) -> TrajectoryNormaliser:
        return cls(**values)

    def __repr__(self) -> str:
        return f"TrajectoryNormaliser({self.to_dict()})"
