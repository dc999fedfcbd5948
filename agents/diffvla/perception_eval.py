"""How well the sensor DiffVLA sees: its perception heads against the ground truth on a sensor collection's
held-out scenes (the scenes `DiffVLADataset.held_out` keeps out of training), and a figure of its detections over
the camera ring.

- agents: nuScenes-style detection AP at centre distances 0.5 / 1 / 2 / 4 m, and the true positives' translation,
  heading and velocity errors (`perception_metrics.detection_ap`), over the true agents inside the BEV window;
- map elements: MapTR's Chamfer AP per element type at 0.5 / 1.0 / 1.5 m (`perception_metrics.chamfer_ap`);
- BEV segmentation IoU of the seg head (SEG_CLASSES) and the raster head (RASTER_CLASSES) at probability 0.5;
- the ego's lane (the lane head): the error of its offset [m] and heading [rad] against the nearest centerline
  heading the ego's way and the route, where both have one, and how often it finds one when there is one;
- the VLM's decisions: accuracy against the labels.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from .checkpoint import _json_default
from .config import BEV_BEHIND, BEV_RESOLUTION, BEV_SIZE, LATERAL, LONGITUDINAL, MAP_TYPES, SEG_CLASSES
from .dataset import DiffVLADataset
from .model import LANE_COLUMNS, LANE_HEADING_SCALE, LANE_OFFSET_SCALE, lane_pose
from .perception import RASTER_CLASSES, decode_agents, decode_lane, decode_map, raster_target
from .perception_metrics import chamfer_ap, detection_ap, segmentation_iou
from .sensor_model import SENSOR_KEYS, TRUTH_KEYS
from .train_sensor import LABEL_KEYS

SCORE_FLOOR = 0.05  # detections and elements down to this score enter the AP curves
X_RANGE = (-BEV_BEHIND, BEV_SIZE * BEV_RESOLUTION - BEV_BEHIND)
Y_RANGE = (-BEV_SIZE * BEV_RESOLUTION / 2, BEV_SIZE * BEV_RESOLUTION / 2)


def lane_errors(predicted: np.ndarray, truth: np.ndarray) -> dict:
    """The lane head's `lane_pose` features (N, 6) against the true ones: per kind, the median and 90th
    percentile of the offset error [m] and the heading error [rad] where both found a lane, and the share of the
    samples with a true lane in which the head found one."""
    out = {}
    for kind, column in LANE_COLUMNS.items():
        scale = LANE_OFFSET_SCALE[kind]
        both = (predicted[:, column + 2] > 0.5) & (truth[:, column + 2] > 0.5)
        offset = np.abs(predicted[both, column] - truth[both, column]) / scale
        heading = np.abs(predicted[both, column + 1] - truth[both, column + 1]) / LANE_HEADING_SCALE
        present = truth[:, column + 2] > 0.5
        out[kind] = {"offset_median": float(np.median(offset)) if both.any() else float("nan"),
                     "offset_p90": float(np.quantile(offset, 0.9)) if both.any() else float("nan"),
                     "heading_median": float(np.median(heading)) if both.any() else float("nan"),
                     "heading_p90": float(np.quantile(heading, 0.9)) if both.any() else float("nan"),
                     "found": float((predicted[present, column + 2] > 0.5).mean()) if present.any() else float("nan"),
                     "samples": int(both.sum())}
    return out


def _true_agents(rows: np.ndarray) -> np.ndarray:
    """(G, 5) x, y, heading, vx, vy of the valid true agent rows inside the BEV window."""
    inside = (rows[:, 8] > 0.5) & (rows[:, 0] >= X_RANGE[0]) & (rows[:, 0] < X_RANGE[1]) \
        & (rows[:, 1] >= Y_RANGE[0]) & (rows[:, 1] < Y_RANGE[1])
    r = rows[inside]
    return np.column_stack([r[:, 0], r[:, 1], np.arctan2(r[:, 3], r[:, 2]), r[:, 4], r[:, 5]])


@torch.no_grad()
def evaluate_perception(model, dataset: DiffVLADataset, indices, batch: int = 64) -> dict:
    """The perception measures of `model` (a `SensorDiffVLA`) over the samples `indices` of `dataset`."""
    model.eval()
    detections, truths, map_predictions, map_truths = [], [], [], []
    seg_pred, seg_true, raster_pred, raster_true = [], [], [], []
    decided, labelled, lanes, true_lanes = [], [], [], []
    for start in range(0, len(indices), batch):
        chunk = np.asarray(indices[start:start + batch])
        inputs, labels = dataset.batch(chunk, keys=SENSOR_KEYS + TRUTH_KEYS, label_keys=LABEL_KEYS)
        tensors = {key: torch.from_numpy(np.ascontiguousarray(value)) for key, value in inputs.items()}
        bev, outputs, _ = model.perceive(tensors)
        rows, scores = decode_agents(outputs["agents"], SCORE_FLOOR)
        points, types, mask, element_scores = decode_map(outputs["map_logits"], outputs["map_points"], SCORE_FLOOR)
        for k in range(len(chunk)):
            keep = rows[k, :, 8] > 0.5
            r = rows[k, keep].numpy()
            detections.append(np.column_stack([r[:, 0], r[:, 1], np.arctan2(r[:, 3], r[:, 2]), r[:, 4], r[:, 5],
                                               scores[k, keep].numpy()]))
            truths.append(_true_agents(inputs["agents"][k]))
            m = mask[k].numpy()
            map_predictions.append((points[k, m].numpy(), types[k, m].numpy(), element_scores[k, m].numpy()))
            true_mask = inputs["map_mask"][k].astype(bool)
            map_truths.append((inputs["map_points"][k][true_mask].astype(np.float64),
                               inputs["map_types"][k][true_mask]))
        seg_pred.append(torch.sigmoid(model.seg_head(bev)).numpy() > 0.5)
        seg_true.append(labels["seg"] > 0.5)
        raster_pred.append(torch.sigmoid(outputs["raster"]).numpy() > 0.5)
        raster_true.append(raster_target(tensors["bev"]).numpy() > 0.5)
        lanes.append(decode_lane(outputs["lane"]).numpy())
        true_lanes.append(lane_pose(tensors["map_points"], tensors["map_types"], tensors["map_mask"]).numpy())
        long_idx, lat_idx = model.vlm.decide(tensors["images"], tensors["prompt"])
        decided.append(np.stack([long_idx.numpy(), lat_idx.numpy()], axis=1))
        labelled.append(np.stack([labels["longitudinal"], labels["lateral"]], axis=1))
    decided, labelled = np.concatenate(decided), np.concatenate(labelled)
    return {
        "samples": int(len(indices)),
        "agents": detection_ap(detections, truths),
        "map": chamfer_ap(map_predictions, map_truths, dict(enumerate(MAP_TYPES))),
        "segmentation": segmentation_iou(np.concatenate(seg_pred), np.concatenate(seg_true), list(SEG_CLASSES)),
        "raster": segmentation_iou(np.concatenate(raster_pred), np.concatenate(raster_true), list(RASTER_CLASSES)),
        "lane": lane_errors(np.concatenate(lanes), np.concatenate(true_lanes)),
        "vlm": {"longitudinal_accuracy": float((decided[:, 0] == labelled[:, 0]).mean()),
                "lateral_accuracy": float((decided[:, 1] == labelled[:, 1]).mean()),
                "longitudinal_classes": list(LONGITUDINAL), "lateral_classes": list(LATERAL)},
    }


def held_out_samples(dataset: DiffVLADataset, count: int | None = None, seed: int = 0) -> np.ndarray:
    """The held-out samples (sorted), `count` of them drawn at random when given."""
    _, val = dataset.held_out()
    if count is not None and count < len(val):
        val = np.sort(np.random.default_rng(seed).choice(val, count, replace=False))
    return val


def write_report(results: dict, out) -> Path:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=1, default=_json_default) + "\n")
    return out





def _box_corners_3d(row: np.ndarray, height: float = 1.6) -> np.ndarray:
    """(8, 3) lidar-frame corners of an agent row (x, y, cos, sin, vx, vy, length, width, valid)."""
    c, s = row[2], row[3]
    half = np.array([row[6], row[7]]) / 2
    corners = []
    for z in (0.0, height):
        for sx, sy in ((1, 1), (1, -1), (-1, -1), (-1, 1)):
            dx, dy = sx * half[0], sy * half[1]
            corners.append([row[0] + c * dx - s * dy, row[1] + s * dx + c * dy, z])
    return np.asarray(corners)


_EDGES = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)]


@torch.no_grad()
def plot_detections(model, dataset: DiffVLADataset, index: int, out) -> Path:
    """One held-out sample: the three front cameras with the true (red) and detected (green) boxes projected, and
    the BEV with the LiDAR returns, the true map (grey), the detected map elements (coloured by type) and boxes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from simdrive.sensors.rig import CAMERAS

    from .sensing import IMAGE_HEIGHT, IMAGE_WIDTH, SENSOR_CAMERAS

    model.eval()
    inputs, _ = dataset.batch([index], keys=SENSOR_KEYS + TRUTH_KEYS, label_keys=())
    tensors = {key: torch.from_numpy(np.ascontiguousarray(value)) for key, value in inputs.items()}
    _, _, decoded = model.perceive(tensors)
    detected = decoded["agents"][0].numpy()
    detected = detected[detected[:, 8] > 0.5]
    truth = inputs["agents"][0]
    truth = truth[truth[:, 8] > 0.5]
    figure = plt.figure(figsize=(13, 6.2), dpi=100)
    grid = figure.add_gridspec(2, 3, height_ratios=[1, 2.2])
    for k, name in enumerate(SENSOR_CAMERAS):
        axes = figure.add_subplot(grid[0, k])
        axes.imshow(inputs["images"][0, k])
        for rows, colour in ((truth, "red"), (detected, "lime")):
            for row in rows:
                uv, depth = CAMERAS[name].project(_box_corners_3d(row), IMAGE_WIDTH, IMAGE_HEIGHT)
                if (depth <= 0.5).any():
                    continue
                for a, b in _EDGES:
                    axes.plot(uv[[a, b], 0], uv[[a, b], 1], color=colour, linewidth=0.8)
        axes.set(xlim=(0, IMAGE_WIDTH), ylim=(IMAGE_HEIGHT, 0), title=name)
        axes.axis("off")
    bev = figure.add_subplot(grid[1, :])
    lidar = inputs["lidar"][0]
    occupied = lidar[1:4].max(0)  # returns above the ground
    ground = lidar[0]
    extent = (Y_RANGE[1], Y_RANGE[0], X_RANGE[0], X_RANGE[1])  # y left on the left: the image as seen from above
    bev.imshow(np.stack([occupied, occupied * 0, ground * 0.35], -1) * 0.9 + 0.1 * ground[..., None],
               extent=extent, origin="upper")
    true_mask = inputs["map_mask"][0].astype(bool)
    for points in inputs["map_points"][0][true_mask]:
        bev.plot(points[:, 1], points[:, 0], color="0.6", linewidth=2.5, alpha=0.6)
    colours = plt.get_cmap("tab10")
    mask = decoded["map_mask"][0].numpy()
    for points, kind in zip(decoded["map_points"][0].numpy()[mask], decoded["map_types"][0].numpy()[mask],
                            strict=True):
        bev.plot(points[:, 1], points[:, 0], color=colours(int(kind)), linewidth=1.2)
    for rows, colour in ((truth, "red"), (detected, "lime")):
        for row in rows:
            corners = _box_corners_3d(row)[[0, 1, 2, 3, 0]]
            bev.plot(corners[:, 1], corners[:, 0], color=colour, linewidth=1.0)
    for kind, name in enumerate(MAP_TYPES):
        bev.plot([], [], color=colours(kind), label=f"detected {name}")
    bev.plot([], [], color="0.6", linewidth=2.5, label="true map")
    bev.plot([], [], color="red", label="true agents")
    bev.plot([], [], color="lime", label="detected agents")
    bev.set(xlim=(Y_RANGE[1], Y_RANGE[0]), ylim=(X_RANGE[0], X_RANGE[1]), xlabel="y [m] (left)",
            ylabel="x [m] (ahead)", aspect="equal",
            title=f"{dataset.tokens[index]} step {int(dataset.steps[index])}: LiDAR (red: above ground, blue: ground)")
    bev.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=8)
    figure.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out)
    plt.close(figure)
    return out


__all__ = ["evaluate_perception", "held_out_samples", "plot_detections", "write_report"]
