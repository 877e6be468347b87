"""A sweep's cells: where each one's file goes, its claim while it runs, its record, and reuse of an equal cell.

Each cell trains one variant on one dataset with one seed and writes one JSON file,
``<out>/<protocol>/<dataset>/<variant>/seed<k>.json`` (atomically: a temporary name renamed into place), or its
failure (``seed<k>.failed.json``). While it runs, ``seed<k>.claim`` names the process that runs it, so that several
sweeps over one results folder never run a cell twice, and ``seed<k>.run/`` holds its checkpoint and logs. A cell
that another protocol ran with the same settings (equal :func:`cell_signature`) is copied (``reused_from``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib
import platform
import re
import time
from typing import Any

from benchmarks.sweep.protocols import PROTOCOLS, Protocol
from benchmarks.sweep.variants import VARIANTS, canonical_settings, same_settings
from sb3_bisim.data.registry import DATASETS, PIXEL_DATASETS
from sb3_bisim.files import pid_alive, write_json_atomically


@dataclasses.dataclass(frozen=True)
class Cell:
    """One (dataset, variant, seed) of a protocol, with the dataset file it trains on.

    :param protocol: the protocol
    :param dataset: the dataset id
    :param variant: a key of ``VARIANTS``
    :param seed: the seed
    :param dataset_path: the dataset file (made by the sweep before any cell runs)
    :param out_root: the results root (``benchmarks.paths.SWEEP_RESULTS`` by default)
    :param dataset_size: the transitions ``dataset_path`` was generated with (a worker that does not see the file,
        e.g. on another Ray node, generates it from the same id, size and seed 0: the same bytes with the same mujoco
        release and CPU; the cell records its file's digest, ``settings.dataset_sha256``)
    """

    protocol: Protocol
    dataset: str
    variant: str
    seed: int
    dataset_path: str
    out_root: str
    dataset_size: int | None = None

    @property
    def path(self) -> pathlib.Path:
        return result_path(self.out_root, self.protocol.name, self.dataset, self.variant, self.seed)


def result_path(out_root: str | os.PathLike, protocol: str, dataset: str, variant: str, seed: int) -> pathlib.Path:
    """``<out_root>/<protocol>/<dataset key>/<variant>/seed<seed>.json`` (see :func:`dataset_key`), always inside
    ``out_root``."""
    root = pathlib.Path(out_root)
    path = root / protocol / dataset_key(dataset) / variant / f"seed{seed}.json"
    if not path.resolve().is_relative_to(root.resolve()):
        raise ValueError(f"cell {protocol}/{dataset}/{variant}/seed{seed}: its result path {path} leaves --out {root}")
    return path


def is_finished(path: pathlib.Path) -> bool:
    """Whether a cell's file exists and holds a final score (a file is only ever written whole)."""
    try:
        return "final_normalized_score" in json.loads(path.read_text())
    except (OSError, ValueError):
        return False


#: the protocol fields a cell's result depends on (the others, e.g. its lists of datasets, seeds and variants, or the
#: checkpoint interval, which exact resume makes irrelevant, do not)
CELL_FIELDS = ("pretrain_steps", "td3bc_steps", "eval_freq", "eval_episodes", "diagnostic_every", "final_eval_episodes",
               "td3bc_kwargs", "pretrain_kwargs", "smoke")


def cell_signature(protocol: dict[str, Any], dataset: str, variant: dict[str, Any], seed: int) -> dict[str, Any]:
    """What a cell's result depends on, as JSON: the dataset and its size, the variant's definition
    (:func:`~benchmarks.sweep.variants.canonical_settings`: a None c_r as the value it gives), the seed and the protocol's
    :data:`CELL_FIELDS` (``protocol`` as ``dataclasses.asdict`` gives it, or as a cell file records it)."""
    # a field a cell file predates has its default (e.g. td3bc_kwargs, which older files do not record)
    defaults = {f.name: f.default for f in dataclasses.fields(Protocol)}
    size = dict((k, v) for k, v in protocol.get("dataset_sizes") or ()).get(dataset, protocol["dataset_size"])
    return json.loads(json.dumps({"dataset": dataset, "dataset_size": size, "variant": canonical_settings(variant),
                                  "seed": seed,
                                  **{k: protocol.get(k, defaults[k]) for k in CELL_FIELDS}}))


def planned_signature(cell: Cell) -> dict[str, Any]:
    """:func:`cell_signature` of a planned cell."""
    return cell_signature(dataclasses.asdict(cell.protocol), cell.dataset, VARIANTS[cell.variant].as_dict(), cell.seed)


def find_same_cell(cell: Cell) -> pathlib.Path | None:
    """A finished cell under the same results root whose result this cell would reproduce (equal
    :func:`cell_signature`: same dataset and size, variant settings, seed, steps and evaluation), or None: the same
    variant in another protocol, else a variant of the same settings under another name
    (:func:`~benchmarks.sweep.variants.same_settings`: ablations' ``simsr_rs_tau0.6`` is ``simsr_rs_ebs``) in any protocol.
    A copy (``reused_from``) is never a source."""
    want = planned_signature(cell)
    candidates = [(other, variant) for variant in same_settings(cell.variant, VARIANTS) for other in PROTOCOLS
                  if (other, variant) != (cell.protocol.name, cell.variant)]
    for other, variant in candidates:
        path = result_path(cell.out_root, other, cell.dataset, variant, cell.seed)
        try:
            record = json.loads(path.read_text())
            settings = record["settings"]
            if "final_normalized_score" in record and "reused_from" not in record and cell_signature(
                    settings["protocol"], record["dataset"], settings["variant"], record["seed"]) == want:
                return path
        except (OSError, ValueError, KeyError, TypeError):
            continue
    return None


def reuse_cell(cell: Cell, source: pathlib.Path) -> None:
    """Write ``cell``'s file as a copy of the equal cell ``source`` (:func:`find_same_cell`), saying so in
    ``reused_from`` and recording this protocol (and this cell's variant name, where the source's variant has the
    same settings under another) in it; its wall time stays the source's."""
    record = json.loads(source.read_text())
    record.update(protocol=cell.protocol.name, variant=cell.variant, reused_from=str(source.relative_to(cell.out_root)))
    record["settings"] = {**record["settings"], "protocol": dataclasses.asdict(cell.protocol),
                          "protocol_description": cell.protocol.describe()}
    write_json_atomically(cell.path, record)


def run_folder(cell: Cell) -> pathlib.Path:
    """A cell's run folder while it runs (``seed<k>.run/``: its checkpoint and logs; removed when the cell is done)."""
    return cell.path.with_suffix(".run")


def dataset_key(dataset: str) -> str:
    """The name of a dataset's folder in the results: a registry id itself, a file a safe name inside ``--out``.

    A file's key is its stem with every character outside ``[A-Za-z0-9._-]`` replaced, plus 8 hex digits of the hash of
    its absolute path (two files of one name do not share a folder), e.g. ``file-hopper_tiny-1a2b3c4d``.
    """
    if dataset in DATASETS or dataset in PIXEL_DATASETS:
        return dataset
    path = pathlib.Path(dataset).expanduser().resolve()
    stem = re.sub(r"[^A-Za-z0-9._-]", "_", path.stem).strip("._") or "dataset"
    return f"file-{stem[:60]}-{hashlib.sha256(str(path).encode()).hexdigest()[:8]}"


def write_outcome(cell: Cell, outcome: dict[str, Any]) -> None:
    """Write a cell's record (``seed<k>.json``) or its failure (``seed<k>.failed.json``, replaced by a later success)."""
    failed = cell.path.with_suffix(".failed.json")
    if outcome["status"] == "done":
        write_json_atomically(cell.path, outcome["record"])
        failed.unlink(missing_ok=True)
    else:
        write_json_atomically(failed, {k: v for k, v in outcome.items() if k != "record"})


def claim_path(cell: Cell) -> pathlib.Path:
    """``seed<k>.claim``: which process runs the cell now (host, pid, start time)."""
    return cell.path.with_suffix(".claim")


def read_claim(cell: Cell) -> dict[str, Any] | None:
    """The holder of the cell's claim (``{}`` for an unreadable claim file), or None when there is no claim."""
    try:
        holder = json.loads(claim_path(cell).read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError):
        return {}
    return holder if isinstance(holder, dict) else {}


def is_stale(holder: dict[str, Any]) -> bool:
    """Whether a claim's holder is a process of this host that has died (a claim of another host is never stale)."""
    return holder.get("host") == platform.node() and isinstance(holder.get("pid"), int) and not pid_alive(holder["pid"])


def try_claim(cell: Cell) -> str | None:
    """Claim a cell for this process (a file made with ``O_EXCL``); None when claimed, else who holds it.

    Several sweeps over one results folder (a second one started to use more cores, or one on another machine
    with the folder shared) then never run the same cell twice. A claim of a dead process on this host is stale
    and taken over; a claim from another host is respected (delete ``seed<k>.claim`` by hand if that run died).
    """
    path = claim_path(cell)
    path.parent.mkdir(parents=True, exist_ok=True)
    me = {"host": platform.node(), "pid": os.getpid(), "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            holder = read_claim(cell) or {}
            if is_stale(holder):
                path.unlink(missing_ok=True)  # stale: that process died
                continue
            return f"{holder.get('host', '?')} pid {holder.get('pid', '?')} since {holder.get('started', '?')}"
        with os.fdopen(fd, "w") as f:
            json.dump(me, f)
        return None
    return "a claim that keeps coming back"
