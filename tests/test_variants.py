"""The one variant table: every main variant has a zoo config (tests/test_zoo.py checks their settings agree), and
the table holds the paper's settings."""

from __future__ import annotations

from pathlib import Path

import pytest

from sb3_bisim.variants import (
    ABLATIONS,
    ALL_VARIANTS,
    CONTROLS,
    FEATURE_NORMALIZED,
    REPRESENTATION_BASELINES,
    VARIANTS,
    canonical_settings,
    get_variant,
    same_settings,
)

CONFIGS = Path(__file__).resolve().parent.parent / "sb3_bisim" / "zoo_configs"


def _variant_of(config: Path) -> str:
    return "td3bc" if config.stem == "td3bc" else config.stem.removeprefix("td3bc_")


def test_every_main_variant_of_the_package_has_a_zoo_config() -> None:
    configs = {_variant_of(c) for c in CONFIGS.glob("*.yml")}
    package = {name for name, v in VARIANTS.items() if v.backend == "sb3_bisim" and name != "simsr_rs_ebs_paper"}
    assert package <= configs, f"no zoo config for {sorted(package - configs)}"


def test_the_table_holds_the_papers_settings() -> None:
    assert VARIANTS["simsr_rs_ebs"].pretrain["expectile"] == 0.6 and VARIANTS["simsr_rs_ebs"].pretrain["reward_scaling"]
    assert VARIANTS["mico_ebs"].pretrain["expectile"] == 0.7 and VARIANTS["mico_ebs"].pretrain["reward_scaling"] is None
    assert VARIANTS["simsr"].pretrain["reward_scaling"] is None and VARIANTS["simsr"].pretrain["reward_scale"] == 1.0
    assert VARIANTS["simsr_rs_ebs_paper"].td3bc == {"reward_scaling": "minmax"} and not VARIANTS["simsr_rs_ebs"].td3bc
    assert {f"simsr_rs_tau{t}" for t in ("0.5", "0.55", "0.6", "0.65", "0.7")} <= set(ABLATIONS)
    assert set(ALL_VARIANTS) == (set(VARIANTS) | set(ABLATIONS) | set(REPRESENTATION_BASELINES) | set(FEATURE_NORMALIZED)
                                 | set(CONTROLS))
    # a _norm variant is its base variant's pretraining with TD3BC on the normalised features
    assert set(FEATURE_NORMALIZED) == {"mico_norm", "mico_ebs_norm", "simsr_rs_ebs_norm"}
    for name, variant in FEATURE_NORMALIZED.items():
        base = VARIANTS[name.removesuffix("_norm")]
        assert variant.pretrain == base.pretrain and variant.td3bc == {**base.td3bc, "normalize_features": True}
    with pytest.raises(ValueError, match="variant"):
        get_variant("dbc")


def test_variants_that_train_alike_are_found_under_each_name() -> None:
    # RS's default c_r is 1 - gamma = 0.01: simsr_rs, simsr_rs_tau0.5 and simsr_rs_cr0.01 are one run
    assert same_settings("simsr_rs_cr0.01") == ["simsr_rs_cr0.01", "simsr_rs", "simsr_rs_tau0.5"]
    assert same_settings("simsr_rs_tau0.6") == ["simsr_rs_tau0.6", "simsr_rs_ebs"]
    # c_r = 1 with min-max rewards is not SimSR without RS (raw rewards, c_r = 1); the _paper pipeline is its own
    assert same_settings("simsr_rs_cr1") == ["simsr_rs_cr1"] and same_settings("simsr") == ["simsr"]
    assert same_settings("simsr_rs_ebs_paper") == ["simsr_rs_ebs_paper"] and same_settings("dbc") == ["dbc"]
    settings = canonical_settings(ABLATIONS["simsr_rs_tau0.5"].as_dict())
    assert settings["pretrain"]["reward_scale"] == 0.01 and ABLATIONS["simsr_rs_tau0.5"].pretrain["reward_scale"] is None
    # without RS a None c_r is 1; an explicit value and settings without reward_scaling are kept
    assert canonical_settings({"pretrain": {"reward_scaling": None, "reward_scale": None}})["pretrain"]["reward_scale"] == 1
    assert canonical_settings({"pretrain": {"reward_scaling": "minmax", "reward_scale": None, "gamma": 0.9}})[
        "pretrain"]["reward_scale"] == 0.1
    assert canonical_settings({"pretrain": {"objective": "simsr"}}) == {"pretrain": {"objective": "simsr"}}
