#!/usr/bin/env bash
# Set up .venv (first run only) and run the main job: train on the built-in
# scene for a minute. Extra arguments go to `clnerf train`; with --view the
# viewer's extra is installed too.
extras=""
for arg in "$@"; do
    if [ "$arg" = "--view" ]; then extras=view; fi
done
source "$(dirname "$0")/venv.sh" "$extras"
exec clnerf train --out runs/builtin --force "$@"
