#!/usr/bin/env bash
# Hardware-in-loop tests on real SocketCAN: boot Debian's own kernel in a small VM
# (virtme-ng + qemu, software emulation: /dev/kvm hangs here), create vcan0, run
# tests/hil with this machine's Python.  Fails loudly when the VM cannot boot.
# Needs: apt qemu-system-x86 linux-image-amd64 busybox-static, pip virtme-ng.
set -euo pipefail
cd "$(dirname "$0")/../.."
PY="${PY:-$(command -v python3)}"
PY="$(cd "$(dirname "$PY")" && pwd)/$(basename "$PY")"   # absolute, not resolved: a venv python must stay the venv's
[ -x "$PY" ] || { echo "HIL: no python at $PY" >&2; exit 1; }
command -v vng >/dev/null || { echo "HIL: vng (virtme-ng) not installed" >&2; exit 1; }
KERNEL="$(ls /boot/vmlinuz-*-amd64 2>/dev/null | sort -V | tail -1)"
[ -n "$KERNEL" ] || { echo "HIL: no Debian kernel in /boot (apt-get install linux-image-amd64)" >&2; exit 1; }
mkdir -p out/hil
rm -f out/hil/result
echo "HIL: booting $KERNEL (software emulation, about 30 s), then tests/hil on vcan0" >&2
set +e
set -o pipefail
# through a pipe: the VM's console otherwise re-opens our stdout, and a redirected
# stdout (a CI log file) was truncated to the VM's output
timeout 1800 vng --run "$KERNEL" --disable-kvm --user root -m 2G --cpus 2 --rwdir "$PWD/out" --exec \
  "cd '$PWD' && modprobe vcan && ip link add dev vcan0 type vcan && ip link set vcan0 up && \
   RT_HIL=1 OPENBLAS_NUM_THREADS=1 '$PY' -m pytest -q -s -p no:cacheprovider tests/hil $*; echo \$? > out/hil/result" 2>&1 | cat
vrc=$?
set -e
if [ ! -s out/hil/result ]; then
    echo "HIL: FAILED - the VM did not boot or did not run the tests (vng exit $vrc)" >&2
    exit 1
fi
rc="$(cat out/hil/result)"
echo "HIL: tests/hil exit code $rc" >&2
exit "$rc"
