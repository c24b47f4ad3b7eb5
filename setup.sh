#!/usr/bin/env bash
# Set up curate on a fresh Debian machine: system libraries, a virtual environment, the CPU
# build of torch, then the package itself. Idempotent; re-running only checks.
#   bash setup.sh          runtime dependencies (onnx, onnxscript and onnxruntime for the ONNX
#                          student and pyarrow for the expert's table among them)
#   bash setup.sh --lock   rewrite setup.lock and setup-dev.lock (after a pyproject.toml change)
#   bash setup.sh --dev    plus test tools (pytest, ruff), Ray (the curate[ray] extra, so its test
#                          runs) and headless Chromium for the gallery test
set -euo pipefail
cd "$(dirname "$0")"
DEV=0; LOCK_ONLY=0
[[ "${1:-}" == "--dev" ]] && DEV=1
[[ "${1:-}" == "--lock" ]] && LOCK_ONLY=1

need_apt=()
# open3d's wheel links libusb-1.0 without shipping it.
ldconfig -p | grep -q 'libusb-1.0.so.0' || need_apt+=(libusb-1.0-0)
if ((DEV)); then
  command -v chromium >/dev/null || need_apt+=(chromium)
fi
# apt runs in the background while pip installs (the two do not touch each other's files), so
# a fresh machine waits for the longer of them rather than their sum.
apt_pid=""
if ((${#need_apt[@]})) && ! ((LOCK_ONLY)); then
  SUDO=""; [[ $(id -u) -ne 0 ]] && SUDO="sudo"
  ( $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need_apt[@]}" ) &
  apt_pid=$!
fi

# Some machines' pip configuration names local package folders that do not exist; pip warns
# about each on every run. The warning is about the machine, not this project: drop it.
quiet_pip() { "$@" 2> >(grep -v "^WARNING: Location '.*' is ignored" >&2); }

PY=${PYTHON:-python3}
LOCK=setup.lock; EXTRAS=""
((DEV)) && { LOCK=setup-dev.lock; EXTRAS="[dev,ray]"; }

# setup.lock / setup-dev.lock pin every package a fresh resolve of pyproject.toml chose
# (bash setup.sh --lock writes them), each as its file (address and sha256), so no resolver
# runs and no index page is read. uv installs them: one process that fetches and unpacks in
# parallel and links the files from its cache (~/.cache/uv). Measured here, the 146 pins of
# setup-dev.lock took 7.1 s into a fresh venv with an empty uv cache and 1.4 s with a warm one,
# against 34 s for the two pip processes below (the packages phase of a fresh clone). uv comes
# from the lock too (its `uv @` line), installed by pip. Anything the pins do not cover (a stale
# lock, another registry, a file gone, no uv wheel for this machine) falls through to two pips
# on the pins, then to the plain resolve, so the lock only makes the set-up faster, never
# different.
install_locked_uv() {
  [[ -f "$LOCK" ]] || return 1
  local pin; pin=$(grep -E '^uv @' "$LOCK") || return 1
  if [[ ! -x .venv/bin/uv ]]; then
    # The venv has no pip yet where it was made without one: this Python's pip installs into it.
    if [[ -n "${SEED_PIP:-}" ]]; then
      pip_into_venv "$pin" || return 1
    else
      quiet_pip "${PIP[@]}" --no-deps "$pin" || return 1
    fi
  fi
  grep -vE '^(#|$|uv @)' "$LOCK" > .venv/lock-uv.txt
  local UV=(.venv/bin/uv pip install -q --python .venv/bin/python --no-deps)
  # pip itself goes in beside the pins (the venv was made without it), for users who
  # `pip install` into the venv later.
  "${UV[@]}" -r .venv/lock-uv.txt ${SEED_PIP:+"$SEED_PIP"} || return 1
  SEED_PIP=""
  # --no-build-isolation: setuptools and wheel (pyproject's build requirements) come from the
  # lock, so the editable install resolves nothing either.
  "${UV[@]}" --no-build-isolation -e . || return 1
}

# The same pins by two pip processes, where uv cannot run: pip works on one package at a time
# and leaves the other core idle, so two share them.
install_locked_pip() {
  [[ -f "$LOCK" ]] || return 1
  # pip spends about 0.3 s per requirement finding it before it unpacks anything, so the
  # halves alternate line by line (each gets half of the small packages) and the two largest
  # wheels, torch and open3d, go one to each. The build requirements (setuptools, wheel) go
  # first, alone, so that the package itself installs beside the two halves, on whichever
  # core frees first: behind the first half it was the last to finish (48.5 s against 41.7 s
  # for the second, on a fresh venv).
  local pins small
  pins=$(grep -vE '^(#|$|uv @)' "$LOCK")
  small=$(grep -vE '^(torch|open3d|open3d-cpu|setuptools|wheel) @' <<<"$pins")
  grep -E '^(setuptools|wheel) @' <<<"$pins" > .venv/lock-build.txt
  { grep -E '^torch @' <<<"$pins"; awk 'NR % 2 == 1' <<<"$small"; } > .venv/lock-a.txt
  { grep -E '^open3d(-cpu)? @' <<<"$pins"; awk 'NR % 2 == 0' <<<"$small"; } > .venv/lock-b.txt
  quiet_pip env -u PYTHONDONTWRITEBYTECODE "${PIP[@]}" --no-deps -r .venv/lock-build.txt || return 1
  quiet_pip "${PIP[@]}" --no-deps --no-build-isolation -e . & local e=$!
  quiet_pip "${PIP[@]}" --no-deps -r .venv/lock-a.txt & local a=$!
  quiet_pip "${PIP[@]}" --no-deps -r .venv/lock-b.txt & local b=$!
  local r=0
  wait "$e" || r=1
  wait "$a" || r=1
  wait "$b" || r=1
  return "$r"
}

if ((LOCK_ONLY)); then
  write_lock() {  # $1: the lock file, $2: the requirement
    local tmp; tmp=$(mktemp -d)
    "$PY" -m venv "$tmp/venv"
    quiet_pip "$tmp/venv/bin/python" -m pip install -q --disable-pip-version-check --dry-run --ignore-installed \
      --report "$tmp/report.json" "torch==2.13.0" "setuptools>=68" wheel uv -e "$2"
    "$PY" - "$tmp/report.json" "$1" <<'PYEOF'
import json, sys
report = json.load(open(sys.argv[1]))
# Each package as the exact file the resolve chose, with its hash: installing a file by its
# address skips the index lookup, where pip spends about 0.3 s of CPU per package parsing
# the registry's page, and pip checks the file against the hash.
lines = []
for i in sorted(report["install"], key=lambda i: i["metadata"]["name"].lower()):
    name, info = i["metadata"]["name"], i["download_info"]
    if name == "curate":
        continue
    sha = info.get("archive_info", {}).get("hashes", {}).get("sha256")
    lines.append(f"{name} @ {info['url']}" + (f"#sha256={sha}" if sha else ""))
with open(sys.argv[2], "w") as fh:
    fh.write("# Written by `bash setup.sh --lock`: every package a resolve of pyproject.toml chose, as\n"
             "# the file to install (address and sha256). A speed-up for setup.sh (no resolver, no\n"
             "# index), never a constraint: a file that cannot be installed falls back to the plain\n"
             "# resolve.\n")
    fh.write("\n".join(lines) + "\n")
print(f"{sys.argv[2]}: {len(lines)} packages")
PYEOF
    rm -rf "$tmp"
  }
  write_lock setup.lock "." && write_lock setup-dev.lock ".[dev,ray]"
  exit 0
fi

# A new venv is made without pip: ensurepip, which `python -m venv` runs, byte-compiles all of
# pip into it, 8 s here before anything else can start. The wheel ensurepip would install goes
# in unpacked, without compiling: by uv beside the pins, else by this Python's own pip where it
# can install into another interpreter (`pip --python`, pip 22.3 on), 3 s.
bundled_pip() {  # the wheel ensurepip would install, where this Python's pip takes --python
  "$PY" - 2> /dev/null <<'PYEOF' || true
import ensurepip, pathlib, pip
if tuple(int(x) for x in pip.__version__.split(".")[:2]) >= (22, 3):
    print(next(pathlib.Path(ensurepip.__file__).parent.glob("_bundled/pip-*.whl"), ""))
PYEOF
}
if [[ ! -x .venv/bin/python ]]; then
  if [[ -n "$(bundled_pip)" ]]; then
    "$PY" -m venv --without-pip .venv
  else
    "$PY" -m venv .venv
  fi
fi
SEED_PIP=""
.venv/bin/python -c "import pip" 2> /dev/null || SEED_PIP=$(bundled_pip)
# This Python's pip installing wheels into the venv, which may have no pip of its own yet.
pip_into_venv() {
  quiet_pip "$PY" -m pip --python .venv/bin/python install -q --no-compile --no-deps --disable-pip-version-check "$@"
}
# pip in the venv, where uv did not put it there: the pip paths below need it.
seed_pip() {
  [[ -z "$SEED_PIP" ]] && return 0
  pip_into_venv "$SEED_PIP"
  SEED_PIP=""
}
PIP=(.venv/bin/python -m pip install -q --no-compile --disable-pip-version-check)
# A venv made before the switch to open3d's CPU-only build holds the default wheel, which
# owns the same files: both go, before anything is installed, and the lock puts the CPU one
# back (uninstalling one afterwards would delete the other's files).
if [[ "$(uname -sm)" == "Linux x86_64" ]] && compgen -G ".venv/lib/python*/site-packages/open3d-*.dist-info" > /dev/null; then
  old=(open3d)
  compgen -G ".venv/lib/python*/site-packages/open3d_cpu-*.dist-info" > /dev/null && old+=(open3d-cpu)
  quiet_pip .venv/bin/python -m pip uninstall -y -q "${old[@]}"
fi
# Both paths pin torch to the CPU build on this machine's disk (the lock, or torch first in the
# plain resolve): a looser request would pull CUDA.
# --no-compile, then compileall on every core: pip compiles the bytecode of torch, ray and
# open3d one file at a time. The bytecode must exist before the tests run: with
# PYTHONDONTWRITEBYTECODE set (as on these machines) Python would compile on every import.
plain_resolve() {
  seed_pip
  quiet_pip "${PIP[@]}" "torch==2.13.0"
  quiet_pip "${PIP[@]}" -e ".$EXTRAS"
}
check_pid=""
if [[ -z "${CURATE_SETUP_MENDED:-}" ]] && install_locked_uv; then
  # Whether the pins fit together and fit pyproject.toml: checked beside the bytecode step
  # below, and acted on after it.
  .venv/bin/uv pip check --python .venv/bin/python > .venv/pip-check.txt 2>&1 & check_pid=$!
elif [[ -z "${CURATE_SETUP_MENDED:-}" ]] && seed_pip && install_locked_pip; then
  .venv/bin/python -m pip check > .venv/pip-check.txt 2>&1 & check_pid=$!
else
  plain_resolve
fi
# Left out: the packages' own test suites, and what no process of the test suite imported (a
# census: every interpreter of a full pytest run, spawned workers and CLI subprocesses
# included, wrote its sys.modules at exit): jedi, pip, setuptools, IPython, prompt_toolkit,
# pybullet's example envs, Ray's libraries (RLlib, Data, Serve, Train, Tune, LLM, AIR),
# sympy.physics, open3d's ML and examples, numpy.distutils. A fifth of the files; the phase
# took 32.9 s instead of 40.2 (two runs each, alternating). Were one imported, it would
# compile on import. (open3d does import dash and plotly.)
# curate's own modules too: in the census, 77 interpreters that exited normally imported curate
# (spawned pool workers, the CLI in subprocesses; killed ones come on top), and each would
# compile the modules it imports.
t_pip=$SECONDS
if ((DEV)) && [[ "${CURATE_BYTECODE:-import}" == import ]]; then
  # The test set-up compiles what gets imported, not every file: two interpreters (one per
  # core) import the heavy libraries with bytecode writing on, which writes the .pyc of
  # exactly the modules they load, and the test session (tests/conftest.py) keeps writing on
  # for its workers and subprocesses, so whatever else a test imports is compiled once, by
  # the first process that needs it. CURATE_BYTECODE=all compiles everything as below.
  # Each list is imported module by module, so one that fails (open3d, while apt is still
  # installing libusb) stops nothing after it; what failed is tried again once apt is done.
  # These imports are also the check that the installed libraries load.
  import_compile() {  # $1: a name for the failures file, then the modules
    local name=$1; shift
    env -u PYTHONDONTWRITEBYTECODE .venv/bin/python - "$@" > ".venv/import-$name.failed" 2>/dev/null <<'PYEOF'
import importlib, sys
for m in sys.argv[1:]:
    try:
        importlib.import_module(m)
    except Exception:
        print(m)
print("__done__")
PYEOF
  }
  # What failed, or every module of a list whose interpreter died before its end.
  import_failed() {  # $1: the name, then the modules
    local f=".venv/import-$1.failed"; shift
    if grep -qx __done__ "$f" 2>/dev/null; then grep -vx __done__ "$f" || true; else printf '%s\n' "$@"; fi
  }
  # Balanced by their compile-and-import time, measured one after the other on a fresh venv:
  # torch 7.6 s and torch._dynamo (which the first torch.optim optimizer imports) 8.6 s, against
  # 16.5 s for the rest together; nothing in the second list imports torch.
  IMPORTS_A=(torch torch._dynamo safetensors.torch)
  IMPORTS_B=(onnx onnxscript onnxruntime pyarrow.parquet scipy.spatial scipy.optimize matplotlib.pyplot PIL.Image pybullet coacd trimesh mcap
             mujoco gymnasium ray jsonschema websockets foxglove pytest xdist curate.cli open3d)
  import_compile a "${IMPORTS_A[@]}" & c1=$!
  import_compile b "${IMPORTS_B[@]}" & c2=$!
  wait "$c1" || true; wait "$c2" || true
  IMPORTED=1
else
  skip='/(tests?|SelfTest)/|site-packages/(jedi|pip|setuptools|pybullet_envs|pybullet_examples|IPython|prompt_toolkit)/'
  skip+='|site-packages/ray/(rllib|data|serve|train|tune|llm|air)/|site-packages/sympy/physics/'
  skip+='|site-packages/open3d/(_ml3d|examples)/|site-packages/numpy/distutils/'
  .venv/bin/python -m compileall -q -j 0 -x "$skip" .venv/lib/python*/site-packages curate > /dev/null 2>&1 || true
fi
t_compile=$SECONDS
if [[ -n "$check_pid" ]] && ! wait "$check_pid"; then
  # A stale lock: the set-up starts over without the pins, on the plain resolve, which mends
  # what they got wrong (apt is waited for first, so that two never run at once).
  echo "setup.sh: the installed pins do not fit together ($(grep -v '^Using Python' .venv/pip-check.txt | head -1)); resolving pyproject.toml" >&2
  [[ -z "$apt_pid" ]] || wait "$apt_pid" || true
  CURATE_SETUP_MENDED=1 exec bash "$PWD/$(basename "$0")" "$@"
fi
if [[ -n "$apt_pid" ]]; then
  wait "$apt_pid" || { echo "setup.sh: apt-get install ${need_apt[*]} failed" >&2; exit 1; }
fi
if ((${IMPORTED:-0})); then
  failed=$(import_failed a "${IMPORTS_A[@]}"; import_failed b "${IMPORTS_B[@]}")
  if [[ -n "$failed" ]]; then
    # shellcheck disable=SC2086  # one module name per word
    import_compile retry $failed || true
    failed=$(import_failed retry $failed)
  fi
  [[ -z "$failed" ]] || { echo "setup.sh: installed modules failed to import: $(echo $failed)" >&2; exit 1; }
else
  .venv/bin/python -c "import open3d, pybullet, coacd, torch, trimesh, mcap, mujoco" 2>/dev/null \
    || { echo "setup.sh: an installed dependency failed to import" >&2; exit 1; }
fi
echo "setup.sh: ready (.venv) in ${SECONDS} s (packages ${t_pip} s, bytecode $((t_compile - t_pip)) s)"
