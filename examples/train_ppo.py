"""Train stable-baselines3 PPO on simdrive for a few minutes: the residual action, the EPDMS-aligned reward.

    pip install -e '.[rl]'                                        # stable-baselines3
    PYTHONPATH=. python examples/train_ppo.py --seconds 180        # -> runs/ppo/policy.zip and policy.json
    PYTHONPATH=. python examples/train_ppo.py --evaluate           # env returns on navtest-mini: policy vs baselines
    PYTHONPATH=. simdrive eval --agent examples.ppo_agent:PPOAgent --split navtest-mini --workers 1

Training draws scenes from navtrain (seeds disjoint from the test splits); the env is
`SimDriveEnv(split="navtrain", config={"action": "residual", "reward": "epdms"})` seen through
`examples.ppo_agent.FeatureObservation`. `--evaluate` drives navtest-mini's scenes with the policy, the zero
residual (the reference plan) and a full brake (standing still) and reports the mean EPDMS-aligned return
and the failed sub-metrics.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a script: make `examples` importable from the repository root
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from simdrive.scenarios import split_scenes

from examples.ppo_agent import DEFAULT_CHECKPOINT, FEATURE_VERSION, FeatureObservation, PPOAgent
from simdrive import rl
from simdrive.env import SimDriveEnv

# The policy reads `features(snapshot)`, not the env's dict observation: keep that dict minimal (it costs ~3 ms
# a step at the defaults, a tenth of the whole step).
# The lateral residual is limited to 1 m: enough to shift within the lane (off an edge, away from a neighbour),
# not to change lanes, which a few minutes of training cannot learn; at the 4 m default, the exploration noise
# alone keeps the ego more than 0.5 m off the centerline (LK) and the policy drifts sideways.
ENV_CONFIG = {"action": {"type": "residual", "lateral": 1.0}, "reward": {"type": "epdms"},
              "observation": {"max_objects": 1, "max_polylines": 1, "polyline_points": 2}}
# PPO settings for a few minutes of experience (about 10-20 k env steps on one core): short episodes (24
# steps of 0.5 s), so a short horizon; small exploration noise (std ~0.22 of the residual's range: 0.2 m
# sideways, 0.4-0.9 m/s^2), because every off-road excursion ends the episode.
PPO_SETTINGS = {"n_steps": 128, "batch_size": 128, "n_epochs": 10, "learning_rate": 3e-4, "gamma": 0.9,
                "gae_lambda": 0.9, "clip_range": 0.2, "ent_coef": 0.0}
POLICY_KWARGS = {"net_arch": [64, 64], "log_std_init": -1.5}


def make_env(split: str = "navtrain", config: dict | None = None):
    return FeatureObservation(SimDriveEnv(split=split, config=config or ENV_CONFIG))


def train(out: Path = DEFAULT_CHECKPOINT.parent, seconds: float = 180.0, timesteps: int = 1_000_000,
          n_envs: int = 4, seed: int = 0, split: str = "navtrain", verbose: int = 1) -> Path:
    """Train until `seconds` of wall time or `timesteps` env steps, whichever comes first; returns the
    checkpoint path (`out/policy.zip`, settings in `out/policy.json`)."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv

    class WallClock(BaseCallback):
        """Stops training after the wall-time budget (checked every env step) and keeps episode stats."""

        def __init__(self):
            super().__init__()
            self.start = time.perf_counter()
            self.returns: list[float] = []

        def _on_step(self) -> bool:
            for info in self.locals.get("infos", []):
                if "episode" in info:
                    self.returns.append(float(info["episode"]["r"]))
            return time.perf_counter() - self.start < seconds

    torch.set_num_threads(1)  # the simulation, not the 64-unit MLP, is the cost; leave the other core alone
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    env = make_vec_env(lambda: make_env(split), n_envs=n_envs, seed=seed, vec_env_cls=DummyVecEnv)
    settings = {**PPO_SETTINGS, "batch_size": min(PPO_SETTINGS["batch_size"], PPO_SETTINGS["n_steps"] * n_envs)}
    model = PPO("MlpPolicy", env, seed=seed, device="cpu", verbose=verbose, policy_kwargs=POLICY_KWARGS, **settings)
    clock = WallClock()
    model.learn(total_timesteps=timesteps, callback=clock)
    elapsed = time.perf_counter() - clock.start
    checkpoint = out / "policy.zip"
    model.save(str(checkpoint))
    unwrapped = env.envs[0].unwrapped
    returns = clock.returns
    summary = {
        "feature_version": FEATURE_VERSION, "action": unwrapped.config["action"], "reward": unwrapped.config["reward"],
        "split": split, "n_envs": n_envs, "seed": seed, "timesteps": int(model.num_timesteps),
        "wall_seconds": round(elapsed, 1), "episodes": len(returns), "ppo": settings, "policy": POLICY_KWARGS,
        "first_returns_mean": float(np.mean(returns[:20])) if returns else None,
        "last_returns_mean": float(np.mean(returns[-20:])) if returns else None,
    }
    checkpoint.with_suffix(".json").write_text(json.dumps(summary, indent=2, default=list) + "\n")
    env.close()
    return checkpoint


def evaluate(policies: dict, split: str = "navtest-mini", scenes: int | None = None) -> dict[str, dict]:
    """Drive each scene of `split` (the first `scenes`) once per policy (snapshot -> residual action) in the
    env with the EPDMS-aligned reward: mean return, episodes ended by collision / off-road, failed terms."""
    env = SimDriveEnv(split=split, config=ENV_CONFIG)
    tokens = [scene.token for scene in split_scenes(split)][:scenes]
    results = {}
    for name, policy in policies.items():
        returns, ends, failed = [], Counter(), Counter()
        for token in tokens:
            env.reset(options={"scene": token})
            total, done, info = 0.0, False, {}
            while not done:
                _, reward, terminated, truncated, info = env.step(policy(env.snapshot()))
                total += reward
                done = terminated or truncated
                failed.update(k for k in rl.EPDMS_TERMS if k != "ego_progress" and info[k] < 1.0)
            ends.update(["collision" if info["crashed"] else "off-road" if info["offroad"] else "full length"])
            returns.append(total)
        results[name] = {"mean_return": float(np.mean(returns)), "ends": dict(ends), "failed_steps": dict(failed)}
    return results


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_CHECKPOINT.parent)
    parser.add_argument("--seconds", type=float, default=180.0, help="wall-time budget of training")
    parser.add_argument("--timesteps", type=int, default=1_000_000, help="env-step budget of training")
    parser.add_argument("--n-envs", type=int, default=4, help="envs stepped in turn (one process)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--split", default="navtrain", help="training scenes")
    parser.add_argument("--evaluate", action="store_true", help="evaluate out/policy.zip instead of training")
    parser.add_argument("--eval-split", default="navtest-mini")
    parser.add_argument("--scenes", type=int, default=None, help="evaluate on the first N scenes only")
    args = parser.parse_args(argv)
    if args.evaluate:
        agent = PPOAgent(args.out / "policy.zip")

        def trained(snapshot):
            return agent.residual(snapshot)

        policies = {"ppo": trained, "zero residual": lambda s: np.zeros(2),
                    "standing still (full brake)": lambda s: np.array([-1.0, 0.0])}
        for name, result in evaluate(policies, args.eval_split, args.scenes).items():
            print(f"{name:28s} mean return {result['mean_return']:6.2f}  ends {result['ends']}  "
                  f"failed steps {result['failed_steps']}")
        return 0
    checkpoint = train(args.out, args.seconds, args.timesteps, args.n_envs, args.seed, args.split)
    print(f"saved {checkpoint}: {json.loads(checkpoint.with_suffix('.json').read_text())}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
