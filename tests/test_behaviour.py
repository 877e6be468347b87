"""Behaviour-policy training: exact episode logs, replay, checkpoints and resume, policy export."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_bisim.data import behaviour as bh
from sb3_bisim.data.generate import load_policy

th.set_num_threads(1)


def _record_random_episodes(env_id: str, n_steps: int, seed: int = 0) -> tuple[bh.EpisodeRecorder, list[np.ndarray]]:
    """Step a recorder with random actions; return it and the observations seen (per step, before acting)."""
    rec = bh.EpisodeRecorder(gym.make(env_id))
    rng = np.random.default_rng(seed)
    obs, _ = rec.reset(seed=seed)
    seen = []
    for _ in range(n_steps):
        seen.append(obs)
        obs, _, terminated, truncated, _ = rec.step(rng.uniform(-1, 1, rec.action_space.shape))
        if terminated or truncated:
            obs, _ = rec.reset()
    return rec, seen


def test_quantisation_round_trip() -> None:
    a = np.array([-1.5, -1.0, -0.3333, 0.0, 0.5, 1.0, 2.0])
    codes = bh.quantize_actions(a)
    assert codes.dtype == np.int16
    back = bh.dequantize_actions(codes)
    assert back.dtype == np.float32
    np.testing.assert_allclose(back, np.clip(a, -1, 1), atol=1 / 32767)
    assert back[0] == -1.0 and back[-1] == 1.0


@pytest.mark.parametrize("env_id", ["Hopper-v5", "HalfCheetah-v5"])
def test_replay_reproduces_logged_episode(env_id: str) -> None:
    rec, seen = _record_random_episodes(env_id, 300)
    # close the episode in progress as a cut one, as a checkpoint does
    rec._close(cut=True)
    episodes = rec.pop_finished()
    base = rec.unwrapped
    log = bh.episodes_to_arrays(episodes, base.model.nq, base.model.nv, rec.action_space.shape[0])
    assert log["lengths"].sum() == 300
    assert np.array_equal(log["start_steps"], np.concatenate([[0], np.cumsum(log["lengths"])[:-1]]))
    out = bh.replay_episode_log(env_id, log, check_rewards=False)
    np.testing.assert_allclose(out["rewards"], log["rewards"], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(out["observations"], np.asarray(seen), atol=1e-9)
    # terminals where the recorded episodes terminated; the cut one ends with a timeout
    ends = np.cumsum(log["lengths"]) - 1
    assert np.array_equal(out["terminals"][ends], log["terminated"])
    assert out["timeouts"][ends[-1]]
    assert out["terminals"].sum() + out["timeouts"].sum() == len(log["lengths"])


def test_replay_detects_a_tampered_log() -> None:
    rec, _ = _record_random_episodes("Hopper-v5", 100)
    rec._close(cut=True)
    base = rec.unwrapped
    log = bh.episodes_to_arrays(rec.pop_finished(), base.model.nq, base.model.nv, 3)
    log["rewards"][5] += 0.1
    with pytest.raises(RuntimeError, match="row 5"):
        bh.replay_episode_log("Hopper-v5", log)


def test_load_episode_log_cuts_at_max_step(tmp_path) -> None:
    rec, _ = _record_random_episodes("Hopper-v5", 200)
    rec._close(cut=True)
    base = rec.unwrapped
    log = bh.episodes_to_arrays(rec.pop_finished(), base.model.nq, base.model.nv, 3)
    bh._save_npz(tmp_path / "ep_000000000.npz", log)
    cut = bh.load_episode_log(tmp_path, max_step=int(log["lengths"][0]) + 3)
    assert cut["lengths"].sum() == log["lengths"][0] + 3
    assert len(cut["actions"]) == len(cut["rewards"]) == log["lengths"][0] + 3
    assert cut["cut"][-1] and not cut["terminated"][-1]
    np.testing.assert_array_equal(cut["actions"], log["actions"][: len(cut["actions"])])
    (tmp_path / "ep_000000999.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match=r"ep_000000999\.npz"):
        bh.load_episode_log(tmp_path)


def test_train_checkpoint_resume_and_export(tmp_path, monkeypatch) -> None:
    monkeypatch.setitem(bh.MEDIUM_TARGET, "hopper", -1e9)  # any evaluation counts as medium
    out, pol = tmp_path / "runs", tmp_path / "policies"
    run = bh.BehaviourRun("hopper", out / "hopper", buffer_size=2000, eval_freq=200, eval_episodes=1, policy_dir=pol)
    run.setup()
    run.train_chunk(400)
    rb = run.model.replay_buffer
    obs_before, act_before = rb.observations[:400].copy(), rb.actions[:400].copy()
    state = json.loads((out / "hopper" / "state.json").read_text())
    assert state["steps"] == 400 and [e["step"] for e in state["evals"]] == [200, 400]
    assert state["medium"]["step"] == 200
    for name in ("hopper-medium.pt", "hopper-medium.json", "hopper-expert.pt", "hopper-medium-replay.npz"):
        assert (pol / name).is_file(), name
    replay_log = bh.load_episode_log(pol / "hopper-medium-replay.npz")
    assert replay_log["lengths"].sum() == 200

    # the exported actor is the model's deterministic policy
    policy = load_policy(out / "hopper" / "best_actor.pt")
    obs = np.random.default_rng(0).normal(size=(5, 11)).astype(np.float32)
    expected, _ = run.model.predict(obs, deterministic=True)
    np.testing.assert_allclose(policy(obs), expected, atol=1e-5)

    # a new process: resume from the files, the buffer is rebuilt exactly from the episode log
    run2 = bh.BehaviourRun("hopper", out / "hopper", buffer_size=2000, eval_freq=200, eval_episodes=1, policy_dir=pol)
    assert run2.steps == 400
    run2.setup()
    rb2 = run2.model.replay_buffer
    assert run2.model.num_timesteps == 400 and rb2.size() == 400
    np.testing.assert_allclose(rb2.observations[:400], obs_before, atol=1e-6)
    np.testing.assert_allclose(rb2.actions[:400], act_before, atol=1 / 32767)
    run2.train_chunk(200)
    state = json.loads((out / "hopper" / "state.json").read_text())
    assert state["steps"] == 600 and state["medium"]["step"] == 200  # medium stays frozen
    assert bh.load_episode_log(out / "hopper" / "episodes")["lengths"].sum() + \
        bh.load_episode_log(out / "hopper" / "pending.npz")["lengths"].sum() == 600
    text = bh.status(out, pol)
    assert "hopper" in text and "600" in text and "medium" in text


def test_medium_replay_includes_the_episode_in_progress(tmp_path, monkeypatch) -> None:
    # HalfCheetah episodes last 1000 steps: the medium evaluation at the chunk end falls inside one
    monkeypatch.setitem(bh.MEDIUM_TARGET, "halfcheetah", -1e9)
    run = bh.BehaviourRun("halfcheetah", tmp_path / "hc", buffer_size=1000, eval_freq=150, eval_episodes=1,
                          policy_dir=tmp_path / "pol")
    run.setup()
    run.train_chunk(150)
    log = bh.load_episode_log(tmp_path / "pol" / "halfcheetah-medium-replay.npz")
    assert log["lengths"].tolist() == [150] and log["cut"].all()
    data = bh.replay_episode_log("HalfCheetah-v5", log)
    assert data["timeouts"][-1] and not data["terminals"].any()


def test_resume_refuses_inconsistent_log(tmp_path, monkeypatch) -> None:
    run = bh.BehaviourRun("hopper", tmp_path / "hopper", buffer_size=1000, eval_freq=100, eval_episodes=1,
                          policy_dir=tmp_path / "pol")
    run.setup()
    run.train_chunk(100)
    for f in (tmp_path / "hopper" / "episodes").glob("ep_*.npz"):
        f.unlink()
    (tmp_path / "hopper" / "pending.npz").unlink()
    run2 = bh.BehaviourRun("hopper", tmp_path / "hopper", buffer_size=1000, policy_dir=tmp_path / "pol")
    with pytest.raises(RuntimeError, match="episode log"):
        run2.setup()


def test_command_line_train_and_status(tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.setitem(bh.MEDIUM_TARGET, "hopper", -1e9)
    chunks: list[int] = []
    original = bh.BehaviourRun.train_chunk
    monkeypatch.setattr(bh.BehaviourRun, "train_chunk", lambda self, n: (chunks.append(n), original(self, n))[1])
    args = ["--out", str(tmp_path / "runs"), "--policy-dir", str(tmp_path / "pol")]
    assert bh.main(["train", "--envs", "hopper", "--total-steps", "500", "--chunk", "100", "--chunk-after-medium", "200",
                    "--eval-freq", "100", "--eval-episodes", "1", "--no-commit", *args]) == 0
    state = json.loads((tmp_path / "runs" / "hopper" / "state.json").read_text())
    # first chunk 100 steps (medium found at 100), then chunks of 200: checkpoints at 100, 300, 500
    assert state["steps"] == 500 and state["medium"]["step"] == 100 and chunks == [100, 200, 200]
    assert sorted(int(f.stem[3:]) for f in (tmp_path / "runs" / "hopper" / "episodes").glob("ep_*.npz"))[0] == 0
    capsys.readouterr()
    assert bh.main(["status", *args]) == 0
    out = capsys.readouterr().out
    assert "steps      500" in out and "medium-replay" in out and "not started" in out


def test_finalize_marks_the_expert_final_and_training_clears_it(tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.setitem(bh.MEDIUM_TARGET, "hopper", -1e9)
    args = ["--out", str(tmp_path / "runs"), "--policy-dir", str(tmp_path / "pol")]
    train = ["train", "--envs", "hopper", "--chunk", "100", "--chunk-after-medium", "100", "--eval-freq", "100",
             "--eval-episodes", "1", "--no-commit", *args]
    with pytest.raises(SystemExit):  # nothing trained yet: a clear error naming the state file
        bh.main(["finalize", "--envs", "hopper", "--no-commit", *args])
    assert "state.json: hopper has no medium and expert policy yet" in capsys.readouterr().err
    assert bh.main([*train[:3], "--total-steps", "200", *train[3:]]) == 0
    expert = tmp_path / "pol" / "hopper-expert"
    weights = expert.with_suffix(".pt").read_bytes()
    assert json.loads(expert.with_suffix(".json").read_text())["final"] is False
    assert bh.main(["finalize", "--envs", "hopper", "--no-commit", *args]) == 0
    meta = json.loads(expert.with_suffix(".json").read_text())
    state = json.loads((tmp_path / "runs" / "hopper" / "state.json").read_text())
    assert meta["final"] is True and state["final"] is True and state["steps"] == 200 and meta["trained_steps"] == 200
    assert expert.with_suffix(".pt").read_bytes() == weights  # the weights are unchanged
    assert f"hopper: final after 200 steps, expert {state['best']['normalized_score']:.1f}" in capsys.readouterr().out
    # training again: the expert may change, the mark is cleared
    assert bh.main([*train[:3], "--total-steps", "300", *train[3:]]) == 0
    assert json.loads(expert.with_suffix(".json").read_text())["final"] is False


def test_sac_run_resumes_and_exports(tmp_path, monkeypatch) -> None:
    monkeypatch.setitem(bh.MEDIUM_TARGET, "hopper", -1e9)
    args = ["--envs", "hopper", "--chunk", "100", "--eval-freq", "100", "--eval-episodes", "1", "--no-commit",
            "--out", str(tmp_path / "runs"), "--policy-dir", str(tmp_path / "pol")]
    assert bh.main(["train", "--total-steps", "100", "--algo", "td3", "hopper=sac", *args]) == 0
    state = json.loads((tmp_path / "runs" / "hopper" / "state.json").read_text())
    assert state["algorithm"] == "SAC"
    # resumed with --algo td3: the run keeps its own algorithm
    assert bh.main(["train", "--total-steps", "200", "--algo", "td3", *args]) == 0
    state = json.loads((tmp_path / "runs" / "hopper" / "state.json").read_text())
    assert state["algorithm"] == "SAC" and state["steps"] == 200
    from stable_baselines3 import SAC

    model = SAC.load(tmp_path / "runs" / "hopper" / "model.zip", device="cpu")
    policy = load_policy(tmp_path / "runs" / "hopper" / "best_actor.pt")
    obs = np.random.default_rng(1).normal(size=(4, 11)).astype(np.float32)
    # no gradient step before learning_starts: the exported actor is the model's actor
    np.testing.assert_allclose(policy(obs), model.predict(obs, deterministic=True)[0], atol=1e-5)
    assert json.loads((tmp_path / "pol" / "hopper-medium-replay.json").read_text())["algorithm"] == "SAC"
    with pytest.raises(SystemExit):
        bh.main(["train", "--algo", "ppo", *args])
