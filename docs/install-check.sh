#!/bin/bash
# docs/install.md's commands, literally, as run on branch dayone in a Debian 12 root without a card,
# an NI driver or a running systemd (the page's "Run here" notes quote this output). Debian-only
# changes: linux-headers-amd64 for linux-headers-$(uname -r), `apt-get -s` (resolve, do not
# install), a sample valve_enable_line for the config check, and a user `op` as OPERATOR.
# To run it again (as root, Debian's debootstrap package):
#   debootstrap --variant=minbase --include=python3,python3-venv,systemd,systemd-sysv,passwd,adduser,kmod \
#       bookworm ROOT http://deb.debian.org/debian
#   mount -t proc proc ROOT/proc; cp /etc/resolv.conf ROOT/etc/   # (and a CA bundle, behind a TLS proxy)
#   mkdir -p ROOT/usr/local/src/rigd && git archive HEAD | tar -x -C ROOT/usr/local/src/rigd
#   cp docs/install-check.sh ROOT/root/ && chroot ROOT /root/install-check.sh
set -x
export PIP_DISABLE_PIP_VERSION_CHECK=1
apt-get install -s git python3-venv dkms linux-headers-amd64 mokutil | grep -E '^(Inst (git|python3-venv|dkms|linux-headers-amd64|mokutil) )|^E:'
cd /usr/local/src/rigd
python3 -m venv /opt/rigd
/opt/rigd/bin/pip install -c constraints/rig.txt '.[metrics]' || exit 1
/opt/rigd/bin/python -m nidaqmx installdriver </dev/null; echo "installdriver exit $?"
/opt/rigd/bin/python -c 'import nidaqmx.system; print(nidaqmx.system.System.local().driver_version)' 2>&1 | tail -1
install -d /opt/rigd/share/doc/rigd
install -m 0644 docs/*.md /opt/rigd/share/doc/rigd/
ln -sf /opt/rigd/bin/rigd /usr/local/bin/rigd
echo 'export RIGD_SOCKET=/run/rigd/rigd.sock' > /etc/profile.d/rigd.sh
install -D -m 0644 systemd/rigd.sysusers.conf /etc/sysusers.d/rigd.conf && systemd-sysusers
getent passwd rigd; getent group rigd
install -d /etc/rigd && install -m 0644 config/*.yaml /etc/rigd/
sed -i 's|^  valve_enable_line: null |  valve_enable_line: Dev1/port0/line1 |' /etc/rigd/daq.yaml
rigd check config --for rig /etc/rigd; echo "check config exit $?"
install -m 0644 systemd/rigd.service systemd/rigd-exporter.service /etc/systemd/system/
systemd-analyze verify /etc/systemd/system/rigd.service /etc/systemd/system/rigd-exporter.service; echo "verify exit $?"
grep -h '^Documentation=' /etc/systemd/system/rigd*.service | sed 's|Documentation=file://||' | xargs ls -l
systemctl enable rigd; echo "enable exit $?"
useradd -m -s /bin/bash op
usermod -aG rigd op
su - op -c 'id -nG; command -v rigd; echo RIGD_SOCKET=$RIGD_SOCKET; rigd --version; rigd status; echo "status exit $?"'
rigd hal check --config /etc/rigd --clocked; echo "hal check exit $?"
