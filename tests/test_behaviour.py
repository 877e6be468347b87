"""Behaviour policies: the episode-log and actor-file formats (package), the trainer (``tools/train_behaviour.py``)."""

from __future__ import annotations

import hashlib
import importlib.util
import json
import pathlib
import re
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_bisim.data import episode_log as el
from sb3_bisim.data.actor_file import (
    BEHAVIOUR_NET_ARCH,
    PolicyFileError,
    export_actor,
    load_policy,
    random_actor,
)
from sb3_bisim.errors import DatasetError, SB3BisimError

th.set_num_threads(1)

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _load_tool():
    """The maintainer tool, imported from its path (it is not part of the package)."""
    spec = importlib.util.spec_from_file_location("train_behaviour", ROOT / "tools" / "train_behaviour.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["train_behaviour"] = module
    spec.loader.exec_module(module)
    return module


tb = _load_tool()


def _record_random_episodes(env_id: str, n_steps: int, seed: int = 0) -> tuple[el.EpisodeRecorder, list[np.ndarray]]:
    """Step a recorder with random actions; return it and the observations seen (per step, before acting)."""
    rec = el.EpisodeRecorder(gym.make(env_id))
    rng = np.random.default_rng(seed)
    obs, _ = rec.reset(seed=seed)
    seen = []
    for _ in range(n_steps):
        seen.append(obs)
        obs, _, terminated, truncated, _ = rec.step(rng.uniform(-1, 1, rec.action_space.shape))
        if terminated or truncated:
            obs, _ = rec.reset()
    return rec, seen


def _hopper_log(n_steps: int) -> dict[str, np.ndarray]:
    rec, _ = _record_random_episodes("Hopper-v5", n_steps)
    rec.close_episode(cut=True)  # the episode in progress becomes a cut one, as a checkpoint does
    return el.episodes_to_arrays(rec.pop_finished(), 6, 6, 3)


# --------------------------------------------------------------------------- episode-log format
def test_quantisation_round_trip() -> None:
    a = np.array([-1.5, -1.0, -0.3333, 0.0, 0.5, 1.0, 2.0])
    codes = el.quantize_actions(a)
    assert codes.dtype == np.int16
    back = el.dequantize_actions(codes)
    assert back.dtype == np.float32
    np.testing.assert_allclose(back, np.clip(a, -1, 1), atol=1 / 32767)
    assert back[0] == -1.0 and back[-1] == 1.0


@pytest.mark.parametrize("env_id", ["Hopper-v5", "HalfCheetah-v5"])
def test_replay_reproduces_logged_episode(env_id: str) -> None:
    rec, seen = _record_random_episodes(env_id, 300)
    rec.close_episode(cut=True)
    base = rec.unwrapped
    log = el.episodes_to_arrays(rec.pop_finished(), base.model.nq, base.model.nv, rec.action_space.shape[0])
    assert log["lengths"].sum() == 300
    assert np.array_equal(log["start_steps"], np.concatenate([[0], np.cumsum(log["lengths"])[:-1]]))
    out = el.replay_episode_log(env_id, log, check_rewards=False)
    np.testing.assert_allclose(out["rewards"], log["rewards"], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(out["observations"], np.asarray(seen), atol=1e-9)
    # terminals where the recorded episodes terminated; the cut one ends with a timeout
    ends = np.cumsum(log["lengths"]) - 1
    assert np.array_equal(out["terminals"][ends], log["terminated"])
    assert out["timeouts"][ends[-1]]
    assert out["terminals"].sum() + out["timeouts"].sum() == len(log["lengths"])


def test_replay_detects_a_tampered_log() -> None:
    log = _hopper_log(100)
    log["rewards"][5] += 0.1
    with pytest.raises(DatasetError, match=r"my\.npz: the replay does not reproduce the recorded rewards \(first at row 5"):
        el.replay_episode_log("Hopper-v5", log, source="my.npz")


def test_save_and_load_episode_log_cut_at_max_step(tmp_path) -> None:
    log = _hopper_log(200)
    el.save_episode_log(tmp_path / "ep_000000000.npz", log)
    assert [p.name for p in tmp_path.iterdir()] == ["ep_000000000.npz"]  # no temporary left, no ".npz.npz"
    whole = el.load_episode_log(tmp_path)
    for key in el.LOG_KEYS:
        np.testing.assert_array_equal(whole[key], log[key])
    cut = el.load_episode_log(tmp_path, max_step=int(log["lengths"][0]) + 3)
    assert cut["lengths"].sum() == log["lengths"][0] + 3
    assert len(cut["actions"]) == len(cut["rewards"]) == log["lengths"][0] + 3
    assert cut["cut"][-1] and not cut["terminated"][-1]
    np.testing.assert_array_equal(cut["actions"], log["actions"][: len(cut["actions"])])


def test_bad_episode_logs_raise_named_errors(tmp_path) -> None:
    log = _hopper_log(100)
    (tmp_path / "ep_000000999.npz").write_bytes(b"not a zip")
    with pytest.raises(DatasetError, match=r"ep_000000999\.npz: not a readable episode log"):
        el.load_episode_log(tmp_path)
    np.savez(tmp_path / "partial.npz", **{k: v for k, v in log.items() if k != "rewards"})
    with pytest.raises(DatasetError, match=r"partial\.npz: not an episode log: missing the arrays \['rewards'\]"):
        el.load_episode_log(tmp_path / "partial.npz")
    np.savez(tmp_path / "short.npz", **dict(log, rewards=log["rewards"][:-1]))
    with pytest.raises(DatasetError, match=r"short\.npz: inconsistent episode log"):
        el.load_episode_log(tmp_path / "short.npz")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match=r"empty: no episode-log files"):
        el.load_episode_log(tmp_path / "empty")
    first, later = tmp_path / "a.npz", tmp_path / "b.npz"
    el.save_episode_log(first, log)
    el.save_episode_log(later, dict(log, start_steps=log["start_steps"] + 1000))
    with pytest.raises(DatasetError, match="out of step order"):
        el.load_episode_log([later, first])
    with pytest.raises(DatasetError, match="missing"):
        el.save_episode_log(tmp_path / "x.npz", {"lengths": log["lengths"]})


# --------------------------------------------------------------------------- actor-file format and the random actor
def test_load_policy_refuses_a_file_of_another_format(tmp_path) -> None:
    from stable_baselines3 import TD3

    model = TD3("MlpPolicy", "Hopper-v5", policy_kwargs=dict(net_arch=[8]), seed=0, device="cpu")
    path = export_actor(model, tmp_path / "a.pt", dict(level="medium"))
    assert json.loads(path.with_suffix(".json").read_text())["net_arch"] == [8]
    assert load_policy(path).net_arch == [8]
    blob = th.load(path, weights_only=True)
    blob["meta"]["format"] = "something-else"
    th.save(blob, tmp_path / "b.pt")
    with pytest.raises(PolicyFileError,
                       match=r"b\.pt: meta/format: expected 'sb3-bisim-actor-v1' or '[^']+', found 'something-else'"):
        load_policy(tmp_path / "b.pt")
    assert issubclass(PolicyFileError, SB3BisimError) and issubclass(PolicyFileError, ValueError)


def test_random_actor_derives_from_its_seed_alone() -> None:
    th.manual_seed(123)
    before = th.rand(1)
    th.manual_seed(123)
    a = random_actor(11, 3, seed=0)
    assert th.equal(th.rand(1), before)  # the caller's torch RNG stream is untouched
    b, c = random_actor(11, 3, seed=0), random_actor(11, 3, seed=1)
    obs = np.random.default_rng(0).normal(size=(64, 11))
    np.testing.assert_array_equal(a(obs), b(obs))
    assert not np.allclose(a(obs), c(obs))
    assert a.net_arch == list(BEHAVIOUR_NET_ARCH) and (a.obs_dim, a.act_dim) == (11, 3)
    # PyTorch's default Linear init: weights and biases uniform in +-1/sqrt(fan_in), as an untrained SB3 actor's
    for w, b_ in a.weights:  # MLPPolicy keeps (in, out) weights
        bound = 1 / np.sqrt(w.shape[0])
        assert np.abs(w).max() <= bound and np.abs(w).max() > 0.9 * bound and np.abs(b_).max() <= bound


@pytest.mark.parametrize("env", ["halfcheetah", "hopper", "walker2d"])
def test_random_actor_has_the_bundled_behaviour_architecture(env: str) -> None:
    from sb3_bisim.data.registry import PACKAGE_POLICY_DIR

    path = PACKAGE_POLICY_DIR / f"{env}-medium.pt"
    if not path.is_file():
        pytest.skip(f"{path} is not bundled")
    assert load_policy(path).net_arch == list(BEHAVIOUR_NET_ARCH)


# --------------------------------------------------------------------------- the trainer (tools/train_behaviour.py)
def test_no_code_of_the_package_or_its_tools_runs_git() -> None:
    sources = [*(ROOT / "sb3_bisim").rglob("*.py"), *(ROOT / "tools").rglob("*.py")]
    offenders = [str(p.relative_to(ROOT)) for p in sources
                 if re.search(r"(?m)^\s*(import|from) subprocess\b|\bos\.(system|popen)\(|[\"']git[\"']\s*,", p.read_text())]
    assert offenders == []
    assert not (ROOT / "sb3_bisim" / "data" / "behaviour.py").exists()


def test_train_checkpoint_resume_and_export(tmp_path, monkeypatch) -> None:
    monkeypatch.setitem(tb.MEDIUM_TARGET, "hopper", -1e9)  # any evaluation counts as medium
    out, pol = tmp_path / "runs", tmp_path / "policies"
    run = tb.BehaviourRun("hopper", out / "hopper", buffer_size=2000, eval_freq=200, eval_episodes=1, policy_dir=pol,
                          algo="TD3")
    run.setup()
    run.train_chunk(400)
    rb = run.model.replay_buffer
    obs_before, act_before = rb.observations[:400].copy(), rb.actions[:400].copy()
    state = json.loads((out / "hopper" / "state.json").read_text())
    assert state["steps"] == 400 and [e["step"] for e in state["evals"]] == [200, 400]
    assert state["medium"]["step"] == 200
    for name in ("hopper-medium.pt", "hopper-medium.json", "hopper-expert.pt", "hopper-medium-replay.npz"):
        assert (pol / name).is_file(), name
    assert sorted(p.name for p in (out / "hopper").iterdir() if p.name.startswith(".")) == []  # no temporaries left
    replay_log = el.load_episode_log(pol / "hopper-medium-replay.npz")
    assert replay_log["lengths"].sum() == 200

    # the exported actor is the model's deterministic policy
    policy = load_policy(out / "hopper" / "best_actor.pt")
    obs = np.random.default_rng(0).normal(size=(5, 11)).astype(np.float32)
    expected, _ = run.model.predict(obs, deterministic=True)
    np.testing.assert_allclose(policy(obs), expected, atol=1e-5)

    # a new process: resume from the files, the buffer is rebuilt exactly from the episode log
    run2 = tb.BehaviourRun("hopper", out / "hopper", buffer_size=2000, eval_freq=200, eval_episodes=1, policy_dir=pol)
    assert run2.steps == 400
    run2.setup()
    rb2 = run2.model.replay_buffer
    assert run2.model.num_timesteps == 400 and rb2.size() == 400
    np.testing.assert_allclose(rb2.observations[:400], obs_before, atol=1e-6)
    np.testing.assert_allclose(rb2.actions[:400], act_before, atol=1 / 32767)
    run2.train_chunk(200)
    state = json.loads((out / "hopper" / "state.json").read_text())
    assert state["steps"] == 600 and state["medium"]["step"] == 200  # medium stays frozen
    assert el.load_episode_log(out / "hopper" / "episodes")["lengths"].sum() + \
        el.load_episode_log(out / "hopper" / "pending.npz")["lengths"].sum() == 600
    text = tb.status(out, pol)
    assert "hopper" in text and "600" in text and "medium" in text


def test_medium_replay_includes_the_episode_in_progress(tmp_path, monkeypatch) -> None:
    # HalfCheetah episodes last 1000 steps: the medium evaluation at the chunk end falls inside one
    monkeypatch.setitem(tb.MEDIUM_TARGET, "halfcheetah", -1e9)
    run = tb.BehaviourRun("halfcheetah", tmp_path / "hc", buffer_size=1000, eval_freq=150, eval_episodes=1,
                          policy_dir=tmp_path / "pol")
    run.setup()
    run.train_chunk(150)
    log = el.load_episode_log(tmp_path / "pol" / "halfcheetah-medium-replay.npz")
    assert log["lengths"].tolist() == [150] and log["cut"].all()
    data = el.replay_episode_log("HalfCheetah-v5", log)
    assert data["timeouts"][-1] and not data["terminals"].any()
    side = json.loads((tmp_path / "pol" / "halfcheetah-medium-replay.json").read_text())
    assert side["format"] == el.EPISODE_LOG_FORMAT and side["transitions"] == 150 and side["medium_step"] == 150


def test_resume_refuses_inconsistent_log(tmp_path) -> None:
    run = tb.BehaviourRun("hopper", tmp_path / "hopper", buffer_size=1000, eval_freq=100, eval_episodes=1,
                          policy_dir=tmp_path / "pol")
    run.setup()
    run.train_chunk(100)
    for f in (tmp_path / "hopper" / "episodes").glob("ep_*.npz"):
        f.unlink()
    (tmp_path / "hopper" / "pending.npz").unlink()
    run2 = tb.BehaviourRun("hopper", tmp_path / "hopper", buffer_size=1000, policy_dir=tmp_path / "pol")
    with pytest.raises(tb.BehaviourRunError, match=r"model\.zip: checkpoint at 100 steps, but the episode log holds 0"):
        run2.setup()


def test_command_line_train_and_status(tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.setitem(tb.MEDIUM_TARGET, "hopper", -1e9)
    chunks: list[int] = []
    original = tb.BehaviourRun.train_chunk
    monkeypatch.setattr(tb.BehaviourRun, "train_chunk", lambda self, n: (chunks.append(n), original(self, n))[1])
    args = ["--out", str(tmp_path / "runs"), "--policy-dir", str(tmp_path / "pol")]
    assert tb.main(["train", "--envs", "hopper", "--total-steps", "500", "--chunk", "100", "--chunk-after-medium", "200",
                    "--eval-freq", "100", "--eval-episodes", "1", *args]) == 0
    state = json.loads((tmp_path / "runs" / "hopper" / "state.json").read_text())
    # first chunk 100 steps (medium found at 100), then chunks of 200: checkpoints at 100, 300, 500
    assert state["steps"] == 500 and state["medium"]["step"] == 100 and chunks == [100, 200, 200]
    assert sorted(int(f.stem[3:]) for f in (tmp_path / "runs" / "hopper" / "episodes").glob("ep_*.npz"))[0] == 0
    capsys.readouterr()
    assert tb.main(["status", *args]) == 0
    out = capsys.readouterr().out
    assert "steps      500" in out and "medium-replay" in out and "not started" in out


def test_finalize_marks_the_expert_final_writes_the_record_and_training_clears_it(tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.setitem(tb.MEDIUM_TARGET, "hopper", -1e9)
    records = tmp_path / "records"
    args = ["--out", str(tmp_path / "runs"), "--policy-dir", str(tmp_path / "pol")]
    train = ["train", "--envs", "hopper", "--chunk", "100", "--chunk-after-medium", "100", "--eval-freq", "100",
             "--eval-episodes", "1", *args]
    with pytest.raises(SystemExit):  # nothing trained yet: a clear error naming the state file
        tb.main(["finalize", "--envs", "hopper", "--record-dir", str(records), *args])
    assert "state.json: hopper has no medium and expert policy yet" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        tb.main(["record", "--envs", "hopper", "--record-dir", str(records), *args])
    assert "state.json: no such run" in capsys.readouterr().err
    assert tb.main([*train[:3], "--total-steps", "200", *train[3:]]) == 0
    expert = tmp_path / "pol" / "hopper-expert"
    weights = expert.with_suffix(".pt").read_bytes()
    assert json.loads(expert.with_suffix(".json").read_text())["final"] is False
    assert tb.main(["finalize", "--envs", "hopper", "--record-dir", str(records), *args]) == 0
    meta = json.loads(expert.with_suffix(".json").read_text())
    state = json.loads((tmp_path / "runs" / "hopper" / "state.json").read_text())
    assert meta["final"] is True and state["final"] is True and state["steps"] == 200 and meta["trained_steps"] == 200
    assert expert.with_suffix(".pt").read_bytes() == weights  # the weights are unchanged
    assert f"hopper: final after 200 steps, expert {state['best']['normalized_score']:.1f}" in capsys.readouterr().out
    # the provenance record: eval log, chosen checkpoints, algorithm, steps, hashes of the exported files
    record = json.loads((records / "hopper.json").read_text())
    assert record["eval_log"]["step"] == [100, 200] and record["trained_steps"] == 200 and record["final"] is True
    assert record["algorithm"] == "SAC" and record["medium"]["step"] == 100  # the env table's algorithm for hopper
    assert record["expert"]["step"] == state["best"]["step"]
    assert record["policy_files"]["hopper-expert.pt"] == hashlib.sha256(weights).hexdigest()
    assert set(record["policy_files"]) >= {"hopper-medium.pt", "hopper-medium-replay.npz"}
    # training again: the expert may change, the mark is cleared
    assert tb.main([*train[:3], "--total-steps", "300", *train[3:]]) == 0
    assert json.loads(expert.with_suffix(".json").read_text())["final"] is False


def test_sac_run_resumes_and_exports(tmp_path, monkeypatch) -> None:
    from stable_baselines3 import SAC

    monkeypatch.setitem(tb.MEDIUM_TARGET, "hopper", -1e9)
    args = ["--envs", "hopper", "--chunk", "100", "--eval-freq", "100", "--eval-episodes", "1",
            "--out", str(tmp_path / "runs"), "--policy-dir", str(tmp_path / "pol")]
    assert tb.main(["train", "--total-steps", "100", "--algo", "td3", "hopper=sac", *args]) == 0
    state = json.loads((tmp_path / "runs" / "hopper" / "state.json").read_text())
    assert state["algorithm"] == "SAC"
    # resumed with --algo td3: the run keeps its own algorithm
    assert tb.main(["train", "--total-steps", "200", "--algo", "td3", *args]) == 0
    state = json.loads((tmp_path / "runs" / "hopper" / "state.json").read_text())
    assert state["algorithm"] == "SAC" and state["steps"] == 200
    model = SAC.load(tmp_path / "runs" / "hopper" / "model.zip", device="cpu")
    policy = load_policy(tmp_path / "runs" / "hopper" / "best_actor.pt")
    obs = np.random.default_rng(1).normal(size=(4, 11)).astype(np.float32)
    # no gradient step before learning_starts: the exported actor is the model's actor
    np.testing.assert_allclose(policy(obs), model.predict(obs, deterministic=True)[0], atol=1e-5)
    assert json.loads((tmp_path / "pol" / "hopper-medium-replay.json").read_text())["algorithm"] == "SAC"
    with pytest.raises(SystemExit):
        tb.main(["train", "--algo", "ppo", *args])
