"""The sweep's report: a markdown table of final normalised scores and PNG plots, from the cells' JSON files.

Reads ``<results>/<protocol>/<dataset>/<variant>/seed<k>.json`` (written by ``benchmarks/sweep.py``) and writes
``<out>/report.md`` (default ``benchmarks/results/<protocol>/``):

- per dataset and variant, the mean +- standard error (``std(ddof=1) / sqrt(n)``) of the final normalised score over
  the seeds that finished;
- per variant, the IQM over all (dataset, seed) runs with its 95% stratified bootstrap interval (rliable's method,
  ``sb3_bisim.metrics.stratified_bootstrap_ci``; strata are datasets and every dataset needs the same number of
  runs, so each dataset contributes its first ``n`` seeds, ``n`` the smallest count among the variant's datasets);
- the paper's claims (``CLAIMS``) against paired differences of the final scores, with the rule stated;
- ``curves_<dataset>.png``: normalised score against TD3+BC steps, mean +- standard error over seeds, per variant;
- ``diagnostics_<dataset>.png``: effective dimension (srank) and bisimulation residual against pretraining steps,
  per pretraining variant.

    python benchmarks/report.py [--protocol mini] [--results benchmarks/results/sweep] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import sys
from collections import defaultdict
from typing import Any

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from sweep import RESULTS, VARIANTS  # noqa: E402  (the variants' order and the results root)

from sb3_bisim.metrics import iqm, stratified_bootstrap_ci  # noqa: E402


def load_results(results_root: str | os.PathLike, protocol: str) -> list[dict[str, Any]]:
    """Every finished cell's record of a protocol (``seed<k>.json``; failure records are left out).

    :param results_root: the sweep's results root
    :param protocol: the protocol's name
    :return: the records, sorted by dataset, variant and seed
    """
    records = []
    for path in sorted((pathlib.Path(results_root) / protocol).glob("*/*/seed*.json")):
        if path.name.endswith(".failed.json"):
            continue
        record = json.loads(path.read_text())
        if record.get("final_normalized_score") is not None:
            records.append(record)
    return sorted(records, key=lambda r: (r["dataset"], _variant_rank(r["variant"]), r["seed"]))


def _variant_rank(variant: str) -> int:
    order = list(VARIANTS)
    return order.index(variant) if variant in order else len(order)


def _by_cell(records: list[dict[str, Any]]) -> dict[tuple[str, str], list[dict[str, Any]]]:
    cells: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for record in records:
        cells[(record["dataset"], record["variant"])].append(record)
    return cells


def mean_and_standard_error(values: list[float]) -> tuple[float, float]:
    """Mean and standard error of the mean (``std(ddof=1) / sqrt(n)``; nan for one value)."""
    array = np.asarray(values, dtype=np.float64)
    se = float(array.std(ddof=1) / math.sqrt(array.size)) if array.size > 1 else math.nan
    return float(array.mean()), se


def score_table(records: list[dict[str, Any]]) -> dict[tuple[str, str], tuple[float, float, int]]:
    """``{(dataset, variant): (mean, standard error, n seeds)}`` of the final normalised scores."""
    return {key: (*mean_and_standard_error([r["final_normalized_score"] for r in group]), len(group))
            for key, group in _by_cell(records).items()}


def iqm_by_variant(records: list[dict[str, Any]], reps: int = 2000, seed: int = 0) -> dict[str, dict[str, Any]]:
    """Per variant: the IQM over datasets x seeds and its 95% stratified bootstrap interval.

    :param records: the cells' records
    :param reps: bootstrap replicates
    :param seed: seed of the resampling
    :return: ``{variant: {"iqm", "low", "high", "datasets", "runs_per_dataset"}}``
    """
    per_variant: dict[str, dict[str, list[float]]] = defaultdict(dict)
    for (dataset, variant), group in _by_cell(records).items():
        per_variant[variant][dataset] = [r["final_normalized_score"] for r in sorted(group, key=lambda r: r["seed"])]
    out = {}
    for variant, scores in per_variant.items():
        runs = min(len(v) for v in scores.values())
        matrix = {dataset: values[:runs] for dataset, values in scores.items()}
        point, low, high = stratified_bootstrap_ci(matrix, statistic=iqm, reps=reps, seed=seed)
        out[variant] = {"iqm": point, "low": low, "high": high, "datasets": len(matrix), "runs_per_dataset": runs}
    return dict(sorted(out.items(), key=lambda item: _variant_rank(item[0])))


#: the paper's claims that the sweep checks: (claim, variant a, variant b, kind); "greater": a above b,
#: "not_below": a at or above b, "equal": a and b the same learner
CLAIMS: tuple[tuple[str, str, str, str], ...] = (
    ("SimSR without RS fails (RS restores it)", "simsr_rs", "simsr", "greater"),
    ("EBS improves SimSR (with RS)", "simsr_rs_ebs", "simsr_rs", "greater"),
    ("EBS improves MICo", "mico_ebs", "mico", "greater"),
    ("SimSR+RS+EBS at or above TD3BC on raw states", "simsr_rs_ebs", "td3bc", "not_below"),
    ("our TD3BC equals d3rlpy's TD3PlusBC on the same data", "td3bc", "d3rlpy_td3bc", "equal"),
)
#: an "equal" claim holds when the mean difference is within this many normalised points and within 2 SE of 0
EQUAL_TOLERANCE = 5.0


def paired_differences(records: list[dict[str, Any]], a: str, b: str) -> list[float]:
    """Final-score differences ``a - b`` over the (dataset, seed) pairs where both variants finished."""
    scores = {(r["dataset"], r["variant"], r["seed"]): r["final_normalized_score"] for r in records}
    return [scores[(d, a, s)] - scores[(d, b, s)] for (d, v, s) in sorted(scores) if v == a and (d, b, s) in scores]


def claim_verdict(differences: list[float], kind: str) -> tuple[float, float, str]:
    """Mean difference, its standard error and a verdict under a stated rule (2 standard errors).

    :param differences: paired differences ``a - b``
    :param kind: ``greater``, ``not_below`` or ``equal``
    :return: ``(mean, se, verdict)``; the verdict is ``supported``, ``contradicted`` or ``not resolved``
        (``too few runs`` below 2 pairs)
    """
    if len(differences) < 2:
        mean = float(differences[0]) if differences else math.nan
        return mean, math.nan, "too few runs"
    mean, se = mean_and_standard_error(differences)
    if kind == "greater":
        verdict = "supported" if mean > 2 * se else "contradicted" if mean < -2 * se else "not resolved"
    elif kind == "not_below":
        verdict = "contradicted" if mean < -2 * se else "supported"
    elif kind == "equal":
        verdict = ("supported" if abs(mean) <= EQUAL_TOLERANCE and abs(mean) <= 2 * se + 1e-12 else
                   "contradicted" if abs(mean) > EQUAL_TOLERANCE and abs(mean) > 2 * se else "not resolved")
    else:
        raise ValueError(f"kind: expected 'greater', 'not_below' or 'equal', got {kind!r}")
    return mean, se, verdict


def claims_markdown(records: list[dict[str, Any]]) -> list[str]:
    """The section that sets the sweep's numbers against the paper's claims."""
    lines = ["## The paper's claims against these runs", "",
             "Paired differences of the final score, a - b, over the (dataset, seed) pairs where both finished; "
             "mean ± standard error. Rule: *greater* is supported when the mean is above 2 SE and contradicted below "
             "-2 SE; *at or above* is contradicted below -2 SE; *equal* is supported when |mean| <= "
             f"{EQUAL_TOLERANCE:g} points and <= 2 SE. A short protocol with few seeds is weak evidence either way.", "",
             "| claim | a - b | difference | pairs | a > b in | verdict |", "|---|---|---|---|---|---|"]
    for claim, a, b, kind in CLAIMS:
        differences = paired_differences(records, a, b)
        if not differences:
            continue
        mean, se, verdict = claim_verdict(differences, kind)
        wins = sum(d > 0 for d in differences)
        spread = f"{mean:+.1f} ± {se:.1f}" if not math.isnan(se) else f"{mean:+.1f}"
        lines.append(f"| {claim} | {a} - {b} | {spread} | {len(differences)} | {wins}/{len(differences)} | {verdict} |")
    return [*lines, ""]


def _fmt(mean: float, se: float, n: int) -> str:
    return f"{mean:.1f} ± {se:.1f} ({n})" if not math.isnan(se) else f"{mean:.1f} ± n/a ({n})"


def _mean_curve(records: list[dict[str, Any]], key: str, sub: str, values: str) -> tuple[np.ndarray, np.ndarray,
                                                                                       np.ndarray] | None:
    """Steps, mean and standard error over seeds of one curve, cut to the shortest seed's length."""
    curves = [(r[key][sub], r[key][values]) for r in records if r.get(key) and r[key].get(values)]
    if not curves:
        return None
    length = min(len(v) for _, v in curves)
    steps = np.asarray(curves[0][0][:length], dtype=np.float64)
    matrix = np.asarray([v[:length] for _, v in curves], dtype=np.float64)
    se = matrix.std(axis=0, ddof=1) / math.sqrt(len(curves)) if len(curves) > 1 else np.zeros(length)
    return steps, matrix.mean(axis=0), se


def plot_learning_curves(records: list[dict[str, Any]], out_dir: pathlib.Path) -> list[pathlib.Path]:
    """One ``curves_<dataset>.png`` per dataset: normalised score against TD3+BC steps, one line per variant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    cells = _by_cell(records)
    for dataset in sorted({d for d, _ in cells}):
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        for (d, variant), group in sorted(cells.items(), key=lambda item: _variant_rank(item[0][1])):
            curve = _mean_curve(group, "eval", "steps", "normalized_scores") if d == dataset else None
            if curve is None:
                continue
            steps, mean, se = curve
            ax.plot(steps, mean, label=f"{variant} ({len(group)})")
            ax.fill_between(steps, mean - se, mean + se, alpha=0.2)
        ax.set(title=dataset, xlabel="TD3+BC gradient steps", ylabel="normalised score")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        path = out_dir / f"curves_{dataset}.png"
        fig.tight_layout()
        fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)
    return paths


def plot_diagnostics(records: list[dict[str, Any]], out_dir: pathlib.Path) -> list[pathlib.Path]:
    """One ``diagnostics_<dataset>.png`` per dataset with pretraining variants: effective dimension, residual mean
    and the fraction of positive residuals against pretraining steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = (("effective_dim", "effective dimension (srank, δ=0.01)"), ("residual_mean", "residual mean"),
              ("residual_positive_frac", "fraction of residuals > 0"))
    paths = []
    cells = _by_cell(records)
    for dataset in sorted({d for d, _ in cells}):
        groups = [(v, g) for (d, v), g in sorted(cells.items(), key=lambda item: _variant_rank(item[0][1]))
                  if d == dataset and any(r.get("effective_dim") for r in g)]
        if not groups:
            continue
        fig, axes = plt.subplots(1, len(panels), figsize=(13, 3.8))
        for ax, (key, label) in zip(axes, panels):
            for variant, group in groups:
                curve = _mean_curve(group, key, "steps", "values")
                if curve is not None:
                    steps, mean, se = curve
                    ax.plot(steps, mean, label=variant)
                    ax.fill_between(steps, mean - se, mean + se, alpha=0.2)
            ax.set(xlabel="pretraining steps", ylabel=label)
            ax.grid(alpha=0.3)
        axes[1].axhline(0.0, color="black", lw=0.8)
        axes[0].legend(fontsize=8)
        fig.suptitle(dataset)
        fig.tight_layout()
        path = out_dir / f"diagnostics_{dataset}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)
    return paths


def markdown(records: list[dict[str, Any]], protocol: str) -> str:
    """The report's markdown: the settings, the per-dataset table and the IQM table."""
    table = score_table(records)
    datasets = sorted({d for d, _ in table})
    variants = sorted({v for _, v in table}, key=_variant_rank)
    descriptions = sorted({r["settings"]["protocol_description"] for r in records if "settings" in r})
    lines = [f"# Sweep report: protocol `{protocol}`", ""]
    lines += [f"- {d}" for d in descriptions]
    wall = sum(r.get("wall_time_s", 0.0) for r in records)
    lines += [f"- {len(records)} finished cells, {wall / 3600:.2f} h of cell wall time in all",
              "- final normalised score = D4RL-normalised return at the last evaluation; "
              "cells: mean ± standard error (seeds)", ""]
    if not records:
        return "\n".join([*lines, "No finished cells yet.", ""])
    lines += ["| dataset | " + " | ".join(variants) + " |", "|---|" + "---|" * len(variants)]
    for dataset in datasets:
        row = [_fmt(*table[(dataset, v)]) if (dataset, v) in table else "-" for v in variants]
        lines.append(f"| {dataset} | " + " | ".join(row) + " |")
    lines += ["", "## IQM over all datasets (95% stratified bootstrap interval, 2000 replicates)", "",
              "| variant | IQM | 95% CI | datasets | runs per dataset |", "|---|---|---|---|---|"]
    for variant, s in iqm_by_variant(records).items():
        lines.append(f"| {variant} | {s['iqm']:.1f} | [{s['low']:.1f}, {s['high']:.1f}] | {s['datasets']} | "
                     f"{s['runs_per_dataset']} |")
    lines += ["", *claims_markdown(records)]
    lines += ["## Plots", ""]
    lines += [f"![{d}](curves_{d}.png)" for d in datasets]
    lines += [f"![{d} diagnostics](diagnostics_{d}.png)" for d in datasets
              if any(r.get("effective_dim") for r in records if r["dataset"] == d)]
    return "\n".join(lines) + "\n"


def write_report(protocol: str, results_root: str | os.PathLike = RESULTS,
                 out_dir: str | os.PathLike | None = None) -> dict[str, Any]:
    """Write ``report.md`` and the PNGs of a protocol's finished cells.

    :param protocol: the protocol's name
    :param results_root: the sweep's results root
    :param out_dir: where to write (default ``benchmarks/results/<protocol>``)
    :return: ``{"report": path, "plots": [paths], "records": n}``
    """
    out = pathlib.Path(out_dir) if out_dir is not None else HERE / "results" / protocol
    out.mkdir(parents=True, exist_ok=True)
    records = load_results(results_root, protocol)
    plots = plot_learning_curves(records, out) + plot_diagnostics(records, out) if records else []
    report = out / "report.md"
    tmp = report.with_name(f".{report.name}.tmp-{os.getpid()}")
    tmp.write_text(markdown(records, protocol))
    os.replace(tmp, report)
    return {"report": report, "plots": plots, "records": len(records)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--protocol", default="mini")
    parser.add_argument("--results", default=str(RESULTS), help="the sweep's results root")
    parser.add_argument("--out", default=None, help="output folder (default benchmarks/results/<protocol>)")
    args = parser.parse_args(argv)
    written = write_report(args.protocol, args.results, args.out)
    print(f"{written['report']}: {written['records']} finished cells, {len(written['plots'])} plots")
    print(written["report"].read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
