"""The sensor DiffVLA: the ground-truth model's planner and guidance on top of its own perception (perception.py).

What changes against `DiffVLA` (model.py), and nothing else:

- the dense branch's BEV features come from the cameras and the LiDAR (`SensorBEV`) instead of the true raster;
- the sparse branch's agent and map tokens are the perception heads' detections (`Perception.decode`), in the
  true tokens' layout, so the planner attends to them as it does to the true ones;
- the VLM (`CameraVLM`) reads the three front camera images with the prompt instead of the top-down render;
- the lane token and the guided choice read the ego's lane from the lane head (`perceived_lane_shifts`), not
  from the true lane graph.

Its batch is `SENSOR_KEYS` (the rendered sensors, the ego status, the command and the prompt); the ground truth
(`TRUTH_KEYS`) enters only the training losses.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from simdrive.frames import EGO_LENGTH, EGO_WIDTH, REAR_AXLE_TO_CENTER, wrap_angle

from .config import BEV_BEHIND, BEV_RESOLUTION, BEV_SIZE, DiffVLAConfig
from .features import _lateral
from .model import LANE_COLUMNS, LANE_HEADING_SCALE, DiffVLA, sample_bev
from .perception import Perception, SensorBEV, perception_loss
from .vlm import CameraVLM

SENSOR_KEYS = ("ego_status", "command", "prompt", "images", "lidar")
TRUTH_KEYS = ("agents", "map_points", "map_types", "map_mask", "bev")  # the perception heads' targets
PERCEPTION_WEIGHTS = {"agent_heat": 1.0, "agent_reg": 1.0, "map_type": 1.0, "map_points": 1.0, "raster": 2.0,
                      "lane": 2.0}


class SensorDiffVLA(DiffVLA):
    vlm_input = "images"

    def __init__(self, config: DiffVLAConfig, anchors, normaliser, prompt_vocab_size: int = 64):
        super().__init__(config, anchors, normaliser, prompt_vocab_size)
        self.bev_encoder = SensorBEV(config.bev_channels)
        self.vlm = CameraVLM(prompt_vocab_size, config.vlm_d_model, config.vlm_layers, heads=4)
        self.perception = Perception(config.bev_channels)

    def bev_features(self, batch) -> torch.Tensor:
        return batch["bev_features"]  # `_encode` perceives first (`perceived_batch`)

    def perceive(self, batch):
        """-> (BEV features (B, C, 32, 32), the heads' raw outputs, their decoded detections)."""
        bev = self.bev_encoder(batch["lidar"], batch["images"])
        outputs = self.perception(bev, batch["command"])
        return bev, outputs, Perception.decode(outputs)

    @staticmethod
    def perceived_batch(batch, bev, decoded) -> dict:
        """The batch with the BEV features and the detections where the ground-truth model has the true tokens
        (detached: the planner's loss reaches the perception through the BEV features only)."""
        return {**batch, "bev_features": bev, "agents": decoded["agents"].detach(),
                "map_points": decoded["map_points"].detach(), "map_types": decoded["map_types"],
                "map_mask": decoded["map_mask"], "lane_pose": decoded["lane_pose"].detach()}

    def _encode(self, batch, decisions, generator=None, with_seg: bool = True, strength=None):
        if "bev_features" not in batch:
            bev, _, decoded = self.perceive(batch)
            batch = self.perceived_batch(batch, bev, decoded)
        return super()._encode(batch, decisions, generator, with_seg, strength)

    def sensor_loss(self, batch, labels, truth, decisions, generator=None, planner: bool = True,
                    lateral_weight: float = 1.0):
        """-> (total, {name: detached scalar}): the perception losses against `truth` (`TRUTH_KEYS`), the BEV
        segmentation, and with `planner` the planner's loss on the perceived batch (`DiffVLA.loss`)."""
        bev, outputs, decoded = self.perceive(batch)
        parts = perception_loss(outputs, truth)
        if planner:  # its total has the BEV segmentation in it (`seg_weight`)
            total, planner_parts = DiffVLA.loss(self, self.perceived_batch(batch, bev, decoded), labels, decisions,
                                                generator, lateral_weight)
        else:
            seg = F.binary_cross_entropy_with_logits(self.seg_head(bev), labels["seg"].float())
            total, planner_parts = self.config.seg_weight * seg, {"seg": seg.detach()}
        total = total + sum(PERCEPTION_WEIGHTS[name] * value for name, value in parts.items())
        out = {name: value.detach() for name, value in parts.items()}
        out.update(planner_parts)
        out["total"] = total.detach()
        return total, out


DRIVABLE_FLOOR = 0.5  # the perceived drivable probability every footprint corner of an admissible plan keeps


def footprint_corners(poses: torch.Tensor) -> torch.Tensor:
    """(..., 8, 3) rear-axle poses -> (..., 8 * 4, 2) the ego box's corners at each pose."""
    c, s = poses[..., 2].cos(), poses[..., 2].sin()
    centre = poses[..., :2] + REAR_AXLE_TO_CENTER * torch.stack([c, s], dim=-1)
    corners = []
    for along, across in ((1, 1), (1, -1), (-1, -1), (-1, 1)):
        dx, dy = along * EGO_LENGTH / 2, across * EGO_WIDTH / 2
        corners.append(centre + torch.stack([c * dx - s * dy, s * dx + c * dy], dim=-1))
    return torch.stack(corners, dim=-2).flatten(-3, -2)


def on_perceived_road(drivable: torch.Tensor, candidates: torch.Tensor, heading: torch.Tensor | None = None,
                      floor: float = DRIVABLE_FLOOR) -> torch.Tensor:
    """(B, K) bool: which candidate plans (B, K, 8, 3) keep every footprint corner where the seg head's drivable
    probability (B, 32, 32) is at least `floor` (bilinear between its 2 m cells). Beyond the BEV window's far
    edge (a highway plan's last 2 s) the road is taken to go on straight along the perceived lane's `heading`
    (B,) [rad] (default: the ego's): a corner there is tried where it meets the window's last row moving back
    along the lane. Corners beside or behind the window pass."""
    b, k = candidates.shape[:2]
    corners = footprint_corners(candidates.float()).reshape(b, -1, 2)
    x, y = corners[..., 0], corners[..., 1]
    far = BEV_SIZE * BEV_RESOLUTION - BEV_BEHIND - BEV_RESOLUTION * 4 / 2  # the last 2 m row's centre
    if heading is not None:
        y = y - (x - far).clamp(min=0.0) * torch.tan(heading.float().clamp(-1.0, 1.0))[:, None]
    x = x.clamp(max=far)
    probability = sample_bev(drivable[:, None].float(), torch.stack([x, y], dim=-1))[..., 0]
    seen = (x > -BEV_BEHIND) & (x <= far) & (y.abs() < BEV_SIZE * BEV_RESOLUTION / 2)
    return ((probability >= floor) | ~seen).reshape(b, k, -1).all(-1)


def perceived_lane_heading(lane) -> float | None:
    """[rad] the perceived lane's direction from `lane_pose` features (6,): the centerline's, else the route's,
    else None."""
    for column in LANE_COLUMNS.values():  # the centerline's, then the route's
        if lane[column + 2] > 0.5:
            return float(lane[column + 1]) / LANE_HEADING_SCALE
    return None


def perceived_lane_shifts(lane, ends) -> np.ndarray:
    """[m] (K,) how far plan endpoints (K, 2) end left of where the ego is in its own lane, as `lane_shifts` but
    against the perceived lane (`lane_pose` features (6,) from the lane head): its centerline taken straight
    from where the ego is, in its perceived direction (else the route's; else the ego's own heading line)."""
    ends = np.atleast_2d(np.asarray(ends, dtype=np.float64))
    heading = perceived_lane_heading(np.asarray(lane, dtype=np.float64))
    if heading is None:
        return ends[:, 1].copy()
    return -np.sin(heading) * ends[:, 0] + np.cos(heading) * ends[:, 1]  # across the lane's direction


def perceived_lateral(candidates, lane) -> np.ndarray:
    """LATERAL indices (K,) of what candidate plans (K, 8, 3) do against the perceived lane (`plan_decisions`'s
    lateral rule)."""
    poses = np.asarray(candidates, dtype=np.float64)
    return _lateral(wrap_angle(poses[:, -1, 2]), perceived_lane_shifts(lane, poses[:, -1, :2]))


__all__ = ["DRIVABLE_FLOOR", "PERCEPTION_WEIGHTS", "SENSOR_KEYS", "SensorDiffVLA", "TRUTH_KEYS",
           "footprint_corners", "on_perceived_road", "perceived_lane_heading",
           "perceived_lane_shifts", "perceived_lateral"]
