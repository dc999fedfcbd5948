"""Scene files (JSON) for ``simdrive score SCENE_FILE [--json]``; format in docs/metric-scene-format.md.

:func:`load_scene` turns a file into a :class:`Scene` (frame inputs plus optional reference, human
and partner); every malformed input raises :class:`SceneFileError` naming the file and the field.
:func:`main` is the command: it prints the sub-metrics and the score and returns an exit code
(0 ok, 2 malformed scene file or usage error).
"""

from __future__ import annotations

import argparse
import difflib
import json
import math
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely

from .inputs import (
    DT,
    HISTORY_DT,
    OBJECT_TYPES,
    RESERVED_ID_TEXT,
    EgoStates,
    FrameInputs,
    InputError,
    MapGeometry,
    Objects,
    Reference,
    reserved_id_message,
)
from .score import METRIC_NAMES, FrameScores, score_frame

FORMAT = "simdrive-metric-scene/1"
EGO_REQUIRED = ("x", "y", "heading", "v_lon")
EGO_OPTIONAL = ("v_lat", "a_lon", "a_lat", "yaw_rate", "yaw_acc")
EGO_SCALARS = ("length", "width", "rear_axle_to_center")
MAX_MAGNITUDE = 1e7  # any number in a scene file: 10,000 km, 115 days, far beyond any speed
MIN_DT, MAX_DT = 1e-3, 10.0  # [s] a sampling interval
OBJECT_ARRAYS = ("x", "y", "heading", "vx", "vy")
NAVSIM_HISTORY_STATES = 4  # NAVSIM's past: t = -1.5, -1.0, -0.5, 0 s at 2 Hz (HISTORY_DT)
# Every key a block may hold: any other (a misspelt "humann") is refused, not silently ignored.
KEYS = {
    "": ("format", "name", "description", "dt", "ego", "history", "history_dt", "objects", "map", "reference",
         "human", "partner", "human_filter", "expected", "navsim"),
    "ego": (*EGO_REQUIRED, *EGO_OPTIONAL, *EGO_SCALARS),
    "object": ("id", "type", "length", "width", *OBJECT_ARRAYS, "valid"),
    "map": ("lanes", "intersections", "drivable_area", "route_centerline", "connectors"),
    "lane": ("polygon", "centerline", "on_route"),
    "connector": ("polygon", "on_route", "red"),
    "reference": ("ego", "progress", "multiplicative"),
    "human": ("ego", "objects"),
    "partner": ("ego", "earlier"),
}


class SceneFileError(ValueError):
    """A malformed scene file; ``field`` is the JSON path of the offending field."""

    def __init__(self, path: str, field: str, message: str):
        where = "" if field.startswith("<") else f"field '{field}': "
        super().__init__(f"{path}: {where}{message}")
        self.path = path
        self.field = field


@dataclass(frozen=True)
class Scene:
    name: str
    inputs: FrameInputs
    reference: Reference | FrameInputs | None
    human: FrameInputs | None
    partner: EgoStates | None
    partner_is_earlier: bool
    human_filter: bool
    expected: dict

    def score(self, human_filter: bool | None = None) -> FrameScores:
        use_filter = self.human_filter if human_filter is None else human_filter
        return score_frame(
            self.inputs,
            reference=self.reference,
            human=self.human,
            partner=self.partner,
            partner_is_earlier=self.partner_is_earlier,
            human_filter_on=use_filter,
        )


class _Reader:
    def __init__(self, path: str):
        self.path = path

    def fail(self, field: str, message: str):
        raise SceneFileError(self.path, field, message)

    def known(self, obj, where: str, kind: str) -> None:
        """Refuse a key that a ``kind`` block does not have (naming it and the nearest known one)."""
        if not isinstance(obj, dict):
            self.fail(where or "<root>", "expected an object")
        for key in obj:
            if key not in KEYS[kind]:
                close = difflib.get_close_matches(str(key), KEYS[kind], n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else f" (known: {', '.join(KEYS[kind])})"
                self.fail(f"{where}.{key}" if where else str(key), f"unknown key{hint}")

    def get(self, obj: dict, key: str, where: str, required: bool = True):
        if not isinstance(obj, dict):
            self.fail(where, "expected an object")
        if key not in obj or obj[key] is None:
            if required:
                self.fail(f"{where}.{key}" if where else key, "missing")
            return None
        return obj[key]

    def numbers(self, value, field: str, length: int | None = None) -> np.ndarray:
        if not isinstance(value, list):
            self.fail(field, f"expected a list of numbers, got {type(value).__name__}")
        for i, v in enumerate(value):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                self.fail(f"{field}[{i}]", f"expected a number, got {json.dumps(v)}")
        array = self.finite(value, field)
        if length is not None and len(array) != length:
            self.fail(field, f"length {len(array)}, expected {length}")
        return array

    def finite(self, value, field: str) -> np.ndarray:
        try:
            array = np.asarray(value, dtype=np.float64)
        except OverflowError:  # a JSON integer beyond float64 (a float literal that large reads as infinity)
            self.fail(field, "contains a number too large for a float")
        if not np.all(np.isfinite(array)):
            self.fail(field, "contains NaN or infinity")
        if np.any(np.abs(array) > MAX_MAGNITUDE):  # geometry that far out breaks GEOS, and no scene is that big
            self.fail(field, f"contains a number beyond +-{MAX_MAGNITUDE:g} (metres, seconds, m/s)")
        return array

    def bools(self, value, field: str, length: int) -> np.ndarray:
        if not isinstance(value, list):
            self.fail(field, f"expected a list of booleans, got {type(value).__name__}")
        for i, v in enumerate(value):
            if not isinstance(v, bool):
                self.fail(f"{field}[{i}]", f"expected true or false, got {json.dumps(v)}")
        if len(value) != length:
            self.fail(field, f"length {len(value)}, expected {length}")
        return np.asarray(value, dtype=bool)

    def scalar(self, value, field: str) -> float:
        try:
            finite = not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)
        except OverflowError:  # a JSON integer beyond float64
            self.fail(field, "a number too large for a float")
        if not finite:
            self.fail(field, f"expected a finite number, got {json.dumps(value)}")
        if abs(value) > MAX_MAGNITUDE:
            self.fail(field, f"a number beyond +-{MAX_MAGNITUDE:g} (metres, seconds, m/s)")
        return float(value)

    def flag(self, value, field: str) -> bool:
        if not isinstance(value, bool):
            self.fail(field, f"expected true or false, got {json.dumps(value)}")
        return value

    def points(self, value, field: str, minimum: int) -> np.ndarray:
        if not isinstance(value, list) or len(value) < minimum:
            self.fail(field, f"expected a list of at least {minimum} [x, y] points")
        for i, p in enumerate(value):
            if (
                not isinstance(p, list)
                or len(p) != 2
                or any(isinstance(c, bool) or not isinstance(c, (int, float)) for c in p)
            ):
                self.fail(f"{field}[{i}]", f"expected an [x, y] pair of numbers, got {json.dumps(p)}")
        return self.finite(value, field)

    def valid_polygons(self, polygons: list[tuple[str, np.ndarray]]) -> None:
        """Refuse invalid polygons (a self-intersecting bow tie, a ring of fewer than 3 distinct points):
        the metric inputs would repair them with ``make_valid``, silently changing the map that DAC, DDC
        and the other sub-metrics test against. ``polygons``: (field, points) pairs, checked at once
        with shapely's vectorised functions; the first invalid one is reported."""
        fields, rings = zip(*polygons, strict=True)
        index = np.repeat(np.arange(len(rings)), [len(r) for r in rings])
        geometries = shapely.polygons(shapely.linearrings(np.concatenate(rings), indices=index))
        invalid = np.flatnonzero(~shapely.is_valid(geometries))
        if len(invalid):
            self.fail(fields[invalid[0]], f"invalid polygon ({shapely.is_valid_reason(geometries[invalid[0]])})")

    def ego(self, obj, where: str, length: int | None, vehicle: EgoStates | None = None) -> EgoStates:
        """An ego block. With ``vehicle`` (the scene's ego), omitted dimensions are the ego's and differing ones
        are refused: NAVSIM scores every proposal (reference, agent, human) with one vehicle."""
        self.known(obj, where, "ego")
        arrays = {}
        for key in EGO_REQUIRED:
            arrays[key] = self.numbers(self.get(obj, key, where), f"{where}.{key}", length)
            length = len(arrays[key])
            if length == 0:
                self.fail(f"{where}.{key}", "no states")
        for key in EGO_OPTIONAL:
            value = self.get(obj, key, where, required=False)
            if value is not None:
                arrays[key] = self.numbers(value, f"{where}.{key}", length)
        scalars = {}
        for key in EGO_SCALARS:
            value = self.get(obj, key, where, required=False)
            if value is not None:
                scalars[key] = self.scalar(value, f"{where}.{key}")
                if scalars[key] <= 0 and key != "rear_axle_to_center":
                    self.fail(f"{where}.{key}", "must be positive")
            if vehicle is not None:
                own = getattr(vehicle, key)
                if value is not None and scalars[key] != own:
                    self.fail(f"{where}.{key}", f"{scalars[key]:g} differs from ego.{key} ({own:g}): NAVSIM scores "
                                                "every block with the ego's one vehicle; omit it or repeat the ego's")
                scalars[key] = own
        return EgoStates(**arrays, **scalars, name=where)

    def history_fits(self, history: EgoStates, history_dt: float, explicit: bool) -> None:
        """Refuse a past whose length or spacing does not fit ``history_dt``: a 10 Hz past read as 2 Hz would feed
        history comfort a past five times too slow, silently. Without an explicit ``history_dt`` the past must be
        NAVSIM's 4 states at 2 Hz; any past must travel, between two states, what its speeds say (within 3x, for
        steps of more than 1 m)."""
        if not explicit and len(history) != NAVSIM_HISTORY_STATES:
            self.fail("history", f"{len(history)} states without 'history_dt': NAVSIM's past is "
                                 f"{NAVSIM_HISTORY_STATES} states at 2 Hz (t = -1.5 .. 0 s); give 'history_dt' "
                                 "for another spacing")
        travelled = np.hypot(np.diff(history.x), np.diff(history.y))
        speed = history.speed
        expected = 0.5 * (speed[1:] + speed[:-1]) * history_dt
        misfit = (np.maximum(travelled, expected) > 1.0) & ~(
            (travelled <= 3.0 * expected) & (expected <= 3.0 * travelled))
        if misfit.any():
            i = int(np.flatnonzero(misfit)[0])
            self.fail("history", f"states {i} and {i + 1} are {travelled[i]:.3g} m apart, but their speeds over "
                                 f"history_dt = {history_dt:g} s give {expected[i]:.3g} m: is 'history_dt' right?")

    def objects(self, value, where: str, n_steps: int) -> Objects:
        if not isinstance(value, list):
            self.fail(where, "expected a list of objects")
        if not value:
            return Objects.empty(n_steps)
        columns = {key: [] for key in (*OBJECT_ARRAYS, "length", "width", "valid")}
        ids, types = [], []
        for i, obj in enumerate(value):
            w = f"{where}[{i}]"
            self.known(obj, w, "object")
            ident = self.get(obj, "id", w)
            if not isinstance(ident, (str, int)) or isinstance(ident, bool):
                self.fail(f"{w}.id", "expected a string or integer id")
            if str(ident) in ids:
                self.fail(f"{w}.id", f"duplicate id {ident!r}")
            if RESERVED_ID_TEXT in str(ident):
                self.fail(f"{w}.id", reserved_id_message(str(ident)))
            ids.append(str(ident))
            kind = self.get(obj, "type", w)
            if kind not in OBJECT_TYPES:
                self.fail(
                    f"{w}.type",
                    f"unknown object type {json.dumps(kind)} (expected one of {list(OBJECT_TYPES)})",
                )
            types.append(kind)
            for key in OBJECT_ARRAYS:
                columns[key].append(self.numbers(self.get(obj, key, w), f"{w}.{key}", n_steps))
            for key in ("length", "width"):
                size = self.scalar(self.get(obj, key, w), f"{w}.{key}")
                if size <= 0:
                    self.fail(f"{w}.{key}", "must be positive")
                columns[key].append(np.full(n_steps, size))
            valid = self.get(obj, "valid", w, required=False)
            columns["valid"].append(
                np.ones(n_steps, bool) if valid is None else self.bools(valid, f"{w}.valid", n_steps)
            )
        stacked = {key: np.stack(v, axis=1) for key, v in columns.items()}
        return Objects(**stacked, ids=tuple(ids), types=tuple(types))

    def map(self, obj, n_steps: int) -> tuple[MapGeometry, np.ndarray]:
        where = "map"
        self.known(obj, where, "map")
        lanes_in = self.get(obj, "lanes", where)
        if not isinstance(lanes_in, list) or not lanes_in:
            self.fail("map.lanes", "expected a non-empty list of lanes")
        lanes, centerlines, on_route = [], [], []
        for i, lane in enumerate(lanes_in):
            w = f"map.lanes[{i}]"
            self.known(lane, w, "lane")
            lanes.append(self.points(self.get(lane, "polygon", w), f"{w}.polygon", 3))
            centerlines.append(self.points(self.get(lane, "centerline", w), f"{w}.centerline", 2))
            on_route.append(self.flag(self.get(lane, "on_route", w), f"{w}.on_route"))
        intersections = []
        for i, poly in enumerate(self.get(obj, "intersections", where, required=False) or []):
            intersections.append(self.points(poly, f"map.intersections[{i}]", 3))
        drivable = self.get(obj, "drivable_area", where, required=False)
        if drivable is not None:
            if not isinstance(drivable, list) or not drivable:
                self.fail("map.drivable_area", "expected a non-empty list of polygons")
            drivable = [self.points(p, f"map.drivable_area[{i}]", 3) for i, p in enumerate(drivable)]
        route = self.points(self.get(obj, "route_centerline", where), "map.route_centerline", 2)
        connectors, connector_on_route, red = [], [], []
        for i, conn in enumerate(self.get(obj, "connectors", where, required=False) or []):
            w = f"map.connectors[{i}]"
            self.known(conn, w, "connector")
            connectors.append(self.points(self.get(conn, "polygon", w), f"{w}.polygon", 3))
            connector_on_route.append(self.flag(self.get(conn, "on_route", w), f"{w}.on_route"))
            red.append(self.bools(self.get(conn, "red", w), f"{w}.red", n_steps))
        self.valid_polygons(
            [(f"map.lanes[{i}].polygon", p) for i, p in enumerate(lanes)]
            + [(f"map.intersections[{i}]", p) for i, p in enumerate(intersections)]
            + [(f"map.drivable_area[{i}]", p) for i, p in enumerate(drivable or [])]
            + [(f"map.connectors[{i}].polygon", p) for i, p in enumerate(connectors)]
        )
        geometry = MapGeometry(
            lanes=lanes,
            centerlines=centerlines,
            lane_on_route=on_route,
            route_centerline=route,
            intersections=intersections,
            drivable_area=drivable,
            connectors=connectors,
            connector_on_route=connector_on_route,
        )
        red_array = np.stack(red, axis=1) if red else np.zeros((n_steps, 0), bool)
        return geometry, red_array


def load_scene(path: str | Path) -> Scene:
    """Read and validate a scene file."""
    path = str(path)
    reader = _Reader(path)
    try:
        with open(path, encoding="utf-8") as handle:
            data = json.load(handle)
    except FileNotFoundError:
        raise SceneFileError(path, "<file>", "no such file") from None
    except json.JSONDecodeError as exc:
        raise SceneFileError(path, "<file>", f"not valid JSON ({exc.msg} at line {exc.lineno})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneFileError(path, "<file>", f"cannot be read ({exc})") from None
    except RecursionError:
        raise SceneFileError(path, "<file>", "not valid JSON (nested too deeply)") from None
    if not isinstance(data, dict):
        reader.fail("<root>", "expected a JSON object")
    if data.get("kind") == "aggregation":
        reader.fail("kind", "an aggregation file (x_hat / starts or stage scores), not a frame scene: "
                            "tests/metrics/test_golden.py checks those")
    reader.known(data, "", "")
    try:
        fmt = data.get("format", FORMAT)
        if fmt != FORMAT:
            reader.fail("format", f"unsupported format {json.dumps(fmt)} (expected {FORMAT!r})")
        dt = reader.scalar(data["dt"], "dt") if "dt" in data else DT
        if not MIN_DT <= dt <= MAX_DT:
            reader.fail("dt", f"must be between {MIN_DT:g} and {MAX_DT:g} s")
        ego = reader.ego(reader.get(data, "ego", ""), "ego", None)
        n_steps = len(ego)
        if n_steps < 2:  # a frame of one state has no motion to score: every metric would read 1
            reader.fail("ego.x", f"{n_steps} state, a frame needs at least 2")
        objects = reader.objects(reader.get(data, "objects", ""), "objects", n_steps)
        geometry, red = reader.map(reader.get(data, "map", ""), n_steps)
        history = data.get("history")
        history = None if history is None else reader.ego(history, "history", None, ego)
        if history is not None and len(history) < 2:  # history comfort cannot interpolate one state: HC would be 1
            reader.fail("history", f"{len(history)} state(s), at least 2 needed")
        history_dt = reader.scalar(data["history_dt"], "history_dt") if "history_dt" in data else HISTORY_DT
        if not MIN_DT <= history_dt <= MAX_DT:
            reader.fail("history_dt", f"must be between {MIN_DT:g} and {MAX_DT:g} s")
        if history is not None:
            reader.history_fits(history, history_dt, "history_dt" in data)
        inputs = FrameInputs(ego=ego, objects=objects, map=geometry, red=red, history=history, dt=dt,
                             history_dt=history_dt)

        reference = None
        ref = data.get("reference")
        if ref is not None:
            reader.known(ref, "reference", "reference")
            if "ego" in ref:  # scored against the frame's own objects, as NAVSIM scores the PDM-Closed proposal
                reference = inputs.with_ego(reader.ego(ref["ego"], "reference.ego", n_steps, ego))
            else:
                reference = Reference(
                    reader.scalar(reader.get(ref, "progress", "reference"), "reference.progress"),
                    reader.scalar(reader.get(ref, "multiplicative", "reference"), "reference.multiplicative"),
                )
        human = None
        hum = data.get("human")
        if hum is not None:
            reader.known(hum, "human", "human")
            human_ego = reader.ego(reader.get(hum, "ego", "human"), "human.ego", n_steps, ego)
            human_objects = (
                objects if hum.get("objects") is None else reader.objects(hum["objects"], "human.objects", n_steps)
            )
            human = inputs.with_ego(human_ego, human_objects)
        partner, earlier = None, True
        par = data.get("partner")
        if par is not None:
            reader.known(par, "partner", "partner")
            partner = reader.ego(reader.get(par, "ego", "partner"), "partner.ego", n_steps, ego)
            earlier = reader.flag(par.get("earlier", True), "partner.earlier")
        human_filter = reader.flag(data.get("human_filter", True), "human_filter")
        expected = data.get("expected") or {}
        if not isinstance(expected, dict):
            reader.fail("expected", "expected an object")
    except InputError as exc:  # MapGeometry names a lane's centerline by index: give its JSON path
        field = re.sub(r"^map\.centerlines\[(\d+)\]", r"map.lanes[\1].centerline", exc.field)
        raise SceneFileError(path, field, exc.reason) from None
    name = str(data.get("name", Path(path).stem))
    return Scene(name, inputs, reference, human, partner, earlier, human_filter, expected)


def scores_to_dict(scores: FrameScores) -> dict:
    def clean(value: float):
        return None if math.isnan(value) else value

    return {
        "score": scores.score,
        "raw_score": scores.raw_score,
        "metrics": {k: clean(v) for k, v in scores.filtered.as_dict().items()},
        "raw_metrics": {k: clean(v) for k, v in scores.raw.as_dict().items()},
        "human_metrics": None if scores.human is None else {k: clean(v) for k, v in scores.human.as_dict().items()},
        "human_filter_applied": scores.human_filter_applied,
        "progress_m": scores.progress_m,
    }


def _format_text(path: str, name: str, scores: FrameScores) -> str:
    lines = [
        f"scene: {name} ({path})",
        f"score: {scores.score:.6f}  (before human filter: {scores.raw_score:.6f})",
    ]
    header = f"{'metric':34s} {'value':>8s} {'raw':>8s}"
    if scores.human is not None:
        header += f" {'human':>8s}"
    lines.append(header)

    def cell(value: float) -> str:
        return f"{'-':>8s}" if math.isnan(value) else f"{value:8.4f}"

    for name_ in METRIC_NAMES:
        row = f"{name_:34s} {cell(getattr(scores.filtered, name_))} {cell(getattr(scores, name_))}"
        if scores.human is not None:
            row += f" {cell(getattr(scores.human, name_))}"
        lines.append(row)
    if math.isnan(scores.two_frame_extended_comfort):
        lines.append("two_frame_extended_comfort: no partner frame, dropped with its weight")
    lines.append(f"progress along route: {scores.progress_m:.3f} m")
    return "\n".join(lines)


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit code 2, no usage dump
        raise SceneFileError("simdrive score", "<arguments>", message)


def main(argv: list[str] | None = None) -> int:
    """``simdrive score SCENE_FILE [--json] [--no-human-filter]``: score one scene file."""
    parser = _Parser(prog="simdrive score", description="Score a scene file with EPDMS sub-metrics.")
    parser.add_argument("scene_file", metavar="SCENE_FILE")
    parser.add_argument("--json", action="store_true", help="print JSON")
    parser.add_argument("--no-human-filter", action="store_true", help="do not apply the human filter")
    try:
        args = parser.parse_args(argv)
        scene = load_scene(args.scene_file)
        scores = scene.score(human_filter=False if args.no_human_filter else None)
    except SceneFileError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except (InputError, ValueError) as exc:
        print(f"error: {getattr(args, 'scene_file', '?')}: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps({"scene": scene.name, "file": args.scene_file, **scores_to_dict(scores)}, indent=2))
    else:
        print(_format_text(args.scene_file, scene.name, scores))
    return 0


if __name__ == "__main__":
    sys.exit(main())
