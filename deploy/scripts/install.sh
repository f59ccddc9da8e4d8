#!/bin/sh
# Install one machine's share of a bundle made by `fleet deploy bundle`, and the systemd units.
#
#   install.sh hub   BUNDLE_DIR [--root DIR]   the hub: router, world, map server, scheduler, recorder
#   install.sh robot ID BUNDLE_DIR [--root DIR] robot ID only
#
# Each machine gets only what it needs: a robot gets ca.pem, its own certificate and key and
# its own json5 (never another robot's key, never ca.key, never the password dictionary).
# Files land in ROOT/etc/fleet (secrets mode 0640, group fleet when that group exists) and
# ROOT/etc/systemd/system. ROOT defaults to /; --root is for trying it out or packaging.
set -eu

usage() { echo "usage: $0 hub BUNDLE_DIR [--root DIR] | $0 robot ID BUNDLE_DIR [--root DIR]" >&2; exit 2; }
[ $# -ge 2 ] || usage
role=$1; shift
id=
if [ "$role" = robot ]; then
    id=$1; shift
    case $id in ''|*[!0-9]*|0*) echo "robot id must be a positive integer, got '$id'" >&2; exit 2;; esac
elif [ "$role" != hub ]; then
    usage
fi
[ $# -ge 1 ] || usage
bundle=$1; shift
root=/
if [ $# -ge 2 ] && [ "$1" = --root ]; then root=$2; shift 2; fi
[ $# -eq 0 ] || usage
[ -d "$bundle" ] || { echo "no bundle directory: $bundle" >&2; exit 2; }

here=$(cd "$(dirname "$0")/.." && pwd)
etc="$root/etc/fleet"
units="$root/etc/systemd/system"
install -d -m 0755 "$etc" "$units"
group=
if getent group fleet >/dev/null 2>&1; then group=fleet; fi

put() {  # put SRC DEST MODE: copy one file; missing optional files are skipped by the caller
    install -m "$3" "$1" "$2"
    if [ -n "$group" ] && [ "$(id -u)" = 0 ]; then chgrp "$group" "$2"; fi
}

if [ "$role" = hub ]; then
    names="router world map_server scheduler recorder"
else
    names="robot$id"
fi
for n in $names; do
    [ -f "$bundle/$n.json5" ] || { echo "the bundle has no $n.json5" >&2; exit 2; }
    put "$bundle/$n.json5" "$etc/$n.json5" 0640
done
if [ -d "$bundle/certs" ]; then
    install -d -m 0755 "$etc/certs"
    put "$bundle/certs/ca.pem" "$etc/certs/ca.pem" 0644
    for n in $names; do
        # Server-only TLS bundles have every certificate too; a robot just does not use its own.
        if [ -f "$bundle/certs/$n.pem" ]; then put "$bundle/certs/$n.pem" "$etc/certs/$n.pem" 0644; fi
        if [ -f "$bundle/certs/$n.key" ]; then put "$bundle/certs/$n.key" "$etc/certs/$n.key" 0640; fi
    done
fi
if [ "$role" = hub ] && [ -f "$bundle/usrpwd.txt" ]; then
    put "$bundle/usrpwd.txt" "$etc/usrpwd.txt" 0640
fi
[ -f "$etc/fleet.env" ] || install -m 0644 "$here/systemd/fleet.env.example" "$etc/fleet.env"
if [ "$role" = hub ]; then
    for u in fleet-router.service fleet-world.service fleet-map-server.service fleet-scheduler.service \
             fleet-recorder.service fleet-hub.target; do
        install -m 0644 "$here/systemd/$u" "$units/$u"
    done
    next="systemctl enable --now fleet-hub.target"
else
    install -m 0644 "$here/systemd/fleet-robot@.service" "$units/fleet-robot@.service"
    next="systemctl enable --now fleet-robot@$id.service"
fi
echo "installed the $role files into $etc and the units into $units"
echo "next: edit $etc/fleet.env (FLEET_HUB), put config.toml in $etc, then: systemctl daemon-reload && $next"
