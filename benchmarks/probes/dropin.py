"""A measured example of the encoder in SB3's own algorithms (issue #46): two small online protocols on Hopper-v5.

What it measures
----------------
- ``sac``: SAC learning online in Hopper-v5 for ``--steps`` env steps (default 100k), three ways and a control, with
  the same seeds:
  ``scratch`` (raw states), ``frozen`` (a SimSR+RS+EBS ``BisimEncoder`` pretrained on ``hopper-medium-replay-v5``,
  its weights fixed) and ``finetuned`` (the same file with ``frozen=False``: actor and critic each fine-tune their
  own copy). The encoder of a seed is pretrained once (``--pretrain-steps``, default 10k) and shared by both encoder
  variants, through ``policy_kwargs=dict(features_extractor_class=BisimEncoder,
  features_extractor_kwargs=dict(pretrained=path, frozen=...))``. The control ``finetuned_untrained`` fine-tunes the
  same encoder at its initial weights (its pretraining runs at learning rate 0, so the seed's initial weights and the
  dataset's normalisation statistics are kept and nothing is learnt): what ``finetuned`` gains over it is the
  pretraining's, what it gains over ``scratch`` is the architecture's and the input normalisation's. SAC's defaults
  otherwise, except ``learning_starts=10_000`` (uniform random actions first, as usual on MuJoCo) and a buffer of
  ``--steps`` transitions (it never fills, so the same as SB3's 1M).
- ``offline_to_online``: ``td3bc_online`` is ``TD3BC`` (raw states, its defaults) trained offline on
  ``hopper-medium-v5`` for ``--offline-steps`` gradient steps (default 100k), then continued online as SB3's ``TD3``
  by ``sb3_bisim.td3bc.continue_online`` for ``--steps`` env steps, its replay buffer seeded with the offline
  dataset (``--seed-buffer``, the default, as in the guide's example; ``--no-seed-buffer``), ``learning_starts=0``
  (its actor acts from the first step); ``td3_scratch`` is ``TD3`` from scratch for the same steps with the same
  settings as the continued one (TD3BC's: learning rate 3e-4, batch 256, 256-256 networks, policy delay 2, target
  noise 0.2 clipped at 0.5), on raw states, ``learning_starts=10_000``. Both explore with Gaussian action noise of
  std 0.1 (SB3's TD3 adds none by default).

Every ``--eval-every`` steps (default 5k; and at step 0 and the last step) the policy runs ``--eval-episodes``
(default 10) deterministic episodes in a fresh Hopper-v5 seeded with ``10_000 + seed``: the same start states at
every evaluation and for every variant of a seed, so that the continued TD3's score at online step 0 is exactly the
TD3BC model's final offline score. An evaluation at step t sees the model after t env steps and their updates
(TD3BC: after t gradient steps). The return and D4RL's normalised score (hopper's reference returns from
``sb3_bisim.data``) are recorded, mean and std over the episodes.

A cell is (experiment, variant, seed): 6 variants x 3 seeds (0, 1, 2) = 18 cells. Each writes one JSON (settings, the
evaluation curve, wall times, versions, the CPU) atomically into ``--out`` (default
``benchmarks/results/dropin/cells/<experiment>/<variant>/seed<k>.json``) when it ends. A finished cell is skipped on
a rerun (one finished with other settings is kept and reported, unless ``--force``); an interrupted cell restarts.
The pretrained encoders and the offline TD3BC models are cached in ``--work`` (default ``~/.sb3_bisim/dropin_work``,
never inside the repository), so an interrupted ``td3bc_online`` cell restarts at its online phase. Two processes may
share ``--out`` and ``--work``: a cell running in one is skipped by the other (a lock in ``--work``).

Run
---
::

    OMP_NUM_THREADS=1 python -m benchmarks.probes.dropin --dry-run   # the cells left and their cost in core-hours
    OMP_NUM_THREADS=1 python -m benchmarks.probes.dropin             # the 18 cells, one after another: ~19 core-hours
    python -m benchmarks.probes.dropin --report                      # benchmarks/results/dropin/report.md and curves.png

The cost is ``--dry-run``'s estimate from the throughput constants below (:data:`THROUGHPUT`, measured with
``--measure`` on a 2-core AMD EPYC with one torch thread); it includes making the two datasets on first use (about
0.1 core-hours) when they are not cached. Per seed: SAC 0.64 (scratch), 1.15 (frozen) and 1.62 (fine-tuned)
core-hours, TD3BC then TD3 0.95, TD3 from scratch 0.45. One process uses one core (one torch thread by default,
``--threads``); on a 2-core machine run two processes with the same arguments (the locks split the cells: about 7.5 h)
or with disjoint ``--seeds``. The caller sets the priority (``nice``).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import importlib.metadata
import json
import os
import pathlib
import platform
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Iterator, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import stable_baselines3
import torch as th
from stable_baselines3 import SAC, TD3
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.vec_env import DummyVecEnv

import sb3_bisim
from benchmarks.paths import REPOSITORY, RESULTS
from benchmarks.provenance import cpu_model
from sb3_bisim import TD3BC, BisimEncoder, load_dataset, pretrain_encoder
from sb3_bisim.data import normalized_score, reference_scores
from sb3_bisim.data.registry import DATASETS, cached_path
from sb3_bisim.files import file_lock, write_json_atomically
from sb3_bisim.td3bc import continue_online

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows: no cell locks (run one process)
    fcntl = None  # type: ignore[assignment]

DEFAULT_OUT = RESULTS / "dropin" / "cells"
DEFAULT_WORK = pathlib.Path("~/.sb3_bisim/dropin_work")
ENV_ID = "Hopper-v5"
PRETRAIN_DATASET = "hopper-medium-replay-v5"
OFFLINE_DATASET = "hopper-medium-v5"
#: the package's own SB3 SAC run on Hopper-v5 (``tools/train_behaviour.py``: SB3's SAC, 256-256, ``learning_starts``
#: 10k, 10 deterministic episodes every 10k steps, seed 0), whose evaluation log the report shows beside ``scratch``
BEHAVIOUR_RUN = RESULTS / "behaviour" / "hopper.json"
#: the paper's SimSR+RS+EBS pretraining: VARIANTS["simsr_rs_ebs"].pretrain of sb3_bisim/variants.py (read at commit
#: ddaedeb; written here as a literal so that this script does not depend on where that table lives)
SIMSR_RS_EBS: dict[str, Any] = {"objective": "simsr", "expectile": 0.6, "reward_scaling": "minmax", "reward_scale": None}
#: the experiments and their variants, in report order
EXPERIMENTS: dict[str, tuple[str, ...]] = {
    "sac": ("scratch", "frozen", "finetuned", "finetuned_untrained"),
    "offline_to_online": ("td3bc_online", "td3_scratch"),
}
#: the experiments' section titles in the report
EXPERIMENT_TITLES = {
    "sac": "SAC online: from scratch, frozen encoder, fine-tuned encoder (and its control)",
    "offline_to_online": "Offline to online: TD3BC then TD3, against TD3 from scratch",
}
VARIANT_LABELS = {
    "scratch": "SAC from scratch (raw states)",
    "frozen": "SAC on a frozen SimSR+RS+EBS encoder",
    "finetuned": "SAC on a fine-tuned SimSR+RS+EBS encoder",
    "finetuned_untrained": "SAC on the same encoder fine-tuned from its initial weights (control: no pretraining)",
    "td3bc_online": "TD3BC offline, then TD3 online (continue_online)",
    "td3_scratch": "TD3 from scratch (raw states)",
}
#: TD3's settings in both offline-to-online variants: TD3BC's defaults, which continue_online carries over
TD3_SETTINGS: dict[str, Any] = dict(learning_rate=3e-4, batch_size=256, tau=0.005, gamma=0.99, policy_delay=2,
                                    target_policy_noise=0.2, target_noise_clip=0.5)
TD3_NET_ARCH = [256, 256]
ACTION_NOISE_STD = 0.1
EVAL_SEED_OFFSET = 10_000
#: Hopper-v5's time limit: an evaluation costs at most episodes x 1000 env steps
EPISODE_STEPS = 1000
#: Steps per second of each phase with one torch thread (OMP_NUM_THREADS=1), measured by ``--measure`` (about 20 s
#: each after a warm-up) on this project's 2-core AMD EPYC VM (torch 2.13.0 CPU, SB3 2.9.2, mujoco 4.2.0), with a niced
#: background sweep busy on the other core: env steps/s of SAC and TD3 with one update a step, after their
#: uniform-random start (``random``, no updates); gradient steps/s of TD3BC on raw states and of SimSR pretraining
#: (batch 256, the 256-256-256 encoder); env steps/s of a deterministic evaluation (SAC's actor on the frozen
#: encoder, the slowest policy here); transitions/s of making hopper-medium-v5 (its behaviour policy rolled out) and
#: hopper-medium-replay-v5 (a training log replayed). The cost of a cell is its steps over these, plus its
#: evaluations at the longest episodes (an upper bound)
THROUGHPUT: dict[str, float] = {
    "random": 2350.0,
    "sac_scratch": 44.0,
    "sac_frozen": 23.9,
    "sac_finetuned": 16.2,
    "td3": 65.5,
    "td3bc": 71.4,
    "pretrain": 102.0,
    "eval": 825.0,
    "generate_medium": 3570.0,
    "generate_medium_replay": 5940.0,
}
#: transitions of the generated datasets at their default size (sb3_bisim.data.registry.DEFAULT_SIZE: 1M for
#: medium; medium-replay holds its training log's 150,000, sb3_bisim/data/policies/hopper-medium-replay.json)
GENERATED_SIZES = {"hopper-medium-v5": 1_000_000, "hopper-medium-replay-v5": 150_000}


# --------------------------------------------------------------------------- settings and cells
@dataclasses.dataclass(frozen=True)
class Config:
    """The sizes and places of a run (the command line's options)."""

    steps: int = 100_000
    eval_every: int = 5_000
    eval_episodes: int = 10
    pretrain_steps: int = 10_000
    offline_steps: int = 100_000
    learning_starts: int = 10_000
    seed_buffer: bool = True
    pretrain_dataset: str = PRETRAIN_DATASET
    offline_dataset: str = OFFLINE_DATASET
    env_id: str = ENV_ID
    device: str = "cpu"
    threads: int = 1
    out: pathlib.Path = DEFAULT_OUT
    work: pathlib.Path = DEFAULT_WORK
    verbose: int = 1

    def __post_init__(self) -> None:
        for name in ("steps", "eval_every", "eval_episodes", "pretrain_steps", "offline_steps", "threads"):
            if getattr(self, name) <= 0:
                raise ValueError(f"--{name.replace('_', '-')}: expected a positive number, got {getattr(self, name)}")
        if self.learning_starts < 0:
            raise ValueError(f"--learning-starts: expected >= 0, got {self.learning_starts}")
        object.__setattr__(self, "out", pathlib.Path(self.out).expanduser().resolve())
        object.__setattr__(self, "work", pathlib.Path(self.work).expanduser().resolve())


@dataclasses.dataclass(frozen=True)
class Cell:
    """One run: an experiment, a variant and a seed."""

    experiment: str
    variant: str
    seed: int

    @property
    def name(self) -> str:
        return f"{self.experiment}/{self.variant}/seed{self.seed}"

    def path(self, out: pathlib.Path) -> pathlib.Path:
        return out / self.experiment / self.variant / f"seed{self.seed}.json"

    @property
    def untrained(self) -> bool:
        """Whether it is the control: SAC on the encoder at its initial weights."""
        return self.variant == "finetuned_untrained"


def plan(experiments: Sequence[str] | None = None, variants: Sequence[str] | None = None,
         seeds: Sequence[int] = (0, 1, 2)) -> list[Cell]:
    """The cells, seed first (every variant gets seed 0 before any gets seed 1, so a partial run is balanced)."""
    experiments = list(EXPERIMENTS) if not experiments else list(experiments)
    for e in experiments:
        if e not in EXPERIMENTS:
            raise ValueError(f"--experiments: expected some of {', '.join(EXPERIMENTS)}, got {e!r}")
    known = {v for e in experiments for v in EXPERIMENTS[e]}
    for v in variants or ():
        if v not in known:
            raise ValueError(f"--variants: expected some of {', '.join(sorted(known))}, got {v!r}")
    return [Cell(e, v, s) for s in seeds for e in experiments for v in EXPERIMENTS[e] if not variants or v in variants]


def _dataset_key(dataset: str) -> str:
    """A dataset id as it is, a file as its absolute path."""
    return dataset if dataset in DATASETS else str(pathlib.Path(dataset).expanduser().resolve())


def _slug(dataset: str) -> str:
    name = dataset if dataset in DATASETS else pathlib.Path(dataset).stem
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)[:60] or "dataset"


def _digest(payload: Any) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:10]


def eval_seed(seed: int) -> int:
    return EVAL_SEED_OFFSET + seed


def encoder_settings(cfg: Config, seed: int, untrained: bool = False) -> dict[str, Any]:
    """The encoder of ``seed``: pretrained, or (``untrained``) at its initial weights, by pretraining at learning
    rate 0."""
    pretrain = {**SIMSR_RS_EBS, "learning_rate": 0.0} if untrained else dict(SIMSR_RS_EBS)
    return {"dataset": _dataset_key(cfg.pretrain_dataset), "pretrain": pretrain, "steps": cfg.pretrain_steps,
            "seed": seed}


def offline_settings(cfg: Config, seed: int) -> dict[str, Any]:
    return {"dataset": _dataset_key(cfg.offline_dataset), "algo": "TD3BC", "td3bc_kwargs": "defaults (raw states)",
            "steps": cfg.offline_steps, "seed": seed, "eval_every": cfg.eval_every, "eval_episodes": cfg.eval_episodes,
            "eval_seed": eval_seed(seed)}


def cell_settings(cell: Cell, cfg: Config) -> dict[str, Any]:
    """What a cell's result depends on (compared on a rerun: a finished cell with other settings is not redone)."""
    common = {"env_id": cfg.env_id, "steps": cfg.steps, "eval_every": cfg.eval_every,
              "eval_episodes": cfg.eval_episodes, "eval_seed": eval_seed(cell.seed), "deterministic_eval": True}
    if cell.experiment == "sac":
        encoder = None
        if cell.variant != "scratch":
            encoder = {**encoder_settings(cfg, cell.seed, cell.untrained), "frozen": cell.variant == "frozen"}
        return {**common, "algo": "SAC", "sac_kwargs": {"learning_starts": cfg.learning_starts,
                                                        "buffer_size": min(cfg.steps, 1_000_000)},
                "encoder": encoder}
    td3 = {**TD3_SETTINGS, "net_arch": TD3_NET_ARCH, "action_noise_std": ACTION_NOISE_STD}
    if cell.variant == "td3bc_online":
        return {**common, "algo": "TD3", "td3": {**td3, "learning_starts": 0}, "seed_buffer": cfg.seed_buffer,
                "offline": offline_settings(cfg, cell.seed)}
    return {**common, "algo": "TD3", "td3": {**td3, "learning_starts": cfg.learning_starts}}


def _jsonable(payload: Any) -> Any:
    return json.loads(json.dumps(payload, default=str))


def read_cell(path: pathlib.Path) -> dict[str, Any] | None:
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) and record.get("finished") else None


def cell_status(cell: Cell, cfg: Config) -> str:
    """``"todo"``, ``"done"`` (finished with these settings) or ``"other"`` (finished with other settings)."""
    record = read_cell(cell.path(cfg.out))
    if record is None:
        return "todo"
    return "done" if record.get("settings") == _jsonable(cell_settings(cell, cfg)) else "other"


# --------------------------------------------------------------------------- evaluation
def evaluate(model: Any, env_id: str, episodes: int, seed: int) -> list[float]:
    """The returns of ``episodes`` deterministic episodes in a fresh ``env_id`` seeded with ``seed``."""
    env = DummyVecEnv([lambda: gym.make(env_id)])
    env.seed(seed)
    try:
        returns, _ = evaluate_policy(model, env, n_eval_episodes=episodes, deterministic=True,
                                     return_episode_rewards=True, warn=False)
    finally:
        env.close()
    return [float(r) for r in returns]


class EvalCurve(BaseCallback):
    """Evaluate every ``every`` steps, at step 0 and (:meth:`finish`) at the last step, after that step's update.

    Online (SAC, TD3), ``on_rollout_start`` runs after the previous step's update; TD3BC calls only ``on_step``,
    before the gradient step it counts, so its step ``t + 1`` evaluates the model of ``t`` gradient steps.
    """

    def __init__(self, cfg: Config, seed: int, label: str, offline: bool = False):
        super().__init__()
        self.cfg, self.seed, self.label, self.offline = cfg, seed, label, offline
        self.refs = reference_scores(cfg.env_id)
        self.points: list[tuple[int, list[float]]] = []
        self.eval_seconds = 0.0

    def _on_rollout_start(self) -> None:
        if not self.offline:
            self._maybe(self.num_timesteps)

    def _on_step(self) -> bool:
        if self.offline:
            self._maybe(self.num_timesteps - 1)
        return True

    def _maybe(self, step: int) -> None:
        if step % self.cfg.eval_every == 0 and (not self.points or step > self.points[-1][0]):
            self.evaluate(self.model, step)

    def evaluate(self, model: Any, step: int) -> None:
        start = time.perf_counter()
        returns = evaluate(model, self.cfg.env_id, self.cfg.eval_episodes, eval_seed(self.seed))
        self.eval_seconds += time.perf_counter() - start
        self.points.append((step, returns))
        if self.cfg.verbose:
            score = f", score {self.score(np.mean(returns)):.1f}" if self.refs else ""
            print(f"[{self.label}] step {step}: return {np.mean(returns):.1f} +- {np.std(returns):.1f}{score}",
                  flush=True)

    def finish(self, model: Any, step: int) -> None:
        if not self.points or self.points[-1][0] != step:
            self.evaluate(model, step)

    def score(self, value: Any) -> float:
        assert self.refs is not None
        return float(normalized_score(value, *self.refs))

    def as_dict(self) -> dict[str, Any]:
        """The curve: steps, mean and std of the return and of the normalised score (None without references)."""
        returns = [np.asarray(r, dtype=np.float64) for _, r in self.points]
        curve: dict[str, Any] = {"steps": [s for s, _ in self.points], "return_mean": [float(r.mean()) for r in returns],
                                 "return_std": [float(r.std()) for r in returns], "score_mean": None, "score_std": None,
                                 "returns": [[float(x) for x in r] for r in returns]}
        if self.refs is not None:
            scale = 100.0 / (self.refs[1] - self.refs[0])
            curve["score_mean"] = [self.score(r.mean()) for r in returns]
            curve["score_std"] = [float(r.std() * scale) for r in returns]
        return curve


# --------------------------------------------------------------------------- shared work: encoders, offline models
def _ready(path: pathlib.Path) -> dict[str, Any] | None:
    """The sidecar record of a cached file, when both exist (the record is written after the file)."""
    info = path.with_suffix(".json")
    if not (path.exists() and info.exists()):
        return None
    try:
        return json.loads(info.read_text())
    except ValueError:
        return None


def encoder_path(cfg: Config, seed: int, untrained: bool = False) -> pathlib.Path:
    settings = encoder_settings(cfg, seed, untrained)
    name = "untrained" if untrained else "simsr_rs_ebs"
    return (cfg.work / "encoders" / _slug(cfg.pretrain_dataset)
            / f"{name}-{cfg.pretrain_steps}steps-seed{seed}-{_digest(settings)}.pt")


def get_encoder(cfg: Config, seed: int, untrained: bool = False) -> tuple[pathlib.Path, dict[str, Any]]:
    """The pretrained SimSR+RS+EBS encoder of ``seed`` (made once, under a lock, then reused by both variants), or
    (``untrained``) the same encoder at its initial weights."""
    path = encoder_path(cfg, seed, untrained)
    settings = encoder_settings(cfg, seed, untrained)
    with file_lock(path):
        info = _ready(path)
        if info is None:
            if cfg.verbose:
                print(f"[encoder seed{seed}] pretraining SimSR+RS+EBS on {cfg.pretrain_dataset} for "
                      f"{cfg.pretrain_steps} steps{' at learning rate 0 (untrained)' if untrained else ''} -> {path}",
                      flush=True)
            dataset = load_dataset(cfg.pretrain_dataset, env=cfg.env_id)
            start = time.perf_counter()
            encoder = pretrain_encoder(dataset, **settings["pretrain"], steps=cfg.pretrain_steps, seed=seed,
                                       device=cfg.device)
            wall = time.perf_counter() - start
            encoder.save(path, overwrite=True)
            info = {"settings": settings, "wall_s": wall, "transitions": len(dataset),
                    "sha256": hashlib.sha256(path.read_bytes()).hexdigest(), "cpu": cpu_model()}
            write_json_atomically(path.with_suffix(".json"), info)
            info = {**info, "from_cache": False}
        else:
            info = {**info, "from_cache": True}
    return path, info


def offline_path(cfg: Config, seed: int) -> pathlib.Path:
    settings = offline_settings(cfg, seed)
    return (cfg.work / "offline" / _slug(cfg.offline_dataset)
            / f"td3bc-{cfg.offline_steps}steps-seed{seed}-{_digest(settings)}.zip")


def get_offline_model(cfg: Config, seed: int) -> tuple[TD3BC, dict[str, Any]]:
    """The TD3BC model of ``seed`` after its offline steps, with its offline curve (trained once, then cached)."""
    path = offline_path(cfg, seed)
    with file_lock(path):
        dataset = load_dataset(cfg.offline_dataset, env=cfg.env_id)
        info = _ready(path)
        if info is not None:
            model = TD3BC.load(path, device=cfg.device, dataset=dataset)
            return model, {**info, "from_cache": True}
        model = TD3BC("MlpPolicy", cfg.env_id, dataset=dataset, seed=seed, device=cfg.device)
        curve = EvalCurve(cfg, seed, f"offline_to_online/td3bc_online/seed{seed} offline", offline=True)
        start = time.perf_counter()
        model.learn(cfg.offline_steps, callback=curve)
        curve.finish(model, cfg.offline_steps)
        info = {"settings": offline_settings(cfg, seed), "curve": curve.as_dict(), "transitions": len(dataset),
                "wall_s": time.perf_counter() - start, "eval_s": curve.eval_seconds, "cpu": cpu_model()}
        model.save(path)
        write_json_atomically(path.with_suffix(".json"), info)
    return model, {**info, "from_cache": False}


# --------------------------------------------------------------------------- the cells
def _encoder_change(model: Any, path: pathlib.Path) -> dict[str, float]:
    """Per extractor, the largest absolute difference of its tensors from the encoder file's."""
    reference = BisimEncoder.load(path).state_dict()
    change = {}
    for net in ("actor", "critic", "critic_target"):
        state = getattr(model, net).features_extractor.state_dict()
        change[net] = max(float((state[k].detach().cpu().double() - v.double()).abs().max()) for k, v in reference.items())
    return change


def run_sac(cell: Cell, cfg: Config) -> tuple[dict[str, Any], SAC]:
    record: dict[str, Any] = {}
    policy_kwargs = None
    encoder = None
    if cell.variant != "scratch":
        encoder, info = get_encoder(cfg, cell.seed, cell.untrained)
        record["encoder"] = {"path": str(encoder), **info}
        policy_kwargs = dict(features_extractor_class=BisimEncoder,
                             features_extractor_kwargs=dict(pretrained=str(encoder), frozen=cell.variant == "frozen"))
    model = SAC("MlpPolicy", cfg.env_id, learning_starts=cfg.learning_starts, buffer_size=min(cfg.steps, 1_000_000),
                policy_kwargs=policy_kwargs, seed=cell.seed, device=cfg.device)
    curve = EvalCurve(cfg, cell.seed, cell.name)
    start = time.perf_counter()
    model.learn(cfg.steps, callback=curve)
    curve.finish(model, cfg.steps)
    record.update(curve=curve.as_dict(), learn_wall_s=time.perf_counter() - start, eval_s=curve.eval_seconds)
    if encoder is not None:
        record["encoder_change"] = _encoder_change(model, encoder)
    return record, model


def _action_noise(env_id: str) -> NormalActionNoise:
    shape = gym.make(env_id).action_space.shape
    return NormalActionNoise(np.zeros(shape), np.full(shape, ACTION_NOISE_STD))


def run_offline_to_online(cell: Cell, cfg: Config) -> tuple[dict[str, Any], TD3]:
    record: dict[str, Any] = {}
    if cell.variant == "td3bc_online":
        offline, info = get_offline_model(cfg, cell.seed)
        record["offline"] = info
        buffer_size = cfg.steps + (len(offline.dataset) if cfg.seed_buffer else 0)
        model = continue_online(offline, cfg.env_id, seed_buffer=cfg.seed_buffer, buffer_size=buffer_size,
                                learning_starts=0, action_noise=_action_noise(cfg.env_id), seed=cell.seed)
    else:
        model = TD3("MlpPolicy", cfg.env_id, **TD3_SETTINGS, buffer_size=cfg.steps, learning_starts=cfg.learning_starts,
                    action_noise=_action_noise(cfg.env_id), policy_kwargs=dict(net_arch=list(TD3_NET_ARCH)),
                    seed=cell.seed, device=cfg.device)
    curve = EvalCurve(cfg, cell.seed, cell.name)
    start = time.perf_counter()
    model.learn(cfg.steps, callback=curve)
    curve.finish(model, cfg.steps)
    record.update(curve=curve.as_dict(), learn_wall_s=time.perf_counter() - start, eval_s=curve.eval_seconds)
    return record, model


def run_cell(cell: Cell, cfg: Config) -> tuple[dict[str, Any], Any]:
    """Run one cell and write its JSON; return the record and the trained model."""
    th.set_num_threads(cfg.threads)
    start = time.perf_counter()
    run = run_sac if cell.experiment == "sac" else run_offline_to_online
    result, model = run(cell, cfg)
    record = {"experiment": cell.experiment, "variant": cell.variant, "seed": cell.seed,
              "settings": cell_settings(cell, cfg), **result, "wall_s": time.perf_counter() - start,
              "finished": True, "finished_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
              "versions": versions(), "cpu": cpu_model(), "threads": cfg.threads, "device": cfg.device}
    write_json_atomically(cell.path(cfg.out), _jsonable(record))
    return record, model


@contextlib.contextmanager
def claim(cell: Cell, cfg: Config) -> Iterator[bool]:
    """Hold the cell's lock (in ``--work``) while it runs; False when another process holds it."""
    if fcntl is None:  # pragma: no cover
        yield True
        return
    lock = cfg.work / "claims" / cell.experiment / cell.variant / f"seed{cell.seed}.lock"
    lock.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            yield False
            return
        try:
            yield True
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def run_all(cells: Sequence[Cell], cfg: Config, force: bool = False, models: dict[str, Any] | None = None) -> dict[str, str]:
    """Run the cells left, one after another; return each cell's outcome (ran, done, other, claimed, failed).

    :param models: where given, the trained model of each cell run, by cell name (to inspect them)
    """
    outcomes = {}
    for cell in cells:
        status = cell_status(cell, cfg)
        if status == "done" or (status == "other" and not force):
            outcomes[cell.name] = status
            if cfg.verbose:
                why = "finished" if status == "done" else "finished with other settings (kept; --force replaces it)"
                print(f"[{cell.name}] skipped: {why}", flush=True)
            continue
        with claim(cell, cfg) as mine:
            if not mine:
                outcomes[cell.name] = "claimed"
                if cfg.verbose:
                    print(f"[{cell.name}] skipped: running in another process", flush=True)
                continue
            if cell_status(cell, cfg) == "done":  # finished by another process meanwhile
                outcomes[cell.name] = "done"
                continue
            if cfg.verbose:
                print(f"[{cell.name}] start", flush=True)
            try:
                record, model = run_cell(cell, cfg)
            except Exception:
                traceback.print_exc()
                outcomes[cell.name] = "failed"
                continue
            outcomes[cell.name] = "ran"
            if models is not None:
                models[cell.name] = model
            if cfg.verbose:
                print(f"[{cell.name}] done in {record['wall_s'] / 60:.1f} min -> {cell.path(cfg.out)}", flush=True)
    return outcomes


# --------------------------------------------------------------------------- records
def versions() -> dict[str, str]:
    found = {"python": platform.python_version(), "torch": th.__version__, "stable_baselines3": stable_baselines3.__version__,
             "gymnasium": gym.__version__, "numpy": np.__version__, "sb3_bisim": sb3_bisim.__version__}
    try:
        found["mujoco"] = importlib.metadata.version("mujoco")
    except importlib.metadata.PackageNotFoundError:
        found["mujoco"] = "not installed"
    try:
        found["git_commit"] = subprocess.run(["git", "-C", str(REPOSITORY), "rev-parse", "HEAD"], capture_output=True,
                                             text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return found


# --------------------------------------------------------------------------- cost
def _evals_cost(cfg: Config, steps: int) -> float:
    points = steps // cfg.eval_every + 1 + (steps % cfg.eval_every != 0)
    return points * cfg.eval_episodes * EPISODE_STEPS / THROUGHPUT["eval"]


def _online_cost(cfg: Config, rate: float, learning_starts: int) -> float:
    random = min(learning_starts, cfg.steps)
    return random / THROUGHPUT["random"] + (cfg.steps - random) / rate + _evals_cost(cfg, cfg.steps)


def _generation_cost(dataset: str) -> float:
    if dataset not in DATASETS or cached_path(dataset).exists():
        return 0.0
    rate = THROUGHPUT["generate_medium_replay" if "medium-replay" in dataset else "generate_medium"]
    return GENERATED_SIZES.get(dataset, 1_000_000) / rate


def measured_online_seconds(cfg: Config) -> dict[tuple[str, str], float]:
    """The median online stage (``learn_wall_s``: ``learn`` with its evaluations) of the finished cells of each
    (experiment, variant), counting only cells finished with the settings ``cfg`` gives them."""
    found: dict[tuple[str, str], list[float]] = {}
    for record in read_cells(cfg.out):
        try:
            cell = Cell(record["experiment"], record["variant"], int(record["seed"]))
            seconds = float(record["learn_wall_s"])
        except (KeyError, TypeError, ValueError):
            continue
        if cell.variant in EXPERIMENTS.get(cell.experiment, ()) and cell_status(cell, cfg) == "done":
            found.setdefault((cell.experiment, cell.variant), []).append(seconds)
    return {key: float(np.median(values)) for key, values in found.items()}


def estimate(cells: Sequence[Cell], cfg: Config, notes: list[str] | None = None,
             measured: dict[tuple[str, str], float] | None = None) -> list[tuple[Cell, float]]:
    """Each cell's cost in seconds of one core: its online stage from the finished cells of its variant where there
    are any (:func:`measured_online_seconds`), else from :data:`THROUGHPUT`; a shared encoder, offline model or
    dataset is counted once, in the first cell that needs it (none when it is cached already), and named in
    ``notes``. ``measured``: :func:`measured_online_seconds`, where the caller has it already."""
    counted: set[str] = set()
    notes = [] if notes is None else notes
    measured = measured_online_seconds(cfg) if measured is None else measured
    out = []

    def once(key: str, seconds: float, cell: Cell, what: str) -> float:
        if key in counted or seconds == 0:
            return 0.0
        counted.add(key)
        notes.append(f"{cell.name} includes {what}: {seconds / 3600:.2f} core-h")
        return seconds

    for cell in cells:
        # the control runs the fine-tuned variant's networks: its measured time stands in until the control has its own
        online = measured.get((cell.experiment, cell.variant)) or measured.get(
            (cell.experiment, cell.variant.removesuffix("_untrained")))
        if cell.experiment == "sac":
            # the control costs what the fine-tuned encoder costs (the same networks)
            rate = THROUGHPUT[f"sac_{cell.variant.removesuffix('_untrained')}"]
            cost = online or _online_cost(cfg, rate, cfg.learning_starts)
            if cell.variant != "scratch" and _ready(encoder_path(cfg, cell.seed, cell.untrained)) is None:
                cost += once(f"encoder{cell.seed}{'-untrained' if cell.untrained else ''}",
                             cfg.pretrain_steps / THROUGHPUT["pretrain"], cell,
                             f"pretraining the seed's encoder ({cfg.pretrain_steps} steps)")
                cost += once(cfg.pretrain_dataset, _generation_cost(cfg.pretrain_dataset), cell,
                             f"making {cfg.pretrain_dataset} (not cached)")
        elif cell.variant == "td3bc_online":
            cost = online or _online_cost(cfg, THROUGHPUT["td3"], 0)
            if _ready(offline_path(cfg, cell.seed)) is None:
                cost += cfg.offline_steps / THROUGHPUT["td3bc"] + _evals_cost(cfg, cfg.offline_steps)
                cost += once(cfg.offline_dataset, _generation_cost(cfg.offline_dataset), cell,
                             f"making {cfg.offline_dataset} (not cached)")
        else:
            cost = online or _online_cost(cfg, THROUGHPUT["td3"], cfg.learning_starts)
        out.append((cell, cost))
    return out


def dry_run(cells: Sequence[Cell], cfg: Config, force: bool = False) -> float:
    """Print the cells left and their cost; write nothing. Return the total in core-hours."""
    status = {cell: cell_status(cell, cfg) for cell in cells}
    left = [c for c in cells if status[c] == "todo" or (force and status[c] == "other")]
    print(f"dropin: {len(left)} of {len(cells)} cells left (out {cfg.out}; work {cfg.work})")
    print(f"  steps {cfg.steps}, eval every {cfg.eval_every} x {cfg.eval_episodes} episodes, pretraining "
          f"{cfg.pretrain_steps} steps on {cfg.pretrain_dataset}, offline {cfg.offline_steps} steps on "
          f"{cfg.offline_dataset}, learning_starts {cfg.learning_starts}, seed_buffer {cfg.seed_buffer}")
    notes: list[str] = []
    measured = measured_online_seconds(cfg)
    costs = estimate(left, cfg, notes, measured)
    for cell, seconds in costs:
        print(f"  {cell.name:<40} {seconds / 3600:6.2f} core-h ({seconds / 60:.1f} min)")
    for cell in cells:
        if status[cell] == "other" and not force:
            print(f"  {cell.name:<40} kept: finished with other settings (--force to redo it)")
    for note in notes:
        print(f"  ({note})")
    total = sum(s for _, s in costs) / 3600
    constants = f"the THROUGHPUT constants of {pathlib.Path(__file__).name}"
    basis = (f"the online stage from the finished cells of {', '.join(sorted(f'{e}/{v}' for e, v in measured))} "
             f"(their median) and {constants} for the rest" if measured else constants)
    print(f"total: {total:.2f} core-hours ({total * 60:.1f} core-min), one core per process; from {basis}, "
          "evaluations counted at 1000-step episodes (an upper bound)")
    return total


# --------------------------------------------------------------------------- report
def read_cells(out: pathlib.Path) -> list[dict[str, Any]]:
    records = []
    for path in sorted(out.glob("*/*/seed*.json")):
        record = read_cell(path)
        if record is not None and record.get("experiment") in EXPERIMENTS:
            records.append(record)
    return records


def _values(curve: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """The curve's steps and its normalised score (the return where there is none)."""
    values = curve["score_mean"] if curve.get("score_mean") is not None else curve["return_mean"]
    return np.asarray(curve["steps"], dtype=np.float64), np.asarray(values, dtype=np.float64)


def area(curve: dict[str, Any]) -> float:
    """The area under the curve over its steps (trapezoids), divided by the steps: the mean score over learning."""
    steps, values = _values(curve)
    if len(steps) < 2 or steps[-1] == steps[0]:
        return float(values[-1])
    return float(np.sum((values[1:] + values[:-1]) / 2 * np.diff(steps)) / (steps[-1] - steps[0]))


#: evaluations at the end of a curve whose mean the report gives beside the final one (the sweep's reports check their
#: verdicts the same way: one evaluation of SAC on Hopper can jump from 12 to 59 between two points 5k steps apart)
LAST_EVALUATIONS = 3


def last_mean(curve: dict[str, Any], k: int = LAST_EVALUATIONS) -> float:
    """The mean score of the curve's last ``k`` evaluations (all of them where it has fewer)."""
    return float(_values(curve)[1][-k:].mean())


def lowest_after_start(curve: dict[str, Any]) -> float:
    """The lowest score of the curve after its first point (its first point where it has one only)."""
    values = _values(curve)[1]
    return float(values[1:].min() if len(values) > 1 else values[0])


def _mean_std(values: Sequence[float]) -> str:
    values = np.asarray(values, dtype=np.float64)
    if len(values) == 1:
        return f"{values[0]:.1f}"
    return f"{values.mean():.1f} ± {values.std(ddof=1):.1f}"


def _settings_line(records: list[dict[str, Any]]) -> str:
    """The settings of an experiment's cells: one value per key, or every value found where they differ."""
    keys = ("steps", "eval_every", "eval_episodes")
    found: dict[str, set[str]] = {k: set() for k in (*keys, "pretrain steps", "offline steps", "seed_buffer")}
    for r in records:
        s = r["settings"]
        for k in keys:
            found[k].add(str(s.get(k)))
        if s.get("encoder"):
            found["pretrain steps"].add(str(s["encoder"]["steps"]))
        if s.get("offline"):
            found["offline steps"].add(str(s["offline"]["steps"]))
            found["seed_buffer"].add(str(s.get("seed_buffer")))
    parts = [f"{k} {' / '.join(sorted(v))}" + (" (the cells differ)" if len(v) > 1 else "") for k, v in found.items() if v]
    return ", ".join(parts)


def report(out: pathlib.Path, report_dir: pathlib.Path) -> pathlib.Path:
    """Write ``report.md`` (and ``curves.png`` when there are cells) into ``report_dir`` from the cells in ``out``."""
    records = read_cells(out)
    report_dir.mkdir(parents=True, exist_ok=True)
    md = report_dir / "report.md"
    lines = ["# Drop-in measured example: SAC and offline-to-online TD3 on Hopper-v5", "",
             f"Written by `python -m benchmarks.probes.dropin --report` from the cells in `{_shown(out)}`; the protocol "
             "is the docstring of `benchmarks/probes/dropin.py`. Scores are D4RL-normalised (hopper's reference returns), "
             "deterministic evaluations; mean ± std over seeds (ddof 1; one seed: its value). AUC: the area under the "
             "score-vs-steps curve divided by the steps, the mean score over learning. One evaluation is noisy here "
             f"(a policy's score can move by 40 between two evaluations 5k steps apart), so the SAC table gives the "
             f"mean of each cell's last {LAST_EVALUATIONS} evaluations beside its final one.", ""]
    if not records:
        lines += ["No cells yet: nothing has run (`python -m benchmarks.probes.dropin`, `--dry-run` for the cost).", ""]
        md.write_text("\n".join(lines))
        return md
    by = {e: {v: [r for r in records if r["experiment"] == e and r["variant"] == v] for v in variants}
          for e, variants in EXPERIMENTS.items()}
    if any(by["sac"].values()):
        group = [r for rs in by["sac"].values() for r in rs]
        lines += [f"## {EXPERIMENT_TITLES['sac']}", "", _settings_line(group) + ".", "",
                  f"| variant | seeds | final score | last {LAST_EVALUATIONS} evaluations | final return | AUC | "
                  "wall time per cell (min) |", "|---|---|---|---|---|---|---|"]
        for v, rs in by["sac"].items():
            if rs:
                lines.append(f"| {VARIANT_LABELS[v]} | {len(rs)} ({', '.join(str(r['seed']) for r in rs)}) | "
                             f"{_mean_std([_values(r['curve'])[1][-1] for r in rs])} | "
                             f"{_mean_std([last_mean(r['curve']) for r in rs])} | "
                             f"{_mean_std([r['curve']['return_mean'][-1] for r in rs])} | "
                             f"{_mean_std([area(r['curve']) for r in rs])} | "
                             f"{np.mean([r['wall_s'] for r in rs]) / 60:.1f} |")
        lines.append("")
        reference = _reference_lines(group)
        if reference:
            lines += [*reference, ""]
    if any(by["offline_to_online"].values()):
        group = [r for rs in by["offline_to_online"].values() for r in rs]
        lines += [f"## {EXPERIMENT_TITLES['offline_to_online']}", "", _settings_line(group) + ".", "",
                  "Score at online step 0: the TD3BC model's final offline score for `td3bc_online`, the untrained "
                  "policy's for `td3_scratch`. Lowest after step 0: the lowest evaluation after the first online "
                  "steps (the dip where the policy unlearns what it had).", "",
                  "| variant | seeds | score at online step 0 | lowest after step 0 | score after the online steps | "
                  "AUC online | wall time per cell (min) |", "|---|---|---|---|---|---|---|"]
        for v, rs in by["offline_to_online"].items():
            if rs:
                lines.append(f"| {VARIANT_LABELS[v]} | {len(rs)} ({', '.join(str(r['seed']) for r in rs)}) | "
                             f"{_mean_std([_values(r['curve'])[1][0] for r in rs])} | "
                             f"{_mean_std([lowest_after_start(r['curve']) for r in rs])} | "
                             f"{_mean_std([_values(r['curve'])[1][-1] for r in rs])} | "
                             f"{_mean_std([area(r['curve']) for r in rs])} | "
                             f"{np.mean([r['wall_s'] for r in rs]) / 60:.1f} |")
        lines.append("")
    lines += _per_seed_lines(by)
    found_versions = sorted({json.dumps(r.get("versions", {}), sort_keys=True) for r in records})
    cpus = sorted({r.get("cpu", "unknown") for r in records})
    lines += [f"{len(records)} cells; CPU: {'; '.join(cpus)}; versions: "
              + "; ".join(", ".join(f"{k} {v}" for k, v in json.loads(f).items() if k != "git_commit")
                          for f in found_versions) + ".", "", "![curves](curves.png)", ""]
    md.write_text("\n".join(lines))
    plot_curves(by, report_dir / "curves.png")
    return md


#: what the per-seed tables show of a cell, per experiment: a label and the figures of its curve
PER_SEED: dict[str, tuple[str, Any]] = {
    "sac": (f"final score / mean of the last {LAST_EVALUATIONS} evaluations / AUC",
            lambda c: (_values(c)[1][-1], last_mean(c), area(c))),
    "offline_to_online": ("score at online step 0 / lowest after step 0 / after the online steps",
                          lambda c: (_values(c)[1][0], lowest_after_start(c), _values(c)[1][-1])),
}


def _per_seed_lines(by: dict[str, dict[str, list[dict[str, Any]]]]) -> list[str]:
    """The report's per-seed tables: the variants of one seed share its encoder or offline model, its env seed and
    its evaluation start states, so a column pairs them (the means above hide which seed is which)."""
    lines = []
    for experiment, variants in by.items():
        seeds = sorted({r["seed"] for rs in variants.values() for r in rs})
        if not seeds:
            continue
        what, figures = PER_SEED[experiment]
        if not lines:
            lines += ["## Per seed", "", "The variants of one seed share its encoder (SAC) or its TD3BC model, its env "
                      "seed and its evaluation start states, so each column pairs them.", ""]
        lines += [f"{EXPERIMENT_TITLES[experiment].split(':')[0]}: {what}.", "",
                  "| variant | " + " | ".join(f"seed {s}" for s in seeds) + " |", "|---|" + "---|" * len(seeds)]
        for v, rs in variants.items():
            if rs:
                of = {r["seed"]: " / ".join(f"{x:.1f}" for x in figures(r["curve"])) for r in rs}
                lines.append(f"| {VARIANT_LABELS[v]} | " + " | ".join(of.get(s, "") for s in seeds) + " |")
        lines.append("")
    return lines


def behaviour_reference(path: pathlib.Path = BEHAVIOUR_RUN) -> dict[str, list[float]] | None:
    """The SAC behaviour run's evaluation log (``steps``, ``return_mean``, ``score_mean``), or ``None`` where the file
    is missing or holds no such log."""
    try:
        log = json.loads(path.read_text())["eval_log"]
        return {"steps": [float(s) for s in log["step"]], "return_mean": [float(r) for r in log["mean_return"]],
                "score_mean": [float(s) for s in log["normalized_score"]]}
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _reference_upto(ref: dict[str, list[float]], last: float) -> list[int]:
    """The indices of the reference run's evaluations at or before step ``last``."""
    return [i for i, s in enumerate(ref["steps"]) if s <= last]


def _reference_lines(records: list[dict[str, Any]], path: pathlib.Path = BEHAVIOUR_RUN) -> list[str]:
    """A paragraph: the behaviour run's score at the SAC cells' last step (the last logged step not beyond it)."""
    ref = behaviour_reference(path)
    if ref is None or not records:
        return []
    at = _reference_upto(ref, max(float(r["settings"]["steps"]) for r in records))
    if not at:
        return []
    i = at[-1]
    return [f"For reference, the package's own SB3 SAC run on Hopper-v5 (`tools/train_behaviour.py`, the run that "
            "made hopper's behaviour policies: SB3's SAC, 256-256, `learning_starts` 10k, seed 0, one run; its log in "
            f"`{_shown(path)}`) scored {ref['score_mean'][i]:.1f} (return {ref['return_mean'][i]:.1f}) at "
            f"{int(ref['steps'][i])} steps; the curves show it dashed."]


def _shown(path: pathlib.Path) -> str:
    try:
        return str(path.resolve().relative_to(REPOSITORY))
    except ValueError:
        return str(path)


def plot_curves(by: dict[str, dict[str, list[dict[str, Any]]]], path: pathlib.Path) -> None:
    """One panel per experiment with cells: each variant's mean score over seeds, with a band of ± their std."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [e for e in EXPERIMENTS if any(by[e].values())]
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 4), squeeze=False)
    for ax, experiment in zip(axes[0], panels):
        for variant, rs in by[experiment].items():
            if not rs:
                continue
            steps = _values(rs[0]["curve"])[0]
            same = [_values(r["curve"])[1] for r in rs if np.array_equal(_values(r["curve"])[0], steps)]
            values = np.stack(same)
            mean, std = values.mean(axis=0), values.std(axis=0, ddof=1) if len(same) > 1 else np.zeros(len(steps))
            ax.plot(steps, mean, label=f"{variant} (n={len(same)})")
            ax.fill_between(steps, mean - std, mean + std, alpha=0.2)
        ref = behaviour_reference() if experiment == "sac" else None
        keep = [] if ref is None else _reference_upto(
            ref, max(_values(r["curve"])[0][-1] for rs in by[experiment].values() for r in rs))
        if keep:
            ax.plot([ref["steps"][i] for i in keep], [ref["score_mean"][i] for i in keep], "k--", linewidth=1,
                    label="SAC behaviour run (seed 0)")
        ax.set_title({"sac": "SAC on Hopper-v5", "offline_to_online": "offline to online (TD3) on Hopper-v5"}[experiment])
        ax.set_xlabel("env steps (online)")
        ax.set_ylabel("normalised score")
        ax.legend()
    fig.tight_layout()
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, path)


# --------------------------------------------------------------------------- throughput
class _Timer(BaseCallback):
    """Times the steps from ``warmup`` on and stops ``seconds`` later; ``marks`` holds the time of steps 1 and
    ``start`` (the first update of an online algorithm) too."""

    def __init__(self, start: int, warmup: int, seconds: float):
        super().__init__()
        self.start, self.warmup, self.seconds = start, warmup, seconds
        self.marks: dict[int, float] = {}
        self.t_end = 0.0
        self.n_end = 0

    def _on_step(self) -> bool:
        now = time.perf_counter()
        if self.num_timesteps in (1, self.start, self.warmup):
            self.marks[self.num_timesteps] = now
        self.t_end, self.n_end = now, self.num_timesteps
        return self.warmup not in self.marks or now - self.marks[self.warmup] < self.seconds

    @property
    def rate(self) -> float:
        """Steps/s after the warm-up."""
        return (self.n_end - self.warmup) / (self.t_end - self.marks[self.warmup])

    @property
    def start_rate(self) -> float:
        """Steps/s before ``start``."""
        return (self.start - 1) / (self.marks[self.start] - self.marks[1])


def measure(seconds: float = 20.0, device: str = "cpu") -> dict[str, float]:
    """Measure :data:`THROUGHPUT` on this machine (about 9 x ``seconds``); files go to a temporary folder."""
    from sb3_bisim.data.generate import make_dataset

    th.set_num_threads(1)
    rates: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        folder = pathlib.Path(tmp)
        for key, dataset_id in (("generate_medium", "hopper-medium-v5"),
                                ("generate_medium_replay", "hopper-medium-replay-v5")):
            start = time.perf_counter()
            make_dataset(dataset_id, size=20_000, seed=0, out=folder / f"{dataset_id}.hdf5", progress_bar=False)
            rates[key] = 20_000 / (time.perf_counter() - start)
            print(f"{key}: {rates[key]:.0f} transitions/s", flush=True)
        data = load_dataset(folder / "hopper-medium-replay-v5.hdf5")
        pretrain_encoder(data, **SIMSR_RS_EBS, steps=20, device=device)  # warm-up
        start = time.perf_counter()
        n = 0
        while time.perf_counter() - start < seconds:
            encoder = pretrain_encoder(data, **SIMSR_RS_EBS, steps=200, device=device)
            n += 200
        rates["pretrain"] = n / (time.perf_counter() - start)
        print(f"pretrain: {rates['pretrain']:.1f} steps/s", flush=True)
        encoder.save(folder / "encoder.pt")
        for variant in ("scratch", "frozen", "finetuned"):
            kwargs = None if variant == "scratch" else dict(
                features_extractor_class=BisimEncoder,
                features_extractor_kwargs=dict(pretrained=str(folder / "encoder.pt"), frozen=variant == "frozen"))
            model = SAC("MlpPolicy", ENV_ID, learning_starts=2000, policy_kwargs=kwargs, seed=0, device=device)
            timer = _Timer(2000, 2200, seconds)
            model.learn(10**7, callback=timer)
            rates[f"sac_{variant}"] = timer.rate
            if variant == "scratch":
                rates["random"] = timer.start_rate
                print(f"random: {timer.start_rate:.0f} steps/s", flush=True)
            print(f"sac_{variant}: {timer.rate:.1f} steps/s", flush=True)
            if variant == "frozen":
                start, n = time.perf_counter(), 0
                while time.perf_counter() - start < seconds / 2:
                    env = DummyVecEnv([lambda: gym.make(ENV_ID)])
                    _, lengths = evaluate_policy(model, env, n_eval_episodes=5, deterministic=True,
                                                 return_episode_rewards=True, warn=False)
                    n += sum(lengths)
                rates["eval"] = n / (time.perf_counter() - start)
                print(f"eval: {rates['eval']:.0f} env steps/s", flush=True)
        model = TD3("MlpPolicy", ENV_ID, **TD3_SETTINGS, learning_starts=2000, action_noise=_action_noise(ENV_ID),
                    policy_kwargs=dict(net_arch=list(TD3_NET_ARCH)), seed=0, device=device)
        timer = _Timer(2000, 2200, seconds)
        model.learn(10**7, callback=timer)
        rates["td3"] = timer.rate
        print(f"td3: {timer.rate:.1f} steps/s", flush=True)
        model = TD3BC("MlpPolicy", ENV_ID, dataset=load_dataset(folder / "hopper-medium-v5.hdf5"), seed=0, device=device)
        timer = _Timer(100, 200, seconds)
        model.learn(10**7, callback=timer)
        rates["td3bc"] = timer.rate
        print(f"td3bc: {timer.rate:.1f} steps/s", flush=True)
    print("THROUGHPUT = " + json.dumps({k: round(v, 1) for k, v in rates.items()}, indent=4))
    return rates


# --------------------------------------------------------------------------- command line
def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def _names(text: str) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()]


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    d = Config()
    p.add_argument("--experiments", type=_names, default=None, help=f"comma-separated, of {', '.join(EXPERIMENTS)} (all)")
    p.add_argument("--variants", type=_names, default=None,
                   help="comma-separated, of " + ", ".join(v for vs in EXPERIMENTS.values() for v in vs) + " (all)")
    p.add_argument("--seeds", type=_ints, default=[0, 1, 2], help="comma-separated (0,1,2)")
    p.add_argument("--steps", type=int, default=d.steps, help=f"online env steps per cell ({d.steps})")
    p.add_argument("--eval-every", type=int, default=d.eval_every, help=f"steps between evaluations ({d.eval_every})")
    p.add_argument("--eval-episodes", type=int, default=d.eval_episodes, help=f"episodes per evaluation ({d.eval_episodes})")
    p.add_argument("--pretrain-steps", type=int, default=d.pretrain_steps,
                   help=f"encoder pretraining steps ({d.pretrain_steps})")
    p.add_argument("--offline-steps", type=int, default=d.offline_steps, help=f"TD3BC gradient steps ({d.offline_steps})")
    p.add_argument("--learning-starts", type=int, default=d.learning_starts,
                   help=f"random steps before the first update of SAC and of TD3 from scratch ({d.learning_starts})")
    p.add_argument("--seed-buffer", action=argparse.BooleanOptionalAction, default=d.seed_buffer,
                   help="seed the continued TD3's replay buffer with the offline dataset (on)")
    p.add_argument("--dataset", default=None, help="one dataset (id or file) for both the pretraining and TD3BC (tests)")
    p.add_argument("--pretrain-dataset", default=None, help=f"the encoder's dataset ({PRETRAIN_DATASET})")
    p.add_argument("--offline-dataset", default=None, help=f"TD3BC's dataset ({OFFLINE_DATASET})")
    p.add_argument("--device", default=d.device, help=f"torch device ({d.device})")
    p.add_argument("--threads", type=int, default=d.threads, help=f"torch threads ({d.threads})")
    p.add_argument("--out", type=pathlib.Path, default=DEFAULT_OUT, help="the cells' folder (benchmarks/results/dropin/cells)")
    p.add_argument("--work", type=pathlib.Path, default=DEFAULT_WORK, help=f"encoders, offline models, locks ({DEFAULT_WORK})")
    p.add_argument("--report-dir", type=pathlib.Path, default=None, help="where --report writes (the parent of --out)")
    p.add_argument("--force", action="store_true", help="redo cells finished with other settings")
    p.add_argument("--quiet", action="store_true", help="print only errors and the end")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--dry-run", action="store_true", help="list the cells left and their cost; write nothing")
    mode.add_argument("--report", action="store_true", help="write report.md and curves.png from the cells")
    mode.add_argument("--measure", action="store_true", help="measure the throughput constants on this machine (~3 min)")
    return p


def config_from_args(args: argparse.Namespace) -> Config:
    return Config(steps=args.steps, eval_every=args.eval_every, eval_episodes=args.eval_episodes,
                  pretrain_steps=args.pretrain_steps, offline_steps=args.offline_steps,
                  learning_starts=args.learning_starts, seed_buffer=args.seed_buffer,
                  pretrain_dataset=args.pretrain_dataset or args.dataset or PRETRAIN_DATASET,
                  offline_dataset=args.offline_dataset or args.dataset or OFFLINE_DATASET,
                  device=args.device, threads=args.threads, out=args.out, work=args.work, verbose=0 if args.quiet else 1)


def main(argv: Sequence[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        cfg = config_from_args(args)
        cells = plan(args.experiments, args.variants, args.seeds)
    except ValueError as error:
        print(f"dropin: {error}", file=sys.stderr)
        return 2
    if args.measure:
        measure(device=cfg.device)
        return 0
    if args.report:
        path = report(cfg.out, args.report_dir or cfg.out.parent)
        print(f"dropin: wrote {path}" + (f" and {path.with_name('curves.png')}" if read_cells(cfg.out) else
                                        " (no cells yet)"))
        return 0
    if args.dry_run:
        dry_run(cells, cfg, force=args.force)
        return 0
    outcomes = run_all(cells, cfg, force=args.force)
    counts = {k: sum(v == k for v in outcomes.values()) for k in ("ran", "done", "other", "claimed", "failed")}
    print("dropin: " + ", ".join(f"{n} {k}" for k, n in counts.items() if n))
    return 1 if counts["failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
