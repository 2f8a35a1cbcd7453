#!/usr/bin/env bash
# The systemd unit for real: boot Debian's kernel in a VM with systemd as init
# (virtme-ng --systemd, software emulation), start the controller through the shipped
# unit on vcan0, stall it with kill -STOP and see the watchdog restart it
# (tools/hil/systemd_in_vm.sh does the work inside; it runs as systemd.run=, then powers
# the VM off).  The shared root has /.dockerenv, so the guest's systemd believes it is in
# a container and reads no kernel command line: systemd.run= reaches it through
# $SYSTEMD_PROC_CMDLINE, which the kernel hands to init as an environment variable.
# Needs what run_vm.sh needs.  Fails loudly when the VM does not boot or the check fails.
set -euo pipefail
cd "$(dirname "$0")/../.."
PY="${PY:-$(command -v python3)}"
PY="$(cd "$(dirname "$PY")" && pwd)/$(basename "$PY")"
command -v vng >/dev/null || { echo "HIL systemd: vng (virtme-ng) not installed" >&2; exit 1; }
KERNEL="$(ls /boot/vmlinuz-*-amd64 2>/dev/null | sort -V | tail -1)"
[ -n "$KERNEL" ] || { echo "HIL systemd: no Debian kernel in /boot" >&2; exit 1; }
OUT=out/hil-systemd
rm -rf "$OUT" && mkdir -p "$OUT"
echo "$PY" > "$OUT/python"
chmod +x tools/hil/systemd_in_vm.sh
# systemd-tmpfiles at boot walks the host's /tmp (the guest's root is the host's, read-only
# over 9p) trying to clean it: 2 to 12 minutes under emulation, growing with whatever the
# machine keeps there, and its timer (15 min after boot) would do it again beside the
# controller.  This check needs neither (the unit's own directories come from systemd, not tmpfiles.d).
MASKS="systemd.mask=systemd-tmpfiles-setup.service systemd.mask=systemd-tmpfiles-clean.timer"
echo "HIL systemd: booting $KERNEL with systemd as init (about 1 min), then the unit on vcan0" >&2
t0=$(date +%s)
set +e
timeout 1800 vng --run "$KERNEL" --disable-kvm --systemd --user root -m 2G --cpus 2 --rwdir "$PWD/out" \
    --append "SYSTEMD_PROC_CMDLINE='systemd.run=$PWD/tools/hil/systemd_in_vm.sh $MASKS'" > "$OUT/console.log" 2>&1 </dev/null
vrc=$?
set -e
echo "HIL systemd: VM ran $(( $(date +%s) - t0 )) s (vng exit $vrc)" >&2
if [ ! -s "$OUT/result" ]; then
    tail -n 40 "$OUT/console.log" >&2
    [ -s "$OUT/log" ] && tail -n 40 "$OUT/log" >&2
    echo "HIL systemd: FAILED - no result (the VM did not boot systemd or did not run the check)" >&2
    exit 1
fi
cat "$OUT/result" >&2
grep -q '^PASS' "$OUT/result" || { tail -n 60 "$OUT/log" >&2; exit 1; }
