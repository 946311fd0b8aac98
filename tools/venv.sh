# Sourced by tools/train.sh and tools/test.sh as `source venv.sh EXTRAS`
# (EXTRAS: "" or a comma-separated list of view, test, intel, oclgrind):
# create .venv beside the repository (once) and install clnerf into it with
# those extras (view: the browser viewer; test: the test tools, the viewer's
# included). torch (test extra only) is pinned to the CPU build that pip
# finds locally. An install is stamped as good only when
# every pip step succeeded and clnerf imports; a failed one prints pip's
# output and stops.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${CLNERF_VENV:-$root/.venv}"
extras="$1"
IFS=, read -ra requested <<<"$extras"
for extra in "${requested[@]}"; do
    case "$extra" in
        view | test | intel | oclgrind) ;;
        *) echo "tools/venv.sh: unknown extra '$extra' in '$extras' (expected \"\" or a" \
                "comma-separated list of view, test, intel, oclgrind)" >&2; exit 2 ;;
    esac
done
if [ ! -x "$venv/bin/python" ]; then
    python3 -m venv "$venv"
fi
stamp="$venv/.clnerf-installed${extras:+-$extras}"
log="$venv/.clnerf-install.log"
pip_install() {  # pip install "$@" quietly; on failure show pip's output and stop
    if ! "$venv/bin/python" -m pip install -q "$@" >"$log" 2>&1; then
        grep -v '^WARNING: Location' "$log" >&2 || true
        echo "clnerf: installing into $venv failed at 'pip install $*'" \
            "(pip's output above, also in $log)" >&2
        exit 1
    fi
}
if [ ! -f "$stamp" ] || [ "$root/pyproject.toml" -nt "$stamp" ]; then
    rm -f "$stamp"
    echo "clnerf: installing into $venv (a minute or two the first time)" >&2
    pip_install --upgrade pip
    pip_install -e "$root${extras:+[$extras]}"
    if ! "$venv/bin/python" -c "import clnerf, pyopencl" 2>"$log"; then
        cat "$log" >&2
        echo "clnerf: installed into $venv, but clnerf does not import (above, also in $log)" >&2
        exit 1
    fi
    rm -f "$log"
    touch "$stamp"
fi
export PATH="$venv/bin:$PATH"
cd "$root"
