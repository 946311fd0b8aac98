#!/usr/bin/env bash
# Set up .venv (first run only) and run the test suite. Extra arguments go to
# pytest. `--device SPEC` first runs it on that OpenCL device (PYOPENCL_CTX=SPEC;
# `intel` and `oclgrind` also install their extra), e.g.
#   bash tools/test.sh --device intel
#   bash tools/test.sh --device oclgrind -k oclgrind
extras=test
if [ "${1:-}" = --device ]; then
    if [ -z "${2:-}" ]; then
        echo "tools/test.sh: --device needs a device spec (pocl, intel, oclgrind, P:D, ...)" >&2
        exit 2
    fi
    export PYOPENCL_CTX="$2"
    case "${2,,}" in
        intel | oclgrind) extras="test,${2,,}" ;;
    esac
    shift 2
fi
source "$(dirname "$0")/venv.sh" "$extras"
exec python -m pytest -q "$@"
