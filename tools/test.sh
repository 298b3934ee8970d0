#!/usr/bin/env bash
# Set up everything the tests need on a fresh Debian machine (system packages, a venv) and run the whole suite.
set -euo pipefail
cd "$(dirname "$0")/.."

need_pkgs=()
for cmd_pkg in mosquitto:mosquitto mosquitto_sub:mosquitto-clients mosquitto_passwd:mosquitto socat:socat \
               systemd-analyze:systemd openssl:openssl; do
  command -v "${cmd_pkg%%:*}" >/dev/null 2>&1 || [ -x "/usr/sbin/${cmd_pkg%%:*}" ] || need_pkgs+=("${cmd_pkg##*:}")
done
# install.sh's test builds a real venv with the system python: it needs python3-venv (Debian splits it out).
probe=$(mktemp -d)
python3 -m venv "$probe/v" >/dev/null 2>&1 || need_pkgs+=(python3-venv)
rm -rf "$probe"
if [ ${#need_pkgs[@]} -gt 0 ]; then
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need_pkgs[@]}" >/dev/null
fi

[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/pip install -q --disable-pip-version-check -e ".[dev,export]"
# The broker is started by the tests themselves on free loopback ports; a system one is not needed.
exec .venv/bin/python -m pytest -q "$@"
