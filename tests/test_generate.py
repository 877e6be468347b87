"""Generated v5 datasets: registry, make_dataset, determinism, errors, the ``sb3-bisim datasets`` CLI."""

from __future__ import annotations

import hashlib
import pathlib
import platform

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch as th

from sb3_bisim.cli import main
from sb3_bisim.data import episode_log as el
from sb3_bisim.data import loading, registry
from sb3_bisim.data.actor_file import export_actor, random_actor
from sb3_bisim.data.dataset import ARRAY_KEYS
from sb3_bisim.data.generate import PolicyFileError, arrays_hash, load_policy, make_dataset
from sb3_bisim.data.loading import load_dataset

th.set_num_threads(1)


def _write_random_policy(path: pathlib.Path, env_id: str, level: str, seed: int) -> None:
    """A tiny randomly initialised TD3 actor, exported like a trained one."""
    from stable_baselines3 import TD3

    model = TD3("MlpPolicy", env_id, policy_kwargs=dict(net_arch=[16, 16]), seed=seed, device="cpu")
    export_actor(model, path, dict(env_id=env_id, level=level, step=0, eval_normalized_score=0.0))


@pytest.fixture(scope="module")
def policies(tmp_path_factory) -> pathlib.Path:
    """A policy folder with random hopper medium/expert actors and a short medium-replay log."""
    folder = tmp_path_factory.mktemp("policies")
    _write_random_policy(folder / "hopper-medium.pt", "Hopper-v5", "medium", 1)
    _write_random_policy(folder / "hopper-expert.pt", "Hopper-v5", "expert", 2)
    rec = el.EpisodeRecorder(gym.make("Hopper-v5"))
    rng = np.random.default_rng(0)
    rec.reset(seed=0)
    for _ in range(400):
        _, _, term, trunc, _ = rec.step(rng.uniform(-1, 1, 3))
        if term or trunc:
            rec.reset()
    rec.close_episode(cut=True)
    log = el.episodes_to_arrays(rec.pop_finished(), 6, 6, 3)
    el.save_episode_log(folder / "hopper-medium-replay.npz", log)
    return folder


@pytest.fixture(autouse=True)
def _isolated(tmp_path, monkeypatch, policies) -> None:
    monkeypatch.setenv("SB3_BISIM_DATA", str(tmp_path / "cache"))
    monkeypatch.setenv("SB3_BISIM_POLICY_DIR", str(policies))
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))


def _digest(path: pathlib.Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _arrays(dataset) -> dict[str, np.ndarray]:
    return {k: getattr(dataset, k) for k in ARRAY_KEYS} | {f"infos/{k}": v for k, v in dataset.infos.items()}


# --------------------------------------------------------------------------- registry
def test_every_id_resolves() -> None:
    ids = registry.dataset_ids()
    assert len(ids) == 15 + 9  # five levels of the mean recipe, the three policy levels of the sampled one
    assert registry.get_spec("hopper-medium-expert-sampled-v5").policy_files == (
        "hopper-medium-sampled.pt", "hopper-expert-sampled.pt")
    assert registry.get_spec("halfcheetah-expert-sampled-v5").policy_files == ("halfcheetah-expert.pt",)  # TD3: noise
    for env in ("halfcheetah", "hopper", "walker2d"):
        for level in registry.LEVELS:
            spec = registry.get_spec(f"{env}-{level}-v5")
            assert spec.env_id == registry.ENVS[env] and spec.level == level
            gym.spec(spec.env_id)  # a registered Gymnasium id
    assert registry.get_spec("hopper-medium-expert-v5").policy_files == ("hopper-medium.pt", "hopper-expert.pt")
    assert registry.get_spec("walker2d-random-v5").policy_files == ()
    assert registry.get_spec("hopper-medium-expert-v5").default_size == 2_000_000


def test_resolve_dataset_id(tmp_path) -> None:
    assert loading.resolve_dataset_id("mujoco/hopper/medium-v0") is None
    assert loading.resolve_dataset_id("some_file.hdf5") is None
    for bad in ("hopper-medium-v4", "hopper-mediun-v5", "walker2d-expert"):
        with pytest.raises(ValueError, match="valid ids: halfcheetah-random-v5"):
            loading.resolve_dataset_id(bad)
    assert registry.data_dir() == tmp_path / "cache"
    # made on first use into the cache, reused afterwards (the cached file is not rewritten)
    cached = registry.cached_path("hopper-random-v5")
    make_dataset("hopper-random-v5", size=300, out=cached, progress_bar=False)
    digest = _digest(cached)
    assert loading.resolve_dataset_id("hopper-random-v5") == cached
    assert _digest(cached) == digest
    data = load_dataset("hopper-random-v5")
    assert len(data) == 300 and data.env_id == "Hopper-v5"


def test_load_dataset_makes_a_missing_id_on_first_use(monkeypatch) -> None:
    import dataclasses

    spec = dataclasses.replace(registry.DATASETS["hopper-medium-v5"], default_size=120)
    monkeypatch.setitem(registry.DATASETS, "hopper-medium-v5", spec)
    cached = registry.cached_path("hopper-medium-v5")
    assert not cached.exists()
    data = load_dataset("hopper-medium-v5")
    assert cached.is_file() and len(data) == 120 and data.metadata["level"] == "medium"
    # what the bytes depend on besides the inputs: the simulator's and the libraries' versions
    assert data.metadata["versions"] == {"mujoco": mujoco.__version__, "gymnasium": gym.__version__,
                                         "numpy": np.__version__, "torch": th.__version__, "machine": platform.machine()}
    mtime = cached.stat().st_mtime_ns
    assert len(load_dataset("hopper-medium-v5")) == 120
    assert cached.stat().st_mtime_ns == mtime  # reused, not regenerated


def test_cached_dataset_of_an_older_policy_is_made_again(monkeypatch, tmp_path) -> None:
    import dataclasses
    import shutil

    policies = tmp_path / "policies"
    policies.mkdir()
    for name in ("hopper-medium.pt", "hopper-medium.json", "hopper-expert.pt", "hopper-expert.json"):
        shutil.copy(registry.PACKAGE_POLICY_DIR / name, policies / name)
    monkeypatch.setenv("SB3_BISIM_POLICY_DIR", str(policies))
    spec = dataclasses.replace(registry.DATASETS["hopper-medium-v5"], default_size=100)
    monkeypatch.setitem(registry.DATASETS, "hopper-medium-v5", spec)
    cached = registry.cached_path("hopper-medium-v5")
    first = load_dataset("hopper-medium-v5")
    assert registry.stale_reason("hopper-medium-v5", cached) is None
    old_digest = _digest(cached)
    # the package now ships another medium policy: the cache is out of date, made again, the old file kept
    shutil.copy(policies / "hopper-expert.pt", policies / "hopper-medium.pt")
    assert "hopper-medium.pt" in registry.stale_reason("hopper-medium-v5", cached)
    with pytest.warns(UserWarning, match="made again from the bundled policy"):
        second = load_dataset("hopper-medium-v5")
    kept = [f for f in cached.parent.iterdir() if ".stale-" in f.name]
    assert len(kept) == 1 and _digest(kept[0]) == old_digest
    assert registry.stale_reason("hopper-medium-v5", cached) is None
    assert not np.array_equal(first.actions, second.actions)


def test_unknown_id_lists_valid_ids(tmp_path) -> None:
    with pytest.raises(ValueError, match="hopper-medium-v5") as info:
        make_dataset("hopper-medium-v2", size=10, out=tmp_path / "x.hdf5")
    assert "valid ids" in str(info.value)
    assert not (tmp_path / "x.hdf5").exists()


# --------------------------------------------------------------------------- make
@pytest.mark.parametrize("level", ["random", "medium", "medium-replay", "medium-expert", "expert"])
def test_make_writes_a_valid_dataset(tmp_path, level: str) -> None:
    dataset_id = f"hopper-{level}-v5"
    path = make_dataset(dataset_id, size=250, out=tmp_path / "d.hdf5", progress_bar=False)
    data = load_dataset(path, env="Hopper-v5")
    assert len(data) == 250
    assert data.env_id == "Hopper-v5" and data.ref_min_score == pytest.approx(-20.272305)
    meta = data.metadata
    assert meta["dataset_id"] == dataset_id and meta["level"] == level and meta["seed"] == 0 and meta["size"] == 250
    assert meta["sb3_bisim_version"] and meta["policy"]
    # episodes are contiguous and end with a terminal or a timeout
    ends = data.terminals | data.timeouts
    assert ends[-1]
    chain = np.all(data.next_observations[:-1] == data.observations[1:], axis=1)
    assert np.all(chain | ends[:-1])
    # qpos / qvel put MuJoCo back into the stored state
    env = gym.make("Hopper-v5")
    env.reset(seed=0)
    for i in (0, 17, 249):
        env.unwrapped.set_state(data.infos["qpos"][i], data.infos["qvel"][i])
        np.testing.assert_allclose(env.unwrapped._get_obs(), data.observations[i], atol=1e-5)


def test_policy_drives_the_actions(tmp_path, policies) -> None:
    path = make_dataset("hopper-medium-v5", size=100, out=tmp_path / "m.hdf5", progress_bar=False)
    data = load_dataset(path)
    policy = load_policy(policies / "hopper-medium.pt")
    np.testing.assert_allclose(data.actions, policy(data.observations), atol=1e-5)
    both = load_dataset(make_dataset("hopper-medium-expert-v5", size=100, out=tmp_path / "me.hdf5", progress_bar=False))
    expert = load_policy(policies / "hopper-expert.pt")
    np.testing.assert_allclose(both.actions[:50], policy(both.observations[:50]), atol=1e-5)
    np.testing.assert_allclose(both.actions[50:], expert(both.observations[50:]), atol=1e-5)
    assert both.metadata["parts"] == {"medium": 50, "expert": 50}


def test_medium_replay_is_the_log(tmp_path, policies) -> None:
    log = el.load_episode_log(policies / "hopper-medium-replay.npz")
    data = load_dataset(make_dataset("hopper-medium-replay-v5", out=tmp_path / "mr.hdf5", progress_bar=False))
    assert len(data) == log["lengths"].sum() == 400
    np.testing.assert_allclose(data.rewards, log["rewards"], rtol=1e-6)
    np.testing.assert_array_equal(data.actions, el.dequantize_actions(log["actions"]))


def test_size_and_seed_and_determinism(tmp_path) -> None:
    a = load_dataset(make_dataset("hopper-medium-v5", size=200, seed=3, out=tmp_path / "a.hdf5", progress_bar=False))
    b = load_dataset(make_dataset("hopper-medium-v5", size=200, seed=3, out=tmp_path / "b.hdf5", progress_bar=False))
    c = load_dataset(make_dataset("hopper-medium-v5", size=200, seed=4, out=tmp_path / "c.hdf5", progress_bar=False))
    r = load_dataset(make_dataset("hopper-random-v5", size=321, seed=3, out=tmp_path / "r.hdf5", progress_bar=False))
    assert len(a) == 200 and len(r) == 321 and a.metadata["seed"] == 3
    assert arrays_hash(_arrays(a)) == arrays_hash(_arrays(b))
    assert arrays_hash(_arrays(a)) != arrays_hash(_arrays(c))
    r2 = load_dataset(make_dataset("hopper-random-v5", size=321, seed=3, out=tmp_path / "r2.hdf5", progress_bar=False))
    assert arrays_hash(_arrays(r)) == arrays_hash(_arrays(r2))


# Recorded on x86_64 with numpy 2.4.6, torch 2.13 and mujoco 4.0.1 (by make_dataset("hopper-random-v5", size=321,
# seed=3) and arrays_hash, as below): a change of seeding, of the random actor, of the rollout or of the file layout
# changes these. The actions are the seeded actor's outputs on MuJoCo's states, so both depend on MuJoCo's build
# (and float32 matmul on the CPU); the platform-independent check is the next test.
GOLDEN_RANDOM = {("4.0.1", "x86_64"): dict(
    actions="c67cb96ce48a6ca26c4fd70a982387f501e08f6b96524b4d374c57eab7884c14",
    arrays="d6285484f8e9212681f3b667998332b14e8232c13bab5162882d8b5d16745fa5",
)}


def test_random_level_matches_its_recorded_hash(tmp_path) -> None:
    import platform

    import mujoco

    d = load_dataset(make_dataset("hopper-random-v5", size=321, seed=3, out=tmp_path / "r.hdf5", progress_bar=False))
    golden = GOLDEN_RANDOM.get((mujoco.__version__, platform.machine()))
    if golden is None:
        pytest.skip(f"no recorded hash for mujoco {mujoco.__version__} on {platform.machine()}")
    assert arrays_hash({"actions": d.actions}) == golden["actions"]
    assert arrays_hash(_arrays(d)) == golden["arrays"]


@pytest.mark.parametrize("seed", [0, 3])
def test_random_level_is_a_seeded_random_actor_not_uniform_actions(tmp_path, seed: int) -> None:
    # D4RL's random level: a randomly initialised actor of the behaviour architecture, derived from the seed
    d = load_dataset(make_dataset("hopper-random-v5", size=400, seed=seed, out=tmp_path / "r.hdf5", progress_bar=False))
    actor = random_actor(11, 3, seed=seed)
    np.testing.assert_allclose(d.actions, actor(d.observations), atol=1e-6)  # a function of the state: no noise
    other = random_actor(11, 3, seed=seed + 1)
    assert not np.allclose(d.actions, other(d.observations), atol=1e-3)
    assert d.metadata["policy"]["init_seed"] == seed and d.metadata["algorithm"] == "random"


def test_progress_bar_counts_up_to_the_size(monkeypatch) -> None:
    import tqdm.auto

    from sb3_bisim.data import generate
    from sb3_bisim.data.generate import rollout

    bars = []

    class Recording(tqdm.auto.tqdm):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            bars.append(self)

    monkeypatch.setattr(generate, "tqdm", Recording)  # the name generate.py imported
    out = rollout("Hopper-v5", None, size=150, seed=0, num_envs=4, progress_bar=True)
    # four envs finish whole episodes past 150 transitions; the bar still stops at the size
    assert len(out["rewards"]) == 150 and bars[0].total == 150 and bars[0].n == 150


def test_minari_export_reads_back(tmp_path) -> None:
    path = make_dataset("hopper-random-v5", size=300, format="minari", progress_bar=False)
    assert path == tmp_path / "minari" / "sb3-bisim" / "hopper" / "random-n300-s0-v5"
    ours = load_dataset(path)
    d4rl = load_dataset(make_dataset("hopper-random-v5", size=300, out=tmp_path / "r.hdf5", progress_bar=False))
    assert len(ours) == 300 and ours.ref_max_score == pytest.approx(3234.3)
    np.testing.assert_array_equal(ours.actions, d4rl.actions)
    np.testing.assert_array_equal(ours.rewards, d4rl.rewards)
    minari = pytest.importorskip("minari")
    ds = minari.load_dataset("sb3-bisim/hopper/random-n300-s0-v5")
    assert ds.total_steps == 300


# --------------------------------------------------------------------------- errors leave files untouched
def test_existing_output_needs_force(tmp_path) -> None:
    out = make_dataset("hopper-random-v5", size=100, out=tmp_path / "r.hdf5", progress_bar=False)
    digest = _digest(out)
    with pytest.raises(FileExistsError, match=r"r\.hdf5"):
        make_dataset("hopper-random-v5", size=200, out=out, progress_bar=False)
    assert _digest(out) == digest
    make_dataset("hopper-random-v5", size=200, out=out, force=True, progress_bar=False)
    assert len(load_dataset(out)) == 200


def test_missing_or_corrupt_policy(tmp_path, monkeypatch, policies) -> None:
    folder = tmp_path / "pol"
    folder.mkdir()
    monkeypatch.setenv("SB3_BISIM_POLICY_DIR", str(folder))
    out = make_dataset("hopper-random-v5", size=100, out=tmp_path / "keep.hdf5", progress_bar=False)
    digest = _digest(out)
    with pytest.raises(PolicyFileError, match=r"hopper-medium\.pt"):
        make_dataset("hopper-medium-v5", size=100, out=out, force=True, progress_bar=False)
    (folder / "hopper-expert.pt").write_bytes(b"\x00garbage" * 10)
    with pytest.raises(PolicyFileError, match=r"hopper-expert\.pt: corrupt"):
        make_dataset("hopper-expert-v5", size=100, out=out, force=True, progress_bar=False)
    (folder / "hopper-medium-replay.npz").write_bytes(b"PK\x03\x04broken")
    with pytest.raises(PolicyFileError, match=r"hopper-medium-replay\.npz"):
        make_dataset("hopper-medium-replay-v5", out=out, force=True, progress_bar=False)
    # a policy for another env does not fit
    (folder / "hopper-medium.pt").write_bytes((policies / "hopper-medium.pt").read_bytes())
    _write_random_policy(folder / "hopper-medium.pt", "HalfCheetah-v5", "medium", 0)
    with pytest.raises(PolicyFileError, match="17 -> 6"):
        make_dataset("hopper-medium-v5", size=100, out=out, force=True, progress_bar=False)
    assert _digest(out) == digest
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_file()) == ["keep.hdf5"]  # no temp files left


# --------------------------------------------------------------------------- CLI
def test_cli_make_info_list(tmp_path, capsys) -> None:
    assert main(["datasets", "make", "hopper-medium-v5", "--size", "150", "--seed", "1", "--out", str(tmp_path),
                 "--no-progress"]) == 0
    path = tmp_path / "hopper-medium-v5.hdf5"
    assert capsys.readouterr().out.strip() == str(path)
    assert len(load_dataset(path)) == 150
    assert main(["datasets", "info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "transitions:      150" in out and "normalised score" in out and '"seed": 1' in out
    assert main(["datasets", "list"]) == 0
    out = capsys.readouterr().out
    table = out.split("\n\n")[0].splitlines()  # the table, then the recipes' descriptions
    listed = [line.split()[0] for line in table[1:]]
    assert listed == registry.dataset_ids()
    assert table[7].split()[3:5] == ["mean", "yes"]  # hopper-medium-v5: the mean recipe, its policy file exists
    sampled = next(line for line in table if line.startswith("hopper-expert-sampled-v5")).split()
    assert sampled[3] == "sampled" and "recipes: mean:" in out
    pixels = out.split("\n\n")[2].splitlines()  # the pixel ids, after the recipes
    assert [line.split()[0] for line in pixels[1:]] == list(registry.PIXEL_DATASETS)
    assert pixels[1].split()[1:3] == ["halfcheetah-random-v5", "32"]


@pytest.mark.parametrize("argv, message", [
    (["datasets", "make", "hopper-medium-v4"], "unknown dataset id"),
    (["datasets", "make", "hopper-random-v5", "--size", "0"], "--size"),
    (["datasets", "make", "hopper-random-v5", "--format", "parquet"], "invalid choice"),
    (["datasets", "info", "/nonexistent/file.hdf5"], "no such file"),
    (["datasets"], "required"),
])
def test_cli_bad_input_exit_2(capsys, argv: list[str], message: str) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "Traceback" not in err
    assert len(err.splitlines()) == 1


def test_cli_existing_output_exit_2(tmp_path, capsys) -> None:
    out = tmp_path / "r.hdf5"
    assert main(["datasets", "make", "hopper-random-v5", "--size", "50", "--out", str(out), "--no-progress"]) == 0
    digest = _digest(out)
    assert main(["datasets", "make", "hopper-random-v5", "--size", "60", "--out", str(out), "--no-progress"]) == 2
    assert "already exists" in capsys.readouterr().err
    assert _digest(out) == digest
