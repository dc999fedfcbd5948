"""HC (history_comfort) and EC (two_frame_extended_comfort), following nuPlan / NAVSIM exactly.

How this matches nuPlan's ``ego_is_comfortable`` (as used by NAVSIM's ``pdm_comfort_metrics``):

Signals (n = number of states, dt the step, 0.1 s in simdrive's own frames):
  * Longitudinal / lateral acceleration: the rear-axle acceleration (a_lon, a_lat) shifted to the box
    centre with nuPlan's ``get_acceleration_shifted`` for the displacement (d, 0): a_x + d * yaw_rate^2 +
    d * yaw_acc in that order, a_y unchanged (nuPlan's formula, kept as is), with d the Pacifica's 1.461 m as
    NAVSIM has it (``NAVSIM_CENTER_SHIFT``), not the scored ego's rear axle to centre.
  * Acceleration magnitude: hypot of the *rear-axle* (a_lon, a_lat), as NAVSIM does.
  * Accelerations are Savitzky-Golay filtered (scipy ``savgol_filter``, mode 'interp'), polynomial
    order 2, window ``min(8, n)``, then rounded to 8 decimals. The window is passed to scipy as is,
    like nuPlan and NAVSIM do: scipy accepts the even window 8, no odd adjustment happens.
  * Jerk (magnitude and longitudinal): first derivative (delta = the mean step of ``arange(n) * dt``, as
    nuPlan's ``_approximate_derivatives`` takes it) of the filtered, rounded
    accelerations by Savitzky-Golay, order 2, window ``min(15, n)``, rounded to 8 decimals.
  * Yaw rate: first derivative of the phase-unwrapped heading, order 2, window ``min(5, n)``
    (nuPlan's default window; NAVSIM's ``window_length=15`` argument is not passed on), rounded.
  * Yaw acceleration: second derivative of the unwrapped heading, order 3, window ``min(5, n)``.

Bounds (strict, every step must satisfy them): lon. acceleration in (-4.05, 2.40) m/s^2;
|lat. acceleration| < 4.89 m/s^2; |jerk| < 8.37 m/s^3; |lon. jerk| < 4.13 m/s^3;
|yaw acceleration| < 1.93 rad/s^2; |yaw rate| < 0.95 rad/s.

HC runs this over the ego's past followed by the 41 simulated states, built as NAVSIM builds it
(``PDMScorer._calculate_history_comfort``): the 2 Hz past (t = -1.5, -1.0, -0.5, 0 s) is interpolated
like nuPlan's ``InterpolatedTrajectory`` (linear in position, velocity and acceleration, headings
unwrapped; the interpolated states carry yaw rate and yaw acceleration 0, as ``EgoState`` rebuilt from a
split state does) at ``arange(start, end, 0.1 s)[:-1]``, i.e. t = -1.5 .. -0.2 s (14 states), and joined
to the simulated states as if the 0.2 s gap to t = 0 were one step (a NAVSIM quirk, replicated). The past is
interpolated every 0.1 s whatever the frame's step, and all states are then time-stamped ``dt`` apart (so at
dt = 0.2 the past runs at twice its speed: NAVSIM's code, replicated).

EC (NAVSIM's ``ego_is_two_frame_extended_comfort``): the later plan's states [:-g] and the earlier
plan's states [g:], g = round(0.5 / dt) (5 at 10 Hz: 36 overlapping states for 41-state frames), each give
four features, computed on
the overlapping slice alone: acceleration magnitude (filtered as above), jerk magnitude, yaw rate,
and yaw acceleration (second derivative with polynomial order 2, window 5, as NAVSIM's
``extract_features`` calls it). EC passes when the RMS over time of each feature difference is
<= 0.7 m/s^2, <= 0.5 m/s^3, <= 0.1 rad/s, <= 0.1 rad/s^2. Without a partner frame EC is NaN and the
frame score drops its weight.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache

import numpy as np
from scipy.ndimage import convolve1d
from scipy.signal import savgol_coeffs, savgol_filter

from .context import FrameContext, register
from .inputs import EgoStates, wrap_angle

DECIMALS = 8
# NAVSIM calls ego_is_comfortable without the vehicle, so nuPlan's rear-axle-to-centre shift of the
# accelerations uses the default vehicle, the Chrysler Pacifica: its centre is 1.461 m ahead of the rear
# axle (half of 4.049 + 1.127 m, less 1.127), whatever the scored ego's dimensions (a quirk, replicated).
NAVSIM_CENTER_SHIFT = 1.461
ACC_WINDOW = 8
JERK_WINDOW = 15
YAW_WINDOW = 5

MIN_LON_ACCEL = -4.05
MAX_LON_ACCEL = 2.40
MAX_ABS_LAT_ACCEL = 4.89
MAX_ABS_MAG_JERK = 8.37
MAX_ABS_LON_JERK = 4.13
MAX_ABS_YAW_ACCEL = 1.93
MAX_ABS_YAW_RATE = 0.95

EC_ACCELERATION = 0.7
EC_JERK = 0.5
EC_YAW_RATE = 0.1
EC_YAW_ACCEL = 0.1
EC_FRAME_INTERVAL_S = 0.5  # NAVSIM's observation interval between the two frames
HISTORY_QUERY_US = int(0.1 * 1e6)  # NAVSIM interpolates the past every 0.1 s, whatever the step length

HC_BOUNDS = ("lon_acceleration", "lat_acceleration", "jerk", "lon_jerk", "yaw_acceleration", "yaw_rate")
EC_FEATURES = ("acceleration", "jerk", "yaw_rate", "yaw_acceleration")


def _unwrap(heading: np.ndarray) -> np.ndarray:
    """nuPlan's phase unwrap: successive differences brought into [-pi, pi] by multiples of 2 pi."""
    two_pi = 2.0 * np.pi
    adjust = np.zeros_like(heading)
    adjust[..., 1:] = np.cumsum(np.round(np.diff(heading, axis=-1) / two_pi), axis=-1)
    return heading - two_pi * adjust


# The cached operator's result differs from scipy's own by at most ~70 eps * (|M| @ |y|) (measured over random
# windows, orders, steps and scales); SLACK keeps a wide margin over that (and over the rounding of the scaling by
# 1e8, below 8 eps * (|M| @ |y|) relative to the scaled values).
SLACK = 1024 * np.finfo(np.float64).eps
SCALE = 10.0**DECIMALS  # np.round(x, 8) is rint(x * 1e8) / 1e8
MARGIN = (SLACK + 8 * np.finfo(np.float64).eps) * SCALE


@lru_cache(maxsize=256)
def _savgol_operator(n: int, window: int, order: int, deriv: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(S, E), (n, n): y @ S is savgol_filter(y, ...) * 1e8 up to rounding in the last bits (mode 'interp' is
    linear), |y| @ E bounds the distance of that from scipy's own result * 1e8."""
    operator = savgol_filter(np.eye(n), window_length=window, polyorder=order, axis=0, **_savgol_kwargs(deriv, dt))
    scaled = np.ascontiguousarray(operator.T) * SCALE
    error = np.abs(np.ascontiguousarray(operator.T)) * MARGIN
    scaled.setflags(write=False)
    error.setflags(write=False)
    return scaled, error


def _filter(values: np.ndarray, window: int, order: int, deriv: int = 0, dt: float = 1.0) -> np.ndarray:
    """scipy's savgol_filter (mode 'interp') along the last axis, window ``min(window, n)``, then rounding to 8
    decimals, as nuPlan / NAVSIM call it on this (batch, time) array, bit for bit."""
    return _filter_each([values], window, order, deriv, dt)[0]


def _filter_each(signals: Sequence[np.ndarray], window: int, order: int, deriv: int = 0, dt: float = 1.0
                 ) -> list[np.ndarray]:
    """``_filter`` of each (B, n) signal, as if each were filtered alone.

    A cached linear operator gives all the values at once, fast; it rounds differently from scipy in the last bits,
    which matters only where a value lies at a rounding half-point of the 8 decimals (2.3999999950000004 must round
    as scipy's own result does: that can decide a bound). Such values are taken from scipy's own arithmetic: away
    from the ends (``_exact_interior``) for all signals at once, at the ends by filtering the signal with scipy
    itself, alone, in the same (batch, time) layout as NAVSIM filters it (scipy's edge fit rounds differently for
    other batch sizes)."""
    n = signals[0].shape[-1]
    window = min(window, n)
    if order >= window:
        raise ValueError(f"comfort needs more than {order} states, got {n}")
    operator, error = _savgol_operator(n, window, order, deriv, float(dt))
    stacked = signals[0] if len(signals) == 1 else np.concatenate(signals, axis=0)
    scaled = stacked @ operator
    rounded = np.rint(scaled)
    # within the error bound of a half-point between two integers, scipy's own value may round the other way
    risky = np.abs(scaled - rounded) >= 0.5 - np.abs(stacked) @ error
    rounded /= SCALE
    risky_edge = _settle_interior(risky, rounded, stacked, window, order, deriv, dt) if risky.any() else None
    out, row = [], 0
    for values in signals:
        rows = slice(row, row + len(values))
        row += len(values)
        if risky_edge is not None and risky_edge[rows].any():
            out.append(np.round(savgol_filter(values, window_length=window, polyorder=order, axis=-1,
                                              **_savgol_kwargs(deriv, dt)), DECIMALS))
        else:
            out.append(rounded[rows])
    return out


def _settle_interior(risky: np.ndarray, rounded: np.ndarray, stacked: np.ndarray, window: int, order: int, deriv: int,
                     dt: float) -> np.ndarray:
    """Replace, in ``rounded``, the rows whose risky values all lie away from the ends by scipy's exact ones
    (``_exact_interior``); return (rows,) which rows have a risky value at an end (left to scipy itself)."""
    n = risky.shape[-1]
    half = window // 2  # scipy fits polynomials to the first and last `half` values ('interp'), convolves the rest
    risky_edge = risky[:, :half].any(axis=-1) | risky[:, n - half:].any(axis=-1)
    rows = np.flatnonzero(risky.any(axis=-1) & ~risky_edge)
    if len(rows):
        rounded[rows, half:n - half] = _exact_interior(stacked[rows], window, order, deriv, dt)[:, half:n - half]
    return risky_edge


def _savgol_kwargs(deriv: int, dt: float) -> dict:
    """The keywords the filters pass to scipy (``delta`` only with a derivative, as nuPlan calls it)."""
    return {"deriv": deriv, "delta": dt} if deriv else {}


@lru_cache(maxsize=256)
def _savgol_coefficients(window: int, order: int, deriv: int, dt: float) -> np.ndarray:
    coefficients = savgol_coeffs(window, order, **_savgol_kwargs(deriv, dt))
    coefficients.setflags(write=False)
    return coefficients


def _exact_interior(values: np.ndarray, window: int, order: int, deriv: int, dt: float) -> np.ndarray:
    """(B, n) rounded to 8 decimals, exact from ``window // 2`` to ``n - window // 2`` only: there scipy's
    ``savgol_filter`` (mode 'interp') is ``scipy.ndimage.convolve1d`` of its coefficients, which computes each row
    by itself, so rows of any signals can go in together and come out bit for bit as scipy filters them. The ends
    are scipy's polynomial fit, which depends on the batch: not computed here."""
    convolved = convolve1d(values, _savgol_coefficients(window, order, deriv, float(dt)), axis=-1, mode="constant")
    return np.round(convolved, DECIMALS)


def sample_spacing(n: int, dt: float) -> float:
    """The ``delta`` NAVSIM's ``_approximate_derivatives`` passes to the filters: the mean difference of the time
    points ``arange(n) * dt`` (which may differ from ``dt`` in the last bits)."""
    if n < 2:
        return dt
    return float(np.diff(np.arange(n) * dt).mean())


def _rows(values) -> np.ndarray:
    """(B, n): the layout NAVSIM filters in (proposals x time); scipy's edge fit rounds differently for other
    batch sizes, so where scipy itself runs (``_filter_each``), each signal goes in as its own (B, n) array."""
    return np.atleast_2d(np.asarray(values, dtype=np.float64))


def comfort_signals_batch(states: Sequence[EgoStates], dt: float) -> dict[str, np.ndarray]:
    """The six filtered nuPlan comfort signals, each (B, n), of B state sequences of one length ``dt`` apart,
    filtered together as NAVSIM's ``ego_is_comfortable`` filters its proposals."""
    a_lon, a_lat, yaw_rate, yaw_acc, heading = (_rows([getattr(e, k) for e in states])
                                                for k in ("a_lon", "a_lat", "yaw_rate", "yaw_acc", "heading"))
    spacing = sample_spacing(a_lon.shape[-1], dt)
    d = NAVSIM_CENTER_SHIFT
    # nuPlan's get_acceleration_shifted, in its order of operations
    lon, lat, magnitude = _filter_each([a_lon + d * yaw_rate**2 + d * yaw_acc, a_lat, np.hypot(a_lon, a_lat)],
                                       ACC_WINDOW, 2)
    jerk, lon_jerk = _filter_each([magnitude, lon], JERK_WINDOW, 2, deriv=1, dt=spacing)
    unwrapped = _unwrap(heading)
    return {
        "lon_acceleration": lon,
        "lat_acceleration": lat,
        "jerk": jerk,
        "lon_jerk": lon_jerk,
        "yaw_acceleration": _filter(unwrapped, YAW_WINDOW, 3, deriv=2, dt=spacing),
        "yaw_rate": _filter(unwrapped, YAW_WINDOW, 2, deriv=1, dt=spacing),
    }


def comfort_within_bounds(s: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per bound, elementwise: whether each value of its signal (``comfort_signals_batch``) lies within it."""
    return {
        "lon_acceleration": (s["lon_acceleration"] > MIN_LON_ACCEL) & (s["lon_acceleration"] < MAX_LON_ACCEL),
        "lat_acceleration": np.abs(s["lat_acceleration"]) < MAX_ABS_LAT_ACCEL,
        "jerk": np.abs(s["jerk"]) < MAX_ABS_MAG_JERK,
        "lon_jerk": np.abs(s["lon_jerk"]) < MAX_ABS_LON_JERK,
        "yaw_acceleration": np.abs(s["yaw_acceleration"]) < MAX_ABS_YAW_ACCEL,
        "yaw_rate": np.abs(s["yaw_rate"]) < MAX_ABS_YAW_RATE,
    }


def comfort_bounds_batch(states: Sequence[EgoStates], dt: float) -> dict[str, np.ndarray]:
    """(B,) per bound: whether it holds over the whole of each sequence (strict bounds)."""
    return {k: np.all(v, axis=-1) for k, v in comfort_within_bounds(comfort_signals_batch(states, dt)).items()}


def comfort_signals(ego: EgoStates, dt: float) -> dict[str, np.ndarray]:
    """The six filtered nuPlan comfort signals of one state sequence, each (n,), the states ``dt`` apart."""
    return {k: v[0] for k, v in comfort_signals_batch([ego], dt).items()}


def comfort_bounds(ego: EgoStates, dt: float) -> dict[str, bool]:
    """Which of the six nuPlan comfort bounds hold over the whole sequence (strict bounds)."""
    return {k: bool(v[0]) for k, v in comfort_bounds_batch([ego], dt).items()}


def interpolated_past(past: EgoStates, past_dt: float) -> EgoStates | None:
    """NAVSIM's history states from the ego's past ``past`` (oldest first, ``past_dt`` apart, the last at
    t = 0): interpolated every 0.1 s (NAVSIM's fixed ``int(0.1 * 1e6)`` us, whatever the frame's step) from the
    first past time up to, not including, the last two samples of ``arange(start, 0, 0.1 s)``; None for fewer than
    2 past states (nuPlan cannot interpolate those)."""
    n = len(past)
    if n < 2:
        return None
    # integer microseconds, as nuPlan's TimePoints
    times = np.round((np.arange(n) - (n - 1)) * past_dt * 1e6)
    query = np.arange(times[0], times[-1], HISTORY_QUERY_US, dtype=np.int64)[:-1].astype(np.float64)
    if len(query) == 0:
        return None

    def linear(values):
        return np.interp(query, times, values)

    zeros = np.zeros(len(query))
    return past._derived([
        linear(past.x), linear(past.y), wrap_angle(linear(np.unwrap(past.heading))), linear(past.v_lon),
        linear(past.v_lat), linear(past.a_lon), linear(past.a_lat), zeros, zeros,
    ])


def history_states(ctx: FrameContext) -> EgoStates | None:
    """The past (see ``interpolated_past``) followed by the simulated states; None without a past. NAVSIM then
    time-stamps all of them ``dt`` apart (the 0.1 s past included: a quirk at other step lengths, replicated)."""
    history = ctx.inputs.history
    past = None if history is None else interpolated_past(history, ctx.inputs.history_dt)
    return None if past is None else EgoStates.concatenate([past, ctx.ego])


@register("history_comfort")
def history_comfort(ctx: FrameContext) -> float:
    """HC in {0, 1}: all six nuPlan comfort bounds hold over the past + simulated states. Without a past it
    is 1, as in NAVSIM (which computes it only when given the human's past trajectory)."""
    states = history_states(ctx)
    if states is None:
        return 1.0
    # NAVSIM filters the proposals together, [reference, agent], and the filters' rounding depends on the batch:
    # the reference's states as proposal 0, or the agent's own where only the reference's numbers are known
    first = states
    if ctx.reference_ego is not None:  # the same past before the reference's states
        first = EgoStates.concatenate([states.slice(slice(0, len(states) - len(ctx.ego))), ctx.reference_ego])
    batch = [first, states]
    signals = comfort_signals_batch(batch, ctx.inputs.dt)
    ctx.__dict__["_history_comfort"] = (signals, len(states) - len(ctx.ego))  # the forensics read them
    return 1.0 if all(bool(ok[1].all()) for ok in comfort_within_bounds(signals).values()) else 0.0


def _ec_features(frames: Sequence[EgoStates], dt: float) -> list[dict[str, np.ndarray]]:
    """NAVSIM's four EC features of each (already sliced) state sequence, each (1, n): ``extract_features`` of a
    single frame, as ``ego_is_two_frame_extended_comfort`` calls it for each frame alone."""
    magnitudes = _filter_each([_rows(np.hypot(e.a_lon, e.a_lat)) for e in frames], ACC_WINDOW, 2)
    jerks = _filter_each(magnitudes, JERK_WINDOW, 2, deriv=1, dt=dt)
    unwrapped = [_unwrap(_rows(e.heading)) for e in frames]
    yaw_rates = _filter_each(unwrapped, YAW_WINDOW, 2, deriv=1, dt=dt)
    yaw_accels = _filter_each(unwrapped, YAW_WINDOW, 2, deriv=2, dt=dt)
    return [{"acceleration": a, "jerk": j, "yaw_rate": r, "yaw_acceleration": y}
            for a, j, r, y in zip(magnitudes, jerks, yaw_rates, yaw_accels, strict=True)]


def ec_frame_gap(dt: float) -> int:
    """NAVSIM's overlap offset of two frames 0.5 s apart, ``round(observation_interval / interval_length)``
    (Python's round: half to even, 0.5 / 0.2 -> 2)."""
    return round(EC_FRAME_INTERVAL_S / dt)


def extended_comfort_rms(later: EgoStates, earlier: EgoStates, dt: float, gap: int | None = None) -> dict[str, float]:
    """RMS over the overlap of each EC feature difference: later[:-gap] against earlier[gap:] (``gap`` by default
    NAVSIM's ``ec_frame_gap(dt)``).

    Each slice's features are computed on the slice alone, each through the filters by itself (as NAVSIM does:
    filtering the two together rounds differently)."""
    gap = ec_frame_gap(dt) if gap is None else gap
    if len(later) != len(earlier):
        raise ValueError(f"EC needs frames of equal length, got {len(later)} and {len(earlier)}")
    if len(later) <= gap:
        raise ValueError(f"EC needs more than {gap} states per frame")
    now, before = _ec_features([later.slice(slice(None, -gap)), earlier.slice(slice(gap, None))],
                               sample_spacing(len(later) - gap, dt))
    return {k: float(np.sqrt(np.mean((now[k] - before[k]) ** 2))) for k in EC_FEATURES}


EC_BOUNDS = {"acceleration": EC_ACCELERATION, "jerk": EC_JERK, "yaw_rate": EC_YAW_RATE,
             "yaw_acceleration": EC_YAW_ACCEL}


def extended_comfort_failures(rms: dict[str, float]) -> dict[str, float]:
    """The EC features whose RMS difference is above its bound (or NaN), with that RMS."""
    return {k: rms[k] for k in EC_FEATURES if not rms[k] <= EC_BOUNDS[k]}


EC_RMS_KEY = "_extended_comfort_rms"  # where a context keeps its EC numbers


def frame_extended_comfort_rms(ctx: FrameContext) -> dict[str, float]:
    """``extended_comfort_rms`` of the frame and its partner (which must be set), the later one first; cached on the
    context (the forensics read the same numbers; ``score_pair`` hands them to the pair's other frame, whose EC is
    the same computation)."""
    cached = ctx.__dict__.get(EC_RMS_KEY)
    if cached is None:
        later, earlier = (ctx.ego, ctx.partner) if ctx.partner_is_earlier else (ctx.partner, ctx.ego)
        cached = ctx.__dict__[EC_RMS_KEY] = extended_comfort_rms(later, earlier, ctx.inputs.dt)
    return cached


@register("two_frame_extended_comfort")
def two_frame_extended_comfort(ctx: FrameContext) -> float:
    """EC in {0, 1}, or NaN without a partner frame."""
    if ctx.partner is None:
        return float("nan")
    return 0.0 if extended_comfort_failures(frame_extended_comfort_rms(ctx)) else 1.0
