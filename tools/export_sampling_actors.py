"""Export the SAC behaviour policies with their log-std heads (actor format v2), for D4RL's collection recipe.

The bundled actor files (``sb3_bisim/data/policies/<env>-<level>.pt``) keep only the mean network. The full SB3 SAC
checkpoints of the behaviour runs (``behaviour_runs/<env>/model.zip``) are in this repository's git history, one
commit per checkpoint. This script reads the candidate checkpoints from the history, evaluates each with *sampled*
actions (the policy's own tanh-Gaussian, the data D4RL collects) and with the mean action, picks for each level the
checkpoint whose sampled score fits it (medium: closest to D4RL's medium level; expert: the highest), and exports it
as ``<env>-<level>-sampled.pt`` (+ ``.json``) into the package's policy folder, with its commit, step, scores and
sha256 recorded in ``benchmarks/results/behaviour/sampled.json``.

The checkpoints are read from a folder of ``<env>-<step>.zip`` files taken out of the history first (the package
and its tools run no git), e.g. for every (commit, step) of :data:`CANDIDATES`::

    mkdir -p /tmp/sac && git show 15f423e:behaviour_runs/hopper/model.zip > /tmp/sac/hopper-160000.zip
    python tools/export_sampling_actors.py --checkpoints /tmp/sac [--episodes 10]

``--print-commands`` prints those ``git show`` lines for all the candidates.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
from stable_baselines3 import SAC

from sb3_bisim.data.actor_file import export_actor, load_policy
from sb3_bisim.data.envs import ENV_TABLE
from sb3_bisim.data.paths import PACKAGE_POLICY_DIR
from sb3_bisim.data.registry import file_sha256
from sb3_bisim.utils import write_json_atomically

REPO = Path(__file__).resolve().parent.parent
RECORD = REPO / "benchmarks" / "results" / "behaviour" / "sampled.json"
#: D4RL v2's medium-level scores of its data (halfcheetah / hopper / walker2d), the target of a medium policy
D4RL_MEDIUM = {"hopper": 44.3, "walker2d": 62.1}
#: the checkpoints of the SAC runs near the bundled snapshots' steps (hopper medium 150k and expert 270k, walker2d
#: medium 200k, have no checkpoint of their own; walker2d's medium candidates go on to 470k, as the sampled actions
#: of the checkpoints near 200k score about 30-35, far below D4RL's medium level): (env, level) -> [(commit, step)]
CANDIDATES: dict[tuple[str, str], list[tuple[str, int]]] = {
    ("hopper", "medium"): [("758f446", 140_000), ("15f423e", 160_000)],
    ("hopper", "expert"): [("0481d58", 260_000), ("54e6979", 310_000)],
    ("walker2d", "medium"): [("ef651a4", 170_000), ("4c07b22", 220_000), ("e3447a1", 270_000), ("3647569", 320_000),
                             ("21a4bc4", 370_000), ("cd04778", 420_000), ("ae7f073", 470_000)],
    ("walker2d", "expert"): [("5ef52aa", 1_170_000)],
}


def checkpoint(folder: Path, env: str, step: int) -> SAC:
    """The SB3 SAC model of ``env`` at ``step`` (this project's own training run: SB3's pickle loading is trusted)."""
    path = folder / f"{env}-{step}.zip"
    if not path.is_file():
        raise SystemExit(f"{path}: not found; take it out of the history first (--print-commands)")
    return SAC.load(path, device="cpu")


def extraction_commands(folder: Path) -> list[str]:
    """The ``git show`` lines that put every candidate checkpoint into ``folder``."""
    return [f"git show {commit}:behaviour_runs/{env}/model.zip > {folder}/{env}-{step}.zip"
            for (env, _), candidates in CANDIDATES.items() for commit, step in candidates]


def evaluate(policy, env_id: str, episodes: int, sampled: bool, seed: int = 0) -> float:
    """Mean return over ``episodes`` with the policy's sampled (or mean) actions."""
    env, rng, returns = gym.make(env_id), np.random.default_rng(seed), []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        total, done = 0.0, False
        while not done:
            batch = obs[None].astype(np.float32)
            action = policy.sample(batch, rng)[0][0] if sampled else policy(batch)[0]
            obs, reward, terminated, truncated, _ = env.step(action)
            total, done = total + float(reward), terminated or truncated
        returns.append(total)
    env.close()
    return float(np.mean(returns))


def score(env: str, mean_return: float) -> float:
    info = ENV_TABLE[env]
    return 100.0 * (mean_return - info.ref_min_score) / (info.ref_max_score - info.ref_min_score)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoints", type=Path, default=Path("/tmp/sac"), help="folder of <env>-<step>.zip")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--print-commands", action="store_true", help="print the git show lines and exit")
    args = parser.parse_args()
    if args.print_commands:
        print(f"mkdir -p {args.checkpoints}", *extraction_commands(args.checkpoints), sep="\n")
        return
    record: dict[str, dict] = {}
    for (env, level), candidates in CANDIDATES.items():
        rows = []
        for commit, step in candidates:
            tmp = Path(f"/tmp/{env}-{level}-{step}.pt")
            info = dict(env_id=ENV_TABLE[env].env_id, level=level, step=step)
            export_actor(checkpoint(args.checkpoints, env, step), tmp, info, with_log_std=True)
            policy = load_policy(tmp)
            sampled = score(env, evaluate(policy, ENV_TABLE[env].env_id, args.episodes, sampled=True))
            mean = score(env, evaluate(policy, ENV_TABLE[env].env_id, args.episodes, sampled=False))
            rows.append(dict(commit=commit, step=step, sampled_score=sampled, mean_action_score=mean, tmp=tmp))
            print(f"{env}-{level} @ {step} ({commit}): sampled {sampled:.1f}, mean action {mean:.1f}", flush=True)
        if level == "medium":
            best = min(rows, key=lambda r: abs(r["sampled_score"] - D4RL_MEDIUM[env]))
        else:
            best = max(rows, key=lambda r: r["sampled_score"])
        target = PACKAGE_POLICY_DIR / f"{env}-{level}-sampled.pt"
        info = dict(env_id=ENV_TABLE[env].env_id, level=level, step=best["step"], source_commit=best["commit"],
                    eval_sampled_normalized_score=best["sampled_score"],
                    eval_normalized_score=best["mean_action_score"], eval_episodes=args.episodes)
        export_actor(checkpoint(args.checkpoints, env, best["step"]), target, info, with_log_std=True)
        record[f"{env}-{level}"] = dict(chosen=dict(commit=best["commit"], step=best["step"],
                                                    sha256=file_sha256(target), file=target.name),
                                        candidates=[{k: v for k, v in r.items() if k != "tmp"} for r in rows],
                                        rule="medium: sampled score closest to D4RL v2's medium level "
                                             f"({D4RL_MEDIUM.get(env)}); expert: the highest sampled score")
    write_json_atomically(RECORD, record)
    print(json.dumps(record, indent=1))


if __name__ == "__main__":
    main()
