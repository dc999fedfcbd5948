"""The DiffVLA network: mini-VLM guidance, hybrid sparse-dense perception and the truncated diffusion planner.

Conventions (see docs/diffvla.md and config.py):

- Trajectories are diffused in normalised (x, y) (`TrajectoryNormaliser`); headings are never noised.
- Regression parametrisation: each decoder layer predicts (x, y) as *offsets in normalised units* from the
  points it was given (layer 1: the noisy sample; layer 2: layer 1's detached output) and the heading as an
  *absolute* normalised heading (radians / heading_scale). The layer's pose output is
  (points + offset, heading), in normalised units; the L1 loss is computed on those normalised units.
- Positive anchor: the clean anchor nearest the ground truth by mean L2 over the 8 (x, y) points, in metres.
- Focal loss: summed over the 32 anchors and averaged over the batch (one positive per sample).
- Inputs are scaled by fixed constants before the MLPs (positions / 32 m, velocities / 10 m/s, sizes / 5 m).
- Switches are read from `self.config` at every call, so a trained model can be ablated at inference by
  replacing `model.config` with a variant's config (`model.set_variant(use_vlm=False)`).
"""

from __future__ import annotations

import functools
import math
import warnings

import numpy as np
import torch
import torch.nn.functional as F
from simdrive.agents.diffvla.config import (
    AGENT_FEATURES,
    BEV_BEHIND,
    BEV_CHANNELS,
    BEV_RESOLUTION,
    BEV_SIZE,
    EGO_STATUS_DIM,
    HISTORY_FRAMES,
    LATERAL,
    LONGITUDINAL,
    MAP_POINTS,
    MAP_TYPES,
    PLAN_POSES,
    SEG_CLASSES,
    DiffVLAConfig,
)
from simdrive.agents.diffvla.diffusion import DDIM
from simdrive.agents.diffvla.features import current_speed
from simdrive.agents.diffvla.vlm import MiniVLM
from simdrive.agents.diffvla.vocab import TrajectoryNormaliser
from torch import nn

COMMANDS = 4
_BEV_HALF_WIDTH = BEV_SIZE * BEV_RESOLUTION / 2.0  # 32 m
_BEV_X_CENTRE = BEV_SIZE * BEV_RESOLUTION / 2.0 - BEV_BEHIND  # +16 m: the raster's centre row
# fixed input scales
_AGENT_SCALE = (1 / 32, 1 / 32, 1.0, 1.0, 1 / 10, 1 / 10, 1 / 5, 1 / 5, 1.0)
_EGO_FRAME_SCALE = (1 / 10, 1 / 10, 1 / 2, 1 / 2, 1.0, 1.0, 1.0, 1.0)
_MAP_SCALE = 1 / 32
_CENTERLINE, _ROUTE = MAP_TYPES.index("centerline"), MAP_TYPES.index("route")
LANE_POSE_FEATURES = 6


# -- pure functions ----------------------------------------------------------------------------------
def sigmoid_focal_loss(logits: torch.Tensor, targets: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0,
                       reduction: str = "sum") -> torch.Tensor:
    """Sigmoid focal loss (Lin et al.): -alpha_t (1 - p_t)^gamma log(p_t), elementwise; reduction sum/mean/none."""
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    loss = ce * (1 - p_t) ** gamma
    if alpha >= 0:
        loss = (alpha * targets + (1 - alpha) * (1 - targets)) * loss
    if reduction == "sum":
        return loss.sum()
    if reduction == "mean":
        return loss.mean()
    if reduction == "none":
        return loss
    raise ValueError(f"unknown reduction {reduction!r}")


def nearest_anchor(anchors: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Index of the anchor (K, 8, 2) nearest each target (B, 8, >=2) by mean L2 over the points -> (B,) long."""
    diff = target[:, None, :, :2] - anchors[None, :, :, :2]  # (B, K, 8, 2)
    return diff.norm(dim=-1).mean(-1).argmin(-1)


PLAN_TIMES = 0.5 * np.arange(1, 9)  # [s] the plan's pose times
ACCELERATION_BOUNDS = (-5.0, 2.0)  # [m/s2] of the re-distributed progress: within what HC allows (-4.05 .. 2.4)


def resample_along_path(poses, arc_lengths):
    """The poses at `arc_lengths` (..., N) along their own path: the polyline from the origin (heading 0)
    through the N poses, extended straight beyond the last one; position and heading interpolated linearly
    (heading along the shortest arc). torch or numpy in, the same type out."""
    is_numpy = isinstance(poses, np.ndarray)
    p = torch.as_tensor(poses)
    shape = p.shape
    p = p.reshape(-1, shape[-2], shape[-1]).to(torch.float64)
    query = torch.as_tensor(arc_lengths, dtype=torch.float64).reshape(p.shape[0], shape[-2])
    last = p[:, -1:]
    ahead = last + torch.cat([1e3 * torch.cos(last[..., 2:]), 1e3 * torch.sin(last[..., 2:]),
                              torch.zeros_like(last[..., 2:])], dim=-1)  # far enough for any 4 s plan
    path = torch.cat([torch.zeros_like(p[:, :1]), p, ahead], dim=1)  # (M, N+2, 3)
    seg = (path[:, 1:, :2] - path[:, :-1, :2]).norm(dim=-1)  # (M, N+1)
    cum = torch.cat([torch.zeros_like(seg[:, :1]), seg.cumsum(-1)], dim=1)  # (M, N+2)
    idx = (torch.searchsorted(cum.contiguous(), query.contiguous(), right=True) - 1).clamp(0, shape[-2])
    seg_len = seg.gather(1, idx)
    frac = ((query - cum.gather(1, idx)) / seg_len.clamp(min=1e-9)).clamp(0.0, 1.0)
    frac = torch.where(seg_len > 1e-9, frac, torch.zeros_like(frac))
    a = path.gather(1, idx[..., None].expand(-1, -1, 3))
    b = path.gather(1, (idx + 1)[..., None].expand(-1, -1, 3))
    xy = a[..., :2] + frac[..., None] * (b[..., :2] - a[..., :2])
    dh = torch.atan2(torch.sin(b[..., 2] - a[..., 2]), torch.cos(b[..., 2] - a[..., 2]))
    heading = a[..., 2] + frac * dh
    out = torch.cat([xy, heading[..., None]], dim=-1).reshape(shape)
    if is_numpy:
        return out.numpy().astype(poses.dtype)
    return out.to(torch.as_tensor(poses).dtype)


def path_progress(poses) -> torch.Tensor:
    """(..., N) arc length of each pose along the polyline from the origin through the poses."""
    p = torch.as_tensor(poses, dtype=torch.float64)
    xy = torch.cat([torch.zeros_like(p[..., :1, :2]), p[..., :2]], dim=-2)
    return (xy[..., 1:, :] - xy[..., :-1, :]).norm(dim=-1).cumsum(-1)


def smooth_progress(poses, speed, bounds=ACCELERATION_BOUNDS) -> torch.Tensor:
    """(..., N) the progress of the constant acceleration from the current `speed` (...) that best fits the
    plan's own progress (least squares), the acceleration within `bounds` (a pair of floats or of (...)
    arrays); a deceleration stops the ego rather than reversing it. What the tracker can follow: the speed
    starts where the ego is and changes smoothly, where the model's raw poses jump by up to 5 m/s from one to
    the next."""
    s = path_progress(poses)
    t = torch.as_tensor(PLAN_TIMES[: s.shape[-1]], dtype=torch.float64)
    v0 = torch.as_tensor(speed, dtype=torch.float64)[..., None].clamp(min=0.0)
    q = 0.5 * t**2
    a = ((s - v0 * t) * q).sum(-1, keepdim=True) / (q * q).sum()
    low, high = (torch.as_tensor(bound, dtype=torch.float64).expand(v0.shape[:-1])[..., None] for bound in bounds)
    a = torch.maximum(torch.minimum(a, high), low)
    stop_time = torch.where(a < 0, v0 / (-a).clamp(min=1e-9), torch.full_like(v0, math.inf))
    at = torch.minimum(t, stop_time)  # standing still from the stop on
    return (v0 * at + a * 0.5 * at**2).clamp(min=0.0)


PATH_SMOOTHING = 1.0  # `smooth_path`'s curvature weight: a pose-to-pose zig-zag shrinks 17-fold, a turn barely


@functools.lru_cache(maxsize=8)
def _whittaker(n: int, weight: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(inverse of I + weight D^T D (n, n), weight * D^T's first column (n, 1)) for the second differences D
    of the unknowns z_1 .. z_n after z_-1 and z_0 = 0 (row k: z_k+1 - 2 z_k + z_k-1; z_-1 enters row 0 only)."""
    ones = torch.ones(n, dtype=torch.float64)
    second = torch.diag(ones) - 2 * torch.diag(ones[1:], -1) + torch.diag(ones[2:], -2)
    smoother = torch.linalg.inv(torch.eye(n, dtype=torch.float64) + weight * second.T @ second)
    return smoother, weight * second[:1].T


def smooth_path(poses, weight: float = PATH_SMOOTHING, heading_share: float = 0.5,
                min_move: float = 0.5) -> torch.Tensor:
    """(..., N, 3) -> (..., N, 3): the plan's positions smoothed, its headings turned part way to the smoothed path.

    The positions z minimise |z - p|^2 + weight * |second differences|^2 (a Whittaker smoother) over the
    path that starts at the ego (z_0 = 0) and, 0.5 s before, came straight along its heading (z_-1 = (-|p_1|,
    0)); so the smoothed path leaves the ego along its heading. Each heading turns `heading_share` of the way
    from the model's own to the smoothed path's direction (the chord between the neighbouring poses; the
    model's own where those lie less than `min_move` [m] apart, as when stopping). Uses nothing but the plan:
    where the raw poses swing +-0.3 m from one to the next, the tracker follows the swing, and comfort and
    lane keeping fail. Why only half way: the model's headings drift less than its positions (a plan whose
    positions wander 1-3 m sideways in 4 s often keeps heading straight on); headings all along the path
    scored best in the two-stage protocol but made the tracker follow the drift into a weave off the road
    in closed loop."""
    p = torch.as_tensor(poses, dtype=torch.float64)
    smoother, entry = _whittaker(p.shape[-2], weight)
    behind = -p[..., :1, :2].norm(dim=-1, keepdim=True) * torch.tensor([1.0, 0.0], dtype=torch.float64)  # z_-1
    xy = smoother @ (p[..., :2] - entry * behind)
    path = torch.cat([torch.zeros_like(xy[..., :1, :]), xy], dim=-2)  # the ego, then the N poses
    ahead = torch.cat([path[..., 2:, :], 2 * path[..., -1:, :] - path[..., -2:-1, :]], dim=-2)  # z_2 .. z_N+1
    chord = ahead - path[..., :-1, :]  # z_i+1 - z_i-1 at the poses i = 1 .. N
    own = p[..., 2]
    turn = torch.atan2(chord[..., 1], chord[..., 0]) - own
    heading = own + heading_share * torch.atan2(torch.sin(turn), torch.cos(turn))
    heading = torch.where(chord.norm(dim=-1) >= min_move, heading, own)
    return torch.cat([xy, heading[..., None]], dim=-1)


def decision_bounds(longitudinal, speed, accelerate: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """The acceleration bounds (low, high) (B,) of the re-distributed progress under the longitudinal
    decisions (B,) (indices into LONGITUDINAL), as the labels define them: DECELERATE a speed change of at least
    3 m/s in 3 s, STOP ending below 2 m/s; KEEP leaves the plan its own (braking for a leader is never
    overruled), and so does ACCELERATE unless `accelerate` (then at least +3 m/s in 3 s)."""
    low_bound, high_bound = ACCELERATION_BOUNDS
    v0 = torch.as_tensor(speed, dtype=torch.float64)
    index = torch.as_tensor(longitudinal)
    low = torch.full_like(v0, low_bound)
    high = torch.full_like(v0, high_bound)
    if accelerate:
        low = torch.where(index == LONGITUDINAL.index("ACCELERATE"), torch.full_like(v0, 1.0), low)
    high = torch.where(index == LONGITUDINAL.index("DECELERATE"), torch.full_like(v0, -1.0), high)
    stop = ((2.0 - v0) / PLAN_TIMES[-1]).clamp(low_bound, 0.0)  # ends below 2 m/s
    high = torch.where(index == LONGITUDINAL.index("STOP"), stop, high)
    return low, high


def redistribute(poses, factor: float, speed=None, bounds=ACCELERATION_BOUNDS, strength=None):
    """Trajectory re-distribution: the poses moved along their own path, their progress scaled by `factor`
    (the paper's 2 % deceleration). With `speed` (the ego's current speed, one per plan), the progress is
    first made physical: `smooth_progress` within `bounds`; `strength` (one per plan, in [0, 1]) blends it
    from the progress within ACCELERATION_BOUNDS (0) to that within `bounds` (1). poses (..., N, 3) (x, y,
    heading) in the ego frame (torch or numpy; the same type comes back)."""
    if factor == 1.0 and speed is None:
        return poses.copy() if isinstance(poses, np.ndarray) else torch.as_tensor(poses).clone()
    progress = path_progress(poses) if speed is None else smooth_progress(poses, speed, bounds)
    if strength is not None and speed is not None:
        free = smooth_progress(poses, speed, ACCELERATION_BOUNDS)
        progress = free + torch.as_tensor(strength, dtype=free.dtype)[..., None] * (progress - free)
    return resample_along_path(poses, factor * progress)


def blend_poses(start, end, weight):
    """Poses (B, N, 3) from `start` (weight 0) to `end` (weight 1, one per plan): positions linearly, headings
    along the shorter way round."""
    w = torch.as_tensor(weight, dtype=start.dtype)[:, None, None]
    turn = torch.atan2(torch.sin(end[..., 2:] - start[..., 2:]), torch.cos(end[..., 2:] - start[..., 2:]))
    return torch.cat([start[..., :2] + w * (end[..., :2] - start[..., :2]), start[..., 2:] + w * turn], dim=-1)


def bev_grid(xy: torch.Tensor) -> torch.Tensor:
    """Ego-frame (x, y) metres (..., 2) -> grid_sample coordinates (gx, gy) of the BEV raster (align_corners
    False): gx = -y / 32 (column 0 = y +32 m), gy = (16 - x) / 32 (row 0 = x +48 m)."""
    gx = -xy[..., 1] / _BEV_HALF_WIDTH
    gy = (_BEV_X_CENTRE - xy[..., 0]) / _BEV_HALF_WIDTH
    return torch.stack([gx, gy], dim=-1)


def sample_bev(features: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """Bilinear BEV features (B, C, H, W) at ego-frame points xy (B, P, 2) metres -> (B, P, C); zero outside.

    Same values as F.grid_sample(bilinear, zeros padding, align_corners=False) at `bev_grid(xy)`."""
    b, c, h, w = features.shape
    return sample_bev_flat(features.flatten(2).transpose(1, 2).reshape(b * h * w, c), b, h, w, xy)


def sample_bev_flat(flat: torch.Tensor, b: int, h: int, w: int, xy: torch.Tensor) -> torch.Tensor:
    """`sample_bev` on features already laid out as (B * H * W, C) rows (an embedding-table lookup: its backward
    is much cheaper on CPU than grid_sample's)."""
    grid = bev_grid(xy)
    u = (grid[..., 0] + 1) * (w / 2) - 0.5  # continuous column, cell centres at integers
    v = (grid[..., 1] + 1) * (h / 2) - 0.5
    u0, v0 = u.floor(), v.floor()
    du, dv = u - u0, v - v0
    u0, v0 = u0.long(), v0.long()
    base = (torch.arange(b, device=xy.device) * (h * w)).reshape(b, *([1] * (xy.ndim - 2)))
    out = 0
    for ou, ov, wt in ((0, 0, (1 - du) * (1 - dv)), (1, 0, du * (1 - dv)), (0, 1, (1 - du) * dv), (1, 1, du * dv)):
        ui, vi = u0 + ou, v0 + ov
        valid = (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
        idx = base + vi.clamp(0, h - 1) * w + ui.clamp(0, w - 1)
        out = out + F.embedding(idx, flat) * (wt * valid)[..., None]
    return out


def sample_bev_features(bev, xy: torch.Tensor) -> torch.Tensor:
    """Sample a `(features (B, C, H, W), rows or None)` pair at xy (B, P, 2) metres -> (B, P, C): the
    embedding-lookup path where rows are given (training: cheaper backward), one grid_sample otherwise
    (inference: fewer ops). Both give the same values."""
    features, flat = bev
    if flat is None:
        grid = bev_grid(xy)[:, :, None, :]
        return F.grid_sample(features, grid, mode="bilinear", padding_mode="zeros", align_corners=False)[
            ..., 0].transpose(1, 2)
    b, _, h, w = features.shape
    return sample_bev_flat(flat, b, h, w, xy)


# `lane_pose`'s units: per kind, its first column and the scale of its offset [1 / m]; headings [rad] x 5
LANE_COLUMNS = {"centerline": 0, "route": 3}
LANE_OFFSET_SCALE = {"centerline": 0.5, "route": 0.25}
LANE_HEADING_SCALE = 5.0


def lane_pose(map_points, map_types, map_mask, max_heading: float = 0.8) -> torch.Tensor:
    """Where the ego (the origin) stands against the lanes of its map input: (B, 6) = for the nearest centerline
    segment heading the ego's way (within `max_heading` rad) and for the nearest route segment, the ego's signed
    lateral offset from the segment's line (left of it positive; clipped to +-4 m and +-8 m), the segment's
    heading, and whether there is one; scaled to about unit range. Read from the same polylines the map tokens
    are made of (nothing privileged). Through the map tokens alone, the planner made only 0.7 of its recovery
    labels' lateral move (docs/diffvla.md, "Training")."""
    points = map_points.float()
    start = points[:, :, :-1]
    along = points[:, :, 1:] - start  # (B, M, S, 2)
    length2 = (along * along).sum(-1)
    t = ((-start * along).sum(-1) / length2.clamp(min=1e-6)).clamp(0.0, 1.0)
    foot = start + t[..., None] * along
    distance2 = (foot * foot).sum(-1)
    offset = (along[..., 1] * start[..., 0] - along[..., 0] * start[..., 1]) / length2.clamp(min=1e-6).sqrt()
    heading = torch.atan2(along[..., 1], along[..., 0])
    usable = map_mask.bool()[..., None] & (length2 > 1e-6) & (heading.abs() < max_heading)
    features = []
    for kind, clip, scale in ((_CENTERLINE, 4.0, LANE_OFFSET_SCALE["centerline"]),
                              (_ROUTE, 8.0, LANE_OFFSET_SCALE["route"])):
        chosen = usable & (map_types.long() == kind)[..., None]
        score = torch.where(chosen, distance2, torch.full_like(distance2, 1e9)).flatten(1)
        best = score.argmin(-1, keepdim=True)
        valid = (score.gather(1, best) < 1e8).float()
        features += [offset.flatten(1).gather(1, best).clamp(-clip, clip) * scale * valid,
                     heading.flatten(1).gather(1, best) * LANE_HEADING_SCALE * valid, valid]
    return torch.cat(features, dim=-1)


def sine_embed(x: torch.Tensor, freqs: int = 8, temperature: float = 1000.0) -> torch.Tensor:
    """(..., D) -> (..., D * 2 * freqs) sin/cos features at 2 pi / temperature^(k / freqs) frequencies."""
    k = torch.arange(freqs, dtype=x.dtype, device=x.device)
    omega = 2 * math.pi / temperature ** (k / freqs)
    ang = x[..., None] * omega
    return torch.cat([ang.sin(), ang.cos()], dim=-1).flatten(-2)


def timestep_embed(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding of diffusion timesteps (B,) -> (B, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    ang = t.float()[:, None] * freqs[None]
    return torch.cat([ang.sin(), ang.cos()], dim=-1)


def _token_mlp(inp: int, d: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(inp, d), nn.ReLU(), nn.LayerNorm(d), nn.Linear(d, d), nn.ReLU(), nn.LayerNorm(d))


# -- modules -----------------------------------------------------------------------------------------
class BEVEncoder(nn.Module):
    """(10, 128, 128) raster -> (C, 32, 32) features: a stride-4 patchify conv and a 3x3 conv (C/2 channels at
    32 x 32), concatenated with a 16 x 16 context path (stride-2 conv, 3x3 conv, bilinear upsampling; C/2)."""

    def __init__(self, in_channels: int, channels: int):
        super().__init__()
        half = channels // 2
        self.stem = nn.Conv2d(in_channels, half, 4, stride=4)
        self.conv1 = nn.Conv2d(half, half, 3, padding=1)
        self.down = nn.Conv2d(half, channels - half, 3, stride=2, padding=1)
        self.conv2 = nn.Conv2d(channels - half, channels - half, 3, padding=1)

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.stem(bev))
        x = F.relu(self.conv1(x)) + x
        c = F.relu(self.down(x))
        c = F.relu(self.conv2(c)) + c
        return torch.cat([x, F.interpolate(c, scale_factor=2.0, mode="bilinear", align_corners=False)], dim=1)


class CrossAttention(nn.Module):
    """Multi-head cross-attention whose key/value projections are computed once per scene (`project`) and
    reused by every denoising step."""

    def __init__(self, d: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(d, d)
        self.kv = nn.Linear(d, 2 * d)
        self.out = nn.Linear(d, d)

    def project(self, keys: torch.Tensor, mask: torch.Tensor):
        """keys (B, L, d), mask (B, L) True = ignore -> (k, v (B, h, L, d/h), attend mask (B, 1, 1, L))."""
        b, length, d = keys.shape
        k, v = self.kv(keys).reshape(b, length, 2, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        return k, v, ~mask[:, None, None, :]

    def forward(self, query: torch.Tensor, kv) -> torch.Tensor:
        k, v, attend = kv
        b, n, d = query.shape
        q = self.q(query).reshape(b, n, self.heads, d // self.heads).transpose(1, 2)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=attend)
        return self.out(out.transpose(1, 2).reshape(b, n, d))


KEY_SETS = ("agents", "map", "ego")


class DecoderLayer(nn.Module):
    """One cascaded diffusion decoder layer (DiffusionDrive's): BEV point sampling, cross-attention to agents,
    map and ego/command tokens, FFN, FiLM time modulation, classification and regression heads."""

    def __init__(self, d: int, heads: int, bev_channels: int, poses: int = PLAN_POSES):
        super().__init__()
        self.poses = poses
        self.bev_pool = nn.Sequential(nn.Linear(poses * bev_channels, d), nn.ReLU(), nn.Linear(d, d))
        self.norm_bev = nn.LayerNorm(d)
        self.attn = nn.ModuleDict({name: CrossAttention(d, heads) for name in KEY_SETS})
        self.norms = nn.ModuleDict({name: nn.LayerNorm(d) for name in KEY_SETS})
        self.ffn = nn.Sequential(nn.Linear(d, 2 * d), nn.ReLU(), nn.Linear(2 * d, d))
        self.norm_ffn = nn.LayerNorm(d)
        self.film = nn.Sequential(nn.SiLU(), nn.Linear(d, 2 * d))
        nn.init.zeros_(self.film[1].weight)
        nn.init.zeros_(self.film[1].bias)
        self.cls_head = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.LayerNorm(d), nn.Linear(d, 1))
        self.reg_head = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, poses * 3))

    def project(self, ctx):
        """Key/value projections of this layer for the scene's key sets."""
        return {name: self.attn[name].project(*ctx[name]) for name in KEY_SETS}

    def forward(self, query, points, bev, normaliser, kv, t_emb, classify: bool = True):
        """query (B, K, d); points (B, K, 8, 2) normalised; bev = (features, rows or None), see
        `sample_bev_features`;
        -> (query, cls (B, K), poses (B, K, 8, 3) normalised)."""
        b, k = query.shape[:2]
        xy = normaliser.denormalise(points).reshape(b, k * self.poses, 2)
        sampled = sample_bev_features(bev, xy).reshape(b, k, -1)  # (B, K, 8 C)
        query = self.norm_bev(query + self.bev_pool(sampled))
        for name in KEY_SETS:
            query = self.norms[name](query + self.attn[name](query, kv[name]))
        query = self.norm_ffn(query + self.ffn(query))
        scale, shift = self.film(t_emb)[:, None].chunk(2, dim=-1)
        query = query * (1 + scale) + shift
        cls = self.cls_head(query)[..., 0] if classify else None
        reg = self.reg_head(query).reshape(b, k, self.poses, 3)
        poses = torch.cat([points + reg[..., :2], reg[..., 2:]], dim=-1)
        return query, cls, poses


class DiffVLA(nn.Module):
    vlm_input = "camera"  # the batch key the VLM reads its image from

    def __init__(self, config: DiffVLAConfig, anchors, normaliser: TrajectoryNormaliser,
                 prompt_vocab_size: int = 64):
        super().__init__()
        anchors = torch.as_tensor(np.asarray(anchors), dtype=torch.float32)
        if anchors.shape != (config.anchors, PLAN_POSES, 2):
            raise ValueError(f"anchors must be ({config.anchors}, {PLAN_POSES}, 2), got {tuple(anchors.shape)}")
        self.config = config
        self.normaliser = normaliser
        self._graphs = None  # traced inference graphs, see `trace_inference`
        self.prompt_vocab_size = prompt_vocab_size
        self.ddim = DDIM.from_config(config)
        d, c = config.d_model, config.bev_channels
        self.register_buffer("anchors", anchors)  # metres
        self.register_buffer("anchors_norm", normaliser.normalise(anchors))
        self.register_buffer("agent_scale", torch.tensor(_AGENT_SCALE))
        self.register_buffer("ego_scale", torch.tensor(_EGO_FRAME_SCALE * HISTORY_FRAMES))

        self.vlm = MiniVLM(prompt_vocab_size, config.vlm_d_model, config.vlm_layers, heads=4)
        # sparse branch
        self.agent_mlp = _token_mlp(len(AGENT_FEATURES), d)
        self.map_mlp = _token_mlp(MAP_POINTS * 2 + len(MAP_TYPES), d)
        self.null_tokens = nn.Parameter(torch.randn(3, d) * 0.02)  # agents, map, ego key sets
        # dense branch
        self.bev_encoder = BEVEncoder(len(BEV_CHANNELS), c)
        self.seg_head = nn.Conv2d(c, len(SEG_CLASSES), 1)
        self.agent_bev = nn.Linear(c, d)
        self.ego_bev = nn.Linear(c, d)
        # command encoder: one Linear over [command, longitudinal, lateral one-hots, ego status]
        self.command_encoder = nn.Linear(COMMANDS + len(LONGITUDINAL) + len(LATERAL) + EGO_STATUS_DIM, d)
        if config.lane_token:  # zero at first: a model grown from one without it plans the same until trained
            self.lane_encoder = nn.Linear(LANE_POSE_FEATURES, d)
            nn.init.zeros_(self.lane_encoder.weight)
            nn.init.zeros_(self.lane_encoder.bias)
        # planner
        self.query_mlp = nn.Sequential(nn.Linear(PLAN_POSES * 2 * 16, d), nn.ReLU(), nn.Linear(d, d))
        self.time_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.layers = nn.ModuleList(DecoderLayer(d, config.heads, c) for _ in range(config.decoder_layers))
        prior = 1.0 / config.anchors
        for layer in self.layers:
            nn.init.constant_(layer.cls_head[-1].bias, -math.log((1 - prior) / prior))
            nn.init.zeros_(layer.reg_head[-1].weight)
            nn.init.zeros_(layer.reg_head[-1].bias)

    # -- bookkeeping -----------------------------------------------------------------------------
    def set_variant(self, **overrides) -> DiffVLA:
        """Switch components (use_vlm, use_sparse, use_dense, oracle_decisions, decelerate, smooth_speed,
        smooth_path) in place."""
        self.config = self.config.replace(**overrides)
        return self

    def trace_inference(self) -> DiffVLA:
        """Run inference (`decide_with_strength`, `plan`) through TorchScript graphs traced on first use: the
        same operators and numbers as eager (tested), a quarter to a third less time at batch 1, where a model
        this small spends most of its time in Python between operators (docs/benchmarks.md). For a model whose
        weights stay as they are: `train()` drops the graphs, and the model runs eager until traced anew.
        (`torch.jit.freeze` would fold the weights in, but its folding changes the rounding.)"""
        self.eval()
        self._graphs = {}
        return self

    def train(self, mode: bool = True) -> DiffVLA:
        if mode:
            self._graphs = None  # the weights may change from here
        return super().train(mode)

    def __getstate__(self):
        state = self.__dict__.copy()
        if state.get("_graphs"):
            state["_graphs"] = {}  # graphs do not pickle; a copy traces its own
        return state

    def _graph(self, name, function, *args):
        """`function(*args)` (tensors or None), through its traced graph where `trace_inference` is on and no
        gradient is wanted. One graph per function, switch setting and set of None arguments: tracing records
        one path (batch sizes are not baked in)."""
        graphs = self._graphs
        if graphs is None or torch.is_grad_enabled():
            return function(*args)
        cfg = self.config
        present = tuple(arg is not None for arg in args)
        tensors = tuple(arg for arg in args if arg is not None)
        key = (name, cfg.use_vlm, cfg.use_sparse, cfg.use_dense, present)  # the switches the graphs read
        if key not in graphs:
            with torch.inference_mode(False), torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore", torch.jit.TracerWarning)  # constants are constants here
                warnings.simplefilter("ignore", DeprecationWarning)  # torch.jit; torch 2.13 (pinned) has it all
                graphs[key] = torch.jit.trace(_Traced(self, function, present).eval(),
                                              tuple(t.clone() for t in tensors), check_trace=False)
        return graphs[key](*tensors)

    def parameter_counts(self) -> dict[str, int]:
        total = sum(p.numel() for p in self.parameters())
        vlm = sum(p.numel() for p in self.vlm.parameters())
        return {"vlm": vlm, "planner": total - vlm, "total": total}

    # -- encoding --------------------------------------------------------------------------------
    def bev_features(self, batch) -> torch.Tensor:
        """The dense branch's BEV features (B, C, 32, 32) of a batch."""
        return self.bev_encoder(batch["bev"].float())

    def _keep_masks(self, b: int, device, generator):
        cfg = self.config
        keep_vlm, keep_sparse, keep_dense = ((torch.ones if flag else torch.zeros)(b, dtype=torch.bool, device=device)
                                             for flag in (cfg.use_vlm, cfg.use_sparse, cfg.use_dense))
        p = cfg.branch_dropout
        if self.training and p > 0:
            r = torch.rand((b, 4), generator=generator).to(device)
            keep_vlm = keep_vlm & (r[:, 0] >= p)
            if cfg.use_sparse and cfg.use_dense:  # never drop both for the same sample
                drop_s, drop_d = r[:, 1] < p, r[:, 2] < p
                both, coin = drop_s & drop_d, r[:, 3] < 0.5
                keep_sparse = ~(drop_s & ~(both & coin))
                keep_dense = ~(drop_d & ~(both & ~coin))
        return keep_vlm, keep_sparse, keep_dense

    def _encode(self, batch, decisions, generator=None, with_seg: bool = True, strength=None):
        """-> (per-layer key/value projections, BEV features (see `sample_bev_features`), seg logits or None;
        None too without `with_seg`: the seg head is a training target only)."""
        cfg = self.config
        ego_status = batch["ego_status"].float()
        b, device = ego_status.shape[0], ego_status.device
        keep_vlm, keep_sparse, keep_dense = self._keep_masks(b, device, generator)
        null = self.null_tokens[:, None, None, :].expand(-1, b, 1, -1)  # (3, B, 1, d)
        no_mask = torch.zeros(b, 1, dtype=torch.bool, device=device)

        seg = None
        if cfg.use_dense:
            bev_raw = self.bev_features(batch)
            seg = self.seg_head(bev_raw) if with_seg else None
            bev = bev_raw * keep_dense[:, None, None, None].to(bev_raw.dtype)
        else:
            bev = torch.zeros(b, cfg.bev_channels, BEV_SIZE // 4, BEV_SIZE // 4, device=device)
        h, w = bev.shape[-2:]
        rows = bev.flatten(2).transpose(1, 2).reshape(b * h * w, -1) if torch.is_grad_enabled() else None
        bev_flat = (bev, rows)

        if cfg.use_sparse:
            agents = batch["agents"].float()
            agent_tok = self.agent_mlp(agents * self.agent_scale)
            agent_tok = agent_tok + self.agent_bev(sample_bev_features(bev_flat, agents[..., :2]))
            agent_mask = (agents[..., 8] < 0.5) | ~keep_sparse[:, None]
            pts = batch["map_points"].float().flatten(2) * _MAP_SCALE
            types = F.one_hot(batch["map_types"].long().clamp(0, len(MAP_TYPES) - 1), len(MAP_TYPES)).float()
            map_tok = self.map_mlp(torch.cat([pts, types], dim=-1))
            map_mask = ~batch["map_mask"].bool() | ~keep_sparse[:, None]
            agents_kv = (torch.cat([null[0], agent_tok], 1), torch.cat([no_mask, agent_mask], 1))
            map_kv = (torch.cat([null[1], map_tok], 1), torch.cat([no_mask, map_mask], 1))
        else:
            agents_kv, map_kv = (null[0], no_mask), (null[1], no_mask)

        long_idx, lat_idx = decisions
        keep = keep_vlm[:, None].float()
        # a decision at strength s enters as s x its one-hot: between none (dropped, 0) and the full answer (1)
        long_keep, lat_keep = (keep, keep) if strength is None else (keep * strength[:, :1], keep * strength[:, 1:])
        onehots = [F.one_hot(batch["command"].long().clamp(0, COMMANDS - 1), COMMANDS).float(),
                   F.one_hot(long_idx.long().to(device), len(LONGITUDINAL)).float() * long_keep,
                   F.one_hot(lat_idx.long().to(device), len(LATERAL)).float() * lat_keep,
                   ego_status * self.ego_scale]
        ego_tok = self.command_encoder(torch.cat(onehots, dim=-1))
        if cfg.lane_token and cfg.use_sparse:  # read from the map polylines: part of the sparse branch
            lane = batch["lane_pose"] if "lane_pose" in batch else lane_pose(batch["map_points"], batch["map_types"],
                                                                               batch["map_mask"])
            ego_tok = ego_tok + self.lane_encoder(lane * keep_sparse[:, None].to(lane.dtype))
        origin = torch.zeros(b, 1, 2, device=device)
        ego_tok = ego_tok[:, None] + self.ego_bev(sample_bev_features(bev_flat, origin))
        ego_kv = (torch.cat([null[2], ego_tok], 1), torch.cat([no_mask, no_mask], 1))
        ctx = {"agents": agents_kv, "map": map_kv, "ego": ego_kv}
        kv = [layer.project(ctx) for layer in self.layers]
        return kv, bev_flat, seg

    def _decode(self, kv, bev, points, t, all_scores: bool = True):
        """points (B, K, 8, 2) normalised noisy sample, t (B,) -> [(cls, poses)] per layer (cls None for all but
        the last layer unless all_scores)."""
        b, k = points.shape[:2]
        query = self.query_mlp(sine_embed(points.reshape(b, k, -1)))
        t_emb = self.time_mlp(timestep_embed(t, self.config.d_model))
        outputs = []
        last = len(self.layers) - 1
        for i, (layer, layer_kv) in enumerate(zip(self.layers, kv, strict=True)):
            query, cls, poses = layer(query, points, bev, self.normaliser, layer_kv, t_emb,
                                      classify=all_scores or i == last)
            outputs.append((cls, poses))
            points = poses[..., :2].detach()
        return outputs

    def _decisions(self, batch, decisions):
        b = batch["ego_status"].shape[0]
        device = batch["ego_status"].device
        if decisions is not None:
            return decisions
        if self.config.oracle_decisions:
            raise ValueError("oracle_decisions is set: pass the ground-truth decisions to plan()")
        if not self.config.use_vlm:
            zero = torch.zeros(b, dtype=torch.long, device=device)
            return zero, zero
        return self.vlm.decide(batch[self.vlm_input], batch["prompt"])

    # -- training --------------------------------------------------------------------------------
    def loss(self, batch, labels, decisions, generator: torch.Generator | None = None, lateral_weight: float = 1.0):
        """-> (total loss, {name: detached scalar}). `decisions` = (long_idx (B,), lat_idx (B,)) from the frozen
        VLM (or the labels for the oracle upper bound); `generator` fixes timesteps, noise and branch dropout;
        the ego-y coordinate's L1 counts `lateral_weight` times."""
        cfg = self.config
        kv, bev, seg = self._encode(batch, decisions, generator)
        target = labels["target"].float()
        b = target.shape[0]
        positive = nearest_anchor(self.anchors, target)
        x0 = self.anchors_norm[None].expand(b, -1, -1, -1)
        noisy, t = self.ddim.noise_train(x0, generator)
        outputs = self._decode(kv, bev, noisy, t.to(target.device))
        target_norm = self.normaliser.normalise(target)
        onehot = F.one_hot(positive, cfg.anchors).float()
        coordinate_weights = target.new_tensor([1.0, lateral_weight, 1.0][:target_norm.shape[-1]])
        total = target.new_zeros(())
        parts = {}
        for i, (cls, poses) in enumerate(outputs):
            focal = sigmoid_focal_loss(cls, onehot, cfg.focal_alpha, cfg.focal_gamma, reduction="sum") / b
            chosen = poses[torch.arange(b, device=poses.device), positive]
            l1 = ((chosen - target_norm).abs() * coordinate_weights).mean()
            total = total + cfg.cls_weight * focal + cfg.reg_weight * l1
            parts[f"cls_{i}"] = focal.detach()
            parts[f"reg_{i}"] = l1.detach()
        if seg is not None:
            seg_loss = F.binary_cross_entropy_with_logits(seg, labels["seg"].float())
            total = total + cfg.seg_weight * seg_loss
            parts["seg"] = seg_loss.detach()
        with torch.no_grad():
            cls, poses = outputs[-1]
            best = poses[torch.arange(b), cls.argmax(-1), :, :2]
            ade = (self.normaliser.denormalise(best) - target[..., :2]).norm(dim=-1).mean()
            parts["ade_m"] = ade
            parts["cls_acc"] = (cls.argmax(-1) == positive).float().mean()
        parts["total"] = total.detach()
        return total, parts

    # -- inference -------------------------------------------------------------------------------
    @property
    def guided(self) -> bool:
        """Whether decisions steer the plan (`guided_choice`, and decisions to steer with)."""
        return self.config.guided_choice and (self.config.use_vlm or self.config.oracle_decisions)

    def decide(self, batch, decisions=None):
        """The decisions the planner is conditioned on: `decisions` if given, else the VLM's (zeros without it)."""
        return self._decisions(batch, decisions)

    def decide_with_strength(self, batch, decisions=None):
        """(decisions, strength): `strength` (B, 2), how strongly the VLM's longitudinal and lateral answers
        steer: each answer's probability margin over the runner-up divided by `guidance_margin`, at most 1.
        An answer that changes between frames then changes the plan little (its margin is small there). None
        (full strength): decisions given, no VLM, or `guidance_margin` 0."""
        cfg = self.config
        if decisions is not None or not cfg.use_vlm or cfg.oracle_decisions or cfg.guidance_margin <= 0:
            return self._decisions(batch, decisions), None
        logits = self._graph("vlm", self.vlm.decision_logits, batch[self.vlm_input], batch["prompt"])
        top = [torch.topk(part.softmax(-1), 2, dim=-1).values for part in logits]
        strength = torch.stack([(p[:, 0] - p[:, 1]) / cfg.guidance_margin for p in top], dim=-1).clamp(max=1.0)
        return (logits[0].argmax(-1), logits[1].argmax(-1)), strength

    def _denoise(self, keys, noise, longitudinal, lateral, strength, *tensors):
        """The network part of `plan`: encoding, then the DDIM steps from the noised anchors `noise` (1, K, 8, 2)
        -> the last step's scores (B, K) and normalised poses (B, K, 8, 3). The batch comes as its `keys` and
        their tensors (what a traced graph takes)."""
        batch = dict(zip(keys, tensors, strict=True))
        kv, bev, _ = self._encode(batch, (longitudinal, lateral), with_seg=False, strength=strength)
        b = batch["ego_status"].shape[0]
        x = noise.expand(b, -1, -1, -1)
        for t, t_prev in self.ddim.schedule():
            ts = torch.full((b,), t, dtype=torch.long, device=x.device)
            cls, poses = self._decode(kv, bev, x, ts, all_scores=False)[-1]
            x = self.ddim.ddim_step(x, poses[..., :2], t, t_prev).clamp(-1.0, 1.0)
        return cls, poses

    @torch.inference_mode()
    def plan(self, batch, decisions=None, generator: torch.Generator | None = None, choose=None,
             strength=None, admissible=None) -> torch.Tensor:
        """Plan (B, 8, 3) (x, y, heading) in metres / radians, ego frame. Deterministic by default (the
        inference noise comes from a generator seeded with config.seed unless one is given, the same for every
        sample of the batch). `choose(candidates (B, K, 8, 3), scores (B, K)) -> (B,)` picks each plan among the
        K anchors' trajectories (default: the best-scoring one). `strength` (B, 2) in [0, 1]: how strongly the
        longitudinal and lateral decisions steer (`decide_with_strength`, which also gives it without
        `decisions`); at s the decision's one-hot enters scaled by s, the chosen trajectory lies the share s
        of the way from the best-scoring one, and the speed profile the share s from the unbounded one.
        `admissible(candidates (B, K, 8, 3)) -> (B, K) bool`: candidates it rejects rank below every other (where
        it leaves any), for the choice and as the best-scoring one alike."""
        was_training = self.training
        if was_training:  # switching every module's mode costs about a tenth of a batch-1 plan: only when needed
            self.eval()
        try:
            if decisions is None:
                decisions, strength = self.decide_with_strength(batch)
            b = batch["ego_status"].shape[0]
            if generator is None:
                generator = torch.Generator().manual_seed(self.config.seed)
            # one noise draw shared by every sample: a frame's plan does not depend on the batch it is in
            noise = self.ddim.noise_infer(self.anchors_norm[None], generator)
            keys = tuple(batch)
            cls, poses = self._graph(("denoise", keys), functools.partial(self._denoise, keys), noise, decisions[0],
                                     decisions[1], strength, *(batch[key] for key in keys))
            rows = torch.arange(b, device=poses.device)
            if admissible is not None:
                keep = torch.as_tensor(admissible(self.normaliser.denormalise(poses)), device=cls.device)
                keep = keep | ~keep.any(-1, keepdim=True)  # none admissible: all stay
                cls = torch.where(keep, cls, cls - 1e4)  # below every admissible one, their order kept
            if choose is None:
                chosen = cls.argmax(-1)
            else:
                chosen = torch.as_tensor(choose(self.normaliser.denormalise(poses), cls), device=poses.device)
            out = self.normaliser.denormalise(poses[rows, chosen])
            if strength is not None and choose is not None:
                out = blend_poses(self.normaliser.denormalise(poses[rows, cls.argmax(-1)]), out, strength[:, 1])
            if self.config.smooth_path:
                out = smooth_path(out).to(out.dtype)
            speed = current_speed(batch["ego_status"]) if self.config.smooth_speed else None
            bounds, bounded = ACCELERATION_BOUNDS, None
            if speed is not None and self.guided:
                # the decisions steer the speed profile
                bounds = decision_bounds(decisions[0], speed, self.config.guide_accelerate)
                bounded = None if strength is None else strength[:, 0]
            if self.config.decelerate != 1.0 or speed is not None:
                out = redistribute(out, self.config.decelerate, speed, bounds, bounded).to(out.dtype)
            return out
        finally:
            if was_training:
                self.train()


class _Traced(nn.Module):
    """`function` of `model` as a module over its arguments that are not None (`present`): what
    `torch.jit.trace` takes."""

    def __init__(self, model: DiffVLA, function, present: tuple[bool, ...]):
        super().__init__()
        self.model = model
        self.function = function
        self.present = present

    def forward(self, *tensors):
        given = iter(tensors)
        return self.function(*(next(given) if present else None for present in self.present))
