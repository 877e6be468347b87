#!/usr/bin/env bash
# The long sweeps in the background on one machine, resumable across sessions: a session's processes end with it, and
# a new session may start on a bare machine. The first seven protocols (paper12, ablations, representations,
# normalized, controls, horizon, recipe) are complete; the queues now run the drop-in example (issue 46) and then
# authors (the paper's scale).
#
#   bash benchmarks/background.sh setup            # venvs, d3rlpy's venv, worktrees (idempotent; 1.6 min when bare)
#   bash benchmarks/background.sh start [WORKERS] [--for MINUTES]
#                                                  # WORKERS (default 2) sweep workers + the commit loop, detached
#                                                  # (runs setup first where the venvs or worktrees are missing);
#                                                  # --for: the session's deadline, MINUTES from now (see below)
#   bash benchmarks/background.sh worker K         # one more worker (K = 1 or 2), in the foreground
#   bash benchmarks/background.sh stop             # end them (a running cell resumes from its checkpoint next time)
#   bash benchmarks/background.sh pause|resume     # SIGSTOP / SIGCONT the workers (for a benchmark on quiet cores)
#   bash benchmarks/background.sh status           # processes, the last finished cells, counts per protocol
#   bash benchmarks/background.sh estimate         # core-hours left per queue line (the sweep's --dry-run; ~30 s)
#   bash benchmarks/background.sh status-file [F]  # counts, estimate and the last 12 h's cells into F (markdown;
#                                                  # default benchmarks/results/sweep_status.md, which commit writes)
#
# Each worker runs from its own git worktree of the commit named in benchmarks/results/sweep_ref.txt (tagged
# sweep-authors where the tag exists; SWEEP_REF overrides it), so that neither edits to main mid-session nor the
# redesign on main change the code a cell runs, at nice 19 with one torch thread, and writes its cells into main's
# benchmarks/results/sweep. That commit has the sweep as the script benchmarks/sweep.py (the worker's command line
# below; main has it as the package, python -m benchmarks.sweep). The workers go through the same queue in different
# orders; a cell claimed by one is skipped by the other (the sweep's claim files), so they split the work. Every 30 minutes the commit loop copies the cells one
# protocol can take from another (--reuse-only), regenerates the reports without plots and commits the finished
# cells the reports counted, by pathspec, under the lock /tmp/git.lock (take the same lock for a commit of your own
# while it runs).
# A session's processes end with it and a new session starts on a bare machine, so a cell still running at the end
# is lost whole, checkpoint and all. With a deadline (start --for MINUTES writes it to $LOGS/deadline; a worker started
# later reads the same file), a worker runs one cell at a time and only cells whose estimate fits in the minutes left
# (python -m benchmarks.sweep.fit; the drop-in example's cells by its --dry-run estimates). When no sweep cell fits,
# it runs one anyway while 15 minutes or more are left (fit --fill: checkpointed cells first), since its core would
# idle otherwise: a session that finds this disk kept (it happens) resumes it from its checkpoints, and fit then
# counts only its steps left. It stops when nothing is left to run. Without a deadline it runs each queue line whole.
# Datasets are generated on first use into $SB3_BISIM_DATA (default ~/.sb3_bisim/datasets) with mujoco 4.0.1, the
# version the committed cells record; a file made on another CPU still has other bytes (rounding), which the
# dataset cards keep apart (benchmarks.sweep.datasets.record_dataset).
set -euo pipefail
MAIN="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
WORK="${SWEEP_WORK:-$(dirname "$MAIN")}"
VENV="$WORK/sweepvenv"
D3RLPY="$WORK/d3rlpyvenv"
LOGS="$WORK/sweep-logs"
OUT="$MAIN/benchmarks/results/sweep"
MUJOCO_VERSION="4.0.1"
PY="$VENV/bin/python"
# the commit the workers run: a file in the repository (a new clone has no local tags)
SWEEP_REF="${SWEEP_REF:-$(cat "$MAIN/benchmarks/results/sweep_ref.txt" 2>/dev/null || true)}"
# the drop-in example of issue 46 (benchmarks/probes/dropin.py), from its own worktree of the commit in
# benchmarks/results/dropin_ref.txt (the sweep's commit predates it), its cells into main's results
DROPIN_REF="${DROPIN_REF:-$(cat "$MAIN/benchmarks/results/dropin_ref.txt" 2>/dev/null || true)}"
DROPIN_WT="$WORK/dropin-wt"
DROPIN_OUT="$MAIN/benchmarks/results/dropin/cells"
# every protocol the background sweeps ran or run, in the order the status and the commits list them
PROTOCOLS="paper12 ablations representations normalized controls horizon recipe authors"
# the protocols the queues run now: their reports are rebuilt by the commit loop (the others' are final; recipe's
# since 040ca3d, its plots with them)
ACTIVE="authors"
# one sweep per line: protocol, and where only some of its cells are this queue's, the variants, datasets and seeds
# ("-": the protocol's own)
# (those six protocols are complete; their queue lines are in the history, 178d660)
# now: recipe first (36 cells, paper12's sizes on the sampled-recipe data: is the expert gap the data's or the
# scale's?), then authors seed 0 of all 18 cells (an interim report), then its seeds 1 and 2. Both workers walk the
# same lines; the claim files split the cells between them
# both workers run the drop-in example (issue 46, "dropin": 15 cells, ~14.5 core-hours; its cell locks split them)
# between recipe and authors: it closes an issue in a few sessions, where authors needs ~100 core-hours
QUEUE_1=("recipe" "dropin" "authors - - 0" "authors - - 1,2")
QUEUE_2=("recipe" "dropin" "authors - - 0" "authors - - 1,2")

need_ref() {  # the workers' commit must be named before a worktree is made or checked out
  if [ -z "$SWEEP_REF" ]; then echo "no commit for the workers: benchmarks/results/sweep_ref.txt or SWEEP_REF" >&2; exit 2; fi
}

setup() {
  need_ref
  mkdir -p "$LOGS"
  if [ ! -x "$PY" ]; then python3 -m venv "$VENV"; fi
  "$PY" -m pip install --quiet torch==2.13.0
  # the package's dependencies (its code comes from the worktrees, by PYTHONPATH); mujoco pinned for the datasets
  "$PY" -m pip install --quiet -e "$MAIN[plots,report]" "mujoco==$MUJOCO_VERSION"
  bash "$MAIN/benchmarks/setup_d3rlpy.sh" "$D3RLPY"
  for k in 1 2; do
    if [ ! -d "$WORK/sweep-wt$k" ]; then git -C "$MAIN" worktree add --quiet --detach "$WORK/sweep-wt$k" "$SWEEP_REF"; fi
  done
  if [ -n "$DROPIN_REF" ] && [ ! -d "$DROPIN_WT" ]; then
    git -C "$MAIN" worktree add --quiet --detach "$DROPIN_WT" "$DROPIN_REF"
  fi
  "$PY" -c "import mujoco, torch; print('sweep venv: mujoco', mujoco.__version__, 'torch', torch.__version__)"
}

worker() {  # worker K: its queue, one sweep after another, from its worktree at $SWEEP_REF
  local k="$1" wt="$WORK/sweep-wt$1" line protocol variants datasets seeds
  need_ref
  git -C "$wt" checkout --quiet --detach "$SWEEP_REF"
  local -n queue="QUEUE_$k"
  for line in "${queue[@]}"; do
    read -r protocol variants datasets seeds <<<"$line"
    [ "$variants" = "-" ] && variants=""
    [ "$datasets" = "-" ] && datasets=""
    if [ "$protocol" = "dropin" ]; then
      if [ -s "$LOGS/deadline" ]; then run_dropin_fitted "$k"; else run_dropin "$k"; fi
      continue
    fi
    if [ -s "$LOGS/deadline" ]; then
      # a queue line limited to some variants or datasets has no fitted form: it runs whole
      if [ -z "$variants" ] && [ -z "$datasets" ]; then run_fitted "$k" "$protocol" "$seeds"; continue; fi
    fi
    echo "=== $(date -u +%FT%TZ) worker $k at $(git -C "$wt" rev-parse --short HEAD): $protocol ${variants:-} ${datasets:-}" \
      "${seeds:+seeds $seeds}"
    run_sweep "$k" "$protocol" "$variants" "$datasets" "$seeds"
  done
  echo "=== $(date -u +%FT%TZ) worker $k: queue done"
}

run_sweep() {  # K PROTOCOL VARIANTS DATASETS SEEDS (empty: the protocol's): the sweep from worker K's worktree
  local wt="$WORK/sweep-wt$1"
  (cd "$wt" && OMP_NUM_THREADS=1 PYTHONPATH="$wt" nice -n 19 "$PY" benchmarks/sweep.py --protocol "$2" \
    ${3:+--variants "$3"} ${4:+--datasets "$4"} ${5:+--seeds "$5"} \
    --out "$OUT" --nice 19 --d3rlpy-python "$D3RLPY/bin/python") || true
}

minutes_left() {  # whole minutes until the deadline in $LOGS/deadline (epoch seconds; negative once past)
  echo $(( ($(cat "$LOGS/deadline") - $(date +%s)) / 60 ))
}

run_fitted() {  # K PROTOCOL SEEDS: one cell at a time, each one whose estimate fits before the deadline
  local k="$1" protocol="$2" seeds="$3" left pick d v s m fill tried=()
  while true; do
    left="$(minutes_left)"
    pick="$(cd "$MAIN" && PYTHONPATH="$MAIN" OMP_NUM_THREADS=1 nice -n 19 "$PY" -m benchmarks.sweep.fit \
      --protocol "$protocol" ${seeds:+--seeds "$seeds"} --out "$OUT" --minutes "$left" --fill \
      --exclude "${tried[@]}")" || {
      echo "=== $(date -u +%FT%TZ) worker $k: benchmarks.sweep.fit failed"; return 0; }
    if [ -z "$pick" ]; then
      echo "=== $(date -u +%FT%TZ) worker $k: no $protocol cell${seeds:+ of seeds $seeds} to run in the $left min left"
      return 0
    fi
    read -r d v s m <<<"$pick"
    tried+=("$d/$v/seed$s")  # once each: a cell that fails or is taken by the other worker is not picked again
    fill=""
    awk -v m="$m" -v left="$left" 'BEGIN { exit !(m > left) }' &&
      fill="; a fill: it will not finish by the deadline, its checkpoints keep its progress if this disk is kept"
    echo "=== $(date -u +%FT%TZ) worker $k at $(git -C "$WORK/sweep-wt$k" rev-parse --short HEAD): $protocol $d $v" \
      "seed $s (~$m min, $left left$fill)"
    run_sweep "$k" "$protocol" "$v" "$d" "$s"
  done
}

run_dropin() {  # the drop-in example's cells left, from its worktree at $DROPIN_REF (resumable: finished cells skipped)
  local k="$1"
  if [ -z "$DROPIN_REF" ] || [ ! -d "$DROPIN_WT" ]; then echo "=== worker $k: no dropin worktree (setup)"; return 0; fi
  git -C "$DROPIN_WT" checkout --quiet --detach "$DROPIN_REF"
  echo "=== $(date -u +%FT%TZ) worker $k at $(git -C "$DROPIN_WT" rev-parse --short HEAD): dropin"
  (cd "$DROPIN_WT" && OMP_NUM_THREADS=1 PYTHONPATH="$DROPIN_WT" nice -n 19 "$PY" -m benchmarks.probes.dropin \
    --out "$DROPIN_OUT" --work "$WORK/dropin-work" --threads 1) || true
}

run_dropin_fitted() {  # worker K: the drop-in cells one at a time, each one whose --dry-run estimate fits before the deadline
  local k="$1" left pick name m tried=" " e v s
  if [ -z "$DROPIN_REF" ] || [ ! -d "$DROPIN_WT" ]; then echo "=== worker $k: no dropin worktree (setup)"; return 0; fi
  git -C "$DROPIN_WT" checkout --quiet --detach "$DROPIN_REF"
  while true; do
    left="$(minutes_left)"
    # the dry run's lines "  EXPERIMENT/VARIANT/seedK   H core-h (M min)": the first not tried whose M fits (main's
    # dry run: its estimate takes the online stage from the finished cells; the cell runs from the worktree)
    pick="$(cd "$MAIN" && PYTHONPATH="$MAIN" OMP_NUM_THREADS=1 nice -n 19 "$PY" -m benchmarks.probes.dropin \
      --out "$DROPIN_OUT" --work "$WORK/dropin-work" --dry-run 2>/dev/null |
      awk -v left="$left" -v tried="$tried" '$3 == "core-h" && $1 ~ /\/seed[0-9]+$/ {
        m = substr($4, 2) + 0; if (m <= left && index(tried, " " $1 " ") == 0) { print $1, m; exit } }')"
    if [ -z "$pick" ]; then echo "=== $(date -u +%FT%TZ) worker $k: no dropin cell fits in the $left min left"; return 0; fi
    read -r name m <<<"$pick"
    tried+="$name "
    IFS=/ read -r e v s <<<"$name"
    echo "=== $(date -u +%FT%TZ) worker $k at $(git -C "$DROPIN_WT" rev-parse --short HEAD): dropin $name (~$m min, $left left)"
    (cd "$DROPIN_WT" && OMP_NUM_THREADS=1 PYTHONPATH="$DROPIN_WT" nice -n 19 "$PY" -m benchmarks.probes.dropin \
      --out "$DROPIN_OUT" --work "$WORK/dropin-work" --threads 1 --experiments "$e" --variants "$v" \
      --seeds "${s#seed}") || true
  done
}

counts() {  # "paper12 45/204, ..." from the cells on disk
  # shellcheck disable=SC2086  # the protocols are words
  (cd "$MAIN" && PYTHONPATH="$MAIN" "$PY" - "$OUT" $PROTOCOLS <<'PY'
import sys
from benchmarks.report.records import load_results
from benchmarks.sweep.protocols import PROTOCOLS
parts = []
for name in sys.argv[2:]:
    protocol = PROTOCOLS[name]
    total = len(protocol.seeds) * sum(len(protocol.variants_of(d)) for d in protocol.datasets)
    parts.append(f"{name} {len(load_results(sys.argv[1], name))}/{total}")
print(", ".join(parts))
PY
  )
}

commit_once() {
  cd "$MAIN"
  # The reports must count exactly the cells the commit holds: a cell a worker finishes while the reports are built
  # would otherwise go into the commit uncounted (aaf2001 held 42 ablation cells, its report 41). So list the new and
  # changed files in the sweep folder, build the reports and list them again; commit the listed files only when the
  # two lists agree (a cell finishing after the second list waits for the next commit).
  local before after message tries=0
  while true; do
    before="$(sweep_changes)"
    build_reports
    message="sweeps: $(counts) cells in; reports regenerated"
    after="$(sweep_changes)"
    [ "$before" = "$after" ] && break
    tries=$((tries + 1))
    if [ "$tries" -ge 3 ]; then echo "$(date -u +%FT%TZ) cells kept finishing during the reports; next time"; return 0; fi
  done
  local paths=(benchmarks/results/recipe benchmarks/results/authors benchmarks/results/sweep_status.md
    benchmarks/results/dropin/report.md benchmarks/results/dropin/curves.png)
  local existing=() p cells=()
  for p in "${paths[@]}"; do [ -e "$p" ] && existing+=("$p"); done
  [ -n "$before" ] && mapfile -t cells <<<"$before"
  existing+=("${cells[@]}")
  (
    flock 9
    git add -- "${existing[@]}"
    if ! git diff --cached --quiet -- "${existing[@]}"; then
      git commit --quiet -m "$message" -- "${existing[@]}"
      echo "$(date -u +%FT%TZ) committed $(git rev-parse --short HEAD)"
    fi
  ) 9>/tmp/git.lock
}

sweep_changes() {  # the sweep folder's new and changed files that git keeps (not checkpoints or claims), one a line
  git -C "$MAIN" ls-files --others --modified --exclude-standard -- benchmarks/results/sweep "$DROPIN_OUT" | sort
}

build_reports() {  # every protocol's report (no plots) and the status file, from the cells on disk
  local protocol
  for protocol in $ACTIVE; do
    if [ -d "$OUT/$protocol" ]; then
      (cd "$MAIN" && PYTHONPATH="$MAIN" OMP_NUM_THREADS=1 nice -n 19 "$PY" -m benchmarks.report --protocol "$protocol" \
        --no-plots >/dev/null 2>&1) || echo "report $protocol failed"
    fi
  done
  if [ -d "$OUT/recipe" ]; then  # recipe's cells beside paper12's, pair by pair
    (cd "$MAIN" && PYTHONPATH="$MAIN" nice -n 19 "$PY" -m benchmarks.report.recipe_table >/dev/null 2>&1) ||
      echo "recipe table failed"
  fi
  if [ -d "$DROPIN_OUT" ]; then  # the drop-in example's table and curves (issue 46)
    (cd "$MAIN" && PYTHONPATH="$MAIN" OMP_NUM_THREADS=1 nice -n 19 "$PY" -m benchmarks.probes.dropin --out "$DROPIN_OUT" \
      --report --quiet >/dev/null 2>&1) || echo "dropin report failed"
  fi
  write_status benchmarks/results/sweep_status.md || echo "status file failed"
}

write_status() {  # FILE: the cells in, the core-hours left and the last 12 hours' cells, as markdown (written whole)
  local file="$1" tmp protocol
  tmp="$(mktemp "$file.XXXXXX")"
  # a stop (the process group's TERM) or a Ctrl-C while writing leaves no temp file beside the status file
  trap "rm -f -- $(printf %q "$tmp"); exit 143" TERM
  trap "rm -f -- $(printf %q "$tmp"); exit 130" INT
  {
    echo "# The background sweeps"
    echo
    echo "Written by \`bash benchmarks/background.sh status-file\` (the commit loop writes it every 30 minutes) at $(date -u +%FT%TZ)."
    echo
    echo "Cells in: $(counts)."
    echo
    echo "Core-hours left (\`python -m benchmarks.sweep --dry-run\` per queue line, from the finished cells' CPU seconds):"
    echo
    estimate | sed 's/^/- /'
    echo
    for protocol in $ACTIVE; do
      echo "The $protocol cells left per variant, with their estimates in wall minutes (\`python -m benchmarks.sweep.fit"\
        "--protocol $protocol --summary\`; \`--list\` for each cell: a worker with a deadline starts a cell only when"\
        "it fits in the minutes left):"
      echo
      (cd "$MAIN" && PYTHONPATH="$MAIN" OMP_NUM_THREADS=1 nice -n 19 "$PY" -m benchmarks.sweep.fit --protocol "$protocol" \
        --out "$OUT" --summary) | sed 's/^/- /'
      echo
    done
    echo "Cells finished in the last 12 hours (\`python -m benchmarks.report --protocol P --since UTC\`):"
    echo
    for protocol in $ACTIVE; do
      (cd "$MAIN" && PYTHONPATH="$MAIN" nice -n 19 "$PY" -m benchmarks.report --protocol "$protocol" --results "$OUT" \
        --since "$(date -u -d '12 hours ago' +%FT%H:%M)") | sed "s/^/- $protocol: /"
    done
  } >"$tmp"
  mv "$tmp" "$file"
  trap - TERM INT
}

commit_loop() {
  while true; do
    sleep 1800
    commit_once || echo "$(date -u +%FT%TZ) commit failed"
  done
}

pids() { pgrep -f "benchmarks/background.sh (worker|commit_loop)" || true; }

start() {
  local workers=2 minutes="" k
  while [ $# -gt 0 ]; do
    case "$1" in
      --for) minutes="${2:-}"; shift 2 || { echo "--for: expected MINUTES" >&2; exit 2; } ;;
      [0-9]*) workers="$1"; shift ;;
      *) echo "start: unknown argument $1 (expected [WORKERS] [--for MINUTES])" >&2; exit 2 ;;
    esac
  done
  if [ -n "$minutes" ] && ! [[ "$minutes" =~ ^[0-9]+$ ]]; then echo "--for: expected whole minutes, got $minutes" >&2; exit 2; fi
  if [ -n "$(pids)" ]; then echo "already running: $(pids | tr '\n' ' ')" >&2; exit 2; fi
  # a bare machine (a new session's): set up first
  if [ ! -x "$PY" ] || [ ! -x "$D3RLPY/bin/python" ] || [ ! -d "$WORK/sweep-wt$workers" ]; then setup; fi
  mkdir -p "$LOGS"
  if [ -n "$minutes" ]; then
    echo $(( $(date +%s) + minutes * 60 )) >"$LOGS/deadline"
    echo "deadline: $(date -u -d "@$(cat "$LOGS/deadline")" +%FT%TZ) (cells that would not finish by then do not start)"
  else
    rm -f "$LOGS/deadline"
  fi
  for k in $(seq 1 "$workers"); do
    setsid nohup bash "$MAIN/benchmarks/background.sh" worker "$k" >>"$LOGS/worker$k.log" 2>&1 </dev/null &
  done
  setsid nohup bash "$MAIN/benchmarks/background.sh" commit_loop >>"$LOGS/commit.log" 2>&1 </dev/null &
  echo "started $workers worker(s) and the commit loop; logs in $LOGS"
}

stop() {
  local p
  for p in $(pids); do kill -- "-$p" 2>/dev/null || kill "$p" 2>/dev/null || true; done
  signal_workers CONT  # a paused worker would not act on the TERM the sweep's end sends it
  pkill -f "benchmarks/sweep.py|benchmarks.probes.dropin" 2>/dev/null || true
}

# the cells run in spawned worker processes (their own sessions, see sweep.lower_priority) and d3rlpy's in a child
signal_workers() { pkill "-$1" -f "benchmarks/sweep.py|benchmarks.probes.dropin|multiprocessing.spawn|d3rlpy_runner.py" || true; }

status() {
  if [ -s "$LOGS/deadline" ]; then
    echo "deadline: $(date -u -d "@$(cat "$LOGS/deadline")" +%FT%TZ) ($(minutes_left) min left; no cell starts that would end later)"
  else
    echo "deadline: none (each queue line runs whole)"
  fi
  echo "processes:"; pgrep -af "background.sh|benchmarks/sweep.py|benchmarks.probes.dropin" | grep -v pgrep || echo "  none"
  echo "running cells (a claim whose process is alive):"
  local claim pid
  while IFS= read -r claim; do
    pid="$(sed -n 's/.*"pid": \([0-9]*\).*/\1/p' "$claim")"
    if [ -n "$pid" ] && kill -0 "$pid" 2>/dev/null; then
      echo "  ${claim#"$OUT"/} (pid $pid, since $(sed -n 's/.*"started": "\([^"]*\)".*/\1/p' "$claim"))"
    fi
  done < <(find "$OUT" -name 'seed*.claim' 2>/dev/null | sort)
  echo "last finished cells:"; grep -h "final normalised score" "$LOGS"/worker*.log 2>/dev/null | tail -5 || true
  echo "cells: $(counts)"
}

estimate() {  # the cost of each queue line's cells left (the sweep's --dry-run: from the finished cells' CPU seconds)
  local line protocol variants datasets seeds said hours total=0
  for line in "${QUEUE_2[@]}"; do
    read -r protocol variants datasets seeds <<<"$line"
    [ "$variants" = "-" ] && variants=""
    [ "$datasets" = "-" ] && datasets=""
    if [ "$protocol" = "dropin" ]; then
      said="$(cd "$MAIN" && PYTHONPATH="$MAIN" OMP_NUM_THREADS=1 "$PY" -m benchmarks.probes.dropin --out "$DROPIN_OUT" \
        --work "$WORK/dropin-work" --dry-run 2>&1 | sed -n 's/^total: \([0-9.]*\) core-hours.*/\1/p')"
      if [ -n "$said" ]; then echo "dropin (issue 46): $said core-hours"; else echo "dropin (issue 46): no estimate"; fi
      total="$(awk -v a="$total" -v b="${said:-0}" 'BEGIN { print a + b }')"
      continue
    fi
    said="$(cd "$MAIN" && PYTHONPATH="$MAIN" OMP_NUM_THREADS=1 nice -n 19 "$PY" -m benchmarks.sweep --protocol "$protocol" \
      ${variants:+--variants "$variants"} ${datasets:+--datasets "$datasets"} ${seeds:+--seeds "$seeds"} --out "$OUT" \
      --dry-run --d3rlpy-python "$D3RLPY/bin/python" 2>&1 |
      sed -n 's/^estimated cost of the \(.*\); .* on 1 worker(s)$/\1/p')"
    echo "$protocol ${variants:-(all variants)}${datasets:+ on $datasets}${seeds:+ seeds $seeds}: ${said:-no estimate}"
    hours="$(sed -n 's/.*: \([0-9.]*\) core-hours.*/\1/p' <<<"$said")"
    total="$(awk -v a="$total" -v b="${hours:-0}" 'BEGIN { print a + b }')"
  done
  echo "in all: $total core-hours (cells running now count as left)"
}
main() {
  local cmd="${1:-status}"
  shift || true
  case "$cmd" in
    setup) setup ;;
    start) start "$@" ;;
    stop) stop ;;
    pause) signal_workers STOP ;;
    resume) signal_workers CONT ;;
    status) status ;;
    estimate) estimate ;;
    status-file) write_status "${1:-$MAIN/benchmarks/results/sweep_status.md}" ;;
    worker) worker "$@" ;;
    commit_loop) commit_loop ;;
    commit) commit_once ;;
    *) echo "unknown command $cmd (setup, start [workers] [--for minutes], worker K, stop, pause, resume, status, estimate, status-file [file], commit)" >&2; exit 2 ;;
  esac
}

# one line, read whole before it runs: the workers and the loop run for hours, and bash reads a script as it goes,
# so without the exit an edit to this file (a git checkout) would have them run whatever bytes follow
main "$@"; exit $?
