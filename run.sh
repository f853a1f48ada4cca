#!/usr/bin/env bash
# One entry point for a fresh checkout: sets up .venv (pinned requirements) and runs a job.
#   ./run.sh experiment [args]   the paper's experiment over the ROS 2 graph, prints the tables
#   ./run.sh test [pytest args]  the whole test suite
#   ./run.sh bench [args]        the benchmark suite
#   ./run.sh setup               only set up .venv
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
cd "$here"
venv="$here/.venv"
stamp="$venv/.requirements.sha"

setup() {
    if ! python3 -c 'import venv, ensurepip' 2>/dev/null; then
        echo "run.sh: python3-venv missing, installing it with apt-get" >&2
        apt-get update -qq && apt-get install -y -qq python3-venv >/dev/null
    fi
    [ -x "$venv/bin/python" ] || python3 -m venv "$venv"
    want="$(cat requirements.txt setup.py | sha256sum | cut -d' ' -f1)"
    if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
        echo "run.sh: installing pinned requirements into .venv (log: .venv/pip.log)" >&2
        if ! { "$venv/bin/python" -m pip install --upgrade pip \
               && "$venv/bin/python" -m pip install -r requirements.txt \
               && "$venv/bin/python" -m pip install --no-deps -e . ; } > "$venv/pip.log" 2>&1
        then
            tail -n 30 "$venv/pip.log" >&2
            echo "run.sh: installation failed, see $venv/pip.log" >&2
            exit 1
        fi
        echo "$want" > "$stamp"
    fi
}

job="${1:-help}"
shift || true
case "$job" in
    setup) setup ;;
    experiment) setup; exec "$venv/bin/delta_experiment" "$@" ;;
    test) setup; exec "$venv/bin/python" -m pytest "$@" ;;
    bench) setup; exec "$venv/bin/delta_bench" "$@" ;;
    *) echo "usage: ./run.sh {experiment|test|bench|setup} [args]" >&2; exit 2 ;;
esac
