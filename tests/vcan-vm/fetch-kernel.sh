#!/usr/bin/env bash
# Fetches a Debian 6.1 kernel (which has can, can-raw, can-dev and vcan as modules) into a
# cache folder and builds what tests/vcan-vm/run-in-vm.sh boots: an uncompressed vmlinux
# (booted through its PVH entry point) and a small initramfs (busybox-static, the modules,
# a bootstrap /init).
#
#   tests/vcan-vm/fetch-kernel.sh [--refresh]
#
# Cache: ${VALHIL_CACHE:-$HOME/.cache/valhil}/vcan-vm/  (never inside the repository)
#   kernel-<version>/vmlinux, initramfs.cpio.gz, version, modules.txt, ready
#   current -> kernel-<version>
# A second run is a no-op (it says so). --refresh downloads the newest matching package again.
#
# Environment:
#   VALHIL_CACHE           cache root (default $HOME/.cache/valhil)
#   VALHIL_VM_KERNEL_PKG   package to download (default: the newest
#                          linux-image-6.1.*-amd64-unsigned that apt-cache knows)
#   VALHIL_VM_KERNEL_DEB   use this local .deb instead of downloading
#
# Needs (installs nothing): apt-get + apt-cache (or VALHIL_VM_KERNEL_DEB), dpkg-deb, xz,
# cpio, gzip, depmod and modprobe (kmod), busybox-static.
set -euo pipefail

CACHE_ROOT="${VALHIL_CACHE:-$HOME/.cache/valhil}/vcan-vm"
REFRESH=0
BUSYBOX=/bin/busybox

# Modules the guest needs (modprobe --show-depends adds their dependencies). The bootstrap
# /init insmods BOOT_MODULES (virtio, 9p, virtio-serial); the CAN modules are only put in the
# initramfs module tree, for deploy/setup-vcan.sh to modprobe inside the guest.
BOOT_MODULES=(virtio_pci virtio_console 9pnet_virtio 9p virtio_rng)
CAN_MODULES=(can can-raw can-dev vcan)

usage() {
    sed -n '2,/^set -euo/p' "$0" | sed '$d' | sed 's/^# \{0,1\}//'
}

log() { printf 'fetch-kernel: %s\n' "$*" >&2; }
die() {
    printf 'fetch-kernel: error: %s\n' "$*" >&2
    exit 1
}

while [ $# -gt 0 ]; do
    case "$1" in
        --refresh) REFRESH=1 ;;
        -h | --help)
            usage
            exit 0
            ;;
        *) die "unknown argument '$1' (try --help)" ;;
    esac
    shift
done

# ---- prerequisites --------------------------------------------------------------------------
missing=()
need() { # need <command> <apt package>
    command -v "$1" >/dev/null 2>&1 || missing+=("$1 (apt-get install $2)")
}
need dpkg-deb dpkg
need xz xz-utils
need cpio cpio
need gzip gzip
need depmod kmod
need modprobe kmod
if [ -z "${VALHIL_VM_KERNEL_DEB:-}" ]; then
    need apt-get apt
    need apt-cache apt
fi
if ! [ -x "$BUSYBOX" ]; then
    missing+=("$BUSYBOX (apt-get install busybox-static)")
elif command -v ldd >/dev/null 2>&1 && ldd "$BUSYBOX" >/dev/null 2>&1; then
    missing+=("a static $BUSYBOX (apt-get install busybox-static; a dynamic busybox cannot run in the initramfs)")
fi
if [ ${#missing[@]} -gt 0 ]; then
    for m in "${missing[@]}"; do printf 'missing: %s\n' "$m" >&2; done
    exit 1
fi

# ---- already done? ----------------------------------------------------------------------------
if [ "$REFRESH" = 0 ] && [ -f "$CACHE_ROOT/current/ready" ]; then
    log "kernel $(cat "$CACHE_ROOT/current/version") already cached in $(readlink -f "$CACHE_ROOT/current"); nothing to do (--refresh to fetch again)"
    exit 0
fi

mkdir -p "$CACHE_ROOT"
work=$(mktemp -d "$CACHE_ROOT/.fetch.XXXXXX")
trap 'rm -rf "$work"' EXIT

# ---- the package ------------------------------------------------------------------------------
if [ -n "${VALHIL_VM_KERNEL_DEB:-}" ]; then
    [ -f "$VALHIL_VM_KERNEL_DEB" ] || die "VALHIL_VM_KERNEL_DEB=$VALHIL_VM_KERNEL_DEB does not exist"
    deb=$VALHIL_VM_KERNEL_DEB
    log "using local package $deb"
else
    pkg=${VALHIL_VM_KERNEL_PKG:-}
    if [ -z "$pkg" ]; then
        pkg=$(apt-cache search --names-only '^linux-image-6\.1\.[0-9]+-[0-9]+-amd64-unsigned$' |
            awk '{print $1}' | sort -V | tail -1)
        [ -n "$pkg" ] || die "apt-cache knows no linux-image-6.1.*-amd64-unsigned package \
(Debian bookworm has them; run 'apt-get update' first, or set VALHIL_VM_KERNEL_PKG or VALHIL_VM_KERNEL_DEB)"
    fi
    log "downloading $pkg"
    # apt-get download writes to the current directory; as root it warns that the _apt user
    # cannot write there, which is harmless.
    (cd "$work" && apt-get download -q "$pkg" 2>&1 | grep -v 'unsandboxed as root' >&2) ||
        die "apt-get download $pkg failed"
    deb=$(find "$work" -maxdepth 1 -name '*.deb' -print -quit)
    [ -n "$deb" ] || die "apt-get download $pkg produced no .deb"
fi

log "unpacking $(basename "$deb")"
dpkg-deb -x "$deb" "$work/root"
vmlinuz=$(find "$work/root/boot" -maxdepth 1 -name 'vmlinuz-*' -print -quit)
[ -n "$vmlinuz" ] || die "no /boot/vmlinuz-* in $deb"
version=${vmlinuz##*/vmlinuz-}
[ -d "$work/root/lib/modules/$version" ] || die "no /lib/modules/$version in $deb"

config="$work/root/boot/config-$version"
if [ -f "$config" ]; then
    for opt in CONFIG_PVH CONFIG_CAN CONFIG_CAN_VCAN CONFIG_CAN_RAW CONFIG_9P_FS CONFIG_VIRTIO_CONSOLE; do
        grep -Eq "^$opt=(y|m)" "$config" || die "kernel $version lacks $opt"
    done
fi

dest="$CACHE_ROOT/kernel-$version"
rm -rf "$dest.new"
mkdir -p "$dest.new"

# ---- vmlinux: the XZ payload of the bzImage ----------------------------------------------------
# Like the kernel tree's scripts/extract-vmlinux: try each XZ magic (FD 37 7A 58 5A 00) until
# one decompresses to an ELF image.
log "extracting vmlinux from $(basename "$vmlinuz")"
found=0
while read -r off; do
    # xz stops after the first stream, so tail may die of SIGPIPE: judge by the output only.
    { tail -c +"$((off + 1))" "$vmlinuz" | xz -dc --single-stream >"$dest.new/vmlinux"; } 2>/dev/null || true
    if [ "$(head -c 4 "$dest.new/vmlinux" | od -An -tx1 | tr -d ' ')" = 7f454c46 ]; then
        found=1
        break
    fi
done < <(LC_ALL=C grep -obUaP '\xfd7zXZ\x00' "$vmlinuz" | cut -d: -f1)
[ "$found" = 1 ] || die "no XZ-compressed ELF payload found in $vmlinuz"

# ---- initramfs --------------------------------------------------------------------------------
log "building the initramfs (busybox + $((${#BOOT_MODULES[@]} + ${#CAN_MODULES[@]})) modules and their dependencies)"
depmod -b "$work/root" "$version"
ird="$work/initramfs"
kmods="lib/modules/$version"
mkdir -p "$ird"/{bin,dev,proc,sys,ctl,mnt/root,"$kmods"}
cp "$BUSYBOX" "$ird/bin/busybox"
ln -s busybox "$ird/bin/sh"
# add_modules <list file> <module>...: copies each module and its dependencies into the
# initramfs module tree (same relative paths) and appends the new ones, in load order.
declare -A seen=()
add_modules() {
    local list=$1 m verb path rel
    shift
    for m in "$@"; do
        modprobe -d "$work/root" -S "$version" --show-depends "$m" >"$work/deps" ||
            die "module $m not found in kernel $version"
        while read -r verb path _; do
            [ "$verb" = insmod ] || continue
            rel=${path#"$work/root/$kmods/"}
            [ -z "${seen[$rel]:-}" ] || continue
            seen[$rel]=1
            mkdir -p "$(dirname "$ird/$kmods/$rel")"
            case "$rel" in
                *.ko) cp "$path" "$ird/$kmods/$rel" ;;
                *.ko.xz) xz -dc "$path" >"$ird/$kmods/${rel%.xz}" && rel=${rel%.xz} ;;
                *) die "unsupported module file $path (only .ko and .ko.xz)" ;;
            esac
            echo "$rel" >>"$list"
        done <"$work/deps"
    done
}
add_modules "$ird/boot-modules.txt" "${BOOT_MODULES[@]}"
add_modules "$work/can-modules.txt" "${CAN_MODULES[@]}"
for f in modules.order modules.builtin modules.builtin.modinfo; do
    [ -f "$work/root/$kmods/$f" ] && cp "$work/root/$kmods/$f" "$ird/$kmods/$f"
done
depmod -b "$ird" "$version"
cat "$ird/boot-modules.txt" "$work/can-modules.txt" >"$dest.new/modules.txt"

# The bootstrap /init: loads the modules, mounts the control share and hands over to the
# guest-init.sh that run-in-vm.sh put there (so changing it needs no initramfs rebuild).
cat >"$ird/init" <<'EOF'
#!/bin/sh
# valhil vcan-vm bootstrap (built by tests/vcan-vm/fetch-kernel.sh)
/bin/busybox mkdir -p /usr/bin /sbin /usr/sbin
/bin/busybox --install -s
mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev
KMODS=/lib/modules/$(uname -r)
while read -r m; do
    insmod "$KMODS/$m" || echo "vcan-vm init: insmod $m failed" >&2
done </boot-modules.txt
if ! mount -t 9p -o trans=virtio,version=9p2000.L,msize=512000 ctl /ctl; then
    echo "vcan-vm init: cannot mount the control share" >&2
    poweroff -f
fi
exec /bin/sh /ctl/guest-init.sh
EOF
chmod 755 "$ird/init"
(cd "$ird" && find . -print0 | LC_ALL=C sort -z | cpio --null -o -H newc --quiet -R 0:0) |
    gzip -6 >"$dest.new/initramfs.cpio.gz"

echo "$version" >"$dest.new/version"
basename "$deb" >"$dest.new/package"
date -u +%FT%TZ >"$dest.new/ready"
rm -rf "$dest"
mv "$dest.new" "$dest"
ln -sfn "kernel-$version" "$CACHE_ROOT/current"
log "done: kernel $version in $dest ($(du -sh "$dest" | cut -f1)): vmlinux, initramfs.cpio.gz"
