#!/bin/bash
# Runs inside the VM that systemd_vm.sh boots with systemd as init (systemd.run= on the
# kernel command line).  Installs the shipped unit with `rt service install`, starts the
# controller on vcan0 through systemd, and checks what systemd sees: READY (active),
# STATUS=, watchdog pings, the journal's RT_* fields, then a `kill -STOP` stall that the
# watchdog must turn into a restart.  Writes out/hil-systemd/result (PASS or FAIL: why).
set -u
ROOT="$(cd "$(dirname "$0")/../.." && pwd)"
OUT="$ROOT/out/hil-systemd"
# virtme-ng mounts --rwdir from its own init, which systemd mode never runs: mount the
# host's out/ (the first --rwdir, tag virtme.initmount0) here, so results reach the host
if ! touch "$ROOT/out/.rw" 2>/dev/null; then
    mount -n -t 9p -o rw,version=9p2000.L,trans=virtio,access=any,msize=524288 virtme.initmount0 "$ROOT/out" \
        || { echo "FAIL: cannot mount out/ read-write"; systemctl poweroff --no-block; exit 1; }
fi
mkdir -p "$OUT"
exec > "$OUT/log" 2>&1
trap 'sync; systemctl poweroff --no-block' EXIT
PY="$(cat "$OUT/python")"
RT="$(dirname "$PY")/rt"
fail() { echo "FAIL: $*" | tee "$OUT/result"; systemctl status rt --no-pager -l; journalctl -u rt --no-pager | tail -50; exit 1; }
echo "systemd $(systemctl --version | head -1); state $(systemctl is-system-running); tmpfiles at boot: $(systemctl show -p LoadState --value systemd-tmpfiles-setup.service)"
modprobe vcan && ip link add dev vcan0 type vcan && ip link set vcan0 up || fail "no vcan0"
stage=/run/rt-stage
"$RT" service install --root "$stage" --exec "$RT" --channel vcan0 || fail "rt service install"
# (verified on the host by tests/test_gateway.py; here only reported: the guest's view of
# the host's units is not the gateway's)
systemd-analyze verify "$stage/etc/systemd/system/rt.service" || echo "note: systemd-analyze verify exit $? in the VM"
cp "$stage/etc/systemd/system/rt.service" /run/systemd/system/rt.service
mkdir -p /run/systemd/system/rt.service.d
# What differs from a gateway, and why: this interpreter lives under /root (mode 700, so
# no rt user can reach it and ProtectHome would hide it); Python under emulation is 20-50x
# slower, so the start timeout and the watchdog are longer and the loop runs time-scaled;
# the guest's root is the host's, exported read-only over 9p, where systemd cannot create
# the mount points of its namespace sandboxing (ProtectSystem, PrivateDevices ...: exit
# 226/NAMESPACE) or /etc/rt: those are off here.  The rest of the unit is as shipped:
# Type=notify, the watchdog, the restart policy, capabilities, the syscall and
# address-family filters.
cat > /run/systemd/system/rt.service.d/vm.conf <<CONF
[Service]
ExecStart=
ExecStart=$RT run --config $OUT/rt.toml --log journal --status-every 5
User=root
Group=root
ConfigurationDirectory=
ProtectSystem=no
ProtectHome=no
PrivateTmp=no
PrivateDevices=no
ProtectKernelTunables=no
ProtectKernelModules=no
ProtectKernelLogs=no
ProtectControlGroups=no
ProtectClock=no
ProtectHostname=no
ProtectProc=default
TimeoutStartSec=600
WatchdogSec=8s
RestartSec=2s
CONF
# diagnostics on too: Zenoh must work under the unit's address-family and system-call filters.
# The loop runs time-scaled: this check is of the unit (READY, STATUS=, the pings, the
# restart), not of the loop's timing, which tests/hil measures.  The supervisor pings only
# while the loop completes 90 % of its ticks, and under emulation a tick's compute p99 has
# ranged 3-12 ms in passing runs and 35 ms in one that failed at 0.1 (a 10 ms period: the
# watchdog killed the healthy process 8 s after READY).  So 0.02 (a 50 ms period), and if
# systemd still restarts it before the stall, once more at 0.005 (200 ms), reported.
write_config() {
    printf '[bus]\ninterface = "socketcan"\nchannel = "vcan0"\n[loop]\ntime_scale = %s\nstale_factor = 30\n[diagnostics]\nenabled = true\nvehicle_id = "vm-1"\nlisten = ["tcp/127.0.0.1:7447"]\nopen_timeout_ms = 5000\n' "$1" > "$OUT/rt.toml"
}
loop_line() { journalctl -u rt --no-pager -o cat --since "@$t_start" | grep -E '^t +[0-9.]+ s ' | tail -1; }
systemctl daemon-reload
for scale in 0.02 0.005; do
    write_config "$scale"
    base=$(systemctl show -p NRestarts --value rt)     # counted from here (a retry's stop may not reset it)
    t_start=$(date +%s)
    systemctl start rt || fail "systemctl start rt (Type=notify: READY never came?)"
    t_ready=$(( $(date +%s) - t_start ))
    [ "$(systemctl is-active rt)" = active ] || fail "not active after start"
    pid1=$(systemctl show -p MainPID --value rt)
    sleep 20
    status=$(systemctl show -p StatusText --value rt)
    restarts=$(( $(systemctl show -p NRestarts --value rt) - ${base:-0} ))
    echo "time scale $scale: READY after $t_ready s, StatusText: $status; restarts $restarts"
    [ "$restarts" = 0 ] && break
    # restarted before the stall: a watchdog timeout with the loop behind is the machine's
    # speed (the journal's loop line says); anything else is the code's
    journalctl -u rt --no-pager --since "@$t_start" | grep -q "Watchdog timeout" || fail "restarted while healthy, not by the watchdog"
    echo "time scale $scale: the watchdog restarted the unstalled process; the loop said: $(loop_line)"
    [ "$scale" = 0.005 ] && fail "restarted while healthy at every time scale (watchdog pings missing?)"
    systemctl stop rt; systemctl reset-failed rt
done
case "$status" in "t "*) ;; *) fail "no STATUS= line from the controller: '$status'";; esac
journalctl -u rt -o json --no-pager > "$OUT/journal.json"
grep -q '"RT_TICKS"' "$OUT/journal.json" || fail "no RT_TICKS field in the journal"
grep -q '"RT_VEHICLE_ID"' "$OUT/journal.json" || fail "no RT_VEHICLE_ID field in the journal"
grep -q 'diagnostics: zenoh peer on tcp/127.0.0.1:7447' "$OUT/journal.json" || fail "Zenoh did not start under the unit"
loop_before=$(loop_line)
# the stall: the process stops, the pings stop, systemd must restart it
kill -STOP "$pid1"
t_stop=$(date +%s)
# restarted: the watchdog's 8 s, then the stop (at most TimeoutStopSec's 5 s) and RestartSec's 2 s
for _ in $(seq 1 60); do
    n=$(( $(systemctl show -p NRestarts --value rt) - ${base:-0} ))
    [ "$n" -ge 1 ] && break
    sleep 1
done
t_restart=$(( $(date +%s) - t_stop ))
[ "$n" -ge 1 ] || fail "not restarted within 60 s of kill -STOP (WatchdogSec 8 s + TimeoutStopSec 5 s + RestartSec 2 s)"
# and up again: the new process starts as slowly as the first did under emulation (a
# fresh-clone run here took 215 s to restart and start again, against the 240 s that were
# allowed for both), so its bound is the first start's
lim=$(( 2 * t_ready + 60 ))
for _ in $(seq 1 "$lim"); do
    pid2=$(systemctl show -p MainPID --value rt)
    [ "$pid2" != "$pid1" ] && [ "$pid2" != 0 ] && [ "$(systemctl is-active rt)" = active ] && break
    sleep 1
done
t_up=$(( $(date +%s) - t_stop ))
[ "$(systemctl is-active rt)" = active ] && [ "$pid2" != "$pid1" ] || \
    fail "restarted but not active again within $lim s (twice the first start's $t_ready s, plus 60)"
journalctl -u rt --no-pager | grep -iE "watchdog|timeout" | tail -5
result=$(systemctl show -p Result --value rt)
systemctl stop rt
echo "PASS: time scale $scale, READY after ${t_ready} s of start; watchdog restart ${t_restart} s after kill -STOP (WatchdogSec 8 s), active again after ${t_up} s; NRestarts $n; pid $pid1 -> $pid2; loop before the stall: $loop_before" | tee "$OUT/result"
