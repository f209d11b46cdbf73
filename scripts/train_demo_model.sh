#!/bin/sh
# Train the shipped default model (docs/demo-model.md) with the project's own commands, step by step.
#
#   scripts/train_demo_model.sh            # from the repository root; run again after a kill: it resumes
#
# Steps: simulate the sim-town `demo` preset -> train the teacher (config/demo.yaml) -> train the biloc-t student
# with the auxiliary objective -> export the deploy file and the model file into biloc_core/default_model/ ->
# evaluate them on the three held-out drives (K = 8). A step whose output exists is skipped; a training step whose
# run folder holds a checkpoint continues from it (--resume). Every command and its wall time go to
# runs/demo_logs/steps.tsv (start UTC, seconds, exit status, command); each step's output to runs/demo_logs/<step>.log.
#
# Environment: BILOC (the `biloc` command; default: biloc_core.cli.main run by PYTHON), PYTHON (default
# .venv/bin/python, what `make venv` creates), THREADS (torch threads, default 1), NICE (default 5),
# STUDENT_EPOCHS (default 16).
set -eu
PYTHON=${PYTHON:-.venv/bin/python}
THREADS=${THREADS:-1}  # one: two torch threads on the shared 2 cores ran ~30x slower (spinning)
NICE=${NICE:-5}
STUDENT_EPOCHS=${STUDENT_EPOCHS:-16}  # the shipped student's (docs/demo-model.md); the teacher runs the recipe's 20
DATA=data/demo
TEACHER=runs/demo_teacher
STUDENT=runs/demo_biloc
EVAL=runs/demo_eval
MODELS=biloc_core/default_model
LOGS=runs/demo_logs
CLI='import sys; from biloc_core.cli import main; sys.exit(main())'
mkdir -p "$LOGS"

# step NAME CMD...: run CMD at low priority, log its output and its wall time (CMD "biloc ...": the biloc CLI)
step() {
    name=$1
    shift
    shown="$*"
    if [ "$1" = biloc ]; then
        shift
        if [ -n "${BILOC:-}" ]; then set -- $BILOC "$@"; else set -- "$PYTHON" -c "$CLI" "$@"; fi
    fi
    start=$(date -u +%s)
    echo "[$(date -u +%H:%M:%S)] $name: $shown"
    status=0
    nice -n "$NICE" "$@" >>"$LOGS/$name.log" 2>&1 || status=$?
    end=$(date -u +%s)
    printf '%s\t%s\t%s\t%s\t%s\n' "$(date -u -d "@$start" +%Y-%m-%dT%H:%M:%SZ)" "$((end - start))" "$status" \
        "$name" "$shown" >>"$LOGS/steps.tsv"
    if [ "$status" -ne 0 ]; then
        echo "$name failed (exit $status); the last lines of $LOGS/$name.log:" >&2
        tail -n 20 "$LOGS/$name.log" >&2
        exit "$status"
    fi
}

resume_flag() { [ -f "$1/checkpoint.safetensors" ] && echo --resume || true; }

[ -f "$DATA/splits.yaml" ] || step simulate biloc simulate --preset demo --out "$DATA" --stats --no-progress

step teacher biloc train --config config/demo.yaml --out "$TEACHER" --threads "$THREADS" --no-progress \
    $(resume_flag "$TEACHER")

step student biloc train --config config/demo.yaml --out "$STUDENT" --threads "$THREADS" --no-progress \
    $(resume_flag "$STUDENT") --set train.stage=student --set model.preset=biloc-t --set 'model.overrides={}' \
    --set aux.enabled=true --set "train.teacher=$PWD/$TEACHER" --set "train.epochs=$STUDENT_EPOCHS"

step export biloc export --checkpoint "$STUDENT" --out "$MODELS/biloc-t-demo.deploy.safetensors" --json
step model_file "$PYTHON" -c 'import sys
from biloc_core.inference import load_localizer
from biloc_core.modelfile import save_model
model, info = load_localizer(sys.argv[1])
save_model(sys.argv[2], model, info)' "$STUDENT" "$MODELS/biloc-t-demo.model.safetensors"

step evaluate biloc evaluate --model "$MODELS/biloc-t-demo.deploy.safetensors" \
    --bags "$DATA/demo" "$DATA/test_00" "$DATA/test_01" -k 8 --threads "$THREADS" --cache-dir runs/demo_cache \
    --out "$EVAL"
echo "done: $MODELS/biloc-t-demo.{deploy,model}.safetensors, $EVAL/results.md"
