"""The code outside the package (the benchmarks package, tools/) imports only names the package and it still define.

A rename in the package broke ``benchmarks/dataset_table.py`` unnoticed (it imported ``sb3_bisim.cli.dataset_summary``
after that became ``OfflineDataset.summary``): no test ran the script. Running each script's ``--help`` costs seconds
a script; this reads their imports instead and looks each name up.
"""

from __future__ import annotations

import ast
import importlib
import importlib.util
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
#: every module of the benchmarks package and every script of tools/
SCRIPTS = sorted([*(ROOT / "benchmarks").rglob("*.py"), *(ROOT / "tools").glob("*.py")])


def _top_level_names(path: Path) -> set[str]:
    """Names a script module defines or imports at its top level (what ``from script import name`` can take)."""
    names: set[str] = set()
    for node in ast.parse(path.read_text(), str(path)).body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            names |= {n.id for t in targets for n in ast.walk(t) if isinstance(n, ast.Name)}
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names |= {(a.asname or a.name).split(".")[0] for a in node.names}
    return names


def _benchmarks_file(module: str, root: Path = ROOT) -> Path | None:
    """The file of a module of the benchmarks package (``benchmarks.sweep.cells``), None when there is none."""
    base = root.joinpath(*module.split("."))
    return next((p for p in (base.with_suffix(".py"), base / "__init__.py") if p.is_file()), None)


def missing_imports(path: Path, root: Path = ROOT) -> list[str]:
    """``module.name`` for each name ``path`` imports (anywhere in it) from sb3_bisim, the benchmarks package (under
    ``root``) or a sibling script that is not there."""
    siblings = {p.stem: p for p in path.parent.glob("*.py")}
    missing = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            root_name = node.module.split(".")[0]
            if root_name == "benchmarks":
                source = _benchmarks_file(node.module, root)
                if source is None:
                    missing.append(node.module)
                    continue
                defined = _top_level_names(source)
                missing += [f"{node.module}.{a.name}" for a in node.names
                            if a.name not in defined and _benchmarks_file(f"{node.module}.{a.name}", root) is None]
            elif root_name == "sb3_bisim":
                module = importlib.import_module(node.module)
                missing += [f"{node.module}.{a.name}" for a in node.names
                            if a.name != "*" and not hasattr(module, a.name)
                            and importlib.util.find_spec(f"{node.module}.{a.name}") is None]
            elif node.module in siblings:
                defined = _top_level_names(siblings[node.module])
                missing += [f"{node.module}.{a.name}" for a in node.names if a.name not in defined]
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "sb3_bisim" and importlib.util.find_spec(alias.name) is None:
                    missing.append(alias.name)
                elif alias.name.split(".")[0] == "benchmarks" and _benchmarks_file(alias.name, root) is None:
                    missing.append(alias.name)
    return missing


def test_there_are_scripts_to_check() -> None:
    assert {"benchmarks/sweep/cli.py", "benchmarks/report/cli.py", "benchmarks/probes/dataset_table.py",
            "tools/train_behaviour.py"} <= {p.relative_to(ROOT).as_posix() for p in SCRIPTS}


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_script_imports_exist(script: Path) -> None:
    assert missing_imports(script) == []


def test_the_check_sees_a_missing_name(tmp_path: Path) -> None:
    (tmp_path / "helper.py").write_text("X = 1\ndef f():\n    pass\n")
    (tmp_path / "benchmarks" / "sweep").mkdir(parents=True)
    (tmp_path / "benchmarks" / "sweep" / "__init__.py").write_text("")
    (tmp_path / "benchmarks" / "sweep" / "cells.py").write_text("def result_path():\n    pass\n")
    script = tmp_path / "script.py"
    script.write_text("from sb3_bisim.cli import dataset_summary\nfrom sb3_bisim import TD3BC\n"
                      "from helper import X, f, g\nimport sb3_bisim.nonexistent\n"
                      "from benchmarks.sweep import cells, nothing\nfrom benchmarks.sweep.cells import result_path, gone\n"
                      "import benchmarks.nowhere\n"
                      "def main():\n    from sb3_bisim.objectives import not_a_loss\n")
    assert sorted(missing_imports(script, tmp_path)) == [
        "benchmarks.nowhere", "benchmarks.sweep.cells.gone", "benchmarks.sweep.nothing", "helper.g",
        "sb3_bisim.cli.dataset_summary", "sb3_bisim.nonexistent", "sb3_bisim.objectives.not_a_loss"]


SHELL_SCRIPTS = sorted([*(ROOT / "benchmarks").glob("*.sh"), *(ROOT / ".ci").glob("*.sh"), ROOT / ".ci" / "run"])


@pytest.mark.parametrize("script", SHELL_SCRIPTS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_shell_script_parses(script: Path) -> None:
    result = subprocess.run(["bash", "-n", str(script)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


def test_background_script_refuses_an_unknown_command_and_names_the_commands() -> None:
    result = subprocess.run(["bash", str(ROOT / "benchmarks" / "background.sh"), "bogus"], capture_output=True, text=True)
    assert result.returncode == 2
    assert "unknown command bogus" in result.stderr and "start [workers]" in result.stderr


def test_background_estimate_reads_each_dry_run_and_adds_them_up(tmp_path: Path) -> None:
    # a stand-in for the sweep venv's python: the dry run's last lines, 1.5 core-hours a queue line
    fake = tmp_path / "sweepvenv" / "bin" / "python"
    fake.parent.mkdir(parents=True)
    fake.write_text("#!/bin/sh\necho 'would run x'\n"
                    "echo 'estimated cost of the 5 cells to run: 1.5 core-hours (from 9 finished cells); 1.5 h on 1 "
                    "worker(s)'\necho 'done: 0 ran'\necho 'total: 2.0 core-hours (120 core-min), one core per process'\n")
    fake.chmod(0o755)
    result = subprocess.run(["bash", str(ROOT / "benchmarks" / "background.sh"), "estimate"], capture_output=True,
                            text=True, env={**os.environ, "SWEEP_WORK": str(tmp_path)})
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    # the four queue lines of worker 2 (the drop-in example's from its own dry run's total), then the sum
    assert len(lines) == 5 and lines[-1] == "in all: 6.5 core-hours (cells running now count as left)"
    assert lines[0] == "recipe (all variants): 5 cells to run: 1.5 core-hours (from 9 finished cells)"
    assert lines[1] == "dropin (issue 46): 2.0 core-hours"
    assert lines[2] == "authors (all variants) seeds 0: 5 cells to run: 1.5 core-hours (from 9 finished cells)"
    assert lines[3] == "authors (all variants) seeds 1,2: 5 cells to run: 1.5 core-hours (from 9 finished cells)"
    # status-file: the same estimate in a markdown file written whole (no temp file left beside it)
    status = tmp_path / "status.md"
    result = subprocess.run(["bash", str(ROOT / "benchmarks" / "background.sh"), "status-file", str(status)],
                            capture_output=True, text=True, env={**os.environ, "SWEEP_WORK": str(tmp_path)})
    assert result.returncode == 0, result.stderr
    text = status.read_text()
    assert text.startswith("# The background sweeps\n") and "- in all: 6.5 core-hours" in text
    assert "- recipe (all variants): 5 cells to run: 1.5 core-hours" in text and "Cells finished in the last 12" in text
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith("status.md")] == ["status.md"]


def test_background_status_file_stopped_mid_write_leaves_the_old_file_and_no_temp_file(tmp_path: Path) -> None:
    # a stand-in python that blocks, so the TERM that `stop` sends the process group lands while the file is written
    fake = tmp_path / "sweepvenv" / "bin" / "python"
    fake.parent.mkdir(parents=True)
    started = tmp_path / "started"
    fake.write_text(f"#!/bin/sh\ntouch {started}\nexec sleep 60\n")
    fake.chmod(0o755)
    status = tmp_path / "status.md"
    status.write_text("old\n")
    proc = subprocess.Popen(["bash", str(ROOT / "benchmarks" / "background.sh"), "status-file", str(status)],
                            env={**os.environ, "SWEEP_WORK": str(tmp_path)}, start_new_session=True)
    try:
        deadline = time.monotonic() + 30
        while not started.exists() and time.monotonic() < deadline:  # the temp file is open, inside the estimate
            time.sleep(0.05)
        assert started.exists() and [p for p in tmp_path.iterdir() if p.name.startswith("status.md.")]
        os.killpg(proc.pid, signal.SIGTERM)
        assert proc.wait(timeout=20) == 143
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith("status.md")) == ["status.md"]
    assert status.read_text() == "old\n"


def test_background_worker_runs_its_queue_lines_with_their_variants_datasets_and_seeds(tmp_path: Path) -> None:
    # worker 1 against a stand-in python that records each sweep's arguments, in a shared clone as its worktree
    calls = tmp_path / "calls.txt"
    fake = tmp_path / "sweepvenv" / "bin" / "python"
    fake.parent.mkdir(parents=True)
    fake.write_text(f"#!/bin/sh\necho \"$*\" >> {calls}\n")
    fake.chmod(0o755)
    subprocess.run(["git", "clone", "--quiet", "--shared", "--no-checkout", str(ROOT), str(tmp_path / "sweep-wt1")],
                   check=True)
    result = subprocess.run(["bash", str(ROOT / "benchmarks" / "background.sh"), "worker", "1"], capture_output=True,
                            text=True, env={**os.environ, "SWEEP_WORK": str(tmp_path)})
    assert result.returncode == 0, result.stderr
    runs = [line.split(" --out ")[0] for line in calls.read_text().splitlines()]
    # "-" stands for the protocol's own variants and datasets
    assert runs == ["benchmarks/sweep.py --protocol recipe", "benchmarks/sweep.py --protocol authors --seeds 0",
                    "benchmarks/sweep.py --protocol authors --seeds 1,2"]
    assert "=== " in result.stdout and "authors" in result.stdout and "seeds 0" in result.stdout
    # from the commit benchmarks/results/sweep_ref.txt names, not main's HEAD
    ref = (ROOT / "benchmarks" / "results" / "sweep_ref.txt").read_text().strip()
    assert subprocess.run(["git", "-C", str(tmp_path / "sweep-wt1"), "rev-parse", "HEAD"], capture_output=True,
                          text=True, check=True).stdout.strip() == ref


def _worker_with_a_deadline(tmp_path: Path, answer: str) -> tuple[subprocess.CompletedProcess, list[str]]:
    """Worker 1 with a deadline an hour away, beside a stand-in python that answers benchmarks.sweep.fit for authors
    seed 0 with ``answer`` once (later asks get nothing) and records every call: its result and the calls."""
    calls = tmp_path / "calls.txt"
    fake = tmp_path / "sweepvenv" / "bin" / "python"
    fake.parent.mkdir(parents=True)
    fake.write_text(f"#!/bin/sh\necho \"$*\" >> {calls}\n"
                    'case "$*" in *benchmarks.sweep.fit*"--protocol authors --seeds 0 "*)\n'
                    f'  if [ ! -e {tmp_path}/picked ]; then touch {tmp_path}/picked; echo "{answer}"; fi ;;\nesac\n')
    fake.chmod(0o755)
    (tmp_path / "sweep-logs").mkdir()
    (tmp_path / "sweep-logs" / "deadline").write_text(f"{int(time.time()) + 3600}\n")
    subprocess.run(["git", "clone", "--quiet", "--shared", "--no-checkout", str(ROOT), str(tmp_path / "sweep-wt1")],
                   check=True)
    result = subprocess.run(["bash", str(ROOT / "benchmarks" / "background.sh"), "worker", "1"], capture_output=True,
                            text=True, env={**os.environ, "SWEEP_WORK": str(tmp_path)})
    assert result.returncode == 0, result.stderr
    return result, calls.read_text().splitlines()


def test_background_worker_with_a_deadline_runs_only_the_cells_that_fit_one_at_a_time(tmp_path: Path) -> None:
    result, lines = _worker_with_a_deadline(tmp_path, "hopper-medium-sampled-v5 td3bc 0 50.0")
    sweeps = [line.split(" --out ")[0] for line in lines if "benchmarks/sweep.py" in line]
    assert sweeps == ["benchmarks/sweep.py --protocol authors --variants td3bc --datasets hopper-medium-sampled-v5 "
                      "--seeds 0"]
    fits = [line for line in lines if "benchmarks.sweep.fit" in line]
    # recipe, authors seed 0 twice (the second time without the cell it ran), authors seeds 1,2
    assert [f.split(" --protocol ")[1].split(" --out ")[0] for f in fits] == ["recipe", "authors --seeds 0",
                                                                             "authors --seeds 0", "authors --seeds 1,2"]
    assert fits[2].endswith("--exclude hopper-medium-sampled-v5/td3bc/seed0")
    minutes = [float(f.split(" --minutes ")[1].split()[0]) for f in fits]
    assert all(58 <= m <= 60 for m in minutes)
    assert "to run in the" in result.stdout and "(~50.0 min," in result.stdout and "a fill" not in result.stdout
    assert all(" --fill " in f for f in fits[1:])  # the sweep's cells, not the drop-in's (no checkpoints)


def test_background_worker_logs_a_cell_that_does_not_fit_as_a_fill(tmp_path: Path) -> None:
    # the one cell fit gives is estimated beyond the hour left (fit --fill's pick when none fits)
    result, lines = _worker_with_a_deadline(tmp_path, "hopper-medium-sampled-v5 td3bc 0 130.0")
    assert "(~130.0 min, 59 left; a fill:" in result.stdout or "(~130.0 min, 60 left; a fill:" in result.stdout
    assert [line.split(" --out ")[0] for line in lines if "benchmarks/sweep.py" in line] == [
        "benchmarks/sweep.py --protocol authors --variants td3bc --datasets hopper-medium-sampled-v5 --seeds 0"]


def test_background_start_refuses_a_deadline_that_is_not_whole_minutes() -> None:
    for args in (["--for", "1.5h"], ["--for"], ["--until", "14:00"]):
        result = subprocess.run(["bash", str(ROOT / "benchmarks" / "background.sh"), "start", *args],
                                capture_output=True, text=True)
        assert result.returncode == 2, args
        assert "--for" in result.stderr or "unknown argument" in result.stderr


def test_background_commit_holds_exactly_the_cells_its_report_counts(tmp_path: Path) -> None:
    # a repository with background.sh and one finished cell; the stand-in python's report lists the cells it finds,
    # and a second cell finishes just after the first report read the folder (a worker, mid-commit)
    repo = tmp_path / "main"
    (repo / "benchmarks").mkdir(parents=True)
    (repo / "benchmarks" / "background.sh").write_text((ROOT / "benchmarks" / "background.sh").read_text())
    cells = repo / "benchmarks" / "results" / "sweep" / "authors" / "hopper-medium-sampled-v5" / "td3bc"
    cells.mkdir(parents=True)
    (cells / "seed0.json").write_text("{}\n")
    late = tmp_path / "late"
    fake = tmp_path / "sweepvenv" / "bin" / "python"
    fake.parent.mkdir(parents=True)
    fake.write_text(
        "#!/bin/sh\n"
        'case "$*" in *benchmarks.report*--no-plots*)\n'
        '  p=$(echo "$*" | sed "s/.*--protocol \\([a-z0-9]*\\).*/\\1/"); mkdir -p benchmarks/results/$p\n'
        '  (cd benchmarks/results/sweep/$p && find . -name "seed*.json" | sort) > benchmarks/results/$p/report.md\n'
        f'  if [ ! -e {late} ]; then touch {late}; echo "{{}}" > {cells}/seed1.json; fi ;;\n'
        "esac\n")
    fake.chmod(0o755)
    git_env = {**os.environ, "SWEEP_WORK": str(tmp_path), "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t",
               "GIT_COMMITTER_NAME": "t", "GIT_COMMITTER_EMAIL": "t@t"}
    subprocess.run(["git", "init", "--quiet", str(repo)], check=True)
    subprocess.run(["git", "-C", str(repo), "add", "benchmarks/background.sh"], check=True)
    subprocess.run(["git", "-C", str(repo), "commit", "--quiet", "-m", "init"], check=True, env=git_env)
    result = subprocess.run(["bash", str(repo / "benchmarks" / "background.sh"), "commit"], capture_output=True,
                            text=True, env=git_env)
    assert result.returncode == 0, result.stderr
    assert late.exists() and "committed" in result.stdout

    def committed(path: str) -> str:
        return subprocess.run(["git", "-C", str(repo), "show", f"HEAD:{path}"], capture_output=True, text=True,
                              check=True).stdout

    tree = subprocess.run(["git", "-C", str(repo), "ls-tree", "-r", "--name-only", "HEAD"], capture_output=True,
                          text=True, check=True).stdout.split()
    held = sorted("./" + p.split("sweep/authors/")[1] for p in tree if "sweep/authors/" in p)
    assert held == ["./hopper-medium-sampled-v5/td3bc/seed0.json", "./hopper-medium-sampled-v5/td3bc/seed1.json"]
    assert committed("benchmarks/results/authors/report.md").split() == held
