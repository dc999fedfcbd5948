"""The frame score and the human filter."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace

from . import areas, collisions, comfort, lanes, progress  # noqa: F401  (register the metrics)
from .context import FrameContext
from .inputs import EgoStates, FrameInputs, InputError, Reference

METRIC_NAMES = (
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "driving_direction_compliance",
    "traffic_light_compliance",
    "ego_progress",
    "time_to_collision_within_bound",
    "lane_keeping",
    "history_comfort",
    "two_frame_extended_comfort",
)
MULTIPLICATIVE_METRICS = METRIC_NAMES[:4]
WEIGHTS = {
    "ego_progress": 5.0,
    "time_to_collision_within_bound": 5.0,
    "lane_keeping": 2.0,
    "history_comfort": 2.0,
    "two_frame_extended_comfort": 2.0,
}
# Human filter: a metric the human fails (value exactly 0) is set to 1 for the agent. EC never (NAVSIM
# computes it after the filter). As NAVSIM scores the human alone (EP normalised by its own progress) and
# without a past, its EP and HC are never 0, so in effect they are never filtered either.
HUMAN_FILTERED = METRIC_NAMES[:8]


@dataclass(frozen=True)
class SubMetrics:
    """The nine EPDMS sub-metrics of a frame (NAVSIM names). EC is NaN without a partner frame."""

    no_at_fault_collisions: float
    drivable_area_compliance: float
    driving_direction_compliance: float
    traffic_light_compliance: float
    ego_progress: float
    time_to_collision_within_bound: float
    lane_keeping: float
    history_comfort: float
    two_frame_extended_comfort: float

    def as_dict(self) -> dict[str, float]:
        """The nine values by NAVSIM name, in report order."""
        return {name: getattr(self, name) for name in METRIC_NAMES}

    @property
    def multiplicative(self) -> float:
        return math.prod(getattr(self, name) for name in MULTIPLICATIVE_METRICS)


def frame_score(m: SubMetrics) -> float:
    """NC * DAC * DDC * TLC * (5 EP + 5 TTC + 2 LK + 2 HC + 2 EC) / 16; EC and its weight are
    dropped (/ 14) when EC is NaN (no partner frame)."""
    total = 0.0
    weight = 0.0
    for name, w in WEIGHTS.items():
        value = getattr(m, name)
        if math.isnan(value):
            if name == "two_frame_extended_comfort":
                continue
            raise ValueError(f"{name} is NaN")
        total += w * value
        weight += w
    return m.multiplicative * total / weight


def human_filter(agent: SubMetrics, human: SubMetrics) -> SubMetrics:
    """Set each of NC, DAC, DDC, TLC, EP, TTC, LK, HC to 1 where the human's value is exactly 0."""
    changes = {name: 1.0 for name in HUMAN_FILTERED if getattr(human, name) == 0.0}
    return replace(agent, **changes)


@dataclass(frozen=True)
class FrameScores(SubMetrics):
    """One frame's result: the nine raw sub-metrics (fields inherited from SubMetrics), the values
    after the human filter (``filtered``; equal to the raw ones without a human), ``score`` computed
    from the filtered values, ``raw_score`` from the raw ones, and EP's ingredients. ``context`` is the frame's
    FrameContext, whose arrays the forensics (``simdrive.metrics.forensics``) read."""

    filtered: SubMetrics = None  # type: ignore[assignment]
    score: float = math.nan  # type: ignore[assignment]
    raw_score: float = math.nan
    progress_m: float = math.nan  # raw progress along the route [m]
    human: SubMetrics | None = None  # the human's raw values when the filter was applied
    context: FrameContext | None = field(default=None, compare=False, repr=False)

    @property
    def raw(self) -> SubMetrics:
        return SubMetrics(**{f.name: getattr(self, f.name) for f in fields(SubMetrics)})

    @property
    def human_filter_applied(self) -> bool:
        return self.human is not None


def evaluate(ctx: FrameContext) -> SubMetrics:
    """All registered sub-metrics on one context."""
    return SubMetrics(**{name: ctx.value(name) for name in METRIC_NAMES})


def human_sub_metrics(human: FrameInputs) -> SubMetrics:
    """The human filter's values of a human frame: NAVSIM scores the human trajectory as the only proposal
    (EP normalised by its own progress) and passes no past (so its HC is 1)."""
    return evaluate(FrameContext(human.without_history()))


def _reference(reference) -> Reference | None:
    if reference is None or isinstance(reference, Reference):
        return reference
    if isinstance(reference, FrameInputs):
        return progress.reference_from_frame(reference)
    raise InputError("reference", "expected Reference, FrameInputs or None")


def score_frame(
    inputs: FrameInputs,
    reference: Reference | FrameInputs | None = None,
    human: FrameInputs | SubMetrics | None = None,
    partner: EgoStates | None = None,
    *,
    partner_is_earlier: bool = True,
    human_filter_on: bool = True,
) -> FrameScores:
    """Score one frame.

    reference: the PDM-Closed reference (a Reference, or its FrameInputs to be measured: NAVSIM scores it
    against the agent frame's objects); None -> EP's maximum is over the agent alone. human: the human's
    frame, scored as NAVSIM does (alone, no reference, no history: ``human_sub_metrics``), or its already
    computed sub-metrics; applied as the human filter when ``human_filter_on``. partner: the ego states of
    the other frame of the pair (planned 0.5 s apart), for EC; ``partner_is_earlier`` says whether it was
    planned 0.5 s before this one (`prev` is the earlier one of stage one's pair, `orig` the later).
    """
    return _score(_context(inputs, reference, partner, partner_is_earlier), human, human_filter_on)


def _context(inputs: FrameInputs, reference, partner: EgoStates | None, partner_is_earlier: bool) -> FrameContext:
    ref = _reference(reference)
    ref_ego = reference.ego if isinstance(reference, FrameInputs) else None
    return FrameContext(inputs, ref, partner, partner_is_earlier, reference_ego=ref_ego)


def _score(ctx: FrameContext, human: FrameInputs | SubMetrics | None, human_filter_on: bool) -> FrameScores:
    raw = evaluate(ctx)
    human_values: SubMetrics | None = None
    if human is not None and human_filter_on:
        if isinstance(human, FrameInputs):
            human_values = human_sub_metrics(human)
        elif isinstance(human, SubMetrics):
            human_values = SubMetrics(**{f.name: getattr(human, f.name) for f in fields(SubMetrics)})
        else:
            raise InputError("human", "expected FrameInputs, SubMetrics or None")
    filtered = raw if human_values is None else human_filter(raw, human_values)
    return FrameScores(
        **raw.as_dict(),
        filtered=filtered,
        score=frame_score(filtered),
        raw_score=frame_score(raw),
        progress_m=progress.raw_progress(ctx),
        human=human_values,
        context=ctx,
    )


def score_pair(
    later: FrameInputs,
    earlier: FrameInputs,
    *,
    reference_later: Reference | FrameInputs | None = None,
    reference_earlier: Reference | FrameInputs | None = None,
    human_later: FrameInputs | SubMetrics | None = None,
    human_earlier: FrameInputs | SubMetrics | None = None,
    human_filter_on: bool = True,
) -> tuple[FrameScores, FrameScores]:
    """Score two frames planned 0.5 s apart as a pair, each the other's EC partner (both get the same
    two-frame extended comfort), as NAVSIM's SceneAggregator pairs them: stage one's `orig` (later, t = 0)
    with `prev` (earlier, t = -0.5 s), and each stage-two `now_i` (t = 4 s) with its `prev_i` (3.5 s).
    The same as ``score_frame`` of each (the later first), with the later partner's EC computation reused for the
    earlier frame (the same states, the same step)."""
    later_ctx = _context(later, reference_later, earlier.ego, True)
    a = _score(later_ctx, human_later, human_filter_on)
    earlier_ctx = _context(earlier, reference_earlier, later.ego, False)
    if earlier.dt == later.dt and comfort.EC_RMS_KEY in later_ctx.__dict__:
        earlier_ctx.__dict__[comfort.EC_RMS_KEY] = later_ctx.__dict__[comfort.EC_RMS_KEY]
    b = _score(earlier_ctx, human_earlier, human_filter_on)
    return a, b
