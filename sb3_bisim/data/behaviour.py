"""Behaviour-policy training for the generated v5 datasets (resumable across sessions).

Restart / resume command (run from the repository root; it continues from the committed
checkpoints under ``behaviour_runs/``)::

    mkdir -p runs && OMP_NUM_THREADS=1 nohup nice -n 10 python -m sb3_bisim.data.behaviour train \
        --envs halfcheetah hopper walker2d --total-steps 1000000 --chunk 20000 --out behaviour_runs \
        --algo td3 hopper=sac walker2d=sac >> runs/behaviour_train.log 2>&1 &

(``--algo`` only matters for runs that do not exist yet: a resumed run keeps the algorithm in its ``state.json``.)

    python -m sb3_bisim.data.behaviour status
    python -m sb3_bisim.data.behaviour finalize --envs hopper   # training has ended: the expert is final

What it does, per env (HalfCheetah-v5, Hopper-v5, Walker2d-v5):

- trains SB3 ``TD3`` (measured here about 1.6x cheaper per env step than SAC: 135 vs 86 steps/s on
  one core for Hopper-v5 with 256-256 nets, batch 256) or ``SAC`` (``--algo``) in chunks, round-robin
  over the envs, the envs that have no *medium* policy yet first. HalfCheetah uses TD3 (medium at
  90k steps); Hopper and Walker2d use SAC, as D4RL did: their first TD3 runs (seed 0) stalled at a
  normalised score of about 11-12 for 160k steps, while SAC reached Hopper's medium level at 150k;
- evaluates every ``eval_freq`` steps (10 deterministic episodes on a separate env), logged to
  ``behaviour_runs/<env>/eval.csv``;
- records every training episode compactly (initial ``qpos``/``qvel``, int16-quantised actions,
  rewards) in ``behaviour_runs/<env>/episodes/*.npz``. The training env executes the *quantised*
  actions, so resetting MuJoCo to the initial state and replaying them reproduces the episode
  exactly; that rebuilds the replay buffer on resume and the ``medium-replay`` dataset;
- keeps the latest model (without replay buffer) in ``behaviour_runs/<env>/model.zip`` and commits the
  run folder and the exported policies after every chunk (20k steps until an env has its medium
  policy, then 50k: each commit carries a ~3 MB model);
- *medium* = the first evaluation whose normalised score reaches the D4RL medium level (minus a
  small tolerance), frozen once chosen; *expert* = the best evaluation so far (its exported ``.json``
  says ``"final": false`` until ``finalize`` declares the training over);
- exports the deterministic actors to ``sb3_bisim/data/policies/<env>-{medium,expert}.pt`` (+ ``.json``)
  and the training log up to the medium checkpoint to ``<env>-medium-replay.npz``.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

from sb3_bisim.data.dataset import REF_SCORES, normalized_score

#: short env keys and their Gymnasium ids
ENV_IDS: dict[str, str] = {"halfcheetah": "HalfCheetah-v5", "hopper": "Hopper-v5", "walker2d": "Walker2d-v5"}
#: normalised score of D4RL's medium datasets (approximately), the *medium* selection target
MEDIUM_TARGET: dict[str, float] = {"halfcheetah": 40.0, "hopper": 44.0, "walker2d": 62.0}
#: the medium checkpoint is the first evaluation scoring at least ``target - MEDIUM_TOLERANCE``
MEDIUM_TOLERANCE = 3.0
#: actions in [-1, 1] are stored as int16 ``round(a * ACTION_SCALE)``
ACTION_SCALE = 32767.0
#: the SB3 algorithms a run can use
ALGOS = ("TD3", "SAC")
#: package folder holding the exported behaviour policies
POLICY_DIR = Path(__file__).resolve().parent / "policies"
#: repository root (for the automatic commits)
REPO_ROOT = Path(__file__).resolve().parents[2]

LOG_KEYS = ("qpos0", "qvel0", "lengths", "start_steps", "actions", "rewards", "terminated", "truncated", "cut")


# --------------------------------------------------------------------------- actions and episode logs
def quantize_actions(actions: np.ndarray) -> np.ndarray:
    """Quantise actions in [-1, 1] to int16.

    :param actions: float actions, any shape
    :return: int16 codes ``round(clip(a, -1, 1) * 32767)``
    """
    return np.round(np.clip(actions, -1.0, 1.0) * ACTION_SCALE).astype(np.int16)


def dequantize_actions(codes: np.ndarray) -> np.ndarray:
    """The float32 actions that the training env executed for int16 ``codes``.

    :param codes: int16 action codes
    :return: float32 actions in [-1, 1]
    """
    return codes.astype(np.float32) / np.float32(ACTION_SCALE)


class EpisodeRecorder(gym.Wrapper):
    """Quantise actions and record each episode's initial MuJoCo state, actions and rewards.

    :param env: a Gymnasium MuJoCo env with actions in [-1, 1]
    :param start_step: global step counter of the first recorded step (to resume a log)
    """

    def __init__(self, env: gym.Env, start_step: int = 0) -> None:
        super().__init__(env)
        assert np.all(env.action_space.low == -1.0) and np.all(env.action_space.high == 1.0), "actions must be in [-1, 1]"
        self.global_step = start_step
        self.finished: list[dict[str, Any]] = []
        self.current: dict[str, Any] | None = None

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict]:
        obs, info = self.env.reset(**kwargs)
        if self.current is not None and self.current["actions"]:
            self._close(cut=True)
        data = self.env.unwrapped.data
        self.current = dict(qpos0=data.qpos.copy(), qvel0=data.qvel.copy(), start_step=self.global_step,
                            actions=[], rewards=[])
        return obs, info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        assert self.current is not None, "reset() first"
        code = quantize_actions(np.asarray(action))
        obs, reward, terminated, truncated, info = self.env.step(dequantize_actions(code))
        self.current["actions"].append(code)
        self.current["rewards"].append(float(reward))
        self.global_step += 1
        if terminated or truncated:
            self._close(terminated=bool(terminated), truncated=bool(truncated))
        return obs, reward, terminated, truncated, info

    def _close(self, terminated: bool = False, truncated: bool = False, cut: bool = False) -> None:
        assert self.current is not None
        ep = self.current
        ep.update(terminated=terminated, truncated=truncated, cut=cut)
        self.finished.append(ep)
        self.current = None

    def pop_finished(self) -> list[dict[str, Any]]:
        """Return and forget the episodes finished since the last call."""
        out, self.finished = self.finished, []
        return out


def episodes_to_arrays(episodes: list[dict[str, Any]], nq: int, nv: int, act_dim: int) -> dict[str, np.ndarray]:
    """Pack a list of recorded episodes into the flat arrays of an episode-log file.

    :param episodes: dicts with ``qpos0, qvel0, start_step, actions, rewards, terminated, truncated, cut``
    :param nq: size of qpos
    :param nv: size of qvel
    :param act_dim: action dimension
    :return: the arrays named in ``LOG_KEYS``
    """
    return dict(
        qpos0=np.array([e["qpos0"] for e in episodes], dtype=np.float64).reshape(-1, nq),
        qvel0=np.array([e["qvel0"] for e in episodes], dtype=np.float64).reshape(-1, nv),
        lengths=np.array([len(e["actions"]) for e in episodes], dtype=np.int64),
        start_steps=np.array([e["start_step"] for e in episodes], dtype=np.int64),
        actions=np.concatenate([np.asarray(e["actions"], dtype=np.int16).reshape(-1, act_dim) for e in episodes])
        if episodes else np.zeros((0, act_dim), np.int16),
        rewards=np.concatenate([np.asarray(e["rewards"], dtype=np.float32) for e in episodes])
        if episodes else np.zeros(0, np.float32),
        terminated=np.array([e["terminated"] for e in episodes], dtype=bool),
        truncated=np.array([e["truncated"] for e in episodes], dtype=bool),
        cut=np.array([e["cut"] for e in episodes], dtype=bool),
    )


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def load_episode_log(files: list[Path] | Path, max_step: int | None = None) -> dict[str, np.ndarray]:
    """Load and concatenate episode-log files (in step order), optionally up to a global step.

    :param files: a run's ``episodes`` folder, one ``.npz`` file, or a list of files
    :param max_step: keep only the transitions with global step ``< max_step``; an episode crossing it is cut there
    :return: the arrays named in ``LOG_KEYS``
    """
    if isinstance(files, Path):
        files = sorted(files.glob("ep_*.npz")) if files.is_dir() else [files]
    parts = []
    for f in files:
        try:
            with np.load(f) as z:
                parts.append({k: z[k] for k in LOG_KEYS})
        except Exception as exc:
            raise ValueError(f"{f}: not a readable episode log ({exc})") from exc
    if not parts:
        raise ValueError(f"no episode-log files found in {files}")
    log = {k: np.concatenate([p[k] for p in parts]) for k in LOG_KEYS}
    order = np.argsort(log["start_steps"], kind="stable")
    if not np.array_equal(order, np.arange(len(order))):
        raise ValueError("episode-log files are out of order")
    if max_step is not None:
        offsets = np.concatenate([[0], np.cumsum(log["lengths"])])
        keep = log["start_steps"] < max_step
        n_ep = int(keep.sum())
        new_len = np.minimum(log["lengths"][:n_ep], max_step - log["start_steps"][:n_ep])
        cut_now = new_len < log["lengths"][:n_ep]
        rows = (np.concatenate([np.arange(offsets[i], offsets[i] + new_len[i]) for i in range(n_ep)])
                if n_ep else np.zeros(0, int))
        log = dict(
            qpos0=log["qpos0"][:n_ep], qvel0=log["qvel0"][:n_ep], lengths=new_len, start_steps=log["start_steps"][:n_ep],
            actions=log["actions"][rows], rewards=log["rewards"][rows],
            terminated=log["terminated"][:n_ep] & ~cut_now, truncated=log["truncated"][:n_ep] & ~cut_now,
            cut=log["cut"][:n_ep] | cut_now,
        )
    return log


def replay_episode_log(env_id: str, log: dict[str, np.ndarray], check_rewards: bool = True,
                       atol: float = 1e-5) -> dict[str, np.ndarray]:
    """Replay a recorded episode log in MuJoCo and return D4RL-style transition arrays.

    :param env_id: Gymnasium id of the env the log was recorded in
    :param log: arrays from :func:`load_episode_log`
    :param check_rewards: raise if a replayed reward differs from the recorded one by more than ``atol``
    :param atol: tolerance of the reward check
    :return: ``observations, actions, rewards, next_observations, terminals, timeouts, qpos, qvel``
    """
    env = gym.make(env_id)
    env.reset(seed=0)
    base = env.unwrapped
    n = int(log["lengths"].sum())
    obs_dim = env.observation_space.shape[0]
    out = dict(
        observations=np.zeros((n, obs_dim), np.float64), next_observations=np.zeros((n, obs_dim), np.float64),
        actions=dequantize_actions(log["actions"]), rewards=np.zeros(n, np.float64),
        terminals=np.zeros(n, bool), timeouts=np.zeros(n, bool),
        qpos=np.zeros((n, base.model.nq), np.float64), qvel=np.zeros((n, base.model.nv), np.float64),
    )
    row = 0
    for i, length in enumerate(log["lengths"]):
        env.reset(seed=0)
        base.set_state(log["qpos0"][i], log["qvel0"][i])
        obs = base._get_obs()
        terminated = False
        for _ in range(int(length)):
            out["observations"][row] = obs
            out["qpos"][row] = base.data.qpos
            out["qvel"][row] = base.data.qvel
            obs, reward, terminated, _, _ = base.step(out["actions"][row])
            out["next_observations"][row] = obs
            out["rewards"][row] = reward
            row += 1
        last = row - 1
        if length > 0:
            if log["terminated"][i] != terminated and not log["cut"][i]:
                raise RuntimeError(f"episode {i}: replayed termination {terminated} differs from the log")
            out["terminals"][last] = bool(log["terminated"][i])
            out["timeouts"][last] = not bool(log["terminated"][i])
    env.close()
    if check_rewards and n:
        err = np.abs(out["rewards"] - log["rewards"].astype(np.float64))
        # recorded rewards are float32: compare relative to their precision
        tol = atol + 1e-6 * np.abs(out["rewards"])
        if np.any(err > tol):
            bad = int(np.argmax(err > tol))
            raise RuntimeError(f"replay does not reproduce the recorded rewards (first at row {bad}, error {err[bad]:.3g})")
    return out


# --------------------------------------------------------------------------- policy export
def actor_layers(model: Any) -> list[th.nn.Linear]:
    """The Linear layers of an SB3 TD3/SAC actor's deterministic mean network, in order."""
    actor = model.actor
    if hasattr(actor, "latent_pi"):  # SAC: latent_pi (+ReLU) then mu, squashed by tanh
        return [m for m in actor.latent_pi if isinstance(m, th.nn.Linear)] + [actor.mu]
    return [m for m in actor.mu if isinstance(m, th.nn.Linear)]


def export_actor(model: Any, path: Path, info: dict[str, Any]) -> None:
    """Save an actor's mean network (ReLU MLP + tanh) as a small ``.pt`` plus a ``.json`` description.

    :param model: an SB3 TD3 or SAC model with an MLP actor and a flatten features extractor
    :param path: the ``.pt`` file to write (the ``.json`` goes beside it)
    :param info: extra fields for the JSON (env id, level, step, eval score, ...)
    """
    layers = actor_layers(model)
    state_dict = {}
    for i, layer in enumerate(layers):
        state_dict[f"{2 * i}.weight"] = layer.weight.detach().cpu().clone()
        state_dict[f"{2 * i}.bias"] = layer.bias.detach().cpu().clone()
    meta = dict(
        format="sb3-bisim-actor-v1", activation="relu", output_activation="tanh",
        obs_dim=int(layers[0].in_features), act_dim=int(layers[-1].out_features),
        net_arch=[int(layer.out_features) for layer in layers[:-1]],
        action_low=model.action_space.low.tolist(), action_high=model.action_space.high.tolist(),
        algorithm=type(model).__name__, **info,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    th.save({"state_dict": state_dict, "meta": meta}, tmp)
    os.replace(tmp, path)
    tmp_json = path.with_suffix(".json.tmp")
    tmp_json.write_text(json.dumps(meta, indent=2) + "\n")
    os.replace(tmp_json, path.with_suffix(".json"))


# --------------------------------------------------------------------------- one env's run
class BehaviourRun:
    """The training state of one env: model, episode recorder, evaluations, checkpoints.

    :param key: env key (``halfcheetah``, ``hopper``, ``walker2d``)
    :param run_dir: folder of this run (``behaviour_runs/<key>``)
    :param buffer_size: replay buffer capacity
    :param eval_freq: evaluate every this many env steps
    :param eval_episodes: deterministic episodes per evaluation
    :param seed: random seed
    :param policy_dir: where the chosen policies are exported
    :param algo: ``TD3`` or ``SAC`` for a new run (a resumed run keeps the algorithm in its ``state.json``)
    """

    def __init__(self, key: str, run_dir: Path, buffer_size: int = 1_000_000, eval_freq: int = 10_000,
                 eval_episodes: int = 10, seed: int = 0, policy_dir: Path = POLICY_DIR, algo: str = "TD3") -> None:
        if algo.upper() not in ALGOS:
            raise ValueError(f"algo: expected one of {ALGOS}, got {algo!r}")
        self.key = key
        self.env_id = ENV_IDS[key]
        self.dir = Path(run_dir)
        self.buffer_size = buffer_size
        self.eval_freq = eval_freq
        self.eval_episodes = eval_episodes
        self.seed = seed
        self.policy_dir = Path(policy_dir)
        self.state = self._read_state()
        self.state.setdefault("algorithm", algo.upper())
        self.model: Any = None
        self.recorder: EpisodeRecorder | None = None
        self.eval_env: gym.Env | None = None

    # state ------------------------------------------------------------------
    def _read_state(self) -> dict[str, Any]:
        path = self.dir / "state.json"
        if path.exists():
            return json.loads(path.read_text())
        return dict(env_id=ENV_IDS[self.key], steps=0, evals=[], medium=None, best=None, seed=self.seed)

    @property
    def algo(self) -> str:
        """The run's algorithm (``TD3`` or ``SAC``)."""
        return str(self.state["algorithm"])

    @property
    def steps(self) -> int:
        return int(self.state["steps"])

    @property
    def has_medium(self) -> bool:
        return self.state.get("medium") is not None

    # setup ------------------------------------------------------------------
    def setup(self) -> None:
        """Create the envs and the model: load the checkpoint and rebuild the replay buffer when there is one."""
        from stable_baselines3 import SAC, TD3
        from stable_baselines3.common.monitor import Monitor
        from stable_baselines3.common.noise import NormalActionNoise
        from stable_baselines3.common.vec_env import DummyVecEnv

        (self.dir / "episodes").mkdir(parents=True, exist_ok=True)
        self._close_pending()
        logged = self._logged_steps()
        self.recorder = EpisodeRecorder(gym.make(self.env_id), start_step=logged)
        venv = DummyVecEnv([lambda: Monitor(self.recorder)])
        self.eval_env = Monitor(gym.make(self.env_id))
        self.eval_env.reset(seed=self.seed + 10_000)
        ckpt = self.dir / "model.zip"
        if ckpt.exists():
            self.model = {"TD3": TD3, "SAC": SAC}[self.algo].load(ckpt, env=venv, device="cpu", buffer_size=self.buffer_size)
            if self.model.num_timesteps != logged:
                raise RuntimeError(f"{ckpt}: checkpoint at {self.model.num_timesteps} steps, "
                                   f"but the episode log holds {logged}")
            self._rebuild_buffer()
            print(f"[{self.key}] resumed at {self.model.num_timesteps} steps, buffer {self.model.replay_buffer.size()}",
                  flush=True)
        elif self.algo == "SAC":  # rl-zoo's MuJoCo settings with 256-256 nets
            self.model = SAC(
                "MlpPolicy", venv, learning_rate=3e-4, buffer_size=self.buffer_size, learning_starts=10_000,
                batch_size=256, tau=0.005, gamma=0.99, train_freq=1, gradient_steps=1, ent_coef="auto",
                policy_kwargs=dict(net_arch=[256, 256]), seed=self.seed, device="cpu", verbose=0,
            )
            print(f"[{self.key}] new SAC run", flush=True)
        else:
            act_dim = venv.action_space.shape[0]
            self.model = TD3(
                "MlpPolicy", venv, learning_rate=3e-4, buffer_size=self.buffer_size, learning_starts=10_000,
                batch_size=256, tau=0.005, gamma=0.99, train_freq=1, gradient_steps=1, policy_delay=2,
                action_noise=NormalActionNoise(np.zeros(act_dim), 0.1 * np.ones(act_dim)),
                policy_kwargs=dict(net_arch=[256, 256]), seed=self.seed, device="cpu", verbose=0,
            )
            print(f"[{self.key}] new TD3 run", flush=True)
        self.state["steps"] = int(self.model.num_timesteps)

    def _logged_steps(self) -> int:
        files = sorted((self.dir / "episodes").glob("ep_*.npz"))
        if not files:
            return 0
        log = load_episode_log(files)
        return int(log["lengths"].sum())

    def _close_pending(self) -> None:
        """An episode in progress at the last checkpoint becomes a finished, cut episode file."""
        pending = self.dir / "pending.npz"
        if not pending.exists():
            return
        with np.load(pending) as z:
            arrays = {k: z[k] for k in LOG_KEYS}
        if len(arrays["lengths"]) and arrays["lengths"].sum() > 0:
            arrays["cut"][:] = True
            _save_npz(self.dir / "episodes" / f"ep_{int(arrays['start_steps'][0]):09d}.npz", arrays)
        pending.unlink()

    def _rebuild_buffer(self) -> None:
        """Refill the replay buffer by replaying the last ``buffer_size`` logged transitions."""
        t0 = time.time()
        log = load_episode_log(self.dir / "episodes")
        total = int(log["lengths"].sum())
        first = max(0, total - self.buffer_size)
        if first > 0:  # keep the episodes that end after `first`
            ends = log["start_steps"] + log["lengths"]
            keep = ends > first
            offsets = np.concatenate([[0], np.cumsum(log["lengths"])])
            i0 = int(np.argmax(keep))
            row0 = int(offsets[i0])
            log = {k: (v[row0:] if k in ("actions", "rewards") else v[i0:]) for k, v in log.items()}
        data = replay_episode_log(self.env_id, log)
        rb = self.model.replay_buffer
        n = min(len(data["rewards"]), rb.buffer_size)
        sl = slice(len(data["rewards"]) - n, None)
        rb.observations[:n, 0] = data["observations"][sl]
        rb.next_observations[:n, 0] = data["next_observations"][sl]
        rb.actions[:n, 0] = data["actions"][sl]
        rb.rewards[:n, 0] = data["rewards"][sl]
        rb.dones[:n, 0] = data["terminals"][sl] | data["timeouts"][sl]
        rb.timeouts[:n, 0] = data["timeouts"][sl]
        rb.pos = n % rb.buffer_size
        rb.full = n == rb.buffer_size
        print(f"[{self.key}] rebuilt {n} buffer transitions from the episode log in {time.time() - t0:.1f}s", flush=True)

    # training ---------------------------------------------------------------
    def train_chunk(self, steps: int) -> None:
        """Train ``steps`` more env steps (evaluating on the way), then checkpoint."""
        from stable_baselines3.common.callbacks import BaseCallback

        run = self

        class _Eval(BaseCallback):
            def _on_step(self) -> bool:
                if self.num_timesteps % run.eval_freq == 0:
                    run.evaluate()
                return True

        t0 = time.time()
        start = self.model.num_timesteps
        self.state["final"] = False  # training goes on: a finalized expert may be replaced
        self.model.learn(steps, reset_num_timesteps=False, callback=_Eval())
        done = self.model.num_timesteps - start
        print(f"[{self.key}] {self.model.num_timesteps} steps ({done / (time.time() - t0):.1f} steps/s)", flush=True)
        self.checkpoint()

    def evaluate(self) -> float:
        """Evaluate the deterministic policy; record it, update the medium / best actors."""
        from stable_baselines3.common.evaluation import evaluate_policy

        returns, _ = evaluate_policy(self.model, self.eval_env, n_eval_episodes=self.eval_episodes, deterministic=True,
                                     return_episode_rewards=True)
        mean = float(np.mean(returns))
        score = float(normalized_score(mean, *REF_SCORES[self.key]))
        step = int(self.model.num_timesteps)
        entry = dict(step=step, mean_return=mean, std_return=float(np.std(returns)), normalized_score=score,
                     time=time.strftime("%Y-%m-%dT%H:%M:%S"))
        self.state["evals"].append(entry)
        info = dict(env_id=self.env_id, step=step, eval_mean_return=mean, eval_normalized_score=score,
                    eval_episodes=self.eval_episodes)
        if self.state.get("best") is None or score > self.state["best"]["normalized_score"]:
            self.state["best"] = entry
            export_actor(self.model, self.dir / "best_actor.pt", dict(info, level="expert"))
        if not self.has_medium and score >= MEDIUM_TARGET[self.key] - MEDIUM_TOLERANCE:
            self.state["medium"] = entry
            export_actor(self.model, self.dir / "medium_actor.pt", dict(info, level="medium"))
        print(f"[{self.key}] eval at {step}: return {mean:.1f}, normalised {score:.1f}", flush=True)
        return score

    def checkpoint(self) -> None:
        """Write the episode log, the model, the state and the eval CSV; export the chosen policies."""
        assert self.recorder is not None
        env = self.recorder.unwrapped
        nq, nv, act_dim = env.model.nq, env.model.nv, self.recorder.action_space.shape[0]
        finished = self.recorder.pop_finished()
        if finished:
            arrays = episodes_to_arrays(finished, nq, nv, act_dim)
            _save_npz(self.dir / "episodes" / f"ep_{int(arrays['start_steps'][0]):09d}.npz", arrays)
        pending = [] if self.recorder.current is None or not self.recorder.current["actions"] else [
            dict(self.recorder.current, terminated=False, truncated=False, cut=True)]
        _save_npz(self.dir / "pending.npz", episodes_to_arrays(pending, nq, nv, act_dim))
        tmp = self.dir / "model.tmp.zip"
        self.model.save(tmp, exclude=["replay_buffer"])
        os.replace(tmp, self.dir / "model.zip")
        self.state["steps"] = int(self.model.num_timesteps)
        with open(self.dir / "eval.csv.tmp", "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=["step", "mean_return", "std_return", "normalized_score", "time"])
            writer.writeheader()
            writer.writerows(self.state["evals"])
        os.replace(self.dir / "eval.csv.tmp", self.dir / "eval.csv")
        self.write_state()
        self.export_policies()

    def write_state(self) -> None:
        """Write ``state.json`` atomically (a temporary file, then a rename)."""
        tmp_state = self.dir / "state.json.tmp"
        tmp_state.write_text(json.dumps(self.state, indent=1) + "\n")
        os.replace(tmp_state, self.dir / "state.json")

    def export_policies(self) -> None:
        """Copy the medium / expert actors (and the medium-replay log) into the package's policy folder."""
        self.policy_dir.mkdir(parents=True, exist_ok=True)
        medium, best = self.state.get("medium"), self.state.get("best")
        if medium is None:
            return
        for level, src in (("medium", "medium_actor.pt"),):
            shutil.copyfile(self.dir / src, self.policy_dir / f"{self.key}-{level}.pt")
            shutil.copyfile((self.dir / src).with_suffix(".json"), self.policy_dir / f"{self.key}-{level}.json")
        # expert: the best evaluation, once it is beyond the medium checkpoint
        if best is not None and best["step"] >= medium["step"]:
            meta = json.loads((self.dir / "best_actor.json").read_text())
            meta["final"] = bool(self.state.get("final", False))  # False: training goes on, the expert may improve
            meta["trained_steps"] = self.steps  # the best of how many env steps
            shutil.copyfile(self.dir / "best_actor.pt", self.policy_dir / f"{self.key}-expert.pt")
            (self.policy_dir / f"{self.key}-expert.json").write_text(json.dumps(meta, indent=2) + "\n")
        replay_path = self.policy_dir / f"{self.key}-medium-replay.npz"
        if not replay_path.exists():
            # the episode in progress at the checkpoint may hold steps before the medium step: include it
            files = [*sorted((self.dir / "episodes").glob("ep_*.npz")), self.dir / "pending.npz"]
            log = load_episode_log([f for f in files if f.exists()], max_step=int(medium["step"]))
            _save_npz(replay_path, log)
            (self.policy_dir / f"{self.key}-medium-replay.json").write_text(json.dumps(dict(
                format="sb3-bisim-episode-log-v1", env_id=self.env_id, level="medium-replay", medium_step=medium["step"],
                transitions=int(log["lengths"].sum()), episodes=len(log["lengths"]), algorithm=self.algo,
                action_encoding=f"int16 / {ACTION_SCALE:g}"), indent=2) + "\n")


# --------------------------------------------------------------------------- driver
def git_commit(paths: list[Path], message: str, retries: int = 10) -> bool:
    """``git add -f`` and commit only ``paths`` (retrying while the index is locked).

    :param paths: files or folders to commit
    :param message: commit message
    :param retries: attempts before giving up
    :return: whether a commit was made
    """
    # only paths holding files: git refuses a pathspec that matches nothing
    rel = [str(Path(p).resolve().relative_to(REPO_ROOT)) for p in paths
           if Path(p).is_file() or (Path(p).is_dir() and any(f.is_file() for f in Path(p).rglob("*")))]
    if not rel:
        return False
    for attempt in range(retries):
        add = subprocess.run(["git", "add", "-f", "-A", "--", *rel], cwd=REPO_ROOT, capture_output=True, text=True)
        if add.returncode == 0:
            res = subprocess.run(["git", "commit", "-q", "-m", message, "--", *rel], cwd=REPO_ROOT, capture_output=True,
                                 text=True)
            if res.returncode == 0:
                return True
            if "nothing to commit" in res.stdout + res.stderr or "no changes added" in res.stdout + res.stderr:
                return False
            err = res.stderr
        else:
            err = add.stderr
        print(f"git commit attempt {attempt + 1} failed: {err.strip()[:200]}", flush=True)
        time.sleep(3 + 2 * attempt)
    return False


def train(envs: list[str], total_steps: int, chunk: int, out: Path, eval_freq: int = 10_000, eval_episodes: int = 10,
          seed: int = 0, commit: bool = True, policy_dir: Path = POLICY_DIR, chunk_after_medium: int | None = None,
          algo: str | dict[str, str] = "TD3") -> None:
    """Round-robin chunked training of the behaviour policies, resuming from ``out`` when it holds runs.

    :param envs: env keys to train
    :param total_steps: target env steps per env
    :param chunk: env steps per chunk (a checkpoint and a commit after each)
    :param out: folder of the runs
    :param eval_freq: evaluate every this many steps (should divide ``chunk``)
    :param eval_episodes: deterministic episodes per evaluation
    :param seed: random seed
    :param commit: commit the run folders and the exported policies after each chunk
    :param chunk_after_medium: env steps per chunk once an env has its medium policy (fewer checkpoint commits;
        default ``chunk``)
    :param algo: algorithm of new runs, for all envs or per env key (resumed runs keep theirs)
    :param policy_dir: where the chosen policies are exported
    """
    th.set_num_threads(1)
    algos = {k: algo for k in envs} if isinstance(algo, str) else {k: algo.get(k, "TD3") for k in envs}
    runs = [BehaviourRun(k, Path(out) / k, buffer_size=min(1_000_000, total_steps), eval_freq=eval_freq,
                         eval_episodes=eval_episodes, seed=seed, policy_dir=policy_dir, algo=algos[k]) for k in envs]
    while True:
        todo = [r for r in runs if r.steps < total_steps]
        if not todo:
            break
        # produce the cheap levels first: envs without a medium policy, then the fewest steps
        run = min(todo, key=lambda r: (r.has_medium, r.steps))
        if run.model is None:
            run.setup()
        size = chunk if not run.has_medium or not chunk_after_medium else chunk_after_medium
        run.train_chunk(min(size, total_steps - run.steps))
        if commit:
            ok = git_commit([run.dir, policy_dir],
                            f"behaviour: {run.key} {run.algo} checkpoint at {run.steps} steps (automatic)")
            print(f"[{run.key}] committed: {ok}", flush=True)
    print("all runs reached", total_steps, "steps", flush=True)


def finalize(envs: list[str], out: Path, policy_dir: Path = POLICY_DIR, commit: bool = True) -> list[str]:
    """Declare the behaviour policies of ``envs`` final: training has ended, the exported expert is the best reached.

    The exported ``<env>-expert.json`` then says ``"final": true`` (the dataset table stops saying "training goes
    on"); the weights are unchanged. Resuming ``train`` later clears the mark again.

    :param envs: env keys
    :param out: folder of the runs
    :param policy_dir: the exported policies' folder
    :param commit: commit the run folders and the exported policies
    :return: one line per env: its steps and its expert's score
    """
    lines, paths = [], []
    for key in envs:
        run = BehaviourRun(key, Path(out) / key, policy_dir=policy_dir)
        if run.state.get("medium") is None or run.state.get("best") is None:
            raise ValueError(f"{run.dir / 'state.json'}: {key} has no medium and expert policy yet; "
                             f"train it first (python -m sb3_bisim.data.behaviour train --envs {key})")
        run.state["final"] = True
        run.write_state()
        run.export_policies()
        best = run.state["best"]
        lines.append(f"{key}: final after {run.steps} steps, expert {best['normalized_score']:.1f} @ {best['step']}")
        paths.append(run.dir / "state.json")
    if commit:
        git_commit([*paths, policy_dir], "behaviour: " + "; ".join(lines))
    return lines


def status(out: Path, policy_dir: Path = POLICY_DIR) -> str:
    """A per-env summary: steps, latest and best evaluation, which levels exist.

    :param out: folder of the runs
    :param policy_dir: the exported policies' folder
    :return: the summary text
    """
    lines = []
    for key in ENV_IDS:
        path = Path(out) / key / "state.json"
        if not path.exists():
            lines.append(f"{key:12s} not started")
            continue
        st = json.loads(path.read_text())
        last = st["evals"][-1] if st["evals"] else None
        best, med = st.get("best"), st.get("medium")
        levels = [lvl for lvl in ("medium", "medium-replay", "expert")
                  if (policy_dir / f"{key}-{lvl}.pt").exists() or (policy_dir / f"{key}-{lvl}.npz").exists()]
        if "medium" in levels and "expert" in levels:
            levels.append("medium-expert")
        fmt = (lambda e: f"{e['normalized_score']:.1f} @ {e['step']}" if e else "-")  # noqa: E731
        lines.append(f"{key:12s} steps {st['steps']:8d} | latest {fmt(last):>16s} | best {fmt(best):>16s} | "
                     f"medium {fmt(med):>16s} | levels: random{', ' if levels else ''}{', '.join(levels)}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Command line: ``train``, ``finalize`` and ``status``."""
    parser = argparse.ArgumentParser(prog="python -m sb3_bisim.data.behaviour", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("train", help="train (or resume) the behaviour policies")
    p.add_argument("--envs", nargs="+", default=list(ENV_IDS), choices=list(ENV_IDS))
    p.add_argument("--total-steps", type=int, default=1_000_000)
    p.add_argument("--chunk", type=int, default=20_000)
    p.add_argument("--chunk-after-medium", type=int, default=50_000,
                   help="chunk size once an env has its medium policy (fewer, larger checkpoint commits)")
    p.add_argument("--eval-freq", type=int, default=10_000)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("behaviour_runs"))
    p.add_argument("--no-commit", action="store_true", help="do not git-commit the checkpoints")
    p.add_argument("--policy-dir", type=Path, default=POLICY_DIR, help="where the chosen policies are exported")
    p.add_argument("--algo", nargs="+", default=["td3"], metavar="ALGO|ENV=ALGO",
                   help="algorithm of new runs (td3 or sac), for all envs or per env, e.g. 'td3 hopper=sac'; "
                        "a resumed run keeps its own")
    f = sub.add_parser("finalize", help="mark the behaviour policies of envs final (training has ended)")
    f.add_argument("--envs", nargs="+", required=True, choices=list(ENV_IDS))
    f.add_argument("--out", type=Path, default=Path("behaviour_runs"))
    f.add_argument("--policy-dir", type=Path, default=POLICY_DIR)
    f.add_argument("--no-commit", action="store_true", help="do not git-commit the result")
    s = sub.add_parser("status", help="print the training status")
    s.add_argument("--out", type=Path, default=Path("behaviour_runs"))
    s.add_argument("--policy-dir", type=Path, default=POLICY_DIR)
    args = parser.parse_args(argv)
    if args.command == "train":
        if args.chunk % args.eval_freq or args.chunk_after_medium % args.eval_freq:
            parser.error("--chunk and --chunk-after-medium must be multiples of --eval-freq")
        algos: dict[str, str] = {}
        default = "TD3"
        for item in args.algo:
            key, _, name = item.rpartition("=")
            if name.upper() not in ALGOS or (key and key not in ENV_IDS):
                parser.error(f"--algo: expected td3, sac or ENV=td3|sac with ENV in {list(ENV_IDS)}, got {item!r}")
            if key:
                algos[key] = name.upper()
            else:
                default = name.upper()
        algos = {k: algos.get(k, default) for k in ENV_IDS}
        train(args.envs, args.total_steps, args.chunk, args.out, args.eval_freq, args.eval_episodes, args.seed,
              commit=not args.no_commit, policy_dir=args.policy_dir, chunk_after_medium=args.chunk_after_medium,
              algo=algos)
    elif args.command == "finalize":
        try:
            print("\n".join(finalize(args.envs, args.out, args.policy_dir, commit=not args.no_commit)))
        except ValueError as error:
            parser.error(str(error))
    else:
        print(status(args.out, args.policy_dir))
    return 0


if __name__ == "__main__":
    sys.exit(main())
