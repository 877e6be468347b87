"""Does MICo pretraining diverge on a dataset, and does a slower target encoder or terminal masking prevent it?

The mini sweep found MICo (expectile 0.5 and 0.7, raw rewards) diverging on hopper-medium-v5: the residual
``target - prediction`` runs to about -7e4 (-1e7 with expectile 0.7) within 10k steps, the effective dimension falls
from 210 to 12 (4) and TD3BC on the encoder scores under 1, while on halfcheetah-medium-v5 it stays near 0.
This script pretrains MICo on one dataset under a few settings and prints, every ``--every`` steps, the fixed-batch
residual mean, the mean feature norm and the effective dimension (srank), so the cause can be read off:

- ``authors``: the sweep's settings (target EMA 0.05 per step, the authors' rate; no terminal masking);
- ``slow_target``: target EMA 0.005 per step (TD3's Polyak rate);
- ``terminal_mask``: the next-state term dropped for pairs touching a terminal transition (hopper's falls).

    python benchmarks/mico_stability.py [--dataset PATH_OR_ID] [--steps 10000] [--expectile 0.5] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch as th

from sb3_bisim import load_dataset, pretrain_encoder
from sb3_bisim.callbacks import BisimResidualCallback, EffectiveDimensionCallback

SETTINGS = {
    "authors": dict(target_update=0.05, terminal_mask=False),
    "slow_target": dict(target_update=0.005, terminal_mask=False),
    "terminal_mask": dict(target_update=0.05, terminal_mask=True),
}


class FeatureNorm(EffectiveDimensionCallback):
    """The effective-dimension callback, also keeping the mean L2 norm of the fixed batch's features."""

    def __init__(self, every: int) -> None:
        super().__init__(every=every, n_samples=2048)
        self.norms: list[tuple[int, float]] = []

    def evaluate(self) -> tuple[int, int]:
        out = super().evaluate()
        with th.no_grad():
            self.norms.append((self.num_timesteps, float(self._encoder(self._observations).norm(dim=1).mean())))
        return out


def run(dataset, name: str, steps: int, every: int, expectile: float, seed: int) -> dict:
    norm, residual = FeatureNorm(every), BisimResidualCallback(every)
    start = time.perf_counter()
    pretrain_encoder(dataset, objective="mico", expectile=expectile, reward_scaling=None, reward_scale=1.0, steps=steps,
                     batch_size=256, seed=seed, device="cpu", callback=[norm, residual], **SETTINGS[name])
    return {"setting": name, **SETTINGS[name], "expectile": expectile, "steps": [s for s, _ in norm.norms],
            "residual_mean": [v for _, v in residual.residual_means], "feature_norm": [v for _, v in norm.norms],
            "effective_dim": [v for _, v in norm.effective_dims], "wall_time_s": time.perf_counter() - start}


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default=str(_default_dataset()))
    parser.add_argument("--steps", type=int, default=10_000)
    parser.add_argument("--every", type=int, default=1000)
    parser.add_argument("--expectile", type=float, default=0.5)
    parser.add_argument("--settings", default=",".join(SETTINGS), help="comma-separated keys of SETTINGS")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", default=None, help="also write the rows to this file")
    args = parser.parse_args(argv)
    th.set_num_threads(args.threads)
    dataset = load_dataset(args.dataset)
    print(f"MICo on {args.dataset} ({len(dataset):,} transitions, {int(dataset.terminals.sum())} terminals), "
          f"expectile {args.expectile}, {args.steps:,} steps, batch 256")
    rows = []
    for name in args.settings.split(","):
        row = run(dataset, name, args.steps, args.every, args.expectile, args.seed)
        rows.append(row)
        print(f"\n{name}: target EMA {row['target_update']}, terminal mask {row['terminal_mask']} "
              f"({row['wall_time_s']:.0f} s)")
        print(f"{'step':>7} {'residual mean':>15} {'feature norm':>13} {'srank':>6}")
        for step, res, nrm, dim in zip(row["steps"], row["residual_mean"], row["feature_norm"], row["effective_dim"]):
            print(f"{step:>7} {res:>15.4g} {nrm:>13.4g} {dim:>6}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"dataset": args.dataset, "rows": rows}, f, indent=1)
    return rows


def _default_dataset():
    from sb3_bisim.data.generate import default_output

    return default_output("hopper-medium-v5", 200_000, 0)


if __name__ == "__main__":
    np.set_printoptions(precision=4)
    main()
