#!/usr/bin/env bash
# Set up .venv (first run only) and run the main job: train on the built-in
# scene for a minute. Extra arguments go to `clnerf train`.
source "$(dirname "$0")/venv.sh" ""
exec clnerf train --out runs/builtin --force "$@"
