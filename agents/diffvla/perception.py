"""The sensor DiffVLA's perception: cameras and LiDAR -> the BEV features of the dense branch, and the detected
agents and map elements the planner attends to as the ground-truth model attends to the true ones.

- `SensorBEV`: the LiDAR channels (`sensing.lidar_bev`) fused with camera features lifted onto the same grid. The
  lift samples each camera's feature map where the grid's cell centres project at two heights: on the ground
  (z = 0, where lane lines, stop lines and the road's edge are painted: exact on a flat road, as in Simple-BEV's
  and IPM's lifts) and at the lamp heads' height (where the lights' colours are). The rig is fixed, so the lift is
  one sparse matrix computed once (`lift_matrix`).
- `AgentHead`: CenterNet on the 32 x 32 BEV features: a centre heatmap and, at each centre, the sub-cell offset,
  size, heading and velocity; `decode` gives the planner's agent rows (the ground-truth model's `agents` layout).
- `MapHead`: DETR-style queries (MapTR's vectorised elements, kept small): each query cross-attends to the BEV
  features and the driving command and gives a type (`MAP_TYPES`, or none) and a 20-point polyline; trained by
  Hungarian matching against the true elements; `decode` gives the planner's map tokens (`map_points`,
  `map_types`, `map_mask`).
- `LaneHead`: where the ego stands in its lane (`model.lane_pose`'s features), for the lane token and the guided
  choice.
- the raster head: auxiliary segmentation of the lines, route and red stop lines at 32 x 32 (`RASTER_CLASSES`).

Ground truth enters only the losses (`perception_loss`), never the outputs.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment
from torch import nn

from simdrive.sensors.rig import CAMERAS

from .config import (
    AGENT_FEATURES,
    BEV_BEHIND,
    BEV_CHANNELS,
    BEV_RESOLUTION,
    BEV_SIZE,
    MAP_POINTS,
    MAP_TYPES,
    MAP_WINDOW,
    MAX_AGENTS,
)
from .model import lane_pose
from .sensing import IMAGE_HEIGHT, IMAGE_WIDTH, LIDAR_CHANNELS, SENSOR_CAMERAS
from .vlm import camera_batch

LIFT_HEIGHTS = (0.0, 4.45)  # [m] the ground and the lamp heads (simdrive.sensors.scene: head centre 4.45 m)
IMAGE_CHANNELS = 16
GRID = BEV_SIZE // 4  # the BEV features' 32 x 32 cells of 2 m
CELL = BEV_RESOLUTION * 4  # [m]
X_TOP = BEV_SIZE * BEV_RESOLUTION - BEV_BEHIND  # +48 m: row 0's top edge
Y_LEFT = BEV_SIZE * BEV_RESOLUTION / 2  # +32 m: column 0's left edge
MAP_QUERIES = 24  # the 99th percentile of true map elements in navtrain's window is 21
RASTER_CLASSES = ("solid_lines", "dashed_lines", "route", "red_stop_lines")
DETECTION_THRESHOLD = 0.3  # agent rows are the heatmap peaks scoring above this (at most MAX_AGENTS)
MAP_THRESHOLD = 0.5  # map tokens are the queries whose probability of being an element is above this
_NONE = len(MAP_TYPES)  # the map head's "no element" class


def cell_centres(size: int = BEV_SIZE) -> np.ndarray:
    """(size, size, 2) ego-frame (x, y) of the cell centres of the BEV grid at `size` cells per side."""
    step = BEV_SIZE * BEV_RESOLUTION / size
    x = X_TOP - (np.arange(size) + 0.5) * step
    y = Y_LEFT - (np.arange(size) + 0.5) * step
    return np.stack(np.meshgrid(x, y, indexing="ij"), axis=-1)


LIFT_SIZE = BEV_SIZE // 2  # the lift's 64 x 64 cells of 1 m


def lift_matrix(size: int = LIFT_SIZE, feature_size: tuple[int, int] = (IMAGE_HEIGHT // 2, IMAGE_WIDTH // 2)):
    """The lift as one fixed sparse matrix (heights * size * size, cams * h * w): row (height, cell) holds the
    bilinear weights of the feature-map pixels where that cell's centre at that height projects in each camera
    of SENSOR_CAMERAS (feature maps of `feature_size`, the images' pixel grid scaled), divided by the number of
    cameras that see it. The rig is fixed, so a lift is a sparse-dense product, whose backward is one too (much
    cheaper on a CPU than `grid_sample`'s)."""
    fh, fw = feature_size
    centres = cell_centres(size).reshape(-1, 2)
    rows, cols, values = [], [], []
    for h_index, height in enumerate(LIFT_HEIGHTS):
        points = np.concatenate([centres, np.full((len(centres), 1), height)], axis=-1)
        entries = []
        for c_index, name in enumerate(SENSOR_CAMERAS):
            uv, depth = CAMERAS[name].project(points, IMAGE_WIDTH, IMAGE_HEIGHT)
            u = (uv[:, 0] + 0.5) * fw / IMAGE_WIDTH - 0.5  # feature-map pixel coordinates (centres at integers)
            v = (uv[:, 1] + 0.5) * fh / IMAGE_HEIGHT - 0.5
            seen = (depth > 0.5) & (u >= -0.5) & (u <= fw - 0.5) & (v >= -0.5) & (v <= fh - 0.5)
            u0, v0 = np.floor(u), np.floor(v)
            corners = []
            for du, dv in ((0, 0), (1, 0), (0, 1), (1, 1)):
                weight = (1 - np.abs(u - (u0 + du))) * (1 - np.abs(v - (v0 + dv)))
                ui, vi = (u0 + du).astype(np.int64), (v0 + dv).astype(np.int64)
                keep = seen & (ui >= 0) & (ui < fw) & (vi >= 0) & (vi < fh) & (weight > 0)
                corners.append((keep, c_index * fh * fw + vi * fw + ui, np.where(keep, weight, 0.0)))
            total = np.sum([w for _, _, w in corners], axis=0)  # < 1 on the border: the pixels inside share it
            for keep, col, weight in corners:
                entries.append((np.flatnonzero(keep), col[keep], weight[keep] / total[keep], seen))
        count = np.sum([e[3] for e in entries[::4]], axis=0)  # cameras seeing each cell at this height
        for cell, col, weight, _ in entries:
            rows.append(h_index * len(centres) + cell)
            cols.append(col)
            values.append(weight / np.maximum(count[cell], 1))
    index = torch.as_tensor(np.stack([np.concatenate(rows), np.concatenate(cols)]))
    shape = (len(LIFT_HEIGHTS) * len(centres), len(SENSOR_CAMERAS) * fh * fw)
    return torch.sparse_coo_tensor(index, torch.as_tensor(np.concatenate(values), dtype=torch.float32), shape,
                                   check_invariants=True).coalesce()


class CameraEncoder(nn.Module):
    """(N, 3, H, W) RGB in [0, 1] -> (N, IMAGE_CHANNELS, H / 2, W / 2): a stride-2 stem and two residual 3 x 3
    convolutions (a receptive field of about 13 pixels: lines, edges and lamp colours are local)."""

    def __init__(self, channels: int = IMAGE_CHANNELS):
        super().__init__()
        self.stem = nn.Conv2d(3, channels, 5, stride=2, padding=2)
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.stem(images - 0.5))
        x = F.relu(self.conv1(x)) + x
        return F.relu(self.conv2(x)) + x


class SensorBEV(nn.Module):
    """(lidar (B, 8, 128, 128) {0, 1}, images (B, 3, 90, 160, 3) uint8) -> BEV features (B, C, 32, 32). The LiDAR
    channels go through a stride-4 stem, the camera features lifted onto the 64 x 64 grid (`lift_matrix`) through a
    stride-2 one; their sum is encoded as the ground-truth model's raster is (`BEVEncoder`'s 3 x 3 and 16 x 16
    context paths)."""

    def __init__(self, channels: int):
        super().__init__()
        half = channels // 2
        self.camera = CameraEncoder()
        self.register_buffer("lift_weights", lift_matrix(), persistent=False)
        self.lidar_stem = nn.Conv2d(len(LIDAR_CHANNELS), half, 4, stride=4)
        self.camera_stem = nn.Conv2d(IMAGE_CHANNELS * len(LIFT_HEIGHTS), half, 2, stride=2)
        self.conv1 = nn.Conv2d(half, half, 3, padding=1)
        self.down = nn.Conv2d(half, channels - half, 3, stride=2, padding=1)
        self.conv2 = nn.Conv2d(channels - half, channels - half, 3, padding=1)

    def lift(self, features: torch.Tensor, b: int) -> torch.Tensor:
        """Camera features (B * cams, C, h, w) -> (B, C * heights, 64, 64) on the BEV grid."""
        c = features.shape[1]
        pixels = features.reshape(b, -1, c, features.shape[2] * features.shape[3]).permute(1, 3, 0, 2)
        lifted = torch.sparse.mm(self.lift_weights, pixels.reshape(-1, b * c))  # (heights * cells, B * C)
        lifted = lifted.reshape(len(LIFT_HEIGHTS), LIFT_SIZE, LIFT_SIZE, b, c)
        return lifted.permute(3, 4, 0, 1, 2).reshape(b, c * len(LIFT_HEIGHTS), LIFT_SIZE, LIFT_SIZE)

    def forward(self, lidar: torch.Tensor, images: torch.Tensor) -> torch.Tensor:
        features = self.camera(camera_batch(images))
        x = F.relu(self.lidar_stem(lidar.float()) + self.camera_stem(self.lift(features, images.shape[0])))
        x = F.relu(self.conv1(x)) + x
        context = F.relu(self.down(x))
        context = F.relu(self.conv2(context)) + context
        up = F.interpolate(context, scale_factor=2.0, mode="bilinear", align_corners=False)
        return torch.cat([x, up], dim=1)


# -- agents -------------------------------------------------------------------------------------------------
AGENT_OUTPUTS = 9  # heatmap logit, offset (2), log size (2), cos / sin heading, velocity (2)


class AgentHead(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        self.net = nn.Sequential(nn.Conv2d(channels, channels, 3, padding=1), nn.ReLU(),
                                 nn.Conv2d(channels, AGENT_OUTPUTS, 1))
        nn.init.constant_(self.net[-1].bias[0], -math.log((1 - 0.01) / 0.01))  # CenterNet's prior

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        return self.net(bev)


def _continuous_cells(xy: torch.Tensor) -> torch.Tensor:
    """Ego-frame (x, y) (..., 2) -> continuous (row, column) on the 32 x 32 grid (cell k spans [k, k + 1))."""
    return torch.stack([(X_TOP - xy[..., 0]) / CELL, (Y_LEFT - xy[..., 1]) / CELL], dim=-1)


def agent_targets(agents: torch.Tensor, sigma: float = 0.8):
    """From the true agent rows (B, 30, 9): (heatmap (B, 32, 32) in [0, 1] with 1 at each centre's cell,
    centre cell indices (B, 30) into the flattened grid, and which rows are valid and inside the grid (B, 30))."""
    rc = _continuous_cells(agents[..., :2])
    cell = rc.floor().long()
    inside = (agents[..., 8] > 0.5) & (cell >= 0).all(-1) & (cell < GRID).all(-1)
    centre = torch.arange(GRID, dtype=agents.dtype, device=agents.device) + 0.5
    d2 = (centre[None, None, :, None] - rc[..., 0, None, None]) ** 2 \
        + (centre[None, None, None, :] - rc[..., 1, None, None]) ** 2  # (B, 30, 32, 32)
    gauss = torch.exp(-d2 / (2 * sigma**2)) * inside[..., None, None]
    index = cell[..., 0].clamp(0, GRID - 1) * GRID + cell[..., 1].clamp(0, GRID - 1)
    heat = gauss.amax(1).flatten(1).scatter_reduce(1, index, inside.to(agents.dtype), reduce="amax")
    return heat.reshape(-1, GRID, GRID), index, inside


def agent_loss(output: torch.Tensor, agents: torch.Tensor) -> dict[str, torch.Tensor]:
    """CenterNet's penalty-reduced focal loss on the heatmap and L1 on the regressions at the true centres."""
    heat, index, inside = agent_targets(agents)
    logit = output[:, 0]
    p = torch.sigmoid(logit).clamp(1e-4, 1 - 1e-4)
    positive = heat >= 1.0
    pos_loss = -(F.logsigmoid(logit) * (1 - p) ** 2)[positive].sum()
    neg_loss = -(F.logsigmoid(-logit) * p**2 * (1 - heat) ** 4)[~positive].sum()
    count = positive.sum().clamp(min=1)
    b = output.shape[0]
    flat = output[:, 1:].flatten(2)  # (B, 8, 1024)
    predicted = flat.gather(2, index[:, None, :].expand(-1, flat.shape[1], -1)).transpose(1, 2)  # (B, 30, 8)
    rc = _continuous_cells(agents[..., :2])
    target = torch.cat([rc - rc.floor(), torch.log(agents[..., 6:8].clamp(min=0.1) / agents.new_tensor([5.0, 2.0])),
                        agents[..., 2:4], agents[..., 4:6] / 10.0], dim=-1)
    predicted = torch.cat([torch.sigmoid(predicted[..., :2]), predicted[..., 2:]], dim=-1)
    weight = inside.float()[..., None]
    regression = ((predicted - target).abs() * weight).sum() / (weight.sum() * target.shape[-1]).clamp(min=1)
    return {"agent_heat": (pos_loss + neg_loss) / count, "agent_reg": regression * (b > 0)}


def decode_agents(output: torch.Tensor, threshold: float = DETECTION_THRESHOLD) -> tuple[torch.Tensor, torch.Tensor]:
    """(agent rows (B, 30, 9) in the ground-truth layout, valid or not in column 8, and their scores (B, 30)): the
    heatmap's local maxima (3 x 3) above `threshold`, best first."""
    p = torch.sigmoid(output[:, 0])
    peaks = p * (p == F.max_pool2d(p[:, None], 3, stride=1, padding=1)[:, 0])
    score, index = peaks.flatten(1).topk(MAX_AGENTS, dim=1)
    flat = output[:, 1:].flatten(2)
    values = flat.gather(2, index[:, None, :].expand(-1, flat.shape[1], -1)).transpose(1, 2)  # (B, 30, 8)
    row, col = (index // GRID).to(output.dtype), (index % GRID).to(output.dtype)
    offset = torch.sigmoid(values[..., :2])
    x = X_TOP - (row + offset[..., 0]) * CELL
    y = Y_LEFT - (col + offset[..., 1]) * CELL
    size = torch.exp(values[..., 2:4].clamp(-3, 3)) * values.new_tensor([5.0, 2.0])
    heading = values[..., 4:6] / values[..., 4:6].norm(dim=-1, keepdim=True).clamp(min=1e-6)
    valid = (score > threshold).to(output.dtype)
    rows = torch.cat([x[..., None], y[..., None], heading, values[..., 6:8] * 10.0, size, valid[..., None]], dim=-1)
    assert rows.shape[-1] == len(AGENT_FEATURES)
    return rows * valid[..., None], score


# -- map ----------------------------------------------------------------------------------------------------
_WINDOW_LOW = torch.tensor([MAP_WINDOW[0], MAP_WINDOW[2]])
_WINDOW_SPAN = torch.tensor([MAP_WINDOW[1] - MAP_WINDOW[0], MAP_WINDOW[3] - MAP_WINDOW[2]])
MAP_POINT_SCALE = 32.0  # [m] the L1 on the points is in these units


class MapHead(nn.Module):
    def __init__(self, channels: int, d: int = 128, heads: int = 4, layers: int = 2, commands: int = 4):
        super().__init__()
        self.queries = nn.Parameter(torch.randn(MAP_QUERIES, d) * 0.1)
        self.command = nn.Embedding(commands, d)
        self.memory = nn.Linear(channels, d)
        self.position = nn.Parameter(torch.randn(GRID * GRID // 4, d) * 0.02)
        layer = nn.TransformerDecoderLayer(d, heads, 2 * d, dropout=0.0, batch_first=True, norm_first=True)
        self.decoder = nn.TransformerDecoder(layer, layers)
        self.norm = nn.LayerNorm(d)
        self.type_head = nn.Linear(d, len(MAP_TYPES) + 1)
        self.point_head = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, MAP_POINTS * 2))

    def forward(self, bev: torch.Tensor, command: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (type logits (B, Q, types + 1), points (B, Q, 20, 2) ego-frame metres inside MAP_WINDOW)."""
        b = bev.shape[0]
        # the queries read the features at 4 m (16 x 16): a quarter of the keys, for elements tens of metres long
        memory = self.memory(F.avg_pool2d(bev, 2).flatten(2).transpose(1, 2)) + self.position
        query = self.queries[None].expand(b, -1, -1) + self.command(command.long().clamp(0, 3))[:, None]
        out = self.norm(self.decoder(query, memory))
        unit = torch.sigmoid(self.point_head(out).reshape(b, MAP_QUERIES, MAP_POINTS, 2))
        return self.type_head(out), unit * _WINDOW_SPAN.to(unit) + _WINDOW_LOW.to(unit)


def map_loss(logits: torch.Tensor, points: torch.Tensor, true_points: torch.Tensor, true_types: torch.Tensor,
             true_mask: torch.Tensor, none_weight: float = 0.1, point_weight: float = 5.0) -> dict[str, torch.Tensor]:
    """Hungarian matching (cost: -2 x the true type's probability + point_weight x the mean L1 in 32 m units),
    then cross-entropy on the types (unmatched queries: none, weighted `none_weight`) and L1 on the matched
    polylines."""
    b = logits.shape[0]
    prob = logits.softmax(-1).detach()
    target_types = torch.full((b, MAP_QUERIES), _NONE, dtype=torch.long, device=logits.device)
    matched_pred, matched_true = [], []
    with torch.no_grad():
        l1 = (points.detach()[:, :, None] - true_points.float()[:, None]).abs().mean((-1, -2)) / MAP_POINT_SCALE
    for k in range(b):
        truth = torch.nonzero(true_mask[k]).flatten()
        if len(truth) == 0:
            continue
        types = true_types[k, truth].long()
        cost = -2.0 * prob[k][:, types] + point_weight * l1[k][:, truth]
        rows, cols = linear_sum_assignment(cost.cpu().numpy())
        rows, cols = torch.as_tensor(rows), truth[torch.as_tensor(cols)]
        target_types[k, rows] = true_types[k, cols].long()
        matched_pred.append(points[k, rows])
        matched_true.append(true_points[k, cols].float())
    weights = torch.ones(len(MAP_TYPES) + 1, device=logits.device)
    weights[_NONE] = none_weight
    type_loss = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), target_types.reshape(-1), weight=weights)
    if matched_pred:
        point_loss = (torch.cat(matched_pred) - torch.cat(matched_true)).abs().mean() / MAP_POINT_SCALE
    else:
        point_loss = points.sum() * 0.0
    return {"map_type": type_loss, "map_points": point_weight * point_loss}


def decode_map(logits: torch.Tensor, points: torch.Tensor, threshold: float = MAP_THRESHOLD):
    """(map_points (B, Q, 20, 2), map_types (B, Q), map_mask (B, Q), element scores (B, Q)) of the queries whose
    probability of being an element is above `threshold`, typed by their most likely type."""
    prob = logits.softmax(-1)
    score = 1.0 - prob[..., _NONE]
    types = prob[..., :_NONE].argmax(-1)
    mask = score > threshold
    return points * mask[..., None, None], types * mask, mask, score


# -- the ego's lane -----------------------------------------------------------------------------------------
LANE_FEATURES = 6  # model.lane_pose's: offset, heading, found; for the nearest centerline, then for the route
_LANE_FOUND = (2, 5)
_LANE_ROWS = (4, 12)  # rows of the 16 x 16 grid (4 m cells) from x = +32 m to x = 0 m ahead of the ego ...
_LANE_COLS = (6, 10)  # ... and columns from y = +8 m to y = -8 m


class LaneHead(nn.Module):
    """Where the ego stands in its lane, regressed from the BEV features around it: `model.lane_pose`'s six
    numbers (its offset from and heading against the nearest centerline heading its way and the route, and
    whether there is one). The planner's lane token reads it, and the guided choice its lane from it: offsets
    and headings from the detected polylines were ten times less precise (docs/diffvla.md, "The sensor model")."""

    def __init__(self, channels: int, d: int = 128):
        super().__init__()
        self.down = nn.Conv2d(channels, channels, 3, stride=2, padding=1)
        cells = (_LANE_ROWS[1] - _LANE_ROWS[0]) * (_LANE_COLS[1] - _LANE_COLS[0])
        self.mlp = nn.Sequential(nn.Linear(channels * cells, d), nn.ReLU(), nn.Linear(d, LANE_FEATURES))

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.down(bev))[:, :, _LANE_ROWS[0]:_LANE_ROWS[1], _LANE_COLS[0]:_LANE_COLS[1]]
        return self.mlp(x.flatten(1))


def decode_lane(output: torch.Tensor) -> torch.Tensor:
    """The head's raw output (B, 6) -> `lane_pose` features: found flags 0 / 1 (logit > 0), the others zero where
    not found, as `lane_pose` gives them."""
    found = [(output[:, k] > 0).to(output.dtype) for k in _LANE_FOUND]
    return torch.stack([output[:, 0] * found[0], output[:, 1] * found[0], found[0],
                        output[:, 3] * found[1], output[:, 4] * found[1], found[1]], dim=-1)


def lane_loss(output: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """BCE on the found flags, L1 on the offsets and headings where found (the `lane_pose` units)."""
    found = list(_LANE_FOUND)
    bce = F.binary_cross_entropy_with_logits(output[:, found], truth[:, found])
    weight = truth[:, [2, 2, 5, 5]]
    values = [0, 1, 3, 4]
    l1 = ((output[:, values] - truth[:, values]).abs() * weight).sum() / weight.sum().clamp(min=1)
    return bce + l1


# -- rasters ------------------------------------------------------------------------------------------------
RASTER_INDEX = [BEV_CHANNELS.index(name) for name in RASTER_CLASSES]


def raster_target(bev: torch.Tensor) -> torch.Tensor:
    """(B, 4, 32, 32) {0, 1}: RASTER_CLASSES of a true BEV raster (B, 10, 128, 128), max-pooled."""
    return F.max_pool2d(bev[:, RASTER_INDEX].float(), 4)


class Perception(nn.Module):
    """The heads on the BEV features; `forward` -> their raw outputs, `decode` -> the planner's sparse inputs."""

    def __init__(self, channels: int):
        super().__init__()
        self.agents = AgentHead(channels)
        self.map = MapHead(channels)
        self.raster = nn.Conv2d(channels, len(RASTER_CLASSES), 1)
        self.lane = LaneHead(channels)

    def forward(self, bev: torch.Tensor, command: torch.Tensor) -> dict[str, torch.Tensor]:
        logits, points = self.map(bev, command)
        return {"agents": self.agents(bev), "map_logits": logits, "map_points": points, "raster": self.raster(bev),
                "lane": self.lane(bev)}

    @staticmethod
    def decode(outputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        agents, agent_scores = decode_agents(outputs["agents"])
        points, types, mask, map_scores = decode_map(outputs["map_logits"], outputs["map_points"])
        return {"agents": agents, "agent_scores": agent_scores, "map_points": points, "map_types": types,
                "map_mask": mask, "map_scores": map_scores, "lane_pose": decode_lane(outputs["lane"])}


def perception_loss(outputs: dict[str, torch.Tensor], truth: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The perception losses against the true `agents`, `map_points` / `map_types` / `map_mask` and `bev`."""
    parts = agent_loss(outputs["agents"], truth["agents"].float())
    parts.update(map_loss(outputs["map_logits"], outputs["map_points"], truth["map_points"], truth["map_types"],
                          truth["map_mask"].bool()))
    parts["raster"] = F.binary_cross_entropy_with_logits(outputs["raster"], raster_target(truth["bev"]))
    parts["lane"] = lane_loss(outputs["lane"], lane_pose(truth["map_points"], truth["map_types"], truth["map_mask"]))
    return parts


__all__ = ["AgentHead", "CameraEncoder", "LIFT_HEIGHTS", "LaneHead", "MAP_QUERIES", "MapHead", "Perception",
           "RASTER_CLASSES", "SensorBEV", "agent_loss", "agent_targets", "cell_centres",
           "decode_agents", "decode_lane", "decode_map", "lane_loss", "lift_matrix", "map_loss", "perception_loss",
           "raster_target"]
