"""Evaluation settings: defaults in one place, and the key that names a scene cache."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import simdrive
from simdrive.metrics.adapter import COMFORT_FEEDS

# two-stage: NAVSIM v2; stage-one: its first stage alone (NAVSIM v1-like, and what `simdrive curate` screens with);
# closed-loop: stage two starts where the agent got; closed-loop-long: the agent drives the whole scene, scored
# in 4 s windows (simdrive.eval.drive)
PROTOCOLS = ("two-stage", "stage-one", "closed-loop", "closed-loop-long")
FRAME_MODES = ("batched", "sequential")
ENDPOINTS = ("planned", "simulated")


@dataclass(frozen=True)
class EvalSettings:
    """What an evaluation does. Only the agent-independent fields enter the scene-cache key."""

    protocol: str = "two-stage"
    human_filter: bool = True
    endpoint: str = "planned"  # x_hat of the stage-two weights: the planned (NAVSIM's code) or simulated end
    comfort_feed: str = "navsim"  # simulated states as comfort sees them: NAVSIM's (a_lat 0) or "physical"
    traffic: str | None = None  # traffic engine; None: simdrive.world.traffic.DEFAULT_ENGINE
    traffic_radius: float | None = 100.0  # [m] traffic simulated around the ego (NAVSIM's 100 m)
    lateral_offsets: tuple[float, ...] = (-2.0, -1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5, 2.0)  # [m]
    longitudinal_step: float = 5.0  # [m] between stage-two start points along the human's lane
    longitudinal_reach: float = 30.0  # [m] what +-4 m/s2 covers in 4 s (32 m), in 5 m steps
    heading_tolerance_deg: float = 20.0
    min_start_points: int = 5
    max_start_points: int = 12  # NAVSIM keeps 5 to 20; fewer is cheaper and changes the weights little
    plan_time_limit: float = 10.0  # [s] per plan call; beyond it the scene is invalid
    drive_seconds: float = 16.0  # [s] closed-loop-long: the drive from t = 0 (it ends earlier at the route's end)
    replan_interval: float = 0.5  # [s] closed-loop-long: between two plans (tracking stays at 10 Hz)
    frames: str = "batched"  # how a scene's frames execute: "batched", as one world, or "sequential" (same results)
    scene_time_limit: float = 300.0  # [s] the agent's whole scene (reset and every plan), enforced by killing
    # its worker process: the backstop for hangs no in-process limit can stop (native code, a caught timeout)

    def __post_init__(self):
        if self.protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {PROTOCOLS}, got {self.protocol!r}")
        if self.endpoint not in ENDPOINTS:
            raise ValueError(f"endpoint must be one of {ENDPOINTS}, got {self.endpoint!r}")
        if self.frames not in FRAME_MODES:
            raise ValueError(f"frames must be one of {FRAME_MODES}, got {self.frames!r}")
        if self.comfort_feed not in COMFORT_FEEDS:
            raise ValueError(f"comfort_feed must be one of {COMFORT_FEEDS}, got {self.comfort_feed!r}")
        if not 1 <= self.min_start_points <= self.max_start_points:
            raise ValueError(f"max_start_points must be at least min_start_points = {self.min_start_points}, "
                             f"got {self.max_start_points}")
        if not 4.0 <= self.drive_seconds <= 120.0:
            raise ValueError(f"drive_seconds must be between 4 and 120, got {self.drive_seconds!r}")
        steps = self.replan_interval / 0.1
        if not (0.1 - 1e-9 <= self.replan_interval <= 4.0 and abs(steps - round(steps)) < 1e-6):
            raise ValueError(f"replan_interval must be a multiple of the 0.1 s step between 0.1 and 4 s, got "
                             f"{self.replan_interval!r}")
        for name in ("plan_time_limit", "scene_time_limit"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)!r}")

    def cache_fields(self) -> dict:
        """The settings the scene cache depends on (not the protocol's agent-side choices)."""
        keep = ("traffic", "traffic_radius", "lateral_offsets", "longitudinal_step", "longitudinal_reach",
                "heading_tolerance_deg", "min_start_points", "max_start_points")
        return {**{name: getattr(self, name) for name in keep}, "stage_two_references": self.stage_two_references,
                "human_log_seconds": self.human_log_seconds}

    @property
    def stage_two_references(self) -> bool:
        """Whether the scene cache holds PDM-Closed's references of the stage-two start points (most of its
        cost): only the two-stage protocol scores from them."""
        return self.protocol == "two-stage"

    @property
    def human_log_seconds(self) -> float | None:
        """How far the scene cache's human log runs [s from t = 0]: the long drive's length plus the 4 s a plan
        looks ahead (for the privileged agents' futures), or None: the scene's end plus 4 s."""
        return self.drive_seconds + 4.0 if self.protocol == "closed-loop-long" else None

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)

    def result_fields(self) -> dict:
        """The settings a scene's result depends on: all but how its frames execute (`frames`: the same results
        either way), so that a run resumes, and its files compare, across the two."""
        fields = self.as_dict()
        del fields["frames"]
        return fields


# The sources a scene cache depends on (the simulation, the metrics, the agents, the scenarios); the CLI,
# the env, reports, rendering and the runner's bookkeeping are not among them.
_CACHE_SOURCES = {
    "simdrive": ("types.py", "frames.py", "tracker.py", "rollout.py", "observe.py", "world", "eval/adapter.py",
                 "eval/execute.py", "eval/cache.py", "eval/startpoints.py", "eval/settings.py"),
    # the references are PDM-Closed's plans; learned agents (diffvla/) do not enter the cache
    "simdrive.metrics": ("",), "simdrive.agents": ("base.py", "registry.py", "pdm_closed.py"),
    # a family's file names the folder of its cached scenes (`cache.scene_path`); split files never change a scene
    "simdrive.scenarios": ("__init__.py", "schema.py"),
}


def _digest(sources: dict[str, tuple[str, ...]]) -> str:
    digest = hashlib.sha256()
    for package, parts in sources.items():
        root = Path(str(resources.files(package)))
        for part in parts:
            base = root / part if part else root
            paths = [base] if base.is_file() else sorted(base.rglob("*"))
            for path in paths:
                if path.suffix in {".py", ".toml"} and "__pycache__" not in path.parts:
                    digest.update(str(path.relative_to(root)).encode())
                    digest.update(path.read_bytes())
    digest.update(simdrive.__version__.encode())
    return digest.hexdigest()[:16]


def code_version() -> str:
    """A hash of the installed source the scene cache depends on: a stale cache is never used."""
    return _digest(_CACHE_SOURCES)


def source_version() -> str:
    """A hash of all of simdrive's installed source: what a scene result depends on besides the agent."""
    return _digest({package: ("",) for package in _CACHE_SOURCES})


def _pickled_libraries() -> dict[str, str]:
    """The versions of the libraries whose objects the cached worlds hold: an upgrade starts a new cache."""
    from importlib.metadata import PackageNotFoundError, version

    found = {}
    for name in ("highway-env", "gymnasium", "numpy", "shapely"):
        try:
            found[name] = version(name)
        except PackageNotFoundError:
            found[name] = ""
    return found


def cache_key(settings: EvalSettings, traffic: str) -> str:
    """Names a scene cache by the code version and the settings (each family's scenes lie in a folder named by
    the hash of its file)."""
    payload = json.dumps({"code": code_version(), "settings": settings.cache_fields(),
                          "traffic": traffic, "libraries": _pickled_libraries()}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:16]
