"""The checked schema of scenario families and splits (TOML files in this package).

A family describes a distribution of scenes (road, traffic, drivers, ego start, route); a split lists
families with seed ranges. Every scene is named by a stable token `<family>-<seed:06d>`.

Checks that need the built road (edges, lanes, goals, where the ego starts) are in `load_family`.
"""

from __future__ import annotations

import re
from collections import Counter
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

RoadKind = Literal["highway", "merge", "exit", "roundabout", "intersection", "two_way"]
SignalState = Literal["green", "yellow", "red"]
NAME = r"^[a-z][a-z0-9_]*$"  # a family's name: its file name, and the part of a token before the seed
MAX_SEED = 999_999  # tokens write the seed with six digits
MAX_COUNT = 100_000  # scenes per split entry
MAX_SPLIT_SCENES = 1_000_000  # scenes per split: far beyond any evaluation, and what a list of them holds easily
EXIT_LENGTH = 100.0  # [m] the exit road's auxiliary lane (`simdrive.world.roads.exit_road` builds it)

# TOML gives lists; strict mode would take only tuples (the items stay strict)
FromList = Field(strict=False)


class FieldError(ValueError):
    """A check across fields that blames one field (dotted, relative to the model that raises it) and its
    value; `_read` reports those instead of the whole model's table."""

    def __init__(self, field: str, message: str, value):
        super().__init__(message)
        self.field, self.value = field, value


class _Strict(BaseModel):
    # strict: a value has the schema's TOML type (lax mode reads `true` as 1 and "10" as 10; an int is still
    # a float); allow_inf_nan=False: every number is finite (inf or nan would pass unbounded fields and
    # ranges and break the world later).
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)


class Range(_Strict):
    """A uniform distribution [low, high]; written in TOML as a number or a two-element list."""

    low: float
    high: float

    @model_validator(mode="before")
    @classmethod
    def _from_toml(cls, value):
        if isinstance(value, int | float) and not isinstance(value, bool):
            return {"low": value, "high": value}
        if isinstance(value, list | tuple):
            if len(value) != 2:
                raise ValueError(f"a range is [low, high], got {list(value)}")
            return {"low": value[0], "high": value[1]}
        if isinstance(value, dict | Range):
            return value
        raise ValueError("a range is a number or [low, high]")

    @model_validator(mode="after")
    def _ordered(self):
        if not self.high >= self.low:
            raise ValueError(f"range high {self.high} is below low {self.low}")
        return self


class ApproachSignal(_Strict):
    """One signalised approach: its green starts `green_start` seconds into the cycle and lasts `green`
    seconds, then `yellow` (default: the table's), then red for the rest of the cycle."""

    green_start: Annotated[float, Field(ge=0.0)] = 0.0  # [s] into the cycle
    green: Annotated[float, Field(gt=0.0)] = 10.0  # [s]
    yellow: Annotated[float, Field(ge=0.0)] | None = None  # [s]; None: SignalParams.yellow


class SignalParams(_Strict):
    """Traffic lights at an intersection (`road = "intersection"`): a fixed-time controller with one signal
    per approach, keyed by the approach's entry node (`o0` .. `o3`); approaches not listed are not signalised.
    `phase` is the cycle time at t = 0 [s], drawn per scene (offsets the whole plan)."""

    cycle: Annotated[float, Field(gt=0.0, le=300.0)] = 50.0  # [s]
    yellow: Annotated[float, Field(ge=0.0)] = 4.0  # [s] default yellow of every approach
    phase: Range = Range(low=0.0, high=0.0)  # [s] cycle time at scene t = 0
    approaches: dict[str, ApproachSignal]

    @model_validator(mode="after")
    def _fits(self):
        if not self.approaches:
            raise ValueError("signals.approaches must name at least one approach")
        for name, approach in self.approaches.items():
            yellow = self.yellow if approach.yellow is None else approach.yellow
            if approach.green_start + approach.green + yellow > self.cycle + 1e-9:
                raise ValueError(f"approach {name!r}: green_start + green + yellow exceeds the cycle {self.cycle}")
        return self


class LeaderParams(_Strict):
    """A vehicle placed `gap` metres (centre to centre) ahead of the ego on its start lane, driving at `speed`
    (0: stopped) and wanting no more; `lane_change` lets it change lanes (MOBIL)."""

    gap: Range = Range(low=30.0, high=30.0)  # [m]
    speed: Range = Range(low=5.0, high=5.0)  # [m/s]
    lane_change: bool = False

    @model_validator(mode="after")
    def _positive(self):
        if self.gap.low < 6.0 or self.speed.low < 0.0:
            raise ValueError("leader gap must be at least 6 m and its speed not negative")
        return self


class CutInParams(_Strict):
    """A vehicle in the lane beside the ego's start lane (`side`), `gap` metres ahead of the ego, that moves
    into the ego's lane at scene time `start` [s] (negative: during the warm-up)."""

    side: Literal["left", "right"] = "left"
    gap: Range = Range(low=12.0, high=12.0)  # [m] centre to centre, along the lane
    speed: Range = Range(low=20.0, high=20.0)  # [m/s]
    start: Range = Range(low=0.0, high=0.0)  # [s]

    @model_validator(mode="after")
    def _positive(self):
        if self.gap.low < 0.0 or self.speed.low < 0.0:
            raise ValueError("cut-in gap and speed must not be negative")
        return self


class IDMParams(_Strict):
    """Intelligent Driver Model parameters (highway-env's names in brackets), drawn per vehicle."""

    time_wanted: Range = Range(low=1.5, high=1.5)  # TIME_WANTED [s]
    distance_wanted: Range = Range(low=10.0, high=10.0)  # DISTANCE_WANTED [m], jam distance incl. length
    comfort_acc_max: Range = Range(low=3.0, high=3.0)  # COMFORT_ACC_MAX [m/s2]
    comfort_acc_min: Range = Range(low=-5.0, high=-5.0)  # COMFORT_ACC_MIN [m/s2]
    delta: Range = Range(low=3.5, high=4.5)  # DELTA, the velocity exponent

    @model_validator(mode="after")
    def _signs(self):
        if self.time_wanted.low <= 0 or self.distance_wanted.low <= 0 or self.comfort_acc_max.low <= 0:
            raise ValueError("time_wanted, distance_wanted and comfort_acc_max must be positive")
        if self.comfort_acc_min.high >= 0:
            raise ValueError("comfort_acc_min must be negative")
        return self


class MOBILParams(_Strict):
    politeness: Range = Range(low=0.0, high=0.0)  # POLITENESS in [0, 1]
    min_acc_gain: Range = Range(low=0.2, high=0.2)  # LANE_CHANGE_MIN_ACC_GAIN [m/s2]
    max_braking_imposed: Range = Range(low=2.0, high=2.0)  # LANE_CHANGE_MAX_BRAKING_IMPOSED [m/s2]

    @model_validator(mode="after")
    def _bounds(self):
        if not (0.0 <= self.politeness.low and self.politeness.high <= 1.0):
            raise ValueError("politeness must lie in [0, 1]")
        return self


class RoadParams(_Strict):
    """Parameters of the base road; each road kind reads the ones it has (see docs/scenarios.md)."""

    lanes: Annotated[int, Field(ge=1, le=6)] = 3
    length: Annotated[float, Field(gt=50.0, le=20000.0)] = 2000.0  # [m] highway, exit: road length
    speed_limit: Annotated[float, Field(gt=0.0, le=40.0)] = 30.0  # [m/s]
    exit_position: Annotated[float, Field(gt=0.0)] = 400.0  # [m] exit: where the exit lane begins
    radius: Annotated[float, Field(gt=5.0, le=100.0)] = 20.0  # [m] roundabout: inner ring radius


class TrafficParams(_Strict):
    density: Annotated[float, Field(ge=0.0, le=200.0)] = 20.0  # vehicles per km and lane
    spawn_behind: Annotated[float, Field(ge=0.0)] = 100.0  # [m] spawn window behind the ego along lanes
    spawn_ahead: Annotated[float, Field(ge=0.0)] = 250.0  # [m] spawn window ahead of the ego
    speed: Range = Range(low=20.0, high=26.0)  # [m/s] initial and desired speeds
    idm: IDMParams = IDMParams()
    mobil: MOBILParams = MOBILParams()
    leader: LeaderParams | None = None  # a slow or stopped vehicle ahead of the ego
    cut_in: CutInParams | None = None  # a vehicle cutting in close ahead of the ego
    oncoming: Annotated[float, Field(ge=0.0, le=200.0)] | None = None  # two_way: inflow density [veh/km]

    @model_validator(mode="after")
    def _speed(self):
        if self.speed.low < 0:
            raise ValueError("traffic speed must not be negative")
        return self


class EgoParams(_Strict):
    start_edge: Annotated[tuple[str, str], FromList]  # road-network edge (from node, to node) of the start lane
    start_lane: Annotated[int, Field(ge=0)] = 0
    start_position: Range = Range(low=100.0, high=100.0)  # [m] along the start lane
    speed: Range = Range(low=20.0, high=25.0)  # [m/s]
    goals: Annotated[tuple[str, ...], FromList]  # destination nodes; each scene draws one
    route_lanes: dict[str, int] = {}  # "from:to" -> lane id the route must take on that edge
    lane_change: bool = True  # whether the human reference driver may change lanes (MOBIL)

    @model_validator(mode="after")
    def _goals(self):
        if not self.goals:
            raise ValueError("goals must name at least one destination node")
        if self.speed.low < 0:
            raise ValueError("ego speed must not be negative")
        return self


class FamilySpec(_Strict):
    name: Annotated[str, Field(pattern=NAME)]
    description: str
    road: RoadKind
    road_params: RoadParams = RoadParams()
    traffic: TrafficParams = TrafficParams()
    ego: EgoParams
    # [s] simulated before t = 0: 1.5 s of history for the frame at t = 0 and for NAVSIM's `prev` frame at -0.5 s
    warmup: Annotated[float, Field(ge=2.0, le=30.0)] = 2.0
    duration: Annotated[float, Field(ge=4.0, le=120.0)] = 12.0  # [s] scene length after t = 0
    signals: SignalParams | None = None  # traffic lights (intersection roads only)

    @model_validator(mode="after")
    def _fields_of_the_road(self):
        if self.signals is not None:
            if self.road != "intersection":
                raise FieldError("road", "signals need road = 'intersection'", self.road)
            unknown = sorted(set(self.signals.approaches) - {"o0", "o1", "o2", "o3"})
            if unknown:
                raise FieldError(f"signals.approaches.{unknown[0]}", "unknown approach (known: o0, o1, o2, o3)",
                                 unknown[0])
        if self.traffic.oncoming is not None and self.road != "two_way":
            raise FieldError("traffic.oncoming", "needs road = 'two_way'", self.traffic.oncoming)
        params = self.road_params
        if self.road == "exit" and params.exit_position + EXIT_LENGTH >= params.length:
            raise FieldError("road_params.exit_position", f"the exit lane ({EXIT_LENGTH:.0f} m from exit_position) "
                             f"must end before the road's length {params.length}", params.exit_position)
        return self


class SplitEntry(_Strict):
    """A family's scenes in a split: a seed range (`first_seed`, `count`) or the seeds listed (`seeds`, as a
    curated split names every seed it kept)."""

    family: str  # a packaged family's name
    first_seed: Annotated[int, Field(ge=0, le=MAX_SEED)] | None = None
    count: Annotated[int, Field(ge=1, le=MAX_COUNT)] | None = None
    seeds: Annotated[tuple[Annotated[int, Field(ge=0, le=MAX_SEED)], ...], FromList] | None = None

    @field_validator("family")
    @classmethod
    def _plain_name(cls, family):
        # scenes are named `<family>-<seed>` and looked up by name, so a path could never be found again
        if not re.fullmatch(NAME, family):
            raise ValueError("a family is given by its plain name (scenarios/families/<name>.toml), not a path")
        return family

    @model_validator(mode="after")
    def _one_way_to_give_seeds(self):
        ranged = self.first_seed is not None or self.count is not None
        if self.seeds is not None:
            if ranged:
                raise FieldError("seeds", "give either seeds or first_seed and count, not both", list(self.seeds))
            if not self.seeds or len(self.seeds) > MAX_COUNT:
                raise FieldError("seeds", f"a list of 1 to {MAX_COUNT} seeds", list(self.seeds))
            repeated = next((seed for seed, count in Counter(self.seeds).items() if count > 1), None)
            if repeated is not None:
                raise FieldError("seeds", f"seed {repeated} is listed twice: a scene would count twice", repeated)
            return self
        for name in ("first_seed", "count"):
            if getattr(self, name) is None:
                raise FieldError(name, "missing (give first_seed and count, or seeds)", None)
        if self.first_seed + self.count - 1 > MAX_SEED:
            raise FieldError("count", f"the last seed {self.first_seed + self.count - 1} is above {MAX_SEED} (tokens "
                             "have six digits)", self.count)
        return self

    def seeds_in_order(self) -> tuple[int, ...] | range:
        return self.seeds if self.seeds is not None else range(self.first_seed, self.first_seed + self.count)


class Curation(_Strict):
    """How `simdrive curate` chose a split's seeds (written by it, read by people and `scenarios show`): the
    recipe, the filter in words and its thresholds, what was screened and kept, and the code that did it."""

    recipe: str
    filter: str
    thresholds: dict[str, float]
    screened: Annotated[int, Field(ge=0)]
    kept: Annotated[int, Field(ge=0)]
    code_version: str
    commit: str = ""
    subset_of: str = ""


class SplitSpec(_Strict):
    name: Annotated[str, Field(pattern=r"^[a-z][a-z0-9_-]*$")]
    description: str
    scenes: Annotated[tuple[SplitEntry, ...], FromList]
    curation: Curation | None = None

    @model_validator(mode="after")
    def _each_scene_once(self):
        if not self.scenes:  # here, not min_length: that one also fires, misleadingly, when an entry is bad
            raise FieldError("scenes", "a split needs at least one [[scenes]] entry", [])
        total = sum(len(entry.seeds_in_order()) for entry in self.scenes)
        if total > MAX_SPLIT_SCENES:  # checked first: the overlap test below would build sets of them all
            raise FieldError("scenes", f"{total} scenes in {len(self.scenes)} entries, at most {MAX_SPLIT_SCENES} "
                             "in a split", total)
        for index, entry in enumerate(self.scenes):
            for earlier, other in enumerate(self.scenes[:index]):
                if other.family != entry.family:
                    continue
                shared = sorted(set(entry.seeds_in_order()) & set(other.seeds_in_order()))
                if shared:
                    raise FieldError(f"scenes.{index}", f"seed {shared[0]} of {entry.family!r} is also in "
                                     f"scenes.{earlier}: a scene would count twice",
                                     entry.model_dump(exclude_none=True))
        return self


# the protocols a recipe may screen with (simdrive.eval.settings.PROTOCOLS): stage one's two 4 s frames, as NAVSIM
# curated navtest, or the long closed loop (the agent drives the scene itself, 16 s), for manoeuvres after 4 s
ScreeningProtocol = Literal["stage-one", "closed-loop-long"]


class CurationFilter(_Strict):
    """Which screened scenes a curated split keeps, from the EPDMS of the screening protocol (`protocol`: stage one,
    NAVSIM's filter, by default): drop the scenes a constant-velocity agent already drives well, and those its
    human reference fails."""

    protocol: ScreeningProtocol = "stage-one"
    trivial_agent: str = "constant_velocity"
    trivial_max: Annotated[float, Field(ge=0.0, le=1.0)] = 0.8  # keep only where the trivial agent scores <= this
    human_min: Annotated[float, Field(ge=0.0, le=1.0)] = 0.8  # keep only where the human scores >= this
    reference_min: Annotated[float, Field(ge=0.0, le=1.0)] = 0.0  # and PDM-Closed >= this (0: not screened)


class PoolEntry(_Strict):
    """A family's candidates: seeds `first_seed` .. `first_seed + count - 1`, screened in order; the first `keep`
    that pass are kept. In a subset recipe (`subset_of`) only `family` and `keep` are given: the first `keep`
    seeds of that family in the parent split."""

    family: Annotated[str, Field(pattern=NAME)]
    keep: Annotated[int, Field(ge=1, le=MAX_COUNT)]
    first_seed: Annotated[int, Field(ge=0, le=MAX_SEED)] | None = None
    count: Annotated[int, Field(ge=1, le=MAX_COUNT)] | None = None

    @model_validator(mode="after")
    def _pool_fits(self):
        if (self.first_seed is None) != (self.count is None):
            raise FieldError("count" if self.count is None else "first_seed", "give first_seed and count together",
                             None)
        if self.count is not None:
            if self.first_seed + self.count - 1 > MAX_SEED:
                raise FieldError("count", f"the last seed {self.first_seed + self.count - 1} is above {MAX_SEED}",
                                 self.count)
            if self.keep > self.count:
                raise FieldError("keep", f"more than the {self.count} seeds screened", self.keep)
        return self

    def seeds(self) -> range:
        return range(self.first_seed, self.first_seed + self.count)


class CurationRecipe(_Strict):
    """How `simdrive curate` makes a split (scenarios/curation/<name>.toml): screen `pool` with the filter's
    protocol (stage one unless `filter.protocol` says otherwise) and keep what passes `filter`, or (`subset_of`)
    take the first seeds of another split."""

    name: Annotated[str, Field(pattern=r"^[a-z][a-z0-9_-]*$")]
    description: str
    subset_of: str = ""
    filter: CurationFilter = CurationFilter()
    pool: Annotated[tuple[PoolEntry, ...], FromList]

    @model_validator(mode="after")
    def _pools(self):
        if not self.pool:
            raise FieldError("pool", "a recipe needs at least one [[pool]] entry", [])
        families = [entry.family for entry in self.pool]
        repeated = next((f for f, n in Counter(families).items() if n > 1), None)
        if repeated:
            raise FieldError("pool", f"family {repeated!r} has two entries", repeated)
        for index, entry in enumerate(self.pool):
            if bool(self.subset_of) == (entry.count is not None):
                raise FieldError(f"pool.{index}.first_seed", "a subset recipe takes seeds from its parent split (no "
                                 "first_seed, count); a screening recipe needs them", entry.first_seed)
        return self
