#!/usr/bin/env bash
# Run the tests marked `vcan` on real SocketCAN.
#
# Where the kernel has vcan0 they run directly. Otherwise (this project's build
# and CI machines, whose kernel has no CAN at all) they run inside a small VM
# that boots Debian's stock kernel under QEMU and shares this filesystem
# read-only: see ../shared/VCAN.md. The VM's tools are installed here if
# missing (Debian packages as root, virtme-ng into the virtualenv).
set -euo pipefail
cd "$(dirname "$0")/../.."
root=$PWD
venv=${VENV:-$root/.venv}
py=$venv/bin/python
pytest_args=(-m vcan -q -p no:cacheprovider --durations=0)  # each test's time in the log: the VM is the slow half

if [ -e /sys/class/net/vcan0 ]; then
    exec "$py" -m pytest "${pytest_args[@]}"
fi

need_apt=()
command -v qemu-system-x86_64 >/dev/null || need_apt+=(qemu-system-x86)
ls /boot/vmlinuz-*-amd64 >/dev/null 2>&1 || need_apt+=(linux-image-amd64)
[ -x /bin/busybox ] || need_apt+=(busybox-static)  # virtme-ng's initramfs
if [ ${#need_apt[@]} -gt 0 ]; then
    if [ "$(id -u)" != 0 ]; then
        echo "error: the vcan tests need ${need_apt[*]} (Debian packages); run as root or install them" >&2
        exit 2
    fi
    echo "installing ${need_apt[*]} for the vcan VM"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need_apt[@]}" >/dev/null
fi
[ -x "$venv/bin/vng" ] || "$py" -m pip install --quiet 'virtme-ng>=1.30'

kernel=$(ls /boot/vmlinuz-*-amd64 | sort -V | tail -n 1)
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
# KVM does not work on these machines (no nested virtualisation): TCG emulation.
# One vCPU: with the host's cores busy, two took twice as long (a vCPU that the
# host deschedules while it holds a guest lock stalls the other).
guest="modprobe vcan && ip link add dev vcan0 type vcan && ip link set up vcan0 \
 && cd '$root' && HIL_REQUIRE_VCAN=1 PYTHONDONTWRITEBYTECODE=1 MPLCONFIGDIR='$out/mpl' \
    '$py' -m pytest ${pytest_args[*]} --basetemp='$out/tmp' > '$out/log' 2>&1; \
 echo \$? > '$out/rc'"
echo "booting $(basename "$kernel") under QEMU for the vcan tests (about 20 s, then the tests)"
PATH=$venv/bin:$PATH timeout 3000 vng --disable-kvm --force-9p --run "$kernel" --user root \
    --memory 2G --cpus 1 --rwdir "$out" --exec "$guest" > "$out/vm.log" 2>&1 || true
if [ ! -f "$out/rc" ]; then
    echo "error: the VM did not run the tests; its console:" >&2
    tail -n 40 "$out/vm.log" >&2
    exit 1
fi
cat "$out/log"
exit "$(cat "$out/rc")"
