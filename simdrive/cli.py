"""The `simdrive` command: one thin function per subcommand (parse, call, print)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from simdrive.scenarios import ScenarioError


def _cmd_scenarios_list(args) -> int:
    """Every family and split; a broken file is listed with its error (one bad file hides nothing else)."""
    from collections import Counter

    from simdrive.scenarios import family_names, load_family, load_split, split_names, split_scenes

    broken = 0
    print("families:")
    for name in family_names():
        try:
            family = load_family(name)
        except ScenarioError as error:
            broken += 1
            print(f"  {name:<16} error: {error}")
            continue
        print(f"  {name:<16} {family.road:<13} {family.description}")
    print("splits:")
    for name in split_names():
        try:
            scenes = split_scenes(name)
        except ScenarioError as error:
            broken += 1
            print(f"  {name:<14} error: {error}")
            continue
        per_family = Counter(scene.family for scene in scenes)
        detail = ", ".join(f"{family} {count}" for family, count in sorted(per_family.items()))
        curation = load_split(name).curation
        made = "" if curation is None else f"  [curated: {curation.kept} kept of {curation.screened} screened]"
        print(f"  {name:<14} {len(scenes):>5} scenes  ({detail})  {load_split(name).description}{made}")
    return 1 if broken else 0


def _cmd_scenarios_show(args) -> int:
    import json
    import tomllib

    from simdrive.scenarios import family_names, load_family, load_split, split_names, split_scenes

    name = args.name
    if name.endswith(".toml") and Path(name).is_file():  # a file by path: a split lists scenes, a family does not
        try:
            is_split = "scenes" in tomllib.loads(Path(name).read_text(encoding="utf-8", errors="replace"))
        except tomllib.TOMLDecodeError:
            is_split = False  # the loader says what is wrong with it
    else:
        is_split = name in split_names() or "splits/" in name
        if not is_split and name not in family_names() and "families/" not in name:
            raise ScenarioError(f"no family or split named {name!r}; families: {', '.join(family_names())}; "
                                f"splits: {', '.join(split_names())}")
    if not is_split:
        print(json.dumps(load_family(name).model_dump(mode="json"), indent=2))
        return 0
    split = load_split(name)
    print(f"{split.name}: {split.description}")
    if split.curation is not None:
        made = split.curation
        thresholds = ", ".join(f"{key} = {value}" for key, value in made.thresholds.items())
        print(f"curated by `simdrive curate {made.recipe}`: {made.kept} kept of {made.screened} screened; "
              f"{made.filter}" + (f" ({thresholds})" if thresholds else "")
              + f"; code {made.code_version}, commit {made.commit or 'unknown'}")
    for scene in split_scenes(name):
        print(f"  {scene.token}")
    return 0


def _at(step) -> str:
    return "no" if step is None else f"yes, at t = {step / 10:.1f} s"


def _cmd_sim(args) -> int:
    from simdrive.agents import load_agent
    from simdrive.rollout import run_closed_loop
    from simdrive.scenarios import scene, split_scenes

    if (args.scenario is None) == (args.split is None):
        raise ScenarioError("give exactly one of --scenario TOKEN or --split NAME")
    from simdrive.eval.execute import AgentFailure
    from simdrive.eval.settings import EvalSettings

    if args.plan_time_limit is None:
        args.plan_time_limit = EvalSettings().plan_time_limit
    agent = load_agent(args.agent, **_agent_args(args))
    if args.scenario:
        try:
            result = run_closed_loop(scene(args.scenario), agent, replan_steps=args.replan_steps, traffic=args.traffic,
                                     plan_time_limit=args.plan_time_limit)
        except AgentFailure as failure:
            print(f"simdrive: scene {args.scenario}: agent {args.agent} failed: {failure}", file=sys.stderr)
            return 1
        ego = result.ego
        print(f"scene {result.token}  agent {result.agent}  {len(result.plans)} plans, {len(ego) - 1} steps "
              f"({ego.time[-1]:.1f} s)")
        print(f"  progress      {result.progress:8.1f} m of {result.route_length:.1f} m of route")
        print(f"  speed         mean {ego.speed.mean():.1f} m/s, final {ego.speed[-1]:.1f} m/s")
        print(f"  collision     {_at(result.collision_step)}")
        print(f"  off-road      {_at(result.offroad_step)}")
        print(f"  (driven from the scene's start, replanning every {args.replan_steps} steps: not eval's two-stage "
              "frames; `simdrive explain RUN TOKEN` tells a scored scene's story)")
        return 0
    from simdrive.eval.runner import select_scenes

    scenes = select_scenes(split_scenes(args.split), args.split, args.scenes, args.families, args.limit)
    return _sim_split(args, agent, scenes, run_closed_loop)


def _sim_split(args, agent, scenes, run_closed_loop) -> int:
    import csv
    from pathlib import Path

    from tqdm import tqdm

    from simdrive.agents import agent_label
    from simdrive.eval.runner import safe_name, split_label

    label = split_label(args.split)
    name = agent_label(args.agent, _agent_args(args))
    rows = []
    import os

    quiet = os.environ.get("SIMDRIVE_NO_PROGRESS") == "1"
    from simdrive.eval.execute import AgentFailure

    failed = 0
    for ref in tqdm(scenes, desc=f"{name} on {label}", unit="scene", disable=quiet):
        row = {"token": ref.token, "family": ref.family, "seed": ref.seed, "agent": name}
        try:
            result = run_closed_loop(ref, agent, replan_steps=args.replan_steps, traffic=args.traffic,
                                     plan_time_limit=args.plan_time_limit)
        except AgentFailure as failure:  # the scene is marked and the run goes on, as in `simdrive eval`
            failed += 1
            rows.append({**row, "progress_m": "", "collision": "", "offroad": "", "mean_speed": "",
                         "error": str(failure)})
            continue
        rows.append({**row, "progress_m": f"{result.progress:.3f}", "collision": int(result.collision_step is not None),
                     "offroad": int(result.offroad_step is not None),
                     "mean_speed": f"{result.ego.speed.mean():.3f}", "error": ""})
    out = Path(args.out) / f"sim_{safe_name(label)}_{safe_name(name)}.csv"
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    driven = [r for r in rows if not r["error"]]
    count = len(driven)
    collisions = sum(r["collision"] for r in driven)
    offroad = sum(r["offroad"] for r in driven)
    progress = sum(float(r["progress_m"]) for r in driven) / max(count, 1)
    print(f"{name} on {label}: {count} scenes, collisions {collisions} ({collisions / max(count, 1):.0%}), "
          f"off-road {offroad} ({offroad / max(count, 1):.0%}), mean progress {progress:.1f} m"
          + (f", {failed} failed (agent errors in the CSV's error column)" if failed else "") + f"  -> {out}")
    return 0


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def _agent_args(args) -> dict:
    from simdrive.agents.registry import parse_agent_args
    from simdrive.eval.runner import EvalSetupError

    try:
        return parse_agent_args(getattr(args, "agent_arg", None))
    except ValueError as error:
        raise EvalSetupError(str(error)) from None


def _settings(args):
    from simdrive.eval.runner import EvalSetupError
    from simdrive.eval.settings import EvalSettings

    options = {"traffic": args.traffic}
    for name in ("protocol", "endpoint", "comfort_feed", "max_start_points", "plan_time_limit", "scene_time_limit",
                 "drive_seconds", "replan_interval", "frames"):
        if getattr(args, name, None) is not None:
            options[name] = getattr(args, name)
    if getattr(args, "no_human_filter", False):
        options["human_filter"] = False
    try:
        return EvalSettings(**options)
    except ValueError as error:
        raise EvalSetupError(str(error)) from None


def _cmd_eval(args) -> int:
    from simdrive.eval.runner import run_eval
    from simdrive.report.tables import summary_table

    summary = run_eval(args.agent, args.split, _settings(args), out=args.out, workers=args.workers,
                       backend=args.backend, resume=args.resume, cache_root=args.cache_dir,
                       ray_address=args.ray_address, agent_args=_agent_args(args), tokens=args.scenes,
                       families=args.families, limit=args.limit, keep_states=args.keep_states)
    print(summary_table(summary.out / "report.csv"))
    print(f"{args.agent} on {args.split}: EPDMS {summary.combined:.4f} over {summary.evaluated} scenes "
          f"({summary.invalid} invalid, {summary.dropped} dropped at cache time) in {summary.seconds:.1f} s "
          f"-> {summary.out}")
    if summary.internal:  # the score is not the agent's: simdrive itself failed on these scenes
        print(f"simdrive eval: error: {summary.internal} of {summary.evaluated} scenes failed inside simdrive, not "
              f"in the agent (first: {summary.first_internal_error}); tracebacks in {summary.out / 'scenes'}",
              file=sys.stderr)
        return 1
    return 0


def _cmd_cache(args) -> int:
    from simdrive.eval.runner import build_cache

    directory, count, dropped = build_cache(args.split, _settings(args), cache_root=args.cache_dir,
                                            workers=args.workers, backend=args.backend, ray_address=args.ray_address,
                                            tokens=args.scenes, families=args.families, limit=args.limit)
    print(f"cache of {args.split}: {count} scenes, {dropped} dropped (fewer than 5 stage-two start points) "
          f"-> {directory}")
    return 0


def _cmd_curate(args) -> int:
    from collections import Counter

    from simdrive.eval.curate import curate

    out, chosen = curate(args.recipe, out=args.out, work=args.work, workers=args.workers, cache_root=args.cache_dir,
                         settings=_settings(args), backend=args.backend, ray_address=args.ray_address)
    kept = Counter(c.family for c in chosen if c.verdict == "kept")
    screened = Counter(c.family for c in chosen)
    for family in screened:
        print(f"  {family:30s} kept {kept[family]:4d} of {screened[family]:5d} screened")
    print(f"{sum(kept.values())} scenes kept of {len(chosen)} -> {out}")
    return 0


def _cmd_study(args) -> int:
    from simdrive.eval.study import STUDY_AGENTS, analyse, default_out, run_study

    agents = args.agents or list(STUDY_AGENTS)
    if args.analyse_only:
        report = analyse(args.out or default_out(args.split), agents, engines=args.engines)
    else:
        from simdrive.eval.settings import EvalSettings

        report = run_study(args.split, agents, out=args.out, workers=args.workers, backend=args.backend,
                           ray_address=args.ray_address, cache_root=args.cache_dir, tokens=args.scenes,
                           families=args.families, limit=args.limit, engines=args.engines,
                           settings=EvalSettings(frames=args.frames))
    print(f"pseudo-vs-closed: {len(report.agents)} agents, {report.scenes} scenes -> {report.out}")
    for row in report.correlations:
        if row["target"] == "closed_loop" and row["level"] == "agents":
            name = {"two_stage": "two-stage EPDMS", "stage_one": "stage-one EPDMS"}.get(row["predictor"],
                                                                                       row["predictor"].upper())
            print(f"  R^2 with the closed-loop score over agents: {name:<16} {row['r2']:.3f} "
                  f"[{row['r2_low']:.3f}, {row['r2_high']:.3f}]")
    return 0


def _cmd_collect(args) -> int:
    from simdrive.agents.diffvla.dataset import DiffVLADataset, Recovery, collect
    from simdrive.agents.diffvla.features import parse_noise

    try:
        noise = parse_noise(args.noise)
    except ValueError as error:
        print(f"simdrive collect: error: {error}", file=sys.stderr)
        return 2
    out = collect(args.split, args.out, workers=args.workers, limit=args.limit, noise=noise if noise.active else None,
                  recovery=None if args.no_recovery else Recovery(), sensors=args.sensors)
    dataset = DiffVLADataset(out)
    size = sum(f.stat().st_size for f in Path(out).iterdir() if f.is_file())
    sources = ", ".join(f"{name} {entry['samples']}" for name, entry in dataset.meta["label_sources"].items())
    print(f"collected {len(dataset)} samples of {args.split} ({sources}; {size / 1e6:.0f} MB) -> {out}")
    return 0


def _cmd_train(args) -> int:
    from simdrive.agents.diffvla.checkpoint import shipped
    from simdrive.agents.diffvla.config import DiffVLAConfig

    out = args.out or shipped(args.model)
    args.data = args.data or ("data/navtrain-sensors" if args.model == "diffvla" else "data/navtrain")
    if args.model == "ego_mlp":
        from simdrive.agents.diffvla.train import train_ego_mlp

        path = train_ego_mlp(args.data, out, seed=args.seed, threads=args.threads)
    elif args.model == "diffvla":  # the sensor model
        from simdrive.agents.diffvla.train_sensor import SensorTraining, train_sensor

        changes = {name: getattr(args, name) for name in ("perception_epochs", "joint_epochs")
                   if getattr(args, name) is not None}
        path = train_sensor(args.data, out, args.init or shipped("diffvla_gt"),
                            SensorTraining(seed=args.seed, **changes), threads=args.threads, proceed=args.proceed)
    else:
        from simdrive.agents.diffvla.train import train_diffvla

        overrides = {"seed": args.seed}
        if args.planner_epochs is not None:
            overrides["planner_epochs"] = args.planner_epochs
        if args.vlm_epochs is not None:
            overrides["vlm_epochs"] = args.vlm_epochs
        if args.guidance_epochs is not None:
            overrides["guidance_epochs"] = args.guidance_epochs
        if args.dagger_share is not None:
            overrides["guidance_dagger_share"] = args.dagger_share
        if args.without:  # a separately trained ablation: the component is off in training too
            overrides.update({f"use_{name}": False for name in args.without})
        path = train_diffvla(args.data, out, DiffVLAConfig().replace(**overrides), threads=args.threads,
                             init=args.init, relabel=args.relabel, dagger=args.dagger)
    print(f"{args.model} -> {path} (metadata {Path(path).with_suffix('.json')})")
    return 0


def _cmd_perception(args) -> int:
    import json

    from simdrive.agents.diffvla.agent import load_diffvla
    from simdrive.agents.diffvla.checkpoint import shipped
    from simdrive.agents.diffvla.dataset import DiffVLADataset
    from simdrive.agents.diffvla.perception_eval import (
        evaluate_perception,
        held_out_samples,
        plot_detections,
        write_report,
    )

    model, config = load_diffvla(args.checkpoint or shipped("diffvla"))
    if not config.sensors:
        print(f"simdrive perception: error: {args.checkpoint}: not a sensor DiffVLA checkpoint", file=sys.stderr)
        return 2
    dataset = DiffVLADataset(args.data)
    samples = held_out_samples(dataset, args.samples)
    results = evaluate_perception(model, dataset, samples)
    write_report({"checkpoint": str(args.checkpoint), "data": str(args.data), **results}, args.out)
    agents, elements = results["agents"], results["map"]
    print(f"{len(samples)} held-out samples: agent mAP {agents['map']:.3f} "
          f"(AP@2m {agents['ap'][2.0]:.3f}, ATE {agents['ate']:.2f} m, AVE {agents['ave']:.2f} m/s), "
          f"map mAP {elements['map']:.3f}, seg IoU {results['segmentation']['mean']:.3f}, "
          f"raster IoU {results['raster']['mean']:.3f} -> {args.out}")
    print(json.dumps({"lane": results["lane"], "vlm": results["vlm"]}))
    if args.plot:
        for k, index in enumerate(samples[:: max(1, len(samples) // max(1, args.plots))][: args.plots]):
            print(plot_detections(model, dataset, int(index), Path(args.plot).with_name(
                f"{Path(args.plot).stem}-{k}{Path(args.plot).suffix}")))
    return 0


def _cmd_dagger(args) -> int:
    from simdrive.agents.diffvla.dagger import run_rounds

    record = run_rounds(args.data, args.init, args.root, rounds=args.rounds, scenes=args.scenes, epochs=args.epochs,
                        workers=args.workers, threads=args.threads, validation=args.validation,
                        extra_split=args.extra_split or "", extra_scenes=args.extra_scenes if args.extra_split else 0,
                        families=args.families, prior=args.prior)
    start = record["init_validation"]
    print(f"round 0 ({args.init}): closed-loop-long EPDMS {start['epdms']:.4f}, episode {start['episode_score']:.4f}"
          f" on {' + '.join(args.validation)}")
    for entry in record["rounds"]:
        scores = entry["validation"]
        print(f"round {entry['round']} ({entry['samples']} samples): EPDMS {scores['epdms']:.4f}, episode "
              f"{scores['episode_score']:.4f} -> {entry['checkpoint']}")
    best = record["best"]["checkpoint"]
    if args.out:
        import shutil

        for suffix in (".pt", ".json", "_training.png"):  # the checkpoint, its metadata, its training plot
            source = Path(best).with_name(Path(best).stem + suffix)
            if source.is_file():
                shutil.copyfile(source, Path(args.out).with_name(Path(args.out).stem + suffix))
        print(f"best: {best} -> {args.out}")
    return 0


def _forward(module: str, function: str):
    def run(args) -> int:
        import importlib

        return getattr(importlib.import_module(module), function)(args.rest)
    return run


def _bench_main(argv: list[str]) -> int:
    usage = "usage: simdrive bench traffic --vehicles N [N ...] [--json]"
    if argv and argv[0] in ("-h", "--help"):
        print(usage)
        return 0
    if not argv or argv[0] != "traffic":
        print(usage, file=sys.stderr)
        return 2
    from simdrive.bench import traffic_main

    return traffic_main(argv[1:])


def _cmd_score(args) -> int:
    from simdrive.metrics.scene_file import main as score_main

    return score_main(args.rest)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="simdrive", description="Closed-loop, reactive driving benchmark "
                                     "on highway-env, scored with NAVSIM v2's Extended PDM Score.")
    commands = parser.add_subparsers(dest="command", required=True)

    scenarios = commands.add_parser("scenarios", help="list and show scenario families and splits")
    scenario_commands = scenarios.add_subparsers(dest="scenarios_command", required=True)
    scenario_commands.add_parser("list", help="families and splits with scene counts").set_defaults(
        func=_cmd_scenarios_list)
    show = scenario_commands.add_parser("show", help="a family's settings or a split's scene tokens")
    show.add_argument("name", help="family or split name (or a path to its TOML file)")
    show.set_defaults(func=_cmd_scenarios_show)

    def subset_options(command):
        command.add_argument("--scenes", nargs="+", metavar="TOKEN", help="only these scenes of the split")
        command.add_argument("--families", nargs="+", metavar="FAMILY", help="only the scenes of these families")
        command.add_argument("--limit", type=_positive_int, help="only the first N (selected) scenes")

    sim = commands.add_parser("sim", help="drive one scene closed loop with an agent and report what happened",
                              description="Drive a scene closed loop from its start, the agent replanning every "
                              "--replan-steps: what happens when the agent drives. This is not `simdrive eval`'s "
                              "score (two-stage: 4 s frames from the human's log; its --protocol closed-loop-long is "
                              "the scored counterpart of this drive).")
    sim.add_argument("--scenario", help="scene token, e.g. highway_dense-001000")
    sim.add_argument("--split", help="drive every scene of a split (CSV per scene under --out)")
    sim.add_argument("--out", default="runs", help="output folder for --split (default runs/)")
    sim.add_argument("--agent", default="constant_velocity", help="agent name or package.module:Class")
    subset_options(sim)
    sim.add_argument("--agent-arg", action="append", metavar="KEY=VALUE", help="agent constructor argument (repeat)")
    sim.add_argument("--replan-steps", type=int, default=5, help="10 Hz steps between plans (default 5)")
    sim.add_argument("--traffic", default=None, help="traffic engine: fast (default) or stock (highway-env's own)")
    sim.add_argument("--plan-time-limit", type=float, default=None, metavar="S",
                     help="seconds for the agent's reset and each plan (default: eval's, 10); beyond, the scene fails")
    sim.set_defaults(func=_cmd_sim)

    def run_options(command, with_agent: bool):
        command.add_argument("--split", default="navtest-mini",
                             help="split name or split file (default navtest-mini)")
        subset_options(command)
        command.add_argument("--workers", type=_positive_int, default=1, help="processes (default 1)")
        command.add_argument("--backend", choices=("local", "ray"), default="local",
                             help="local process pool or a Ray cluster (install simdrive[ray])")
        command.add_argument("--ray-address", default=None, help="Ray cluster address (default: a local instance)")
        command.add_argument("--cache-dir", default="cache", help="scene cache root (default cache/)")
        command.add_argument("--traffic", default=None, help="traffic engine: fast (default) or stock")
        command.add_argument("--max-start-points", type=_positive_int, default=None,
                             help="stage-two start points per side (at least 5)")
        if with_agent:
            command.add_argument("--agent", required=True, help="agent name or package.module:Class")
            command.add_argument("--agent-arg", action="append", metavar="KEY=VALUE",
                                 help="agent constructor argument, e.g. checkpoint_path=runs/x.pt (repeat for several)")
            command.add_argument("--protocol", choices=("two-stage", "stage-one", "closed-loop", "closed-loop-long"),
                                 default="two-stage",
                                 help="two-stage (NAVSIM v2, default), stage-one (its first stage alone), closed-loop "
                                      "(stage two from where the agent got) or closed-loop-long (the agent drives "
                                      "the scene, scored in 4 s windows; docs/evaluation.md)")
            command.add_argument("--drive-seconds", type=_positive_float, default=None,
                                 help="[s] closed-loop-long: the drive's length (default 16)")
            command.add_argument("--replan-interval", type=_positive_float, default=None,
                                 help="[s] closed-loop-long: between plans, a multiple of 0.1 s (default 0.5)")
            command.add_argument("--out", default=None, help="run directory (default runs/<split>/<agent>)")
            command.add_argument("--resume", action="store_true",
                                 help="keep the finished scenes of an earlier run of the same agent, settings and "
                                      "code; redo the rest")
            command.add_argument("--keep-states", action="store_true",
                                 help="also keep the executed ego and object states of every scored frame "
                                      "(scenes/<token>.states.npz; `simdrive explain` reads them)")
            command.add_argument("--plan-time-limit", type=_positive_float, default=None,
                                 help="[s] per plan call (default 10); beyond it the scene is invalid")
            command.add_argument("--scene-time-limit", type=_positive_float, default=None,
                                 help="[s] per scene for the agent's reset and plans, enforced by killing its "
                                      "worker process (default 300)")
            command.add_argument("--no-human-filter", action="store_true", help="score stage one unfiltered")
            command.add_argument("--endpoint", choices=("planned", "simulated"), default="planned",
                                 help="x_hat of the stage-two weights (NAVSIM's code: planned)")
            command.add_argument("--comfort-feed", choices=("navsim", "physical"), default="navsim",
                                 help="simulated states as HC/EC see them: NAVSIM's (lateral acceleration 0) or "
                                      "physical (v x yaw rate)")
            command.add_argument("--frames", choices=("batched", "sequential"), default=None,
                                 help="execute a scene's frames as one batched world (default) or one at a time: "
                                      "the same results, bit for bit")

    evaluate = commands.add_parser("eval", help="EPDMS evaluation of an agent on a split (report.csv and more)")
    run_options(evaluate, with_agent=True)
    evaluate.set_defaults(func=_cmd_eval)
    cache = commands.add_parser("cache", help="build the scene cache of a split (eval builds what is missing)")
    run_options(cache, with_agent=False)
    cache.set_defaults(func=_cmd_cache)
    curate_parser = commands.add_parser("curate", help="screen a pool of scenes and write a curated split file "
                                        "(recipes: scenarios/curation/)")
    curate_parser.add_argument("recipe", help="curation recipe name or file, e.g. navtest")
    curate_parser.add_argument("--out", default=None,
                               help="split file to write (default runs/curate/<name>/<name>.toml)")
    curate_parser.add_argument("--work", default=None,
                               help="screening runs and screen.csv (default runs/curate/<name>)")
    curate_parser.add_argument("--workers", type=_positive_int, default=1, help="processes (default 1)")
    curate_parser.add_argument("--backend", choices=("local", "ray"), default="local")
    curate_parser.add_argument("--ray-address", default=None)
    curate_parser.add_argument("--cache-dir", default="cache", help="scene cache root (default cache/)")
    curate_parser.add_argument("--traffic", default=None, help="traffic engine: fast (default) or stock")
    curate_parser.set_defaults(func=_cmd_curate)
    study = commands.add_parser("study", help="studies over several evaluations (docs/evaluation.md)")
    study_commands = study.add_subparsers(dest="study_command", required=True)
    pvc = study_commands.add_parser("pseudo-vs-closed", help="every agent under two-stage and closed-loop-long: "
                                    "how well pseudo-simulation predicts the closed loop")
    pvc.add_argument("--split", default="navtest", help="split name or split file (default navtest)")
    subset_options(pvc)
    pvc.add_argument("--agents", nargs="+", metavar="AGENT", help="default: simdrive.eval.study.STUDY_AGENTS")
    pvc.add_argument("--workers", type=_positive_int, default=1, help="processes (default 1)")
    pvc.add_argument("--backend", choices=("local", "ray"), default="local")
    pvc.add_argument("--ray-address", default=None)
    pvc.add_argument("--cache-dir", default="cache", help="scene cache root (default cache/)")
    pvc.add_argument("--out", default=None, help="study folder (default runs/study/<split>)")
    pvc.add_argument("--engines", nargs="+", metavar="ENGINE",
                     help="traffic engines (default the run's); several: runs per engine, correlations crossed")
    pvc.add_argument("--analyse-only", action="store_true", help="run nothing: analyse the run folders there are")
    pvc.add_argument("--frames", choices=("batched", "sequential"), default="batched",
                     help="execute each scene's frames as one batched world (default) or one at a time (the same "
                          "results)")
    pvc.set_defaults(func=_cmd_study)
    collect_parser = commands.add_parser("collect", help="record a split as a training dataset: the human's drive, "
                                                    "plus perturbed states labelled by PDM-Closed")
    collect_parser.add_argument("--split", default="navtrain", help="split name (default navtrain)")
    collect_parser.add_argument("--out", required=True, help="dataset folder (git-ignored, e.g. data/navtrain)")
    collect_parser.add_argument("--workers", type=_positive_int, default=2, help="processes (default 2)")
    collect_parser.add_argument("--limit", type=_positive_int, default=None, help="only the first N scenes")
    collect_parser.add_argument("--noise", nargs="+", default=(), metavar="KEY=VALUE",
                                help="perception noise on the agent tokens (off by default): position_sigma, "
                                     "heading_sigma, miss_probability, range_limit")
    collect_parser.add_argument("--no-recovery", action="store_true",
                                help="the human's samples only, no perturbed states labelled by PDM-Closed")
    collect_parser.add_argument("--sensors", action="store_true",
                                help="also render every sample's cameras and LiDAR (the sensor DiffVLA's data; "
                                     "about 130 kB a sample)")
    collect_parser.set_defaults(func=_cmd_collect)

    train = commands.add_parser("train", help="train DiffVLA (from sensors: diffvla; on ground truth: diffvla_gt) or "
                                "the ego-status MLP on a collected dataset")
    train.add_argument("model", choices=("diffvla", "diffvla_gt", "ego_mlp"))
    train.add_argument("--data", default=None, help="dataset folder from `simdrive collect` (default: "
                       "data/navtrain-sensors for diffvla, data/navtrain otherwise)")
    train.add_argument("--out", default=None, help="checkpoint path (default: the shipped one in the package)")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    train.add_argument("--vlm-epochs", type=int, default=None)
    train.add_argument("--planner-epochs", type=int, default=None)
    train.add_argument("--guidance-epochs", type=int, default=None, help="stage 3 epochs (0: none; with --init, "
                       "its stage 3 is kept: --relabel --guidance-epochs 0 retrains the VLM alone)")
    train.add_argument("--init", default=None, help="a DiffVLA checkpoint trained on this data: keep its stages 1 "
                       "and 2 and run stage 3 (guidance) on top of it; for diffvla: the ground-truth checkpoint "
                       "its planner starts from (default: the shipped diffvla_gt)")
    train.add_argument("--perception-epochs", type=int, default=None, help="diffvla: epochs of perception "
                       "and VLM alone (default 1)")
    train.add_argument("--joint-epochs", type=int, default=None, help="diffvla: epochs of everything "
                       "together (default 3)")
    train.add_argument("--proceed", default=None, help="diffvla: go on from this earlier sensor checkpoint "
                       "(trained on top of the same --init)")
    train.add_argument("--relabel", action="store_true", help="with --init: the decision labels were made anew on "
                       "the same samples; train stage 1 (the VLM) again before stage 3")
    train.add_argument("--without", nargs="+", choices=("vlm", "sparse", "dense"), default=(),
                       help="train an ablation without these components")
    train.add_argument("--dagger", nargs="+", default=(), metavar="DIR",
                       help="DAgger rounds' data (simdrive dagger) to aggregate with --data (stage 3, with --init)")
    train.add_argument("--dagger-share", type=float, default=None, help="the DAgger samples' share of stage 3's "
                       "draws (default 0.3)")
    train.set_defaults(func=_cmd_train)

    perception = commands.add_parser("perception", help="the sensor DiffVLA's perception against the ground truth "
                                     "on a sensor collection's held-out scenes (detection AP, map AP, BEV IoU)")
    perception.add_argument("--checkpoint", default=None, help="sensor checkpoint (default: the shipped one)")
    perception.add_argument("--data", default="data/navtrain-sensors", help="sensor collection (collect --sensors)")
    perception.add_argument("--samples", type=_positive_int, default=None, help="at most N held-out samples")
    perception.add_argument("--out", default="runs/perception/diffvla.json", help="report (JSON)")
    perception.add_argument("--plot", default=None, help="also draw detections over the cameras: PNG path stem")
    perception.add_argument("--plots", type=_positive_int, default=3, help="how many samples to draw")
    perception.set_defaults(func=_cmd_perception)

    dagger = commands.add_parser("dagger", help="closed-loop training of DiffVLA: rounds of driving closed-loop-long "
                                 "on navtrain, PDM-Closed labelling the states reached, stage 3 on the aggregate")
    dagger.add_argument("--data", default="data/navtrain", help="the base dataset (simdrive collect)")
    dagger.add_argument("--init", required=True, help="the DiffVLA checkpoint round 1 drives with")
    dagger.add_argument("--root", default="runs/dagger", help="rounds' data, checkpoints and validation runs")
    dagger.add_argument("--rounds", type=_positive_int, default=3, help="at most this many rounds (default 3)")
    dagger.add_argument("--scenes", type=_positive_int, default=600, help="training scenes driven per round")
    dagger.add_argument("--epochs", type=_positive_int, default=2, help="stage-3 epochs per round (default 2)")
    dagger.add_argument("--extra-split", default=None, help="training scenes of families the base lacks, driven "
                        "beside it each round (e.g. navtrain-long)")
    dagger.add_argument("--extra-scenes", type=_positive_int, default=150, help="of --extra-split per round")
    dagger.add_argument("--validation", nargs="+", default=["navholdout"], metavar="SPLIT",
                        help="the validation split(s) that choose between rounds (over all their scenes)")
    dagger.add_argument("--families", nargs="+", default=(), metavar="FAMILY",
                        help="aim the rounds at these families: draw their scenes only")
    dagger.add_argument("--prior", nargs="+", default=(), metavar="DIR",
                        help="earlier rounds' data (another --root's round folders) to aggregate as well")
    dagger.add_argument("--workers", type=_positive_int, default=2)
    dagger.add_argument("--threads", type=_positive_int, default=2, help="torch threads of training")
    dagger.add_argument("--out", default=None, help="copy the best round's checkpoint (and metadata) here")
    dagger.set_defaults(func=_cmd_dagger)

    for name, module, function, text in (
            ("leaderboard", "simdrive.report.leaderboard", "leaderboard_main", "merge runs into a ranked table"),
            ("regress", "simdrive.report.regress", "regress_main", "compare scores against a baseline"),
            ("report", "simdrive.report.html", "report_main", "a static HTML page over runs (charts, worst scenes)"),
            ("render", "simdrive.render", "render_main", "animate a scene driven by an agent (GIF / MP4)"),
            ("explain", "simdrive.explain", "explain_main", "why a scene of a run scored as it did: each failed "
             "check, when and against what"),
            ("bench", "simdrive.cli", "_bench_main", "benchmarks: `simdrive bench traffic --vehicles N [--json]`")):
        forwarded = commands.add_parser(name, help=text, add_help=False)
        forwarded.add_argument("rest", nargs=argparse.REMAINDER)
        forwarded.set_defaults(func=_forward(module, function))

    score = commands.add_parser("score", help="score a user-supplied scene file (see docs/metric-scene-format.md)",
                                add_help=False)
    score.add_argument("rest", nargs=argparse.REMAINDER)
    score.set_defaults(func=_cmd_score)
    return parser


# their own parsers take the arguments
FORWARDED = ("leaderboard", "regress", "report", "render", "explain", "bench", "score")


# The one-line errors (exit 2) by module: only a loaded module can have raised its error, so `--help` and quick
# commands need not import the runner, torch or highway-env to catch them.
SETUP_ERRORS = {"simdrive.scenarios": "ScenarioError", "simdrive.agents.registry": "AgentNotFound",
                "simdrive.world.traffic": "UnknownEngine", "simdrive.agents.diffvla.checkpoint": "CheckpointError",
                "simdrive.eval.runner": "EvalSetupError"}


def _loaded(errors: dict[str, str]) -> tuple[type[BaseException], ...]:
    return tuple(getattr(sys.modules[module], name) for module, name in errors.items() if module in sys.modules)


def main(argv: list[str] | None = None) -> int:
    import logging

    if not logging.getLogger("simdrive").handlers:  # what is not a result goes to stderr, one line each
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter("simdrive: %(message)s"))
        logging.getLogger("simdrive").addHandler(handler)
        logging.getLogger("simdrive").setLevel(logging.INFO)
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    if argv and argv[0] in FORWARDED:  # argparse's REMAINDER would not take a leading option such as --help
        args = parser.parse_args([argv[0]])
        args.rest = argv[1:]
    else:
        args = parser.parse_args(argv)
    try:
        return args.func(args)
    except BrokenPipeError:  # `simdrive ... | head`: the reader left; no traceback, and nothing more to say
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except Exception as error:  # noqa: BLE001 - sorted below; anything else is raised again
        import errno

        if isinstance(error, _loaded(SETUP_ERRORS)):
            print(f"simdrive: error: {error}", file=sys.stderr)
            return 2
        if isinstance(error, _loaded({"simdrive.eval.runner": "EvalInterrupted"})):
            print(f"simdrive: {error}", file=sys.stderr)
            return 128 + error.signal_number
        if isinstance(error, OSError) and error.errno in (errno.ENOSPC, errno.EDQUOT):
            print(f"simdrive: error: {error.strerror} writing {error.filename}: what was finished before is kept "
                  "(free space, then run it again with --resume)", file=sys.stderr)
            return 1
        raise


def entry() -> None:
    """The `simdrive` command: `main`, then exit, also where an agent module left a non-daemon thread running
    (it would keep the process alive after the report); the streams are flushed first."""
    import threading

    code = main()
    if any(t.is_alive() and not t.daemon for t in threading.enumerate() if t is not threading.main_thread()):
        import logging
        import os

        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":
    entry()
