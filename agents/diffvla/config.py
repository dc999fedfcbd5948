"""DiffVLA's configuration and the contract between its data, model and agent (see docs/diffvla.md).

Everything the feature builder produces, the dataset stores and the model consumes is named here, with
shapes, so that collection (`features.py`, `dataset.py`), the network (`vlm.py`, `model.py`) and the agent
(`agent.py`) agree. Frames and units: the ego frame at planning time (x forward, y left, rear axle origin,
SI units), as everywhere in simdrive.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

# -- inputs ----------------------------------------------------------------------------------------
HISTORY_FRAMES = 4  # t-1.5, t-1.0, t-0.5, t (2 Hz), oldest first
EGO_STATUS_DIM = HISTORY_FRAMES * 8  # per frame: velocity (2), acceleration (2), command one-hot (4)

MAX_AGENTS = 30
AGENT_FEATURES = ("x", "y", "cos_h", "sin_h", "vx", "vy", "length", "width", "valid")

MAX_MAP_ELEMENTS = 48
MAP_POINTS = 20
MAP_TYPES = ("centerline", "solid_line", "dashed_line", "stop_line_red", "stop_line_yellow", "stop_line_green",
             "route")
MAP_WINDOW = (-32.0, 64.0, -32.0, 32.0)  # [m] x_min, x_max, y_min, y_max of the map crop around the ego

BEV_SIZE = 128  # cells per side
BEV_RESOLUTION = 0.5  # [m / cell]
BEV_BEHIND = 16.0  # [m] x from -16 to +48, y from -32 to +32
BEV_CHANNELS = ("drivable", "solid_lines", "dashed_lines", "centerlines", "route", "red_stop_lines", "vehicles",
                "vehicles_0.5s_ago", "vehicles_1.0s_ago", "ego_past")
SEG_CLASSES = ("drivable", "centerlines", "vehicles", "vehicles_in_1s", "vehicles_in_2s")  # multi-label targets
SEG_SIZE = 32  # the auxiliary head predicts at 32 x 32 (targets max-pooled from 128 x 128)

CAMERA_SIZE = 64  # the mini-VLM's "camera": a 64 x 64 top-down render, palette indices (uint8)
CAMERA_PALETTE = (  # index -> RGB
    (56, 94, 58),  # 0 off-road
    (88, 88, 92),  # 1 road
    (98, 102, 120),  # 2 route
    (228, 228, 228),  # 3 lane line
    (70, 130, 225),  # 4 vehicle
    (245, 200, 45),  # 5 ego
    (235, 40, 40),  # 6 red / yellow light
    (40, 210, 80),  # 7 green light
)
PROMPT_TOKENS = 12  # token ids, 0 = padding

# -- decisions (Senna's vocabulary) ----------------------------------------------------------------
LONGITUDINAL = ("KEEP", "ACCELERATE", "DECELERATE", "STOP")
LATERAL = ("STRAIGHT", "LEFT_CHANGE", "RIGHT_CHANGE", "LEFT_TURN", "RIGHT_TURN")

# -- outputs ---------------------------------------------------------------------------------------
PLAN_POSES = 8  # 4 s at 0.5 s: (x, y, heading)

# The batch the model consumes (torch, batch first). Dataset and agent both produce exactly this.
BATCH_SPEC = {
    "ego_status": ((EGO_STATUS_DIM,), "float32"),
    "command": ((), "int64"),  # simdrive.types.Command
    "agents": ((MAX_AGENTS, len(AGENT_FEATURES)), "float32"),  # rows beyond the valid ones are zero
    "map_points": ((MAX_MAP_ELEMENTS, MAP_POINTS, 2), "float32"),
    "map_types": ((MAX_MAP_ELEMENTS,), "int64"),  # index into MAP_TYPES
    "map_mask": ((MAX_MAP_ELEMENTS,), "bool"),
    "bev": ((len(BEV_CHANNELS), BEV_SIZE, BEV_SIZE), "float32"),  # {0, 1}
    "camera": ((CAMERA_SIZE, CAMERA_SIZE), "int64"),  # palette indices
    "prompt": ((PROMPT_TOKENS,), "int64"),
}
LABEL_SPEC = {
    "target": ((PLAN_POSES, 3), "float32"),  # the human's future poses
    "longitudinal": ((), "int64"),  # index into LONGITUDINAL
    "lateral": ((), "int64"),  # index into LATERAL
    "seg": ((len(SEG_CLASSES), SEG_SIZE, SEG_SIZE), "float32"),  # {0, 1}
}


@dataclass(frozen=True)
class DiffVLAConfig:
    """Model and training settings. Variants (ablations) are small overrides, see `VARIANTS`."""

    # network
    d_model: int = 128
    heads: int = 4
    decoder_layers: int = 2  # cascaded diffusion decoder layers
    bev_channels: int = 64  # BEV feature map channels (at 32 x 32)
    vlm_d_model: int = 96
    vlm_layers: int = 3
    # the ego's pose against the lanes of its map input (`model.lane_pose`) joins the ego/command token: the way
    # back from stage two's off-centre starts depends on the offset from the lane centre
    lane_token: bool = True
    # perception: False = the ground-truth model (`diffvla_gt`: true boxes, map and raster); True = the sensor model
    # (`sensor_model.py`: cameras and LiDAR through its own perception heads)
    sensors: bool = False
    # trajectory vocabulary and diffusion
    anchors: int = 32
    train_timesteps: int = 1000
    truncation_train: int = 50  # t drawn from [0, 50) in training
    truncation_infer: int = 8  # inference noises the anchors to t = 8 ...
    infer_timesteps: tuple[int, ...] = (10, 0)  # ... and denoises in 2 DDIM steps
    # losses
    cls_weight: float = 10.0
    reg_weight: float = 8.0
    seg_weight: float = 14.0 / 12.0  # DiffusionDrive's 14 : 12 against the planner
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    # components (ablations)
    use_vlm: bool = True  # VLM decisions enter the command encoder
    use_sparse: bool = True  # agent and map tokens
    use_dense: bool = True  # BEV features (grid sampling, queries)
    oracle_decisions: bool = False  # ground-truth decisions instead of the VLM's (upper bound, privileged)
    decelerate: float = 0.98  # trajectory re-distribution: progress scale along the path; 1.0 disables
    smooth_speed: bool = True  # re-distribution: progress refit as a constant acceleration from the current speed
    smooth_path: bool = True  # re-distribution: positions smoothed, headings turned half way (`model.smooth_path`)
    guided_choice: bool = True  # the plan is the best-scoring anchor trajectory that does what the decisions say
    guided_candidates: int = 4  # ... among the planner's best-scoring few (never an implausible one)
    # the sensor model: plans with a footprint corner where its seg head's drivable probability is below this rank
    # last (`sensor_model.on_perceived_road`); 0 admits every plan
    drivable_floor: float = 0.0
    # the VLM's answers steer with strength min(1, probability margin over the runner-up / this); 0: always full
    guidance_margin: float = 0.3
    guide_accelerate: bool = False  # ACCELERATE also raises the speed profile's lower bound (else braking only)
    # training (per stage: vlm, planner)
    seed: int = 0
    vlm_epochs: int = 4  # the paper's pretrained VLM is tuned for one epoch; the mini-VLM starts from scratch
    vlm_lr: float = 5e-4
    vlm_batch: int = 256
    planner_epochs: int = 5  # 5 passes over navtrain with its recovery samples (about 75 k samples)
    planner_lr: float = 1e-3
    planner_batch: int = 64
    weight_decay: float = 1e-4
    branch_dropout: float = 0.15  # training drops the VLM, sparse or dense input with this probability each
    # stage 3 (guidance): the planner goes on with rare decisions (turns, lane changes, stops, speed changes) drawn
    # more often, still on the VLM's predicted decisions; the cases the decisions are about, where it drove worst
    guidance_epochs: int = 3
    guidance_lr: float = 3e-4
    guidance_label_rate: float = 0.0  # share conditioned on the labels instead (0: the paper's rule; 0.5 did worse)
    guidance_balance: float = 0.5  # a sample is drawn with weight (frequency of its decision pair) ** -balance ...
    guidance_max_weight: float = 5.0  # ... relative to the commonest pair's, at most this
    # Stage two starts 0.5-2 m off the lane centre and LK wants it back within 2 s: stage 3 draws the recovery
    # samples (labels from PDM-Closed) this share of the time, and their lateral (ego y) error counts this much
    # more (the progress along the path is refitted at inference anyway).
    guidance_recovery_share: float = 0.35
    guidance_dagger_share: float = 0.3  # the DAgger rounds' samples' share of stage 3's draws (when there are any)
    guidance_lateral_weight: float = 5.0

    def replace(self, **overrides) -> DiffVLAConfig:
        unknown = sorted(set(overrides) - {f.name for f in dataclasses.fields(self)})
        if unknown:
            raise ValueError(f"unknown DiffVLAConfig keys: {', '.join(unknown)}")
        return dataclasses.replace(self, **overrides)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> DiffVLAConfig:
        values = dict(values)
        values.setdefault("lane_token", False)  # checkpoints from before 2026-12-22 have no lane token
        if "infer_timesteps" in values:
            values["infer_timesteps"] = tuple(values["infer_timesteps"])
        return cls().replace(**values)


# Inference-time variants of one trained model: agent name -> config overrides.
VARIANTS = {
    "diffvla_gt": {},
    "diffvla_gt_no_vlm": {"use_vlm": False},
    "diffvla_gt_dense_only": {"use_sparse": False},
    "diffvla_gt_sparse_only": {"use_dense": False},
    "diffvla_gt_no_decel": {"decelerate": 1.0, "smooth_speed": False, "smooth_path": False},  # no re-distribution
    "diffvla_gt_oracle": {"oracle_decisions": True},
}

# The sensor model's variants (sensor_model.py): the same inference switches on the sensor checkpoint.
SENSOR_VARIANTS = {
    "diffvla": {},
    "diffvla_no_vlm": {"use_vlm": False},
    "diffvla_dense_only": {"use_sparse": False},
    "diffvla_sparse_only": {"use_dense": False},
    "diffvla_oracle": {"oracle_decisions": True},
}
