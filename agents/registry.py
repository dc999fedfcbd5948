"""Finding agents by name: built-ins, the `simdrive.agents` entry-point group, or `package.module:Class`."""

from __future__ import annotations

import hashlib
import importlib
import json
import traceback
from importlib.metadata import entry_points
from pathlib import Path

from simdrive.agents.base import Agent

BUILTIN = {
    "constant_velocity": "simdrive.agents.constant_velocity:ConstantVelocityAgent",
    "human": "simdrive.agents.human:HumanAgent",
    "pdm_closed": "simdrive.agents.pdm_closed:PDMClosedAgent",
    "pdm_closed_noisy": "simdrive.agents.degraded:PDMClosedNoisy",
    "pdm_closed_delayed": "simdrive.agents.degraded:PDMClosedDelayed",
    "pdm_closed_slow": "simdrive.agents.degraded:PDMClosedSlow",
    "pdm_closed_left_bias": "simdrive.agents.degraded:PDMClosedLeftBias",
    "human_noisy": "simdrive.agents.degraded:HumanNoisy",
    "human_delayed": "simdrive.agents.degraded:HumanDelayed",
    "human_slow": "simdrive.agents.degraded:HumanSlow",
    "human_left_bias": "simdrive.agents.degraded:HumanLeftBias",
    "ego_mlp": "simdrive.agents.diffvla.agent:EgoMLPAgent",
    "diffvla": "simdrive.agents.diffvla.agent:DiffVLASensorAgent",
    "diffvla_no_vlm": "simdrive.agents.diffvla.agent:DiffVLASensorNoVLM",
    "diffvla_dense_only": "simdrive.agents.diffvla.agent:DiffVLASensorDenseOnly",
    "diffvla_sparse_only": "simdrive.agents.diffvla.agent:DiffVLASensorSparseOnly",
    "diffvla_oracle": "simdrive.agents.diffvla.agent:DiffVLASensorOracle",
    "diffvla_gt": "simdrive.agents.diffvla.agent:DiffVLAAgent",
    "diffvla_gt_no_vlm": "simdrive.agents.diffvla.agent:DiffVLANoVLM",
    "diffvla_gt_dense_only": "simdrive.agents.diffvla.agent:DiffVLADenseOnly",
    "diffvla_gt_sparse_only": "simdrive.agents.diffvla.agent:DiffVLASparseOnly",
    "diffvla_gt_no_decel": "simdrive.agents.diffvla.agent:DiffVLANoDecel",
    "diffvla_gt_oracle": "simdrive.agents.diffvla.agent:DiffVLAOracle",
}
ENTRY_POINT_GROUP = "simdrive.agents"


# an agent label longer than this names its arguments by a digest instead (folder names stay short)
MAX_LABEL = 64


class AgentNotFound(LookupError):
    pass


def agent_label(name: str, arguments: dict | None = None) -> str:
    """The name of an agent with its constructor arguments, as runs, folders, leaderboards and reports show it:
    ``pdm_closed`` without arguments, ``pdm_closed@target_speed=25`` with them (keys sorted, values as JSON, text
    as it is), or ``pdm_closed@args-<digest>`` where the readable form would be long or not a safe file name."""
    if not arguments:
        return name
    encoded = {key: value if isinstance(value, str) else json.dumps(value, sort_keys=True, separators=(",", ":"))
               for key, value in arguments.items()}
    readable = f"{name}@" + ",".join(f"{key}={encoded[key]}" for key in sorted(encoded))
    separators = any(c in text for text in encoded.values() for c in ",=@")  # a value "1,b=2" would read as two
    if not separators and len(readable) <= MAX_LABEL and all(c.isalnum() or c in "-_.:=,@" for c in readable):
        return readable
    digest = hashlib.sha256(json.dumps(arguments, sort_keys=True).encode()).hexdigest()[:12]
    return f"{name}@args-{digest}"


def available() -> dict[str, str]:
    """Agent names with where they come from (built-ins first, then installed plugins)."""
    found = dict(BUILTIN)
    for entry in entry_points(group=ENTRY_POINT_GROUP):
        found.setdefault(entry.name, entry.value)
    return found


def _raised_at(error: BaseException) -> str:
    """' (file.py:line)' of the innermost frame that raised, or ''."""
    frames = traceback.extract_tb(error.__traceback__)
    return f" ({Path(frames[-1].filename).name}:{frames[-1].lineno})" if frames else ""


def _load_object(path: str):
    module_name, _, attribute = path.partition(":")
    if not attribute:
        raise AgentNotFound(f"agent {path!r}: expected 'package.module:Class'")
    try:
        module = importlib.import_module(module_name)
    except ImportError as error:
        raise AgentNotFound(f"agent {path!r}: cannot import {module_name!r}: {error}") from None
    except (Exception, SystemExit) as error:  # noqa: BLE001 - the module's own code failed: one line, not a traceback
        where = _raised_at(error)
        raise AgentNotFound(f"agent {path!r}: importing {module_name!r} raised {type(error).__name__}: {error}"
                            f"{where}") from None
    try:
        return getattr(module, attribute)
    except AttributeError:
        raise AgentNotFound(f"agent {path!r}: module {module_name!r} has no {attribute!r}") from None


def agent_class(name: str) -> type[Agent]:
    if ":" in name:
        cls = _load_object(name)
    else:
        known = available()
        if name not in known:
            raise AgentNotFound(f"unknown agent {name!r}; known: {', '.join(sorted(known))}")
        cls = _load_object(known[name])
    for attribute in ("plan", "reset", "privileged", "inputs"):
        if not hasattr(cls, attribute):
            raise AgentNotFound(f"agent {name!r}: {cls!r} lacks {attribute!r} (see simdrive.agents.base.Agent)")
    return cls


def load_agent(name: str, **kwargs) -> Agent:
    return agent_class(name)(**kwargs)


def parse_agent_args(items) -> dict:
    """`--agent-arg KEY=VALUE ...` as constructor keywords; VALUE is read as JSON when it parses (numbers,
    true/false, lists), else kept as text (paths). A malformed item raises ValueError naming it."""
    found = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        if not sep or not key.isidentifier():
            raise ValueError(f"--agent-arg {item!r}: expected KEY=VALUE with KEY a Python name")
        try:
            found[key] = json.loads(value)
        except ValueError:
            found[key] = value
    return found
