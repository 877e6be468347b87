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
    get_variant,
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
