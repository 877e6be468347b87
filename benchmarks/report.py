"""The sweep's report: markdown tables, rliable's statistics and PNG plots, from the cells' JSON files.

Reads ``<results>/<protocol>/<dataset>/<variant>/seed<k>.json`` (written by ``benchmarks/sweep.py``) and writes
``<out>/report.md`` (default ``benchmarks/results/<protocol>/``):

- how many cells are in, per variant, of the protocol's grid (it works on a partial sweep, and says so on none);
- the datasets' cards (``<dataset>/dataset.json``: size, the data's own score, digest) and how many cells recorded
  the same digest;
- per dataset and variant, the mean +- standard error (``std(ddof=1) / sqrt(n)``) of the final normalised score over
  the seeds that finished;
- per variant, the IQM over all (dataset, seed) runs with its 95% stratified bootstrap interval, the performance
  profile (``profiles.png``) and the probability of improvement of the paper's pairs (``improvement.png``), all by
  rliable (``pip install 'sb3-bisim[report]'``). Strata are datasets and rliable needs the same number of runs in
  each, so each dataset contributes its first ``n`` seeds, ``n`` the smallest count among the variant's datasets;
- what the paper's text says each D4RL figure shows (``PAPER_FIGURES``), and the paper's claims (``CLAIMS``) against
  paired differences of the final scores, overall and per dataset, with the rule stated, and again on the mean of
  each cell's last three evaluations (a check that a verdict does not rest on one noisy final evaluation); the
  expectile and c_r ablations when the protocol has them;
- ``curves_<dataset>.png``: normalised score against TD3+BC steps, mean +- standard error over seeds, per variant;
- ``diagnostics_<dataset>.png``: effective dimension (srank) and bisimulation residual against pretraining steps.

    python benchmarks/report.py [--protocol mini|paper12|ablations|representations|normalized|controls|horizon]
                                [--results benchmarks/results/sweep] [--out DIR]
    python benchmarks/report.py --protocol paper12 --since 2026-12-17T10:37   # the cells finished since, a line each
"""

from __future__ import annotations

import argparse
import datetime
import functools
import json
import math
import os
import pathlib
import sys
import warnings
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from sb3_bisim.utils import write_file_atomically
from sb3_bisim.variants import (  # the one table of variants
    ABLATION_REWARD_SCALES,
    ABLATION_TAUS,
    ALL_VARIANTS,
    same_settings,
)

HERE = pathlib.Path(__file__).resolve().parent
#: the sweep's results root (``sweep.RESULTS``)
RESULTS = HERE / "results" / "sweep"
#: bootstrap replicates of the IQM and probability-of-improvement intervals
REPS = 2000
#: bootstrap replicates of the performance profiles' bands (only drawn in profiles.png)
PROFILE_REPS = 500
#: the thresholds of the performance-profile table (normalised score)
PROFILE_TABLE_TAUS = (25.0, 50.0, 75.0, 100.0)


class ReportError(ValueError):
    """A cell file that is not a cell record, or a missing optional dependency; the message says which and why."""


# ----------------------------------------------------------------------------- the cells
def load_results(results_root: str | os.PathLike, protocol: str) -> list[dict[str, Any]]:
    """Every finished cell's record of a protocol (``seed<k>.json``; failure records are left out).

    :param results_root: the sweep's results root
    :param protocol: the protocol's name
    :return: the records, sorted by dataset, variant and seed
    :raises ReportError: a file that is not JSON or lacks a cell's keys
    """
    records = []
    for path in sorted((pathlib.Path(results_root) / protocol).glob("*/*/seed*.json")):
        if path.name.endswith(".failed.json"):
            continue
        try:
            record = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as error:
            raise ReportError(f"{path}: expected a cell record (JSON), found unreadable text: {error}") from None
        missing = [key for key in ("dataset", "variant", "seed") if not isinstance(record, dict) or key not in record]
        if missing:
            raise ReportError(f"{path}: expected a cell record with keys dataset, variant, seed; missing {missing}")
        if record.get("final_normalized_score") is not None:
            records.append(record)
    return sorted(records, key=lambda r: (r["dataset"], _variant_rank(r["variant"]), r["seed"]))


def _variant_rank(variant: str) -> int:
    order = list(ALL_VARIANTS)
    return order.index(variant) if variant in order else len(order)


def _by_cell(records: list[dict[str, Any]]) -> dict[tuple[str, str], list[dict[str, Any]]]:
    cells: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for record in records:
        cells[(record["dataset"], record["variant"])].append(record)
    return cells


def _variants(records: list[dict[str, Any]]) -> list[str]:
    return sorted({r["variant"] for r in records}, key=_variant_rank)


def planned_cells(records: list[dict[str, Any]]) -> dict[str, int] | None:
    """Cells per variant in the protocol's grid, read from the ``settings.protocol`` of the newest record (by
    ``finished_at``: a protocol that grew counts its new cells once one of its cells ran with it).

    The grid is every dataset x seed for the protocol's ``variants`` and the datasets its ``extra`` names; records
    of an older protocol without ``variants`` count the variants seen on every dataset.

    :return: ``{variant: planned cells}``, or None when no record has the protocol's settings
    """
    with_spec = [r for r in records if isinstance(r.get("settings"), dict) and isinstance(r["settings"].get("protocol"), dict)]
    spec = max(with_spec, key=lambda r: str(r.get("finished_at", "")))["settings"]["protocol"] if with_spec else None
    if spec is None or "datasets" not in spec or "seeds" not in spec:
        return None
    datasets, seeds = list(spec["datasets"]), list(spec["seeds"])
    planned = {variant: len(datasets) * len(seeds) for variant in spec.get("variants") or _variants(records)}
    for variant, extra_datasets in spec.get("extra") or ():
        if variant not in planned:
            planned[variant] = len([d for d in extra_datasets if d in datasets]) * len(seeds)
    return dict(sorted(planned.items(), key=lambda item: _variant_rank(item[0])))


def coverage_markdown(records: list[dict[str, Any]]) -> list[str]:
    """The table of cells in per variant, of the protocol's grid (a partial sweep says so)."""
    planned = planned_cells(records) or {}
    counts = defaultdict(int)
    for record in records:
        counts[record["variant"]] += 1
    variants = sorted(set(planned) | set(counts), key=_variant_rank)
    total = sum(planned.values())
    head = f"{len(records)} of {total} cells are in" if planned else f"{len(records)} cells are in (grid unknown)"
    lines = [f"**{head}.**", "", "| variant | cells in | of | datasets with a cell |", "|---|---|---|---|"]
    for variant in variants:
        datasets = len({r["dataset"] for r in records if r["variant"] == variant})
        lines.append(f"| {variant} | {counts[variant]} | {planned.get(variant, '?')} | {datasets} |")
    return [*lines, ""]


def _is_version(entry: Any) -> bool:
    """Whether a card (or one of its ``earlier`` entries) holds a digest and the sizes."""
    return (isinstance(entry, dict) and isinstance(entry.get("sha256"), str)
            and all(isinstance(entry.get(key), int) for key in ("transitions", "episodes")))


def load_dataset_cards(results_root: str | os.PathLike, protocol: str) -> dict[str, dict[str, Any]]:
    """``{dataset: card}`` from the ``<results>/<protocol>/<dataset>/dataset.json`` the sweep writes
    (``sweep.record_dataset``); an unreadable card, or one without its digest and sizes, is left out (the section
    then says the dataset has none), and so is an ``earlier`` entry without them.
    """
    cards = {}
    for path in sorted((pathlib.Path(results_root) / protocol).glob("*/dataset.json")):
        try:
            card = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError, OSError):
            continue
        if _is_version(card) and isinstance(card.get("dataset"), str):
            earlier = card.get("earlier")
            card["earlier"] = [entry for entry in earlier if _is_version(entry)] if isinstance(earlier, list) else []
            cards[card["dataset"]] = card
    return cards


def add_source_versions(cards: dict[str, dict[str, Any]], records: list[dict[str, Any]],
                        results_root: str | os.PathLike) -> dict[str, dict[str, Any]]:
    """``cards`` with the versions that reused cells ran on: a cell copied from another protocol (``reused_from``,
    ``<protocol>/<dataset>/...``) trained on that protocol's data, which this protocol's card may never have met (it
    was made on another machine). Each digest such a cell recorded that ``cards`` lacks and the source protocol's card
    describes is added to ``earlier``, marked ``"card": <source protocol>``. Returns new cards; ``cards`` is left as it
    is, and so is a dataset with no card here."""
    out = {dataset: {**card, "earlier": list(card.get("earlier", []))} for dataset, card in cards.items()}
    sources: dict[str, dict[str, dict[str, Any]]] = {}
    for record in records:
        source, digest = record.get("reused_from"), (record.get("settings") or {}).get("dataset_sha256")
        card = out.get(record["dataset"])
        if not isinstance(source, str) or not isinstance(digest, str) or card is None:
            continue
        if digest in {version["sha256"] for version in [card, *card["earlier"]]}:
            continue
        protocol = pathlib.PurePosixPath(source).parts[0]
        if protocol not in sources:
            sources[protocol] = load_dataset_cards(results_root, protocol)
        other = sources[protocol].get(record["dataset"])
        found = next((v for v in ([other, *other["earlier"]] if other else []) if v["sha256"] == digest), None)
        if found is not None:
            card["earlier"].append({**{k: v for k, v in found.items() if k != "earlier"}, "card": protocol})
    return out


def datasets_markdown(records: list[dict[str, Any]], cards: dict[str, dict[str, Any]]) -> list[str]:
    """The data the cells trained on: each version of each dataset's file (its card and the card's ``earlier``
    entries) with the number of cells that recorded its digest."""
    lines = ["## Datasets", "",
             "The files the sweep trained on (`<dataset>/dataset.json`, written by `benchmarks/sweep.py` when it finds "
             "or makes them): size, the data's own mean return as a D4RL-normalised score, and the SHA-256 of the "
             "arrays. Each cell records the digest of the file it ran on (`settings.dataset_sha256`; cells before "
             "2026-12-17 07:40 UTC do not). The same generator, policy file and seed give other bytes on another CPU "
             "or MuJoCo release (rounding, which the rollouts amplify), so a dataset the sweep met on more than one "
             "machine has more than one version: the card keeps the ones it replaced (`earlier`); a version marked "
             "with another protocol's card is the one that protocol's cells, reused here, ran on. The statistics pool "
             "a dataset's cells over its versions, as draws of one data distribution; the versions' own scores show "
             "how far apart they are.", "",
             "| dataset | version | transitions | episodes | data's normalised score | sha256 | made with | cells |",
             "|---|---|---|---|---|---|---|---|"]
    unknown: list[str] = []
    for dataset in sorted({r["dataset"] for r in records} | set(cards)):
        cells = [r for r in records if r["dataset"] == dataset]
        digests = [(r.get("settings") or {}).get("dataset_sha256") for r in cells]
        card = cards.get(dataset)
        if card is None:
            recorded = sum(1 for d in digests if d)
            lines.append(f"| {dataset} | no card | | | | | | {recorded} recorded, {len(digests) - recorded} not |")
            continue
        versions = [card, *card.get("earlier", [])]
        for k, version in enumerate(versions):
            score = version.get("normalized_score")
            made = version.get("versions") if isinstance(version.get("versions"), dict) else {}
            parts = [str(version["cpu"])] if version.get("cpu") else []
            parts += [f"mujoco {made['mujoco']}"] if made.get("mujoco") else []
            made_with = ", ".join(parts) or "-"
            name = "now" if k == 0 else f"{version['card']}'s card" if version.get("card") else "earlier"
            lines.append(f"| {dataset} | {name} | {version['transitions']:,} | "
                         f"{version['episodes']:,} | {'-' if not isinstance(score, (int, float)) else f'{score:.1f}'} | "
                         f"`{version['sha256'][:12]}` | {made_with} | {digests.count(version['sha256'])} |")
        if None in digests:
            lines.append(f"| {dataset} | not recorded | | | | | | {digests.count(None)} |")
        known = {version["sha256"] for version in versions}
        unknown += [f"{r['dataset']}/{r['variant']}/seed{r['seed']}" for r, d in zip(cells, digests, strict=True)
                    if d is not None and d not in known]
    if unknown:
        lines += ["", f"**{len(unknown)} cell(s) ran on bytes no card describes:** " + ", ".join(unknown)
                  + ". Their data's score is not known; rerun them (`sweep.py --force`) to have it."]
    return [*lines, ""]


def mean_and_standard_error(values: list[float]) -> tuple[float, float]:
    """Mean and standard error of the mean (``std(ddof=1) / sqrt(n)``; nan for one value)."""
    array = np.asarray(values, dtype=np.float64)
    se = float(array.std(ddof=1) / math.sqrt(array.size)) if array.size > 1 else math.nan
    return float(array.mean()), se


def score_table(records: list[dict[str, Any]]) -> dict[tuple[str, str], tuple[float, float, int]]:
    """``{(dataset, variant): (mean, standard error, n seeds)}`` of the final normalised scores."""
    return {key: (*mean_and_standard_error([r["final_normalized_score"] for r in group]), len(group))
            for key, group in _by_cell(records).items()}


def _fmt(mean: float, se: float, n: int) -> str:
    return f"{mean:.1f} ± {se:.1f} ({n})" if not math.isnan(se) else f"{mean:.1f} ± n/a ({n})"


def score_markdown(records: list[dict[str, Any]]) -> list[str]:
    """The per-dataset table: mean ± SE (seeds) of each variant."""
    table = score_table(records)
    variants = _variants(records)
    lines = ["| dataset | " + " | ".join(variants) + " |", "|---|" + "---|" * len(variants)]
    for dataset in sorted({d for d, _ in table}):
        row = [_fmt(*table[(dataset, v)]) if (dataset, v) in table else "-" for v in variants]
        lines.append(f"| {dataset} | " + " | ".join(row) + " |")
    return [*lines, ""]


#: the TD3+BC steps of paper12's cells: a protocol trained longer gets its scores at each multiple of this
HORIZON_STEP = 50_000


def score_at_step(record: dict[str, Any], step: int) -> float | None:
    """The normalised score of the evaluation at TD3+BC ``step`` (None if the cell has no evaluation there)."""
    evaluations = record.get("eval") or {}
    for at, score in zip(evaluations.get("steps") or (), evaluations.get("normalized_scores") or ()):
        if at == step:
            return float(score)
    return None


def horizon_markdown(records: list[dict[str, Any]], every: int = HORIZON_STEP) -> list[str]:
    """Mean ± SE (seeds) of each variant's score at every multiple of ``every`` TD3+BC steps, and each variant's
    paired difference there to TD3BC (or to the first variant): whether a gap at paper12's 50k steps closes with
    more training.
    Empty when no cell was evaluated past ``every`` steps."""
    steps = sorted({int(at) for r in records for at in (r.get("eval") or {}).get("steps") or () if at % every == 0})
    if len(steps) < 2:
        return []
    variants = _variants(records)
    header = "| dataset | variant | " + " | ".join(f"{at // 1000}k" for at in steps) + " |"
    lines = [f"## Score against TD3+BC steps (every {every // 1000}k)", "",
             f"Mean ± SE (seeds) of the normalised score at each multiple of {every:,} TD3+BC steps, in the same runs "
             "(at a protocol's last step, the final evaluation, over more episodes than the others). A difference row is "
             "paired over the seeds where both variants have that evaluation, against TD3BC.", "",
             header, "|---|---|" + "---|" * len(steps)]

    for dataset in sorted({r["dataset"] for r in records}):
        here = [r for r in records if r["dataset"] == dataset]
        present = [v for v in variants if any(r["variant"] == v for r in here)]
        base = "td3bc" if "td3bc" in present else present[0]
        rows = [(variant, [[score for r in here if r["variant"] == variant
                            for score in [score_at_step(r, at)] if score is not None] for at in steps])
                for variant in present]
        rows += [(f"{a} - {base}", [paired_differences(here, a, base, value=functools.partial(score_at_step, step=at))
                                    for at in steps]) for a in present if a != base]
        lines += [f"| {dataset} | {label} | " + " | ".join(_fmt(*mean_and_standard_error(v), len(v)) if v else "-"
                                                         for v in values) + " |" for label, values in rows]
    return [*lines, ""]


# ----------------------------------------------------------------------------- rliable
def _rliable() -> tuple[Any, Any]:
    """``rliable.library`` and ``rliable.metrics``, or a :class:`ReportError` saying how to install them."""
    try:
        from rliable import library, metrics
    except (ImportError, TypeError) as error:  # TypeError: rliable 1.2.0's arch import under pandas 3
        raise ReportError("benchmarks/report.py: the IQM, intervals, performance profiles and probability of "
                          "improvement need rliable: pip install 'sb3-bisim[report]' (rliable==1.2.0 arch==7.2.0 "
                          f"'pandas<3'); importing it failed: {error}") from None
    return library, metrics


@contextmanager
def _seeded(seed: int) -> Iterator[None]:
    """Reproducible rliable intervals: its ``StratifiedBootstrap`` (1.2.0) draws from NumPy's global generator,
    whatever ``random_state`` says, so seed that one here and put its state back after. arch 7.2 warns that
    ``random_state`` (which rliable passes on) will change; silenced, the numbers do not depend on it."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="random_state is deprecated", category=FutureWarning)
            yield
    finally:
        np.random.set_state(state)


def score_matrix(records: list[dict[str, Any]], variant: str,
                 datasets: list[str] | None = None) -> tuple[list[str], np.ndarray] | None:
    """A variant's final scores as rliable's ``(runs, datasets)`` matrix, the first ``n`` seeds of each dataset.

    :param records: the cells' records
    :param variant: the variant
    :param datasets: the datasets to use (default: every dataset the variant has a cell on)
    :return: ``(datasets, matrix)``, ``n`` the smallest seed count among them; None when a dataset has no cell
    """
    per_dataset: dict[str, list[float]] = defaultdict(list)
    for record in sorted(records, key=lambda r: r["seed"]):
        if record["variant"] == variant:
            per_dataset[record["dataset"]].append(float(record["final_normalized_score"]))
    names = sorted(per_dataset) if datasets is None else list(datasets)
    if not names or any(not per_dataset.get(d) for d in names):
        return None
    runs = min(len(per_dataset[d]) for d in names)
    return names, np.asarray([per_dataset[d][:runs] for d in names], dtype=np.float64).T


def iqm_by_variant(records: list[dict[str, Any]], reps: int = REPS, seed: int = 0) -> dict[str, dict[str, Any]]:
    """Per variant: rliable's IQM over datasets x seeds and its 95% stratified bootstrap interval.

    :param records: the cells' records
    :param reps: bootstrap replicates
    :param seed: seed of the resampling
    :return: ``{variant: {"iqm", "low", "high", "datasets", "runs_per_dataset"}}``
    """
    library, metrics = _rliable()
    matrices = {v: m for v in _variants(records) if (m := score_matrix(records, v)) is not None}
    with _seeded(seed):
        points, intervals = library.get_interval_estimates(
            {v: matrix for v, (_, matrix) in matrices.items()}, lambda scores: np.array([metrics.aggregate_iqm(scores)]),
            reps=reps, random_state=np.random.RandomState(seed))
    return {v: {"iqm": float(points[v][0]), "low": float(intervals[v][0, 0]), "high": float(intervals[v][1, 0]),
                "datasets": len(names), "runs_per_dataset": matrix.shape[0]} for v, (names, matrix) in matrices.items()}


def performance_profiles(records: list[dict[str, Any]], taus: np.ndarray, reps: int = PROFILE_REPS,
                         seed: int = 0) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """rliable's score distributions (fraction of runs above each threshold) with 95% bootstrap bands, per variant."""
    library, _ = _rliable()
    matrices = {v: m[1] for v in _variants(records) if (m := score_matrix(records, v)) is not None}
    with _seeded(seed):
        return library.create_performance_profile(matrices, taus, reps=reps)


def improvement_pairs(records: list[dict[str, Any]]) -> list[tuple[str, str]]:
    """The (a, b) pairs of :data:`CLAIMS` whose two variants both have cells, in the claims' order."""
    present = set(_variants(records))
    pairs = [(a, b) for _, a, b, kind, _ in CLAIMS if kind != "equal" and a in present and b in present]
    return list(dict.fromkeys(pairs))


def probability_of_improvement(records: list[dict[str, Any]], reps: int = REPS,
                               seed: int = 0) -> dict[tuple[str, str], dict[str, Any]]:
    """rliable's P(a > b) over the datasets both variants have, with its 95% stratified bootstrap interval.

    :return: ``{(a, b): {"p", "low", "high", "datasets", "runs_per_dataset"}}`` for :func:`improvement_pairs`
    """
    library, metrics = _rliable()
    pairs = {}
    for a, b in improvement_pairs(records):
        common = sorted({r["dataset"] for r in records if r["variant"] == a}
                        & {r["dataset"] for r in records if r["variant"] == b})
        x, y = score_matrix(records, a, common) if common else None, score_matrix(records, b, common) if common else None
        if x is not None and y is not None:
            pairs[(a, b)] = (x[1], y[1])
    if not pairs:
        return {}
    with _seeded(seed):
        points, intervals = library.get_interval_estimates(
            {f"{a} > {b}": xy for (a, b), xy in pairs.items()}, metrics.probability_of_improvement, reps=reps,
            random_state=np.random.RandomState(seed))
    out = {}
    for (a, b), (x, y) in pairs.items():
        low, high = np.ravel(intervals[f"{a} > {b}"])
        out[(a, b)] = {"p": float(points[f"{a} > {b}"]), "low": float(low), "high": float(high), "datasets": x.shape[1],
                       "runs_per_dataset": min(x.shape[0], y.shape[0])}
    return out


def _interval(statistic: dict[str, Any], spec: str) -> str:
    """``[low, high]``, or n/a with one run per dataset (the stratified bootstrap resamples each dataset's runs:
    with one, every replicate is the point estimate, and its "interval" says nothing about the spread)."""
    if statistic["runs_per_dataset"] < 2:
        return "n/a (1 run per dataset)"
    return f"[{statistic['low']:{spec}}, {statistic['high']:{spec}}]"


def statistics_markdown(statistics: dict[str, Any]) -> list[str]:
    """The IQM, performance-profile and probability-of-improvement sections (numbers by rliable).

    :param statistics: :func:`compute_statistics`'s
    """
    profile_taus, profiles, improvement, reps = (statistics[k] for k in ("taus", "profiles", "improvement", "reps"))
    lines = [f"## IQM over all datasets (rliable, 95% stratified bootstrap interval, {reps} replicates)", "",
             "| variant | IQM | 95% CI | datasets | runs per dataset |", "|---|---|---|---|---|"]
    for variant, s in statistics["iqm"].items():
        lines.append(f"| {variant} | {s['iqm']:.1f} | {_interval(s, '.1f')} | {s['datasets']} | "
                     f"{s['runs_per_dataset']} |")
    columns = [int(np.argmin(np.abs(profile_taus - tau))) for tau in PROFILE_TABLE_TAUS]
    lines += ["", "## Performance profiles (rliable: fraction of runs with a final score above the threshold)", "",
              "![performance profiles](profiles.png)", "",
              "| variant | " + " | ".join(f"> {profile_taus[i]:g}" for i in columns) + " |",
              "|---|" + "---|" * len(columns)]
    for variant, profile in profiles.items():
        lines.append(f"| {variant} | " + " | ".join(f"{profile[i]:.2f}" for i in columns) + " |")
    lines += ["", f"## Probability of improvement (rliable, 95% stratified bootstrap interval, {reps} replicates)", "",
              "P(a > b): the probability that a run of a scores above a run of b on the same dataset (Mann-Whitney), "
              "averaged over the datasets both have. Above 0.5 with the interval clear of 0.5 is a robust "
              "improvement.", ""]
    if improvement:
        lines += ["![probability of improvement](improvement.png)", "",
                  "| a | b | P(a > b) | 95% CI | datasets |", "|---|---|---|---|---|"]
        lines += [f"| {a} | {b} | {s['p']:.2f} | {_interval(s, '.2f')} | {s['datasets']} |"
                  for (a, b), s in improvement.items()]
    else:
        lines.append("No pair of the paper's claims has both variants yet.")
    return [*lines, ""]


# ----------------------------------------------------------------------------- the paper's claims
#: what the paper's text says each D4RL figure shows (its D4RL results are learning curves, no table); ``datasets``
#: names the datasets the text makes the claim on (None: all the figure's datasets, no per-dataset statement)
PAPER_FIGURES: tuple[dict[str, Any], ...] = (
    {"figure": "Figure 1 (`fig:reward_scaling`, Section 5.2)", "datasets": ("halfcheetah-medium-expert",),
     "claim": "SimSR without RS: the effective dimension drops markedly and grows unstable as training goes on, and "
              "the residual stays above 0 (G does not converge); with RS it does not (3 seeds, "
              "halfcheetah-medium-expert-v2)."},
    {"figure": "Figure 2 (`fig:standard_curve`, Section 6.1)", "datasets": None,
     "claim": "12 D4RL datasets, 10 seeds: without RS, SimSR almost fails in every dataset; EBS effectively enhances "
              "the downstream performance for both SimSR and MICo (tau 0.6 for SimSR, 0.7 for MICo on all "
              "datasets); SimSR+RS is comparable to TD3BC; SimSR+RS+EBS further enhances final performance and "
              "sample efficiency. MICo+RS is excluded (RS harmful to MICo). No per-dataset statement."},
    {"figure": "Figure 3 (`fig:IQM`, Section 6.1)", "datasets": None,
     "claim": "IQM of the normalised return with bootstrap distributions (rliable's criterion): performance gains "
              "over the backbones."},
    {"figure": "Table 2 (`tab:vd4rl`, Section 6.2: V-D4RL pixels, DrQ+BC, 3 seeds)", "datasets": None,
     "claim": "CURL, DRIML, HOMER and ICM (the inverse model) against MICo with latent dynamics -> +EBS and SimSR_full "
              "-> +RS+EBS: SimSR+RS+EBS does not achieve the highest score in all datasets but the best overall (total "
              "4043 against 3571 for HOMER, the best baseline); the modifications improve MICo and SimSR. The "
              "`representations` protocol runs these objectives on states with TD3BC (`simsr_full` is the table's "
              "SimSR_full+RS+EBS, `mico_dyn` its MICo+EBS); the table itself is on pixels (protocol `pixels`)."},
    {"figure": "Appendix figure `app:fig:standard_curve_tau` (Ablation Study - Value of Expectile)", "datasets": None,
     "claim": "tau in {0.3, ..., 0.7} on 12 D4RL datasets: the final performance improves gradually with a larger "
              "tau, is best at tau = 0.6, and declines sharply at 0.7."},
    {"figure": "Appendix figure `fig:reward_scaling` (Ablation Study - Effectiveness of Reward Scaling)",
     "datasets": None,
     "claim": "6 D4RL datasets, 3 seeds: min-max or standardised rewards with c_r in {1, 0.1, 0.01, 0.001}; the "
              "last two (0.01, 0.001) show better gains."},
    {"figure": "Appendix figure `fig:mico_ablation` (Case Study on MICo)", "datasets": None,
     "claim": "6 D4RL datasets, 3 seeds: an unsuitable reward scaling dramatically decreases MICo's performance; "
              "EBS increases it in many datasets."},
)

#: the representation baselines of the paper's Table 2, by variant
_BASELINE_LABELS = (("curl", "CURL"), ("driml", "DRIML"), ("homer", "HOMER"), ("inverse", "ICM (inverse model)"))
#: the paper's claims that the sweep checks: (claim, variant a, variant b, kind, where the paper says it);
#: "greater": a above b, "not_below": a at or above b, "equal": a and b the same learner
CLAIMS: tuple[tuple[str, str, str, str, str], ...] = (
    ("SimSR without RS fails (RS restores it)", "simsr_rs", "simsr", "greater", "Figure 2"),
    ("EBS improves SimSR (with RS)", "simsr_rs_ebs", "simsr_rs", "greater", "Figure 2"),
    ("EBS improves MICo", "mico_ebs", "mico", "greater", "Figure 2"),
    ("SimSR+RS+EBS at or above TD3BC on raw states", "simsr_rs_ebs", "td3bc", "not_below", "Figure 2"),
    ("our TD3BC equals d3rlpy's TD3PlusBC on the same data", "td3bc", "d3rlpy_td3bc", "equal", "ours"),
    ("tau 0.6 above tau 0.5 (SimSR+RS)", "simsr_rs_tau0.6", "simsr_rs_tau0.5", "greater", "appendix, tau"),
    ("tau 0.7 worse than tau 0.6 (SimSR+RS)", "simsr_rs_tau0.6", "simsr_rs_tau0.7", "greater", "appendix, tau"),
    ("c_r 0.01 above c_r 1 (min-max rewards)", "simsr_rs_cr0.01", "simsr_rs_cr1", "greater", "appendix, c_r"),
    ("c_r 0.001 above c_r 1 (min-max rewards)", "simsr_rs_cr0.001", "simsr_rs_cr1", "greater", "appendix, c_r"),
    ("TD3BC on the normalised rewards (the paper's pipeline) equals raw rewards", "simsr_rs_ebs_paper", "simsr_rs_ebs",
     "equal", "Algorithm 1"),
    *((f"SimSR_full+RS+EBS at or above {label} (best overall)", "simsr_full", baseline, "not_below",
       "Table 2 (pixels; here states)") for baseline, label in _BASELINE_LABELS),
    *((f"SimSR+RS+EBS (no dynamics) at or above {label}", "simsr_rs_ebs", baseline, "not_below",
       "Table 2 (pixels; here states)") for baseline, label in _BASELINE_LABELS),
    # not the paper's: the README's finding on the features' scale (protocol normalized)
    ("normalised features improve MICo", "mico_norm", "mico", "greater", "ours (feature scale)"),
    ("normalised features improve MICo+EBS", "mico_ebs_norm", "mico_ebs", "greater", "ours (feature scale)"),
    ("normalised features do not hurt SimSR+RS+EBS", "simsr_rs_ebs_norm", "simsr_rs_ebs", "not_below",
     "ours (feature scale)"),
    ("MICo+EBS on normalised features at or above TD3BC", "mico_ebs_norm", "td3bc", "not_below",
     "ours (feature scale)"),
    ("SimSR+RS+EBS on normalised features at or above TD3BC", "simsr_rs_ebs_norm", "td3bc", "not_below",
     "ours (feature scale)"),
    # the paper's main claim in the authors' own pipeline (TD3BC on the same min-max rewards; protocol authors)
    ("SimSR+RS+EBS (the authors' pipeline) at or above TD3BC on raw states", "simsr_rs_ebs_paper", "td3bc",
     "not_below", "Figure 2 (authors' pipeline)"),
    ("SimSR+RS+EBS on normalised features at or above the authors' pipeline", "simsr_rs_ebs_norm",
     "simsr_rs_ebs_paper", "not_below", "ours (feature scale)"),
    # not the paper's: the control of the frozen-encoder pipeline (protocol controls)
    ("SimSR+RS+EBS pretraining improves on its initial (random) encoder", "simsr_rs_ebs", "random_encoder", "greater",
     "ours (control)"),
    ("a random frozen encoder at or above TD3BC on raw states", "random_encoder", "td3bc", "not_below",
     "ours (control)"),
)
#: the margin, in normalised points, of the "equal" (both bounds within it) and "not_below" (lower bound above
#: minus it) claims: a difference smaller than this is not one the sweep's seeds could tell apart from noise
EQUAL_TOLERANCE = 5.0
#: evaluations averaged by the claims' robustness check (:func:`robustness_markdown`)
LAST_EVALUATIONS = 3
#: Student's t 97.5% quantiles for 1 to 30 degrees of freedom (the half-width of a 95% interval in standard errors)
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
         2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042)


def t_quantile_975(df: int) -> float:
    """Student's t 97.5% quantile with ``df`` degrees of freedom: the table for ``df <= 30``, above it the
    Cornish-Fisher expansion around the normal quantile 1.96 (within 1e-3 there)."""
    if df < 1:
        raise ValueError(f"df: expected at least 1 degree of freedom, got {df}")
    if df <= len(_T975):
        return _T975[df - 1]
    z = 1.959964
    return z + (z ** 3 + z) / (4 * df) + (5 * z ** 5 + 16 * z ** 3 + 3 * z) / (96 * df ** 2)


def final_score(record: dict[str, Any]) -> float | None:
    return record["final_normalized_score"]


def final_effective_dim(record: dict[str, Any]) -> float | None:
    """The last effective dimension of the pretraining (None without pretraining diagnostics)."""
    values = (record.get("effective_dim") or {}).get("values")
    return float(values[-1]) if values else None


def paired_differences(records: list[dict[str, Any]], a: str, b: str, dataset: str | None = None,
                       value: Callable[[dict[str, Any]], float | None] = final_score) -> list[float]:
    """Differences ``value(a) - value(b)`` over the (dataset, seed) pairs where both variants finished.

    :param records: the cells' records
    :param a: the first variant
    :param b: the second variant
    :param dataset: only this dataset (default all)
    :param value: what to compare (default the final normalised score)
    """
    scores = {(r["dataset"], r["variant"], r["seed"]): value(r) for r in records
              if dataset is None or r["dataset"] == dataset}
    scores = {key: v for key, v in scores.items() if v is not None}
    return [scores[(d, a, s)] - scores[(d, b, s)] for (d, v, s) in sorted(scores) if v == a and (d, b, s) in scores]


def dataset_mean_differences(records: list[dict[str, Any]], a: str, b: str,
                             value: Callable[[dict[str, Any]], float | None] = final_score) -> list[float]:
    """Per dataset, the mean of the paired differences ``value(a) - value(b)`` over its seeds (datasets where both
    variants finished a seed): one value a dataset, for an interval that treats the dataset as the unit."""
    per_dataset = [paired_differences(records, a, b, dataset, value) for dataset in sorted({r["dataset"] for r in records})]
    return [float(np.mean(d)) for d in per_dataset if d]


def across_datasets(records: list[dict[str, Any]], a: str, b: str, kind: str,
                    value: Callable[[dict[str, Any]], float | None] = final_score) -> str:
    """The claim's figure with the dataset as the unit: the mean of the per-dataset mean differences, its 95% t
    interval over the ``k`` datasets (``k - 1`` degrees of freedom) and the mark the rule of :func:`claim_verdict`
    gives it (✓ supported, ✗ contradicted, ? not resolved). The pairs' interval treats each (dataset, seed) pair as
    an independent draw, though seeds of one dataset share it; this one asks whether the difference holds from dataset
    to dataset, on fewer degrees of freedom, and can come out wider or narrower. With one seed a dataset the two are
    the same."""
    means = dataset_mean_differences(records, a, b, value)
    if len(means) < 2:
        return "-"
    mean, se, verdict = claim_verdict(means, kind)
    half = t_quantile_975(len(means) - 1) * se
    sign = {"supported": "✓", "contradicted": "✗"}.get(verdict, "?")
    return f"{mean:+.1f} [{mean - half:+.1f}, {mean + half:+.1f}] ({len(means)}) {sign}"


def claim_verdict(differences: list[float], kind: str) -> tuple[float, float, str]:
    """Mean difference, its standard error and a verdict from the 95% t interval of the mean.

    With ``lo, hi = mean -+ t SE``, ``t`` Student's 97.5% quantile with ``n - 1`` degrees of freedom for ``n`` pairs
    (12.7 at 2 pairs, 4.3 at 3, 2.6 at 6, 2.1 at 20), and the margin ``m`` (:data:`EQUAL_TOLERANCE`):

    - ``greater`` (a above b): supported when ``lo > 0``, contradicted when ``hi < 0``;
    - ``not_below`` (a at or above b, a non-inferiority claim): contradicted when ``hi < 0`` (a significantly
      below b), supported when ``lo > -m`` (a loss larger than the margin is ruled out);
    - ``equal`` (the same learner): supported when ``-m < lo`` and ``hi < m`` (the interval inside the margin, an
      equivalence test), contradicted when the interval lies wholly outside it;

    and otherwise not resolved. A wide interval resolves nothing: a noisy difference near 0 does not support
    ``equal`` or ``not_below``.

    :param differences: paired differences ``a - b``
    :param kind: ``greater``, ``not_below`` or ``equal``
    :return: ``(mean, se, verdict)``; the verdict is ``supported``, ``contradicted`` or ``not resolved``
        (``too few runs`` below 2 pairs)
    """
    if kind not in ("greater", "not_below", "equal"):
        raise ValueError(f"kind: expected 'greater', 'not_below' or 'equal', got {kind!r}")
    if len(differences) < 2:
        mean = float(differences[0]) if differences else math.nan
        return mean, math.nan, "too few runs"
    mean, se = mean_and_standard_error(differences)
    half_width = t_quantile_975(len(differences) - 1) * se
    lo, hi, margin = mean - half_width, mean + half_width, EQUAL_TOLERANCE
    if kind == "greater":
        verdict = "supported" if lo > 0 else "contradicted" if hi < 0 else "not resolved"
    elif kind == "not_below":
        verdict = "contradicted" if hi < 0 else "supported" if lo > -margin else "not resolved"
    else:
        verdict = ("supported" if -margin < lo and hi < margin else
                   "contradicted" if lo > margin or hi < -margin else "not resolved")
    return mean, se, verdict


def _claim_row(claim: str, a: str, b: str, differences: list[float], kind: str, where: str, across: str) -> str:
    mean, se, verdict = claim_verdict(differences, kind)
    wins = sum(d > 0 for d in differences)
    spread = f"{mean:+.1f} ± {se:.1f}" if not math.isnan(se) else f"{mean:+.1f}"
    return (f"| {claim} | {where} | {a} - {b} | {spread} | {len(differences)} | {wins}/{len(differences)} | {verdict} "
            f"| {across} |")


def claims_markdown(records: list[dict[str, Any]]) -> list[str]:
    """The section that sets the sweep's numbers against the paper's claims, overall."""
    lines = ["## The paper's claims against these runs", "",
             "Paired differences of the final score, a - b, over the (dataset, seed) pairs where both finished; "
             "mean ± standard error. Rule, on the 95% interval mean ± t SE (t: Student's 97.5% quantile with n - 1 "
             "degrees of freedom for n pairs: 12.7 at 2 pairs, 4.3 at 3, 2.6 at 6): *greater* is supported when the "
             "interval is "
             "above 0 and contradicted when it is below 0; *at or above* is contradicted when it is below 0 and "
             f"supported when it is above -{EQUAL_TOLERANCE:g} points (a larger loss ruled out); *equal* is supported "
             f"when it lies within ±{EQUAL_TOLERANCE:g} points and contradicted when it lies wholly outside; otherwise "
             "not resolved. A short protocol with few seeds is weak evidence either way.",
             "*Across datasets* applies the same rule with the dataset as the unit: the mean over datasets of each "
             "dataset's mean difference, its 95% t interval over the k datasets (k - 1 degrees of freedom) and the "
             "mark (✓ supported, ✗ contradicted, ? not resolved). The pairs' interval counts the seeds of one "
             "dataset as independent draws; this one asks whether the difference holds from dataset to dataset, "
             "with t's quantile for k - 1 degrees of freedom (12.7 at 2 datasets), and can disagree with the pairs' "
             "either way (with one seed a dataset the two agree).", "",
             "| claim | paper | a - b | difference | pairs | a > b in | verdict | across datasets |",
             "|---|---|---|---|---|---|---|---|"]
    lines += _claim_rows(records, final_score)
    dims = paired_differences(records, "simsr_rs", "simsr", value=final_effective_dim)
    if dims:
        lines.append(_claim_row("without RS the effective dimension drops (last pretraining value)", "simsr_rs",
                                "simsr", dims, "greater", "Figure 1",
                                across_datasets(records, "simsr_rs", "simsr", "greater", final_effective_dim)))
    return [*lines, ""]


def _claim_rows(records: list[dict[str, Any]], value: Callable[[dict[str, Any]], float | None]) -> list[str]:
    """A row of the claims table for each claim of :data:`CLAIMS` with a pair, on ``value`` of each cell."""
    rows = []
    for claim, a, b, kind, where in CLAIMS:
        differences = paired_differences(records, a, b, value=value)
        if differences:
            rows.append(_claim_row(claim, a, b, differences, kind, where, across_datasets(records, a, b, kind, value)))
    return rows


def last_evaluations_mean(record: dict[str, Any], n: int = LAST_EVALUATIONS) -> float | None:
    """The mean of a cell's last ``n`` evaluations' normalised scores (None with fewer than ``n``)."""
    scores = (record.get("eval") or {}).get("normalized_scores") or []
    return float(np.mean(scores[-n:])) if len(scores) >= n else None


def robustness_markdown(records: list[dict[str, Any]], n: int = LAST_EVALUATIONS) -> list[str]:
    """The claims again on the mean of each cell's last ``n`` evaluations: whether a verdict rests on one final
    evaluation of a policy whose score swings from one evaluation to the next."""
    rows = _claim_rows(records, lambda record: last_evaluations_mean(record, n))
    if not rows:
        return []
    curves = [r for r in records if len((r.get("eval") or {}).get("normalized_scores") or []) >= 2]
    widest = max(curves, key=lambda r: np.ptp(r["eval"]["normalized_scores"]), default=None)
    example = "" if widest is None else (
        f" (the widest here: {widest['dataset']}/{widest['variant']}/seed{widest['seed']}, "
        + ", ".join(f"{x:.1f}" for x in widest["eval"]["normalized_scores"]) + ")")
    return ["## The claims on the mean of the last evaluations (a check of the above)", "",
            f"The same pairs and rule on the mean of each cell's last {n} evaluations instead of the final one (in "
            "paper12: 30k, 40k and 50k steps, 5, 5 and 10 episodes). A single final evaluation of a short run carries "
            f"the policy's swings from one evaluation to the next{example}; a verdict that differs here rests on "
            "where the run happened to stop.", "",
            "| claim | paper | a - b | difference | pairs | a > b in | verdict | across datasets |",
            "|---|---|---|---|---|---|---|---|", *rows, ""]


def _mark(differences: list[float], kind: str) -> str:
    if not differences:
        return "-"
    mean, se, verdict = claim_verdict(differences, kind)
    sign = {"supported": "✓", "contradicted": "✗"}.get(verdict, "?")
    spread = f"{mean:+.1f} ± {se:.1f}" if not math.isnan(se) else f"{mean:+.1f}"
    return f"{spread} ({len(differences)}) {sign}"


def per_dataset_claims_markdown(records: list[dict[str, Any]]) -> list[str]:
    """The paper's Figure 2 claims beside ours, dataset by dataset (the paper's text states them for all twelve)."""
    claims = [(claim, a, b, kind) for claim, a, b, kind, where in CLAIMS if where == "Figure 2"
              and paired_differences(records, a, b)]
    if not claims:
        return []
    lines = ["## The paper's claims beside ours, per dataset", "",
             "The paper's Figure 2 text states each claim for its twelve datasets as a whole (\"SimSR almost fails in "
             "every dataset\"); here each dataset on its own: a - b over its seeds, mean ± SE (pairs), ✓ supported, "
             "✗ contradicted, ? not resolved (the rule above; with 3 seeds a dataset alone is weak evidence).", "",
             "| dataset | " + " | ".join(f"{claim} ({a} - {b})" for claim, a, b, _ in claims) + " |",
             "|---|" + "---|" * len(claims)]
    for dataset in sorted({r["dataset"] for r in records}):
        marks = [_mark(paired_differences(records, a, b, dataset), kind) for _, a, b, kind in claims]
        lines.append(f"| {dataset} | " + " | ".join(marks) + " |")
    return [*lines, ""]


def paper_figures_markdown() -> list[str]:
    """What the paper's text says each of its D4RL figures shows."""
    lines = ["## What the paper claims (Zang et al., NeurIPS 2023; its D4RL results are learning curves in figures)",
             "", "| figure | datasets the text names | the text's claim |", "|---|---|---|"]
    for entry in PAPER_FIGURES:
        where = ", ".join(entry["datasets"]) if entry["datasets"] else "all of the figure's"
        lines.append(f"| {entry['figure']} | {where} | {entry['claim']} |")
    return [*lines, ""]


# ----------------------------------------------------------------------------- ablations
def ablation_table(records: list[dict[str, Any]], variants: list[str]) -> tuple[list[str], dict[str, str]]:
    """The rows of one ablation: per dataset, mean ± SE (seeds) of each of ``variants`` (or a same-settings one)."""
    table, source = score_table(records), {}
    for variant in variants:
        source[variant] = next((v for v in same_settings(variant) if any(key[1] == v for key in table)), variant)
    lines = []
    for dataset in sorted({d for d, v in table if v in source.values()}):
        cells = [table.get((dataset, source[v])) for v in variants]
        means = [c[0] if c else -math.inf for c in cells]
        best = variants[int(np.argmax(means))] if any(c for c in cells) else "-"
        lines.append(f"| {dataset} | " + " | ".join(_fmt(*c) if c else "-" for c in cells) + f" | {best} |")
    return lines, source


def tau_verdict(records: list[dict[str, Any]]) -> tuple[str, str]:
    """The appendix's claim "tau best near 0.6": the best tau by mean final score over the datasets, and a verdict.

    Supported when the best is 0.55, 0.6 or 0.65 and 0.6 is above 0.7 by the claims' rule; contradicted when the
    best is 0.5 or 0.7 and above 0.6 by that rule; otherwise not resolved.
    """
    means = {}
    for tau in ABLATION_TAUS:
        variant = f"simsr_rs_tau{tau:g}"
        # one score a (dataset, seed): a variant of the same settings (or its copy under this name) is the same run
        aliases = same_settings(variant)
        scores: dict[tuple[str, int], float] = {}
        for r in sorted((r for r in records if r["variant"] in aliases), key=lambda r: aliases.index(r["variant"])):
            scores.setdefault((r["dataset"], r["seed"]), r["final_normalized_score"])
        if scores:
            means[tau] = float(np.mean(list(scores.values())))
    if len(means) < 2 or 0.6 not in means:
        return "-", "too few runs"
    best = max(means, key=means.get)
    drop = claim_verdict(paired_differences(records, "simsr_rs_tau0.6", "simsr_rs_tau0.7"), "greater")[2]
    beaten = claim_verdict(paired_differences(records, f"simsr_rs_tau{best:g}", "simsr_rs_tau0.6"), "greater")[2]
    if best in (0.55, 0.6, 0.65) and drop == "supported":
        verdict = "supported"
    elif best in (0.5, 0.7) and beaten == "supported":
        verdict = "contradicted"
    else:
        verdict = "not resolved"
    return f"{best:g}", verdict


def ablations_markdown(records: list[dict[str, Any]]) -> list[str]:
    """The expectile and c_r ablations, when the records have them."""
    present = set(_variants(records))
    taus = [f"simsr_rs_tau{t:g}" for t in ABLATION_TAUS]
    scales = [f"simsr_rs_cr{c:g}" for c in ABLATION_REWARD_SCALES]
    lines: list[str] = []
    for title, variants in (("Expectile tau of SimSR+RS (the appendix: best at 0.6, a sharp drop at 0.7)", taus),
                            ("c_r with min-max rewards, expectile 0.5 (the appendix: 0.01 and 0.001 better)", scales)):
        if not present & set(variants):
            continue
        rows, source = ablation_table(records, variants)
        lines += [f"## {title}", "", "| dataset | " + " | ".join(variants) + " | best |",
                  "|---|" + "---|" * (len(variants) + 1), *rows, ""]
        lines += [f"- {v}: the cells of {s} (the same settings)" for v, s in source.items() if v != s]
        if variants is taus:
            best, verdict = tau_verdict(records)
            lines += [f"- best tau by mean final score over the datasets: {best}; \"tau best near 0.6 and worse at "
                      f"0.7\": **{verdict}** (best in 0.55-0.65 and 0.6 above 0.7 by the claims' rule)"]
        lines.append("")
    return lines


# ----------------------------------------------------------------------------- plots
def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def variant_colors(variants: list[str]) -> dict[str, Any]:
    """One colour per variant, the same in every plot of a report: matplotlib's tab10 for up to 10 variants and tab20
    beyond (the default cycle repeats after 10, so the ablations' 11 variants drew two lines in one colour)."""
    cmap = _pyplot().get_cmap("tab10" if len(variants) <= 10 else "tab20")
    return {variant: cmap(i % cmap.N) for i, variant in enumerate(variants)}


def _save(fig: Any, path: pathlib.Path) -> pathlib.Path:
    """Save a figure atomically as PNG and close it."""
    fig.tight_layout()
    write_file_atomically(path, lambda tmp: fig.savefig(tmp, dpi=100, format="png"))
    _pyplot().close(fig)
    return path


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
    plt = _pyplot()
    paths = []
    cells = _by_cell(records)
    colors = variant_colors(_variants(records))
    for dataset in sorted({d for d, _ in cells}):
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        for (d, variant), group in sorted(cells.items(), key=lambda item: _variant_rank(item[0][1])):
            curve = _mean_curve(group, "eval", "steps", "normalized_scores") if d == dataset else None
            if curve is None:
                continue
            steps, mean, se = curve
            ax.plot(steps, mean, label=f"{variant} ({len(group)})", color=colors[variant])
            ax.fill_between(steps, mean - se, mean + se, alpha=0.2, color=colors[variant])
        ax.set(title=dataset, xlabel="TD3+BC gradient steps", ylabel="normalised score")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        paths.append(_save(fig, out_dir / f"curves_{dataset}.png"))
    return paths


def plot_diagnostics(records: list[dict[str, Any]], out_dir: pathlib.Path) -> list[pathlib.Path]:
    """One ``diagnostics_<dataset>.png`` per dataset with pretraining variants: effective dimension, residual mean
    and the fraction of positive residuals against pretraining steps."""
    plt = _pyplot()
    panels = (("effective_dim", "effective dimension (srank, δ=0.01)"), ("residual_mean", "residual mean"),
              ("residual_positive_frac", "fraction of residuals > 0"))
    paths = []
    cells = _by_cell(records)
    colors = variant_colors(_variants(records))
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
                    ax.plot(steps, mean, label=variant, color=colors[variant])
                    ax.fill_between(steps, mean - se, mean + se, alpha=0.2, color=colors[variant])
            ax.set(xlabel="pretraining steps", ylabel=label)
            ax.grid(alpha=0.3)
        axes[1].axhline(0.0, color="black", lw=0.8)
        axes[0].legend(fontsize=8)
        fig.suptitle(dataset)
        paths.append(_save(fig, out_dir / f"diagnostics_{dataset}.png"))
    return paths


def plot_profiles(taus: np.ndarray, profiles: dict[str, np.ndarray], bands: dict[str, np.ndarray],
                  out_dir: pathlib.Path, colors: dict[str, Any]) -> pathlib.Path:
    """``profiles.png``: rliable's performance profiles with their 95% bands, each variant in its colour of
    ``colors`` (:func:`variant_colors`, as in the curves)."""
    fig, ax = _pyplot().subplots(figsize=(6.4, 4.2))
    for variant, profile in profiles.items():
        ax.plot(taus, profile, label=variant, color=colors[variant])
        ax.fill_between(taus, bands[variant][0], bands[variant][1], alpha=0.15, color=colors[variant])
    ax.set(xlabel="normalised score τ", ylabel="fraction of runs with score > τ", ylim=(0, 1.02))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, out_dir / "profiles.png")


def plot_improvement(improvement: dict[tuple[str, str], dict[str, Any]], out_dir: pathlib.Path) -> pathlib.Path:
    """``improvement.png``: P(a > b) with its 95% interval per pair (rliable's figure, drawn with matplotlib)."""
    fig, ax = _pyplot().subplots(figsize=(6.4, 0.5 + 0.45 * len(improvement)))
    for row, s in enumerate(improvement.values()):
        ax.plot([s["low"], s["high"]], [row, row], lw=6, alpha=0.5, color="tab:blue")
        ax.plot([s["p"]], [row], "o", color="black")
    ax.set_yticks(range(len(improvement)), [f"{a} > {b}" for a, b in improvement], fontsize=8)
    ax.axvline(0.5, color="black", lw=0.8, ls="--")
    ax.set(xlabel="P(a > b)", xlim=(0, 1))
    ax.invert_yaxis()
    return _save(fig, out_dir / "improvement.png")


# ----------------------------------------------------------------------------- the report
def _header(records: list[dict[str, Any]], protocol: str) -> list[str]:
    descriptions = sorted({r["settings"]["protocol_description"] for r in records
                           if isinstance(r.get("settings"), dict) and "protocol_description" in r["settings"]})
    wall = sum(r.get("wall_time_s", 0.0) for r in records)
    return [f"# Sweep report: protocol `{protocol}`", "", *[f"- {d}" for d in descriptions],
            f"- {len(records)} finished cells, {wall / 3600:.2f} h of cell wall time in all",
            "- final normalised score = D4RL-normalised return at the last evaluation; "
            "cells: mean ± standard error (seeds)", "",
            f"    python benchmarks/report.py --protocol {protocol}", ""]


def markdown(records: list[dict[str, Any]], protocol: str, statistics: dict[str, Any] | None = None,
             cards: dict[str, dict[str, Any]] | None = None) -> str:
    """The report's markdown.

    :param records: the cells' records
    :param protocol: the protocol's name
    :param statistics: :func:`compute_statistics`'s (default: computed here)
    :param cards: the datasets' cards (:func:`load_dataset_cards`); None or empty: no datasets section
    """
    lines = _header(records, protocol)
    if not records:
        return "\n".join([*lines, f"No finished cells yet for protocol `{protocol}`: run `python benchmarks/sweep.py "
                          f"--protocol {protocol}` (it resumes cell by cell), then this report again.", ""])
    statistics = statistics or compute_statistics(records)
    lines += ["## Cells", "", *coverage_markdown(records), *(datasets_markdown(records, cards) if cards else []),
              "## Final normalised score per dataset", "", *score_markdown(records), *horizon_markdown(records)]
    lines += statistics_markdown(statistics)
    lines += [*paper_figures_markdown(), *claims_markdown(records), *robustness_markdown(records),
              *per_dataset_claims_markdown(records), *ablations_markdown(records)]
    datasets = sorted({r["dataset"] for r in records})
    lines += ["## Plots", "", *[f"![{d}](curves_{d}.png)" for d in datasets]]
    lines += [f"![{d} diagnostics](diagnostics_{d}.png)" for d in datasets
              if any(r.get("effective_dim") for r in records if r["dataset"] == d)]
    return "\n".join(lines) + "\n"


def compute_statistics(records: list[dict[str, Any]], reps: int = REPS, seed: int = 0) -> dict[str, Any]:
    """rliable's IQM with intervals, performance profiles (with bands) and probability of improvement.

    :param records: the cells' records (at least one)
    :param reps: bootstrap replicates of the IQM and probability-of-improvement intervals
    :param seed: seed of their resampling
    :return: ``{"iqm", "taus", "profiles", "bands", "improvement", "reps"}``
    """
    top = max(100.0, max(r["final_normalized_score"] for r in records))
    taus = np.linspace(0.0, math.ceil(top / 10) * 10, 101)
    profiles, bands = performance_profiles(records, taus, min(reps, PROFILE_REPS), seed)
    return {"iqm": iqm_by_variant(records, reps, seed), "taus": taus, "profiles": profiles, "bands": bands,
            "improvement": probability_of_improvement(records, reps, seed), "reps": reps}


def write_report(protocol: str, results_root: str | os.PathLike = RESULTS, out_dir: str | os.PathLike | None = None,
                 reps: int = REPS, plots: bool = True) -> dict[str, Any]:
    """Write ``report.md`` and the PNGs of a protocol's finished cells.

    :param protocol: the protocol's name
    :param results_root: the sweep's results root
    :param out_dir: where to write (default ``benchmarks/results/<protocol>``)
    :param reps: bootstrap replicates of the intervals
    :param plots: draw the PNGs too; without, only ``report.md`` is written and the PNGs already there are left as
        they are (a running sweep's frequent commits then add kilobytes, not a new set of images each time)
    :return: ``{"report": path, "plots": [paths], "records": n}``
    :raises ReportError: a cell file that is not a record, or rliable missing (when there are cells)
    """
    out = pathlib.Path(out_dir) if out_dir is not None else HERE / "results" / protocol
    records = load_results(results_root, protocol)
    statistics = compute_statistics(records, reps) if records else None
    out.mkdir(parents=True, exist_ok=True)
    drawn: list[pathlib.Path] = []
    if statistics is not None and plots:
        drawn += plot_learning_curves(records, out) + plot_diagnostics(records, out)
        drawn.append(plot_profiles(statistics["taus"], statistics["profiles"], statistics["bands"], out,
                                   variant_colors(_variants(records))))
        if statistics["improvement"]:
            drawn.append(plot_improvement(statistics["improvement"], out))
    cards = add_source_versions(load_dataset_cards(results_root, protocol), records, results_root)
    text = markdown(records, protocol, statistics, cards)
    report = write_file_atomically(out / "report.md", lambda tmp: tmp.write_text(text))
    return {"report": report, "plots": drawn, "records": len(records)}


def finished_since(records: list[dict[str, Any]], since: str) -> list[str]:
    """The cells finished at or after ``since`` (ISO 8601 UTC, e.g. ``2026-12-17T10:37``, against the records'
    ``finished_at``), oldest first: a line each with the final score, the evaluations before it and the CPU time,
    what a closing note quotes. Copies of another protocol's cells (``reused_from``) are counted in a last line, not
    listed: their own protocol lists them.

    :raises ReportError: ``since`` is not a date and time of that form
    """
    try:
        start = datetime.datetime.fromisoformat(since.removesuffix("Z")).replace(tzinfo=datetime.timezone.utc)
    except ValueError:
        raise ReportError(f"--since: expected a UTC date and time like 2026-12-17T10:37, got {since!r}") from None

    def when(record: dict[str, Any]) -> datetime.datetime | None:
        try:
            stamp = datetime.datetime.fromisoformat(str(record.get("finished_at", "")).removesuffix("Z"))
        except ValueError:
            return None
        return stamp.replace(tzinfo=datetime.timezone.utc)

    recent = [r for t, r in sorted(((when(r), r) for r in records), key=lambda pair: pair[0] or start)
              if t is not None and t >= start]
    copies = [r for r in recent if r.get("reused_from")]
    lines = []
    for r in (r for r in recent if not r.get("reused_from")):
        evaluations = ", ".join(f"{x:.1f}" for x in (r.get("eval") or {}).get("normalized_scores", [])[:-1])
        cpu = r.get("cpu_time_s")
        lines.append(f"{r['finished_at']} {r['dataset']}/{r['variant']}/seed{r['seed']}: "
                     f"{r['final_normalized_score']:.1f}" + (f" (evaluations before: {evaluations})" if evaluations else "")
                     + (f", {cpu / 60:.0f} CPU min" if cpu else ""))
    if copies:
        lines.append(f"(and {len(copies)} copies of other protocols' cells, e.g. {copies[0]['reused_from']})")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--protocol", default="mini")
    parser.add_argument("--results", default=str(RESULTS), help="the sweep's results root")
    parser.add_argument("--out", default=None, help="output folder (default benchmarks/results/<protocol>)")
    parser.add_argument("--reps", type=int, default=REPS, help=f"bootstrap replicates (default {REPS})")
    parser.add_argument("--no-plots", action="store_true",
                        help="write report.md only, leaving the PNGs as they are (for a running sweep's commits)")
    parser.add_argument("--since", default=None, metavar="UTC",
                        help="print the cells finished since then (e.g. 2026-12-17T10:37) and write nothing")
    args = parser.parse_args(argv)
    if args.since is not None:
        try:
            lines = finished_since(load_results(args.results, args.protocol), args.since)
        except ReportError as error:
            print(f"report.py: error: {error}", file=sys.stderr)
            return 2
        print("\n".join(lines) if lines else f"no {args.protocol} cell finished since {args.since}")
        return 0
    try:
        written = write_report(args.protocol, args.results, args.out, args.reps, plots=not args.no_plots)
    except ReportError as error:
        print(f"report.py: error: {error}", file=sys.stderr)
        return 2
    print(f"{written['report']}: {written['records']} finished cells, {len(written['plots'])} plots")
    print(written["report"].read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
