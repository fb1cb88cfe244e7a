#!/usr/bin/env bash
# Create and bring up a virtual CAN interface (default vcan0) for sbw-can.
# Idempotent: an interface that exists is only brought up. Needs root (or CAP_NET_ADMIN).
#
#   sudo bash scripts/setup-vcan.sh            # vcan0, classic CAN (MTU 16)
#   sudo bash scripts/setup-vcan.sh vcan1 72   # another name, CAN FD capable MTU
set -euo pipefail

IFACE=${1:-vcan0}
MTU=${2:-16}

if [ "$(id -u)" -ne 0 ]; then
    echo "setup-vcan: needs root to load the vcan module and create $IFACE (try: sudo $0 $*)" >&2
    exit 1
fi
if ! command -v ip >/dev/null 2>&1; then
    echo "setup-vcan: 'ip' not found: install iproute2" >&2
    exit 1
fi
if [ ! -d /sys/module/vcan ]; then
    if ! modprobe vcan 2>/dev/null; then
        echo "setup-vcan: the vcan kernel module is missing or cannot be loaded on $(uname -r)" >&2
        echo "            (Debian/Ubuntu: it ships in linux-modules-extra or the distribution kernel;" >&2
        echo "             containers: load it on the host and share the network namespace)" >&2
        exit 1
    fi
fi
if ! ip link show "$IFACE" >/dev/null 2>&1; then
    ip link add dev "$IFACE" type vcan
fi
if [ "$(cat "/sys/class/net/$IFACE/mtu")" != "$MTU" ]; then
    ip link set dev "$IFACE" down   # a vcan takes a new MTU only while down
    ip link set dev "$IFACE" mtu "$MTU"
fi
ip link set up "$IFACE"
ip -details link show "$IFACE"
