#!/usr/bin/env bash
# Set up everything the tests need on a fresh Debian machine (system packages, a venv) and run the whole suite.
set -euo pipefail
cd "$(dirname "$0")/.."

need_pkgs=()
for cmd_pkg in mosquitto:mosquitto mosquitto_sub:mosquitto-clients mosquitto_passwd:mosquitto socat:socat \
               systemd-analyze:systemd udevadm:udev openssl:openssl setpriv:util-linux unshare:util-linux git:git; do
  command -v "${cmd_pkg%%:*}" >/dev/null 2>&1 || [ -x "/usr/sbin/${cmd_pkg%%:*}" ] || need_pkgs+=("${cmd_pkg##*:}")
done
# install.sh's test builds a real venv with the system python: it needs python3-venv (Debian splits it out).
probe=$(mktemp -d)
python3 -m venv "$probe/v" >/dev/null 2>&1 || need_pkgs+=(python3-venv)
rm -rf "$probe"
# test_install_venv.py builds the checkout offline with Debian's python3: it needs setuptools and wheel there.
/usr/bin/python3 -c "import setuptools, wheel" >/dev/null 2>&1 || need_pkgs+=(python3-setuptools python3-wheel)
if [ ${#need_pkgs[@]} -gt 0 ]; then
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need_pkgs[@]}" >/dev/null
fi

[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/pip install -q --disable-pip-version-check -e ".[dev,export]"
# The broker is started by the tests themselves on free loopback ports; a system one is not needed.
# -rs prints every skip's reason; a skip not on tests/skip_policy.py's allow-list fails the run.
exec .venv/bin/python -m pytest -q -rs "$@"
