"""The one env table: short name -> Gymnasium id, D4RL reference scores and the behaviour policies' algorithm.

Every module that needs to know about the three MuJoCo envs (the dataset ids, the normalised score, the
behaviour-policy trainer, the benchmark sweep) reads this table.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym


@dataclass(frozen=True)
class EnvInfo:
    """What the package knows about one env.

    :param name: short name used in dataset ids (``hopper``)
    :param env_id: the Gymnasium id (``Hopper-v5``)
    :param ref_min_score: D4RL's return of a random policy (``REF_MIN_SCORE`` of d4rl's gym-mujoco infos)
    :param ref_max_score: D4RL's return of an expert policy (``REF_MAX_SCORE``)
    :param behaviour_algo: the SB3 algorithm the bundled behaviour policies were trained with
    """

    name: str
    env_id: str
    ref_min_score: float
    ref_max_score: float
    behaviour_algo: str

    @property
    def ref_scores(self) -> tuple[float, float]:
        """D4RL's (random, expert) reference returns."""
        return self.ref_min_score, self.ref_max_score


#: the envs, by short name
ENV_TABLE: dict[str, EnvInfo] = {
    "halfcheetah": EnvInfo("halfcheetah", "HalfCheetah-v5", -280.178953, 12135.0, "TD3"),
    "hopper": EnvInfo("hopper", "Hopper-v5", -20.272305, 3234.3, "SAC"),
    "walker2d": EnvInfo("walker2d", "Walker2d-v5", 1.629008, 4592.3, "SAC"),
}
#: short env names and their Gymnasium ids
ENVS: dict[str, str] = {name: info.env_id for name, info in ENV_TABLE.items()}
#: D4RL's reference returns (random, expert) by short name
REF_SCORES: dict[str, tuple[float, float]] = {name: info.ref_scores for name, info in ENV_TABLE.items()}


def env_info(env_id: str | None) -> EnvInfo | None:
    """The table entry of an env id such as ``Hopper-v5``, a short name, or a dataset id such as ``hopper-medium-v2``.

    :param env_id: the id or name (case-insensitive; a namespace such as ``mujoco/`` is ignored)
    :return: the entry, or None when the id names none of the envs
    """
    if not env_id:
        return None
    name = str(env_id).lower().split("/")[-1]
    for key, info in ENV_TABLE.items():
        if name.startswith(key):
            return info
    return None


def reference_scores(env_id: str | None) -> tuple[float, float] | None:
    """D4RL's (min, max) reference returns for an env id such as ``Hopper-v5`` or ``hopper-medium-v2``."""
    info = env_info(env_id)
    return None if info is None else info.ref_scores


def file_env_id_problem(env_id: str) -> str | None:
    """Why an env id read from a data or run file may not reach ``gym.make``, or None when it may.

    ``gym.make("module:Env-v0")`` imports ``module`` first, so an id from a file that names a module would run that
    module's code; only a registered id without a module part is accepted. An id the caller gives (the command line,
    code) may still name a module, as Gymnasium allows: this check is for ids that come from files.

    :param env_id: the id as the file stores it
    :return: what is wrong with it, in words, or None
    """
    if ":" in env_id:
        return f"a registered Gymnasium env id without a module part, got {env_id[:80]!r} (an id 'module:Env' " \
               "would import that module, running its code: name the module's env on the command line instead)"
    if env_id not in gym.registry:
        return (f"a registered Gymnasium env id (such as 'Hopper-v5'), got {env_id[:80]!r}, which is not registered "
                "(import the package that registers it before loading)")
    return None
