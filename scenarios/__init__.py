"""Scenario families and splits: TOML data files in this package, checked against `schema`.

    load_family("highway_dense") -> FamilySpec       load_split("navtest-mini") -> SplitSpec
    split_scenes("navtest-mini") -> [SceneRef]       scene("highway_dense-001000") -> SceneRef
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from functools import cache
from importlib import resources
from pathlib import Path

from pydantic import ValidationError

from .schema import FamilySpec, SplitSpec

__all__ = [
    "FamilySpec", "SplitSpec", "SceneRef", "ScenarioError", "family_names", "split_names", "load_family",
    "load_split", "split_scenes", "scene", "make_token", "parse_token",
]


class ScenarioError(ValueError):
    """A scenario or split file that cannot be used; the message names the file, the field and the value."""


@dataclass(frozen=True, order=True)
class SceneRef:
    token: str
    family: str
    seed: int


def make_token(family: str, seed: int) -> str:
    return f"{family}-{seed:06d}"


def parse_token(token: str) -> tuple[str, int]:
    family, sep, seed = token.rpartition("-")
    if not sep or not seed.isdigit() or not family:
        raise ScenarioError(f"scene token {token!r} is not of the form <family>-<seed>")
    return family, int(seed)


def _data_dir(kind: str):
    return resources.files(__name__).joinpath(kind)


def family_names() -> list[str]:
    return sorted(p.name[:-5] for p in _data_dir("families").iterdir() if p.name.endswith(".toml"))


def split_names() -> list[str]:
    return sorted(p.name[:-5] for p in _data_dir("splits").iterdir() if p.name.endswith(".toml"))


def _read(path, model):
    label = str(path)
    try:
        text = Path(path).read_text() if isinstance(path, str | Path) else path.read_text()
    except FileNotFoundError:
        raise ScenarioError(f"{label}: file not found") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ScenarioError(f"{label}: not valid TOML: {error}") from None
    try:
        return model.model_validate(data)
    except ValidationError as error:
        first = error.errors()[0]
        where = ".".join(str(part) for part in first["loc"]) or "<root>"
        value = first.get("input")
        shown = "" if first["type"] == "missing" else f" (value: {value!r})"
        extra = f"; and {error.error_count() - 1} more" if error.error_count() > 1 else ""
        raise ScenarioError(f"{label}: field '{where}': {first['msg']}{shown}{extra}") from None


def _resolve(name_or_path: str | Path, kind: str):
    text = str(name_or_path)
    if text.endswith(".toml") or "/" in text:
        return Path(text)
    path = _data_dir(kind).joinpath(f"{text}.toml")
    if not path.is_file():
        known = family_names() if kind == "families" else split_names()
        raise ScenarioError(f"{kind[:-1] if kind == 'splits' else 'family'} {text!r} is unknown; known: "
                            f"{', '.join(known)}")
    return path


@cache
def load_family(name_or_path: str | Path) -> FamilySpec:
    path = _resolve(name_or_path, "families")
    spec = _read(path, FamilySpec)
    stem = Path(str(path)).stem
    if spec.name != stem:
        raise ScenarioError(f"{path}: field 'name': must equal the file name {stem!r} (value: {spec.name!r})")
    return spec


@cache
def load_split(name_or_path: str | Path) -> SplitSpec:
    path = _resolve(name_or_path, "splits")
    spec = _read(path, SplitSpec)
    for index, entry in enumerate(spec.scenes):
        try:
            load_family(entry.family)
        except ScenarioError as error:
            raise ScenarioError(f"{path}: field 'scenes.{index}.family': {error} (value: {entry.family!r})") from None
    return spec


def split_scenes(name_or_path: str | Path) -> list[SceneRef]:
    """The scenes of a split, in file order."""
    split = load_split(name_or_path)
    return [
        SceneRef(make_token(entry.family, seed), entry.family, seed)
        for entry in split.scenes
        for seed in range(entry.first_seed, entry.first_seed + entry.count)
    ]


def scene(token: str) -> SceneRef:
    family, seed = parse_token(token)
    load_family(family)
    return SceneRef(token, family, seed)
