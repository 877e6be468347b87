"""The one table of the paper's variants: what each pretrains, and how TD3BC trains on it.

The zoo YAML files (``sb3_bisim/zoo_configs``), the sweep (``benchmarks/sweep.py``), the demo and the command line
read their settings from here (a test checks the YAML against this table).

A variant's ``pretrain`` holds keyword arguments of :func:`sb3_bisim.pretrain_encoder` (None: TD3BC on raw states),
without ``steps`` (a protocol's choice); ``td3bc`` holds keyword arguments of :class:`sb3_bisim.TD3BC`;
``backend`` is ``"sb3_bisim"`` or ``"d3rlpy"`` (d3rlpy's TD3PlusBC, run by the sweep in its own environment).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any


@dataclasses.dataclass(frozen=True)
class Variant:
    """One variant of the comparison.

    :param name: its key in :data:`VARIANTS`
    :param description: one line for tables and ``--help``
    :param pretrain: keyword arguments of ``pretrain_encoder`` (None: raw states)
    :param td3bc: keyword arguments of ``TD3BC`` that differ from its defaults
    :param backend: ``"sb3_bisim"`` or ``"d3rlpy"``
    """

    name: str
    description: str
    pretrain: dict[str, Any] | None = None
    td3bc: dict[str, Any] = dataclasses.field(default_factory=dict)
    backend: str = "sb3_bisim"

    def as_dict(self) -> dict[str, Any]:
        """The settings as plain JSON-able values (for run records)."""
        return {"backend": self.backend, "pretrain": None if self.pretrain is None else dict(self.pretrain),
                "td3bc": dict(self.td3bc)}


_SIMSR_RS = {"objective": "simsr", "expectile": 0.5, "reward_scaling": "minmax", "reward_scale": None}
# MICo with terminal masking: without it MICo bootstraps through the true terminal next states this package stores,
# which the authors' D4RL-style pipeline never saw, and diverges on hopper (benchmarks/mico_stability.py)
_MICO = {"objective": "mico", "expectile": 0.5, "reward_scaling": None, "reward_scale": 1.0, "terminal_mask": True}


def _table(*variants: Variant) -> MappingProxyType:
    return MappingProxyType({v.name: v for v in variants})


#: the main comparison (issue-level names; ``reward_scale`` None is c_r = 1 - gamma with RS)
VARIANTS: MappingProxyType = _table(
    Variant("td3bc", "TD3+BC on raw states (normalised with the dataset's mean and std)"),
    Variant("simsr", "SimSR without RS: raw rewards, c_r = 1, expectile 0.5",
            {"objective": "simsr", "expectile": 0.5, "reward_scaling": None, "reward_scale": 1.0}),
    Variant("simsr_rs", "SimSR + RS: min-max rewards, c_r = 1 - gamma, expectile 0.5", dict(_SIMSR_RS)),
    Variant("simsr_rs_ebs", "SimSR + RS + EBS (the paper's method), expectile 0.6; TD3BC on raw rewards",
            dict(_SIMSR_RS, expectile=0.6)),
    Variant("simsr_rs_ebs_paper", "SimSR + RS + EBS with TD3BC on the same min-max rewards (the paper's pipeline)",
            dict(_SIMSR_RS, expectile=0.6), {"reward_scaling": "minmax"}),
    Variant("mico", "MICo, expectile 0.5, no RS, terminal mask", dict(_MICO)),
    Variant("mico_ebs", "MICo + EBS, expectile 0.7, no RS (the paper excludes MICo + RS), terminal mask",
            dict(_MICO, expectile=0.7)),
    Variant("d3rlpy_td3bc", "d3rlpy's TD3PlusBC on raw states (a reference implementation)", backend="d3rlpy"),
)

#: the appendix's ablations: the expectile tau of SimSR + RS, and c_r with min-max rewards (expectile 0.5)
ABLATION_TAUS = (0.5, 0.55, 0.6, 0.65, 0.7)
ABLATION_REWARD_SCALES = (1.0, 0.1, 0.01, 0.001)
ABLATIONS: MappingProxyType = _table(
    *(Variant(f"simsr_rs_tau{tau:g}", f"SimSR + RS with expectile {tau:g}", dict(_SIMSR_RS, expectile=tau))
      for tau in ABLATION_TAUS),
    *(Variant(f"simsr_rs_cr{c:g}", f"SimSR with min-max rewards and c_r = {c:g}, expectile 0.5",
              dict(_SIMSR_RS, reward_scale=c)) for c in ABLATION_REWARD_SCALES),
)

#: the paper's representation baselines (its V-D4RL table) and SimSR / MICo with the authors' latent dynamics, on
#: states here; TD3BC trains on raw rewards as in the main variants. ``mico_dyn`` keeps the main MICo's terminal
#: mask and EBS (the paper's table pairs MICo + dynamics with EBS); ``simsr_full`` is ``simsr_rs_ebs`` + dynamics
REPRESENTATION_BASELINES: MappingProxyType = _table(
    Variant("curl", "CURL: contrastive between two RAS augmentations of a state, bilinear W, EMA key encoder",
            {"objective": "curl"}),
    Variant("driml", "DRIML: InfoNCE between (phi(s_t), a_t) and phi(s_t+1) through score networks",
            {"objective": "driml"}),
    Variant("homer", "HOMER: real vs. fake (s, a, s') classifier, s' through a 32-state Gumbel bottleneck",
            {"objective": "homer"}),
    Variant("inverse", "inverse model (ICM): predict a_t from phi(s_t), phi(s_t+1)", {"objective": "inverse"}),
    Variant("simsr_full", "SimSR + RS + EBS with the latent dynamics ensemble (SimSR_full)",
            dict(_SIMSR_RS, expectile=0.6, latent_dynamics=True)),
    Variant("mico_dyn", "MICo + EBS with the latent dynamics ensemble, expectile 0.7, no RS, terminal mask",
            dict(_MICO, expectile=0.7, latent_dynamics=True)),
    # not the authors': mico_dyn bootstrapping through the drawn member's mean (mico_dyn diverged on walker2d-medium)
    Variant("mico_dyn_mean", "mico_dyn with the dynamics member's mean mu as the next latent, not a sample (not the "
            "authors')", dict(_MICO, expectile=0.7, latent_dynamics=True, dynamics_target="mean")),
)

#: not the paper's: the main MICo and SimSR variants with TD3BC on the frozen features normalised with their dataset
#: mean and std (``TD3BC(normalize_features=True)``), as TD3+BC normalises raw states; the same pretraining as the
#: variant without ``_norm``. MICo's raw features are a large common offset with little spread (README, findings)
FEATURE_NORMALIZED: MappingProxyType = _table(*(
    Variant(f"{name}_norm", f"{VARIANTS[name].description}; TD3BC on the features normalised with their dataset mean "
            "and std", dict(VARIANTS[name].pretrain), {**VARIANTS[name].td3bc, "normalize_features": True})
    for name in ("mico", "mico_ebs", "simsr_rs_ebs")))

#: not the paper's: a control for the frozen-encoder pipeline. ``random_encoder`` is ``simsr_rs_ebs``'s encoder at
#: its initial weights (the same seed draws the same weights), frozen: its pretraining runs at learning rate 0, so
#: the weights never move and its diagnostics are those of the initialisation. TD3BC on it against ``simsr_rs_ebs``
#: is what the bisimulation objective adds over a random frozen projection of the normalised state
CONTROLS: MappingProxyType = _table(
    Variant("random_encoder", "the initial (untrained) weights of simsr_rs_ebs's encoder, frozen (pretraining at "
            "learning rate 0); not the paper's", dict(_SIMSR_RS, expectile=0.6, learning_rate=0.0)),
)

#: every variant by name
ALL_VARIANTS: MappingProxyType = MappingProxyType({**VARIANTS, **ABLATIONS, **REPRESENTATION_BASELINES,
                                                   **FEATURE_NORMALIZED, **CONTROLS})


def canonical_settings(settings: Mapping[str, Any]) -> dict[str, Any]:
    """A variant's settings (:meth:`Variant.as_dict`, or as a run record stores them) with a ``reward_scale`` of None
    written as the c_r it gives, so that two variants that train alike compare equal: ``1 - gamma`` with reward
    scaling (RS), 1 without (:func:`sb3_bisim.pretrain_encoder`). ``simsr_rs_cr0.01`` is then ``simsr_rs_tau0.5``
    (and ``simsr_rs``), whose None gives 1 - 0.99; the pretraining is the same bit for bit, since c_r enters the loss
    as a float32 factor (``tests/test_pretrain.py``). Settings without an explicit ``reward_scaling`` are left as
    they are (its default depends on the objective)."""
    out = json.loads(json.dumps(dict(settings)))
    pretrain = out.get("pretrain")
    if isinstance(pretrain, dict) and "reward_scaling" in pretrain and pretrain.get("reward_scale", None) is None:
        gamma = pretrain.get("gamma", 0.99)
        pretrain["reward_scale"] = round(1.0 - gamma, 12) if pretrain["reward_scaling"] else 1.0
    return out


def same_settings(name: str, table: Mapping[str, Variant] = ALL_VARIANTS) -> list[str]:
    """``name`` and, after it, the variants of ``table`` that train alike (equal :func:`canonical_settings`), e.g.
    ``same_settings("simsr_rs_tau0.6") == ["simsr_rs_tau0.6", "simsr_rs_ebs"]``; ``[name]`` for a name not in it."""
    if name not in table:
        return [name]
    settings = canonical_settings(table[name].as_dict())
    return [name, *(v for v, variant in table.items() if v != name and canonical_settings(variant.as_dict()) == settings)]


def get_variant(name: str) -> Variant:
    """The variant called ``name``; ``ValueError`` listing the names when there is none."""
    try:
        return ALL_VARIANTS[name]
    except KeyError:
        raise ValueError(f"variant: expected one of {', '.join(ALL_VARIANTS)}, got {name!r}") from None


#: V-D4RL's DrQ+BC configuration (keyword arguments of ``sb3_bisim.drqbc.DrQBC``; ``zoo_configs/drqbc.yml``)
DRQBC_PRESET: MappingProxyType = MappingProxyType(dict(
    learning_rate=3e-4, batch_size=256, gamma=0.99, tau=0.01, alpha=2.5, policy_delay=1, n_step=3, trunk_dim=50,
    augmentation="random_shift", augmentation_pad=4, std_schedule=(1.0, 0.1, 250_000), std_clip=0.3,
    policy_kwargs=dict(net_arch=[1024, 1024]),
))
#: the paper's pixel table in this package's MuJoCo-pixel form: DrQ+BC on raw pixels, and on frozen encoders
#: pretrained with SimSR + RS + EBS, with MICo + EBS + latent dynamics and with the four representation baselines
#: (``pretrain``: keyword arguments of ``sb3_bisim.bisim.pixel_pretrain.pretrain_pixel_encoder``; ``td3bc``: of
#: ``DrQBC``; backend ``"drqbc"``)
PIXEL_VARIANTS: MappingProxyType = _table(
    Variant("drqbc", "DrQ+BC on raw pixels (V-D4RL's configuration)", None, dict(DRQBC_PRESET), backend="drqbc"),
    Variant("drqbc_simsr_rs_ebs", "DrQ+BC on a frozen SimSR + RS + EBS image encoder (expectile 0.6)",
            {"objective": "simsr", "expectile": 0.6, "reward_scaling": "minmax", "reward_scale": None},
            dict(DRQBC_PRESET), backend="drqbc"),
    Variant("drqbc_mico_ebs_dyn", "DrQ+BC on a frozen MICo + EBS image encoder with latent dynamics (expectile 0.7)",
            {"objective": "mico", "expectile": 0.7, "reward_scaling": None, "reward_scale": 1.0, "terminal_mask": True,
             "latent_dynamics": True}, dict(DRQBC_PRESET), backend="drqbc"),
    Variant("drqbc_curl", "DrQ+BC on a frozen CURL image encoder (two random shifts, bilinear W, EMA key encoder)",
            {"objective": "curl"}, dict(DRQBC_PRESET), backend="drqbc"),
    Variant("drqbc_driml", "DrQ+BC on a frozen DRIML image encoder (InfoNCE of (s_t, a_t) against s_t+1)",
            {"objective": "driml"}, dict(DRQBC_PRESET), backend="drqbc"),
    Variant("drqbc_homer", "DrQ+BC on a frozen HOMER image encoder (real vs. fake transitions, 32-state bottleneck)",
            {"objective": "homer"}, dict(DRQBC_PRESET), backend="drqbc"),
    Variant("drqbc_inverse", "DrQ+BC on a frozen inverse-model (ICM) image encoder", {"objective": "inverse"},
            dict(DRQBC_PRESET), backend="drqbc"),
)
