#!/usr/bin/env bash
# Checks that installing the plugin WITHOUT the lock keeps a torch the user already has,
# as long as it lies inside pyproject.toml's range, and that the lock (README/CI) replaces
# it with the locked build. Needs the package index (network); a dry run, installs nothing
# but a stub:
#   1. a temp venv gets a metadata-only stub distribution `torch` $STUB_VERSION (no code),
#   2. `pip install --dry-run --report` of the project without -c: torch must not be in
#      the install list (pip keeps the installed one),
#   3. the same with -c requirements-lock.txt: torch must be in it, at the locked version.
#
#   bash benchmarks/check_torch_kept.sh                 # stub torch 2.14.1
#   STUB_VERSION=2.11.0 bash benchmarks/check_torch_kept.sh
#   SKIP_LOCK=1 bash benchmarks/check_torch_kept.sh     # step 2 only
#
# Guard: pip serves no metadata-only files from this index, so a dry run that wanted another
# torch would download the whole wheel (multi-GB CUDA builds); the run is killed at the first
# "Downloading torch-" / "Downloading nvidia" line and the check fails.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
PYTHON=${PYTHON:-python3}
STUB_VERSION=${STUB_VERSION:-2.14.1}
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT

"$PYTHON" -m venv "$TMP/venv"
PY="$TMP/venv/bin/python"

# A wheel is a zip with a .dist-info folder; this one holds metadata and nothing else.
"$PY" - "$TMP" "$STUB_VERSION" <<'EOF'
import sys, zipfile
tmp, version = sys.argv[1], sys.argv[2]
info = f"torch-{version}.dist-info"
files = {
    f"{info}/METADATA": f"Metadata-Version: 2.1\nName: torch\nVersion: {version}\n"
                        "Summary: metadata-only stub for benchmarks/check_torch_kept.sh\n",
    f"{info}/WHEEL": "Wheel-Version: 1.0\nGenerator: check_torch_kept\nRoot-Is-Purelib: true\n"
                     "Tag: py3-none-any\n",
}
files[f"{info}/RECORD"] = "".join(f"{name},,\n" for name in files) + f"{info}/RECORD,,\n"
with zipfile.ZipFile(f"{tmp}/torch-{version}-py3-none-any.whl", "w") as whl:
    for name, text in files.items():
        whl.writestr(name, text)
EOF
"$PY" -m pip install -q --no-index --no-deps "$TMP/torch-$STUB_VERSION-py3-none-any.whl"
echo "+ stub installed: $("$PY" -m pip list 2>/dev/null | grep -E '^torch ')"

# dry_run LABEL EXPECT ARGS...: EXPECT is "kept" (torch not in the install list) or a
# version the install list must give torch.
dry_run() {
  local label=$1 expect=$2
  shift 2
  echo "+ [$label] pip install --dry-run --report $* (in the temp venv)"
  "$PY" - "$TMP/report-$label.json" "$expect" "$@" <<'EOF'
import json, re, subprocess, sys
report, expect, args = sys.argv[1], sys.argv[2], sys.argv[3:]
cmd = [sys.executable, "-m", "pip", "install", "--dry-run", "--progress-bar", "off",
       "--report", report, *args]
proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
guard = re.compile(r"Downloading (torch|nvidia)[-_]", re.I)
for line in proc.stdout:
    if guard.search(line):
        proc.kill()
        sys.exit(f"FAIL: pip went for another torch build from the index: {line.strip()}")
    if line.startswith(("Requirement already satisfied: torch", "Would install")):
        print("  pip:", line.strip()[:300] + (" ..." if len(line.strip()) > 300 else ""))
if proc.wait() != 0:
    sys.exit(f"FAIL: pip exited {proc.returncode}")
with open(report) as f:
    install = {i["metadata"]["name"].lower(): i["metadata"]["version"]
               for i in json.load(f)["install"]}
print(f"  install list: {len(install)} distributions; torch: {install.get('torch', 'absent')};"
      f" torchrl {install.get('torchrl')}, tensordict {install.get('tensordict')},"
      f" mujoco {install.get('mujoco')}")
if expect == "kept":
    if "torch" in install:
        sys.exit(f"FAIL: torch {install['torch']} would replace the installed one")
    print("  OK: the installed torch is kept")
else:
    got = install.get("torch", "")
    if got.split("+")[0] != expect.split("+")[0]:
        sys.exit(f"FAIL: expected torch {expect} in the install list, got {got or 'none'}")
    print(f"  OK: the lock replaces it with torch {got}")
EOF
}

dry_run no-lock kept -e "$ROOT"
if [ -z "${SKIP_LOCK:-}" ]; then
  LOCKED=$(sed -n 's/^torch==//p' requirements-lock.txt)
  dry_run lock "$LOCKED" -c "$ROOT/requirements-lock.txt" -e "$ROOT"
fi
echo "check_torch_kept: OK (stub torch $STUB_VERSION)"
