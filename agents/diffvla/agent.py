"""The DiffVLA agent, its ablation variants, and the ego-status MLP baseline, driving from shipped checkpoints.

The agents read the scene (`inputs = {"scene"}`: the snapshot without the human's future) and build their own
features; only the oracle variant is privileged, to derive ground-truth decisions from the human's future.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from simdrive.agents.base import Agent, Observation
from simdrive.agents.diffvla import checkpoint
from simdrive.agents.diffvla.config import (
    BATCH_SPEC,
    CAMERA_PALETTE,
    SEG_CLASSES,
    SENSOR_VARIANTS,
    VARIANTS,
    DiffVLAConfig,
)
from simdrive.agents.diffvla.ego_mlp import EgoStatusMLP
from simdrive.agents.diffvla.features import (
    PROMPT_VOCAB,
    PerceptionNoise,
    decisions_from_future,
    detokenize,
    ego_status,
    features_from_snapshot,
    noise_rng,
    plan_decisions,
    prompt_text,
)
from simdrive.agents.diffvla.sensing import SENSOR_CONFIG, model_inputs
from simdrive.agents.diffvla.sensor_model import (
    DRIVABLE_FLOOR,
    SENSOR_KEYS,
    on_perceived_road,
    perceived_lane_heading,
    perceived_lateral,
)
from simdrive.agents.diffvla.vlm import VLMAdapter, parse_answer
from simdrive.agents.diffvla.vocab import TrajectoryNormaliser

from simdrive import frames
from simdrive.types import PLAN_DT, Trajectory

# Inference switches that one trained model may run with; everything else must match the checkpoint.
INFERENCE_SWITCHES = ("use_vlm", "use_sparse", "use_dense", "oracle_decisions", "decelerate", "smooth_speed",
                      "smooth_path", "guided_choice", "guidance_margin", "guide_accelerate",
                      "guided_candidates", "drivable_floor")


def load_diffvla(path=None, overrides: dict | None = None, expected: DiffVLAConfig | None = None):
    """The model of a checkpoint with inference `overrides` applied; `expected` (optional) is the architecture
    the caller needs. Anything that does not fit is a `CheckpointError` naming the file and field."""
    from simdrive.agents.diffvla.train import build_model  # training code pulls sklearn; only needed here

    path = Path(path or checkpoint.shipped("diffvla_gt"))
    payload = checkpoint.read(path, "diffvla")
    stored = payload["config"]
    if expected is not None:
        checkpoint.check_config(path, stored, expected.to_dict(), ignore=INFERENCE_SWITCHES)
    bad_switches = sorted(set(overrides or {}) - set(INFERENCE_SWITCHES))
    if bad_switches:
        raise checkpoint.CheckpointError(f"{path}: {', '.join(bad_switches)} cannot change at inference")
    config = DiffVLAConfig.from_dict(stored).replace(**(overrides or {}))
    extra = payload["extra"]
    anchors = extra.get("anchors")
    if not isinstance(anchors, torch.Tensor) or tuple(anchors.shape) != (config.anchors, 8, 2):
        shape = tuple(anchors.shape) if isinstance(anchors, torch.Tensor) else anchors
        raise checkpoint.CheckpointError(f"{path}: field 'extra.anchors' has shape {shape}, "
                                         f"expected ({config.anchors}, 8, 2)")
    digest = payload["metadata"].get("anchors_digest")
    if digest != checkpoint.array_digest(anchors.numpy()):
        raise checkpoint.CheckpointError(f"{path}: field 'extra.anchors' does not match the anchors it was trained "
                                         f"with (digest {digest!r})")
    if list(extra.get("prompt_vocab", ())) != list(PROMPT_VOCAB):
        raise checkpoint.CheckpointError(f"{path}: field 'extra.prompt_vocab' differs from this code's vocabulary")
    model = build_model(config, anchors.numpy(), TrajectoryNormaliser.from_dict(extra["normaliser"]))
    checkpoint.load_into(path, model, payload["state_dict"])
    return model.eval(), config


def oracle_decisions(snapshot) -> tuple[int, int]:
    """The decisions of the human's logged future, as the training labels were made. Stage two places the ego off
    the log, and the log seen from there would read the offset as a speed or lane change; so the future is seen
    from the human's own pose now, extrapolated back from its first two logged poses (on the log: the ego)."""
    logged = frames.poses_to_world(snapshot.human_future.poses, snapshot.ego_pose)
    step = logged[1, :2] - logged[0, :2]
    human_now = np.array([*(logged[0, :2] - step), logged[0, 2]])
    future = frames.poses_to_local(logged, human_now)
    return decisions_from_future(future, float(np.hypot(*step)) / PLAN_DT, snapshot.map, snapshot.route,
                                 human_now)


def _decisions(pairs: list[tuple[int, int]]) -> tuple[torch.Tensor, torch.Tensor]:
    """(longitudinal, lateral) index pairs per frame -> the model's two (B,) int64 tensors."""
    longitudinal, lateral = zip(*pairs, strict=True)
    return torch.tensor(longitudinal, dtype=torch.int64), torch.tensor(lateral, dtype=torch.int64)


def _stack(features: list[dict]) -> dict[str, torch.Tensor]:
    return {key: torch.from_numpy(np.stack([f[key] for f in features]).astype(dtype, copy=False))
            for key, (_, dtype) in BATCH_SPEC.items()}


class DiffVLAAgent(Agent):
    """`diffvla_gt`, DiffVLA on ground truth (the scene snapshot less the human's future: the upper bound of what
    perception costs the sensor `diffvla`), and its variants (`VARIANTS`: one trained model, components switched
    off at inference)."""

    name = "diffvla_gt"
    inputs = frozenset({"scene"})
    privileged = False
    variants = VARIANTS  # agent name -> its inference switches
    oracle = "diffvla_gt_oracle"

    def __init__(self, checkpoint_path=None, threads: int = 1, noise: PerceptionNoise | None = None,
                 vlm: VLMAdapter | None = None, **overrides):
        """`noise`: the perception-noise model on the agent tokens (off by default, as in all reported results);
        `vlm`: another VLM answering through `answer(images, prompt) -> text` instead of the shipped mini-VLM;
        `overrides`: inference switches on top of the variant's (see `INFERENCE_SWITCHES`)."""
        torch.set_num_threads(threads)  # eval workers are processes: one thread each
        self.noise = noise if noise is not None and noise.active else None
        self.vlm = vlm
        self.model, self.config = load_diffvla(checkpoint_path, {**self.variants[self.name], **overrides})
        self.model.trace_inference()  # the same plans, faster
        if self.config.oracle_decisions and not self.privileged:
            raise ValueError(f"oracle decisions need the privileged agent `{self.oracle}`")

    def plan(self, observation: Observation) -> Trajectory:
        return self.plan_batch([observation])[0]

    def plan_batch(self, observations: Sequence[Observation]) -> list[Trajectory]:
        return self.plan_snapshots([observation["snapshot"] for observation in observations])

    def plan_snapshots(self, snapshots, features: list[dict] | None = None) -> list[Trajectory]:
        """The plans from `snapshots`; `features`: theirs, when the caller has made them already (DAgger's
        collection stores them as the samples)."""
        if features is None:
            features = [features_from_snapshot(s, self.noise, noise_rng(s.token, s.step) if self.noise else None)
                        for s in snapshots]
        batch = _stack(features)
        decisions = None
        if self.config.oracle_decisions:  # ground truth from the human's future: the upper bound, privileged
            decisions = _decisions([oracle_decisions(s) for s in snapshots])
        elif self.vlm is not None and self.config.use_vlm:  # an external VLM: the camera as RGB, the prompt as text
            palette = np.asarray(CAMERA_PALETTE, dtype=np.uint8)
            answers = [self.vlm.answer([palette[camera]], prompt_text(s.command, s.ego.speed[-1]))
                       for s, camera in zip(snapshots, batch["camera"].numpy(), strict=True)]
            decisions = _decisions([parse_answer(answer) for answer in answers])
        with torch.no_grad():
            decisions, strength = self.model.decide_with_strength(batch, decisions)
            choose = (guided_choice(snapshots, decisions, self.config.guided_candidates) if self.model.guided
                      else None)
            poses = self.model.plan(batch, decisions, choose=choose, strength=strength)
        return [Trajectory(p) for p in poses.double().numpy()]


def guided_choice(snapshots, decisions, candidates: int = 4):
    """The plan the lateral decision asks for: of the planner's `candidates` best-scoring anchor
    trajectories, the best-scoring one that does what the decision says (`plan_decisions`: straight on, a
    lane change or a turn to a side); the best-scoring one when none does. (The longitudinal decision acts on
    the speed profile: `model.decision_bounds`.)"""
    def lateral_of(index, plans):
        snapshot = snapshots[index]
        return plan_decisions(plans, snapshot.ego.speed[-1], snapshot.map, snapshot.route, snapshot.ego_pose)[1]
    return _choice(decisions[1].cpu().numpy(), lateral_of, candidates)


def _choice(wanted, lateral_of, candidates: int):
    """`choose(trajectories, scores)` for `DiffVLA.plan`: per frame, the best-scoring of the `candidates` best
    trajectories whose `lateral_of(frame index, plans (K, 8, 3))` is the `wanted` lateral decision, else the best."""
    def choose(trajectories, scores):
        chosen = []
        for index in range(len(wanted)):
            order = torch.argsort(scores[index], descending=True)[:candidates].numpy()
            matching = order[lateral_of(index, trajectories[index, order].double().numpy()) == wanted[index]]
            chosen.append(int(matching[0]) if len(matching) else int(order[0]))
        return np.asarray(chosen)
    return choose


def _variant(name: str, privileged: bool = False, base: type[DiffVLAAgent] | None = None) -> type[DiffVLAAgent]:
    """A variant class of `base` (default `DiffVLAAgent`) named `name`; a privileged one also gets the scene."""
    base = base or DiffVLAAgent
    inputs = frozenset(base.inputs | ({"scene"} if privileged else set()))
    return type(f"{base.__name__.removesuffix('Agent')}_{name}", (base,),
                {"name": name, "privileged": privileged, "inputs": inputs, "__module__": __name__})


DiffVLANoVLM = _variant("diffvla_gt_no_vlm")
DiffVLADenseOnly = _variant("diffvla_gt_dense_only")
DiffVLASparseOnly = _variant("diffvla_gt_sparse_only")
DiffVLANoDecel = _variant("diffvla_gt_no_decel")
DiffVLAOracle = _variant("diffvla_gt_oracle", privileged=True)
VARIANT_CLASSES = {"diffvla_gt": DiffVLAAgent, "diffvla_gt_no_vlm": DiffVLANoVLM,
                   "diffvla_gt_dense_only": DiffVLADenseOnly, "diffvla_gt_sparse_only": DiffVLASparseOnly,
                   "diffvla_gt_no_decel": DiffVLANoDecel, "diffvla_gt_oracle": DiffVLAOracle}
assert set(VARIANT_CLASSES) == set(VARIANTS)


class DiffVLASensorAgent(DiffVLAAgent):
    """`diffvla`, the sensor DiffVLA (sensor_model.py), and its variants (`SENSOR_VARIANTS`): it reads NAVSIM's
    `AgentInput` (the three front cameras at 160 x 90 and the LiDAR of now and 0.5 s ago, `sensing.SENSOR_CONFIG`;
    the ego statuses and the driving command) and nothing else. Only the oracle variant also gets the scene, for the
    ground-truth decisions of the human's future."""

    name = "diffvla"
    inputs = frozenset({"cameras", "lidar"})
    sensors = SENSOR_CONFIG
    variants = SENSOR_VARIANTS
    oracle = "diffvla_oracle"

    def __init__(self, checkpoint_path=None, threads: int = 1, vlm: VLMAdapter | None = None, **overrides):
        path = checkpoint_path or checkpoint.shipped("diffvla")
        super().__init__(path, threads, None, vlm, **{"drivable_floor": DRIVABLE_FLOOR, **overrides})
        if not self.config.sensors:
            raise checkpoint.CheckpointError(f"{path}: field 'config.sensors' is false: a ground-truth DiffVLA "
                                             "checkpoint, not a sensor one")

    def plan_batch(self, observations: Sequence[Observation]) -> list[Trajectory]:
        arrays = [model_inputs(observation["agent_input"]) for observation in observations]
        batch = {key: torch.from_numpy(np.stack([a[key] for a in arrays])) for key in SENSOR_KEYS}
        decisions = None
        if self.config.oracle_decisions:
            decisions = _decisions([oracle_decisions(observation["snapshot"]) for observation in observations])
        elif self.vlm is not None and self.config.use_vlm:  # an external VLM: the front images, the prompt as text
            answers = [self.vlm.answer(list(a["images"]), detokenize(a["prompt"])) for a in arrays]
            decisions = _decisions([parse_answer(answer) for answer in answers])
        with torch.no_grad():
            bev, _, decoded = self.model.perceive(batch)
            perceived = self.model.perceived_batch(batch, bev, decoded)
            decisions, strength = self.model.decide_with_strength(batch, decisions)
            choose = perceived_choice(decoded, decisions, self.config.guided_candidates) if self.model.guided else None
            admissible = None
            if self.config.drivable_floor > 0:  # never a plan off the road it sees, where it has another
                drivable = torch.sigmoid(self.model.seg_head(bev)[:, SEG_CLASSES.index("drivable")])
                headings = [perceived_lane_heading(lane) for lane in decoded["lane_pose"].numpy()]
                heading = torch.tensor([0.0 if h is None else h for h in headings])
                admissible = functools.partial(on_perceived_road, drivable, heading=heading,
                                               floor=self.config.drivable_floor)
            poses = self.model.plan(perceived, decisions, choose=choose, strength=strength, admissible=admissible)
        return [Trajectory(p) for p in poses.double().numpy()]


def perceived_choice(decoded, decisions, candidates: int = 4):
    """`guided_choice` against the perceived lane (`sensor_model.perceived_lateral`) instead of the lane graph."""
    lanes = decoded["lane_pose"].cpu().numpy()
    return _choice(decisions[1].cpu().numpy(), lambda index, plans: perceived_lateral(plans, lanes[index]),
                   candidates)


DiffVLASensorNoVLM = _variant("diffvla_no_vlm", base=DiffVLASensorAgent)
DiffVLASensorDenseOnly = _variant("diffvla_dense_only", base=DiffVLASensorAgent)
DiffVLASensorSparseOnly = _variant("diffvla_sparse_only", base=DiffVLASensorAgent)
DiffVLASensorOracle = _variant("diffvla_oracle", privileged=True, base=DiffVLASensorAgent)
SENSOR_VARIANT_CLASSES = {"diffvla": DiffVLASensorAgent, "diffvla_no_vlm": DiffVLASensorNoVLM,
                          "diffvla_dense_only": DiffVLASensorDenseOnly, "diffvla_sparse_only": DiffVLASensorSparseOnly,
                          "diffvla_oracle": DiffVLASensorOracle}
assert set(SENSOR_VARIANT_CLASSES) == set(SENSOR_VARIANTS)


def load_ego_mlp(path=None) -> EgoStatusMLP:
    path = Path(path or checkpoint.shipped("ego_mlp"))
    payload = checkpoint.read(path, "ego_mlp")
    model = EgoStatusMLP(**payload["config"])
    checkpoint.load_into(path, model, payload["state_dict"])
    return model.eval()


class EgoMLPAgent(Agent):
    """NAVSIM's ego-status MLP: ego velocity, acceleration and command only."""

    name = "ego_mlp"
    inputs = frozenset({"scene"})

    def __init__(self, checkpoint_path=None, threads: int = 1):
        torch.set_num_threads(threads)
        self.model = load_ego_mlp(checkpoint_path)

    def plan(self, observation: Observation) -> Trajectory:
        return self.plan_batch([observation])[0]

    def plan_batch(self, observations: Sequence[Observation]) -> list[Trajectory]:
        status = np.stack([ego_status(observation["snapshot"]) for observation in observations])
        with torch.no_grad():
            poses = self.model(torch.from_numpy(status.astype(np.float32)))
        return [Trajectory(p) for p in poses.double().numpy()]
