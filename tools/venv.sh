# Sourced by tools/train.sh and tools/test.sh as `source venv.sh EXTRAS`
# (EXTRAS may be ""): create .venv beside the repository (once) and install
# clnerf into it with those extras. torch (test extra only) is pinned to the
# CPU build that pip finds locally.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${CLNERF_VENV:-$root/.venv}"
extras="$1"
case "$extras" in
    "" | test) ;;
    *) echo "tools/venv.sh: unknown extras '$extras' (expected \"\" or test)" >&2; exit 2 ;;
esac
if [ ! -x "$venv/bin/python" ]; then
    python3 -m venv "$venv"
fi
stamp="$venv/.clnerf-installed${extras:+-$extras}"
if [ ! -f "$stamp" ] || [ "$root/pyproject.toml" -nt "$stamp" ]; then
    # pip's warnings about this machine's local package indexes are noise
    "$venv/bin/python" -m pip install -q --upgrade pip 2>&1 | grep -v '^WARNING: Location' || true
    "$venv/bin/python" -m pip install -q -e "$root${extras:+[$extras]}" 2>&1 \
        | grep -v '^WARNING: Location' || true
    if ! "$venv/bin/python" -c "import clnerf, pyopencl"; then
        echo "clnerf: installing into $venv failed (see the pip output above)" >&2
        exit 1
    fi
    touch "$stamp"
fi
export PATH="$venv/bin:$PATH"
cd "$root"
