#!/bin/sh
# A command in User-mode Linux with a real SocketCAN vcan0: the kernel runs as a process of
# this machine (no virtualisation needed), on the host's own file system (hostfs, so the
# checkout and its .venv are where they are here), one CPU, and Debian's UML modules give it
# can, can-raw and vcan. Used to put sarcd's timing on SocketCAN beside udp_multicast's.
#
#     sh bench/uml.sh '.venv/bin/python bench/axes.py --cases 2x1000 --json /tmp/x.json'
#
# The command runs as root in the checkout; its output is printed when it ends, and its exit
# status is this script's. Needs the
# user-mode-linux package (apt-get install user-mode-linux; installed here when missing).
set -eu
[ $# -eq 1 ] || { echo "usage: sh bench/uml.sh 'COMMAND'" >&2; exit 2; }
ROOT=$(cd "$(dirname "$0")/.." && pwd)
command -v linux.uml >/dev/null || apt-get install -y user-mode-linux >/dev/null
MODULES=$(ls -d /usr/lib/uml/modules/*/kernel | head -n 1)
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT
printf '%s\n' "$1" >"$WORK/cmd"
cat >"$WORK/init" <<EOF
#!/bin/sh
mount -t proc proc /proc
mount -t sysfs sys /sys
for m in net/can/can net/can/can-raw drivers/net/can/dev/can-dev drivers/net/can/vcan; do
    insmod $MODULES/\$m.ko
done
ip link add dev vcan0 type vcan && ip link set up vcan0
export HOME=/root PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
cd "$ROOT" && sh "$WORK/cmd" >"$WORK/out" 2>&1
echo \$? >"$WORK/rc"
poweroff -f
EOF
chmod +x "$WORK/init"
linux.uml mem=3G rootfstype=hostfs rootflags=/ rw quiet init="$WORK/init" \
    con0=fd:0,fd:1 con=null >"$WORK/console" 2>&1 </dev/null || true
[ -f "$WORK/out" ] && cat "$WORK/out"
if [ ! -s "$WORK/rc" ]; then
    echo "uml.sh: the UML kernel ended before the command did; its console:" >&2
    tail -n 20 "$WORK/console" >&2
    exit 1
fi
exit "$(cat "$WORK/rc")"
