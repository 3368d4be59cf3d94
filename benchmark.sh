#!/usr/bin/env bash
# Run algorithms x datasets x seeds, then write the paper's tables and learning curves (report.py).
#
#   bash benchmark.sh                                  # the paper sweep: 5 algos x 11 datasets x 5 seeds
#   bash benchmark.sh --quick                          # CPU profile, about 4 min on 2 cores (see below)
#   ALGOS="bc fbc" SEEDS="0 1" bash benchmark.sh -- --device cuda --track
#   DATASETS="/data/hopper_medium_replay.hdf5 lift-mg" bash benchmark.sh --dry-run
#
# Settings (environment variable, or the flag beside it; a flag wins over the variable):
#   ALGOS     --algos "A B"      algorithms, each an algos/<name>.py   (default: bc cql dt fbc fdt)
#   DATASETS  --datasets "D ..." registered names or .hdf5 paths      (default: the 9 D4RL + 2 robomimic sets)
#   SEEDS     --seeds "0 1 ..."  seeds                                 (default: 0 1 2 3 4)
#   JOBS      --jobs N           runs at once                          (default: 1; quick profile: 2)
#   RUNS      --runs DIR         root of the run folders               (default: runs)
#   RESULTS   --results DIR      where report.py writes tables/curves  (default: results)
#   PROFILE   --profile P        paper (each script's defaults = the paper config) or quick;
#                                --quick is --profile quick
#   PYTHON                       interpreter                           (default: python)
#   OMP_NUM_THREADS              threads per run (default with JOBS > 1: cores / JOBS)
#             --dry-run          print the commands that would run, run nothing
#             --no-report        do not run report.py at the end
#   Everything after `--` is passed to every script, after the profile's flags (so it overrides them).
#
# A run goes to $RUNS/<algo>__<dataset>__s<seed> (dataset: registered name, or a file's stem), its
# stdout/stderr to log.txt there (appended, one header per session). A run whose summary.json exists
# is skipped; one with a checkpoint.pt but no summary.json (interrupted) is continued with --resume.
# A failed run does not stop the others; failures are listed at the end with their logs, and the
# exit status is 1 if any run failed.
set -u
{  # bash reads this block whole before running it: editing the file cannot derail a sweep in progress

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
PAPER_ALGOS="bc cql dt fbc fdt"
PAPER_DATASETS="halfcheetah-medium hopper-medium walker2d-medium
halfcheetah-medium-replay hopper-medium-replay walker2d-medium-replay
halfcheetah-medium-expert hopper-medium-expert walker2d-medium-expert lift-mg can-mg"
REGISTERED=" $(echo $PAPER_DATASETS) "

# Quick profile (CPU): BC vs FBC on two sparsified Hopper sets, 3 seeds, 10k gradient steps each
# (1/10 of the paper's), evaluated every 2k steps on 10 episodes (20 at the end): 12 runs, 2 at once.
# Measured on 2 shared cores: 4 min; final score medium-replay BC 18.0 ± 3.6 vs FBC 32.2 ± 3.0,
# medium-expert BC 81.2 ± 6.2 vs FBC 92.0 ± 0.2 (on Hopper data in the D4RL layout, not D4RL's own files).
# Left out by default: robomimic (Lift's FBC, states raw, reached only 0.2 success after 15k steps, and each of its
# 400-step episodes costs ~3 s of robosuite) and DT/FDT/CQL (a DT step, batch 512 x 60 tokens, takes
# seconds on a CPU). Name them in ALGOS/DATASETS to add them; they get the flags below.
QUICK_ALGOS="bc fbc"
QUICK_DATASETS="hopper-medium-replay hopper-medium-expert"
QUICK_SEEDS="0 1 2"

quick_flags() {  # algo dataset -> the quick profile's flags for that run
    local algo="$1" dataset="$2" budget evals
    case "$algo" in
        dt|fdt) budget="--epochs 2 --steps-per-epoch 25" ;;  # enough to measure its cost, not to learn
        cql)    budget="--epochs 4 --steps-per-epoch 250" ;;
        *)      budget="--epochs 10 --steps-per-epoch 1000" ;;
    esac
    case "$dataset" in  # robosuite: 20k steps, evaluated every 5k on 10 episodes
        lift*|can*) evals="--eval-every 5 --eval-episodes 10 --final-eval-episodes 10 --eval-envs 10"
                    [ "$algo" = bc ] || [ "$algo" = fbc ] && budget="--epochs 20 --steps-per-epoch 1000" ;;
        *)          evals="--eval-every 2 --eval-episodes 10 --final-eval-episodes 20 --eval-envs 20" ;;
    esac
    [ "$algo" != bc ] && [ "$algo" != fbc ] && evals="--eval-every 1 --eval-episodes 5 --final-eval-episodes 5 --eval-envs 5"
    echo "$budget $evals"
}

usage() { sed -n '2,/^set -u/p' "$0" | sed '$d' | sed 's/^# \{0,1\}//'; }
die() { echo "benchmark.sh: $*" >&2; exit 2; }

DRY_RUN=0 REPORT=1 EXTRA=()
while [ $# -gt 0 ]; do
    case "$1" in
        --algos)     [ $# -ge 2 ] || die "$1 needs a value"; ALGOS="$2"; shift 2 ;;
        --datasets)  [ $# -ge 2 ] || die "$1 needs a value"; DATASETS="$2"; shift 2 ;;
        --seeds)     [ $# -ge 2 ] || die "$1 needs a value"; SEEDS="$2"; shift 2 ;;
        --jobs)      [ $# -ge 2 ] || die "$1 needs a value"; JOBS="$2"; shift 2 ;;
        --runs)      [ $# -ge 2 ] || die "$1 needs a value"; RUNS="$2"; shift 2 ;;
        --results)   [ $# -ge 2 ] || die "$1 needs a value"; RESULTS="$2"; shift 2 ;;
        --profile)   [ $# -ge 2 ] || die "$1 needs a value"; PROFILE="$2"; shift 2 ;;
        --quick)     PROFILE=quick; shift ;;
        --dry-run)   DRY_RUN=1; shift ;;
        --no-report) REPORT=0; shift ;;
        -h|--help)   usage; exit 0 ;;
        --)          shift; EXTRA=("$@"); break ;;
        *)           die "unknown option $1 (extra script arguments go after --; see --help)" ;;
    esac
done

PROFILE="${PROFILE:-paper}"
case "$PROFILE" in
    paper) ALGOS="${ALGOS:-$PAPER_ALGOS}" DATASETS="${DATASETS:-$PAPER_DATASETS}" SEEDS="${SEEDS:-0 1 2 3 4}" JOBS="${JOBS:-1}" ;;
    quick) ALGOS="${ALGOS:-$QUICK_ALGOS}" DATASETS="${DATASETS:-$QUICK_DATASETS}" SEEDS="${SEEDS:-$QUICK_SEEDS}" JOBS="${JOBS:-2}" ;;
    *) die "unknown profile '$PROFILE' (paper or quick)" ;;
esac
RUNS="${RUNS:-runs}" RESULTS="${RESULTS:-results}" PYTHON="${PYTHON:-python}"
[[ "$JOBS" =~ ^[1-9][0-9]*$ ]] || die "JOBS must be a positive integer, got '$JOBS'"
read -r -a ALGO_LIST <<< "$(echo $ALGOS)"
read -r -a DATASET_LIST <<< "$(echo $DATASETS)"
read -r -a SEED_LIST <<< "$(echo $SEEDS)"
[ ${#ALGO_LIST[@]} -gt 0 ] && [ ${#DATASET_LIST[@]} -gt 0 ] && [ ${#SEED_LIST[@]} -gt 0 ] || die "nothing to run"

# Check the choices before starting anything (a missing script is only a warning in a dry run)
for algo in "${ALGO_LIST[@]}"; do
    if [ ! -f "$HERE/algos/$algo.py" ]; then
        [ "$DRY_RUN" = 1 ] && echo "warning: $HERE/algos/$algo.py does not exist" >&2 || die "no script $HERE/algos/$algo.py"
    fi
done
for seed in "${SEED_LIST[@]}"; do [[ "$seed" =~ ^[0-9]+$ ]] || die "seeds must be integers, got '$seed'"; done

dataset_name() {  # what the scripts name a dataset: a file's stem, or the registered name
    local d="$1" base
    if [[ "$d" == *.hdf5 || "$d" == *.h5 || "$d" == */* ]]; then
        base="$(basename "$d")"; echo "${base%.*}"
    else
        d="${d,,}"; echo "${d%-v2}"
    fi
}
for d in "${DATASET_LIST[@]}"; do
    name="$(dataset_name "$d")"
    if [[ "$d" == *.hdf5 || "$d" == *.h5 || "$d" == */* ]]; then
        [ -f "$d" ] || { [ "$DRY_RUN" = 1 ] && echo "warning: no such file $d" >&2 || die "no such file $d"; }
    else
        [[ "$REGISTERED" == *" $name "* ]] || die "unknown dataset '$d': a registered name ($(echo $PAPER_DATASETS)) or an .hdf5 path"
    fi
done

export PYTHONUNBUFFERED="${PYTHONUNBUFFERED:-1}"  # logs are live, and complete when a run is killed

# Several runs at once on a CPU: one BLAS/OpenMP pool each, sized to share the cores
if [ "$JOBS" -gt 1 ] && [ -z "${OMP_NUM_THREADS:-}" ] && [ "$DRY_RUN" = 0 ]; then
    threads=$(( $(nproc 2>/dev/null || echo 1) / JOBS )); export OMP_NUM_THREADS=$(( threads > 0 ? threads : 1 ))
fi

# The run list: one line of command per run still to do
declare -a RUN_DIRS=() RUN_CMDS=()
skipped=0
for seed in "${SEED_LIST[@]}"; do  # seed-major: a sweep stopped early still has every method on its first seeds
    for d in "${DATASET_LIST[@]}"; do
        name="$(dataset_name "$d")"
        for algo in "${ALGO_LIST[@]}"; do
            run_dir="$RUNS/${algo}__${name}__s${seed}"
            if [ -f "$run_dir/summary.json" ]; then
                echo "# skip $run_dir (finished: summary.json exists)"
                skipped=$((skipped + 1))
                continue
            fi
            cmd=("$PYTHON" "$HERE/algos/$algo.py" --dataset "$d" --seed "$seed" --run-dir "$run_dir")
            [ -f "$run_dir/checkpoint.pt" ] && cmd+=(--resume)
            [ "$PROFILE" = quick ] && read -r -a flags <<< "$(quick_flags "$algo" "$name")" && cmd+=("${flags[@]}")
            cmd+=("${EXTRA[@]}")
            RUN_DIRS+=("$run_dir")
            RUN_CMDS+=("$(printf '%q ' "${cmd[@]}")")
        done
    done
done
total=${#RUN_CMDS[@]}

if [ "$DRY_RUN" = 1 ]; then
    for c in "${RUN_CMDS[@]}"; do echo "${c% }"; done
    echo "# $total to run, $skipped finished (profile $PROFILE, JOBS=$JOBS)"
    exit 0
fi

# The job pool: at most JOBS runs at once; each writes its exit status beside its log
STATUS_DIR="$(mktemp -d)"
declare -a PIDS=()
stop() {
    echo "benchmark.sh: interrupted; stopping ${#PIDS[@]} running job(s) (rerun to resume them)" >&2
    for pid in "${PIDS[@]}"; do kill -TERM "$pid" 2>/dev/null; done
    wait; rm -rf "$STATUS_DIR"; exit 130
}
trap stop INT TERM

run_one() {  # index: run RUN_CMDS[index] with its output in <run_dir>/log.txt
    local i="$1" dir="${RUN_DIRS[$1]}" rc
    mkdir -p "$dir"
    { echo "=== $(date '+%F %T') $(hostname): ${RUN_CMDS[$i]}"; } >> "$dir/log.txt"
    eval "exec ${RUN_CMDS[$i]}" >> "$dir/log.txt" 2>&1 < /dev/null &  # exec: $! is the script itself
    local child=$!
    trap 'kill -TERM "$child" 2>/dev/null; wait "$child"; echo "=== stopped" >> "$dir/log.txt"; exit 143' TERM
    wait "$child"
    rc=$?
    echo "$rc" > "$STATUS_DIR/$i"
    echo "[$(date '+%T')] done ($rc) $dir"
    return "$rc"
}

sweep_start=$(date +%s)
echo "$total runs to do, $skipped finished, $JOBS at once (profile $PROFILE)"
for i in "${!RUN_CMDS[@]}"; do
    while [ "$(jobs -rp | wc -l)" -ge "$JOBS" ]; do wait -n; done
    echo "[$(date '+%T')] start $((i + 1))/$total ${RUN_DIRS[$i]}"
    run_one "$i" &
    PIDS+=("$!")
done
wait
trap - INT TERM
elapsed=$(( $(date +%s) - sweep_start ))

failed=0
for i in "${!RUN_CMDS[@]}"; do
    rc="$(cat "$STATUS_DIR/$i" 2>/dev/null || echo '?')"
    if [ "$rc" != 0 ]; then
        [ "$failed" = 0 ] && echo "Failed runs:"
        echo "  exit $rc: ${RUN_DIRS[$i]}  (log: ${RUN_DIRS[$i]}/log.txt)"
        failed=$((failed + 1))
    fi
done
rm -rf "$STATUS_DIR"
echo "sweep: $((total - failed)) of $total runs finished in ${elapsed}s ($skipped skipped as finished)"

if [ "$REPORT" = 1 ]; then
    "$PYTHON" "$HERE/report.py" --runs "$RUNS" --out "$RESULTS" --expected-seeds "${#SEED_LIST[@]}" \
        || { echo "benchmark.sh: report.py failed" >&2; failed=$((failed + 1)); }
fi
[ "$failed" = 0 ]
exit
}
