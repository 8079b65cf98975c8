#!/usr/bin/env bash
# The learned tasks of this folder: `pds learn` on four LASA shapes with each of its learners
# (the `learn` and `lasa` extras), each task.yaml kept as <shape>-<method>.yaml. `pds sweep`
# draws them as its "learned" scenario family (docs/campaign/README.md).
set -euo pipefail
cd "$(dirname "$0")/../.."
scratch=$(mktemp -d)
trap 'rm -rf "$scratch"' EXIT
for shape in Angle GShape Sshape Worm; do
    for method in lpvds seds lmds; do
        .venv/bin/pds learn --lasa "$shape" --method "$method" --out "$scratch/$shape-$method" --quiet \
            >/dev/null
        cp "$scratch/$shape-$method/task.yaml" "examples/learned/$shape-$method.yaml"
    done
done
ls examples/learned
