#!/bin/sh
# Install (or uninstall) Nocturne on Debian / Raspberry Pi OS from the checkout this script lives in.
#
#   sudo ./install.sh                      venv in /opt/nocturne, unit, user, directories, udev rule, config
#   sudo ./install.sh --enable             ... and enable + start the service now
#   sudo ./install.sh --uninstall          remove program and system files; keep config, clips, logs, user
#   ./install.sh --root DIR --no-venv      lay everything out under DIR (tests, image builds); no host changes
#
# Run `./install.sh --help` for every option. docs/install.md is the technician's guide.
set -eu

PREFIX_REL=/opt/nocturne            # the unit's ExecStart= names this path; do not change one without the other
UNIT_REL=/etc/systemd/system/nocturne.service
SYSUSERS_REL=/etc/sysusers.d/nocturne.conf
TMPFILES_REL=/etc/tmpfiles.d/nocturne.conf
UDEV_REL=/etc/udev/rules.d/70-nocturne-bedside.rules
CONF_DIR_REL=/etc/nocturne
BIN_LINK_REL=/usr/local/bin/nocturne

ROOT=""
MODE=install
VENV_MODE=create                    # create | none | from
VENV_FROM=""
PYTHON=python3
SYSTEM_SITE=""
PIP_ARGS=""
ENABLE=no
BEDSIDE_VID=10c4                    # Silicon Labs CP2102 USB-UART bridge (see systemd/70-nocturne-bedside.rules)
BEDSIDE_PID=ea60
BEDSIDE_SERIAL=""

CHECKOUT=$(cd "$(dirname "$0")" && pwd)

say() { printf 'install.sh: %s\n' "$*"; }
die() { printf 'install.sh: error: %s\n' "$*" >&2; exit 1; }

usage() {
    cat <<EOF
Usage: install.sh [options]            install Nocturne from $CHECKOUT
       install.sh --uninstall [--root DIR]

  --root DIR              install into DIR instead of / (a throwaway root for tests or an image build);
                          only DIR is touched: no daemon-reload, no udevadm, no systemctl start
  --uninstall             remove the program, unit, udev rule and snippets; keep /etc/nocturne (config),
                          /var/lib/nocturne (state, clips), /var/log/nocturne and the nocturne user
  --enable                enable and start nocturne.service at the end (with --root or without a running
                          systemd: enable only, so it starts at the next boot)
  --python PY             interpreter for the venv (default: python3; Nocturne needs >= 3.11)
  --system-site-packages  let the venv see the distribution's Python packages (apt's python3-numpy ...)
  --pip-args "ARGS"       extra arguments for pip install (e.g. "--no-deps --no-index --no-build-isolation")
  --no-venv               do not create a venv (file layout only; the unit's ExecStart will be missing)
  --venv-from PATH        link $PREFIX_REL/venv to an existing venv PATH instead of creating one
  --bedside-vid HEX       USB vendor id of the bedside unit's serial adapter (default $BEDSIDE_VID)
  --bedside-pid HEX       USB product id (default $BEDSIDE_PID)
  --bedside-serial S      also match the adapter's USB serial number (recommended if the box has another
                          adapter with the same ids)
  -h, --help              this text
EOF
}

while [ $# -gt 0 ]; do
    case "$1" in
        --root) [ $# -ge 2 ] || die "--root needs a directory"; ROOT=$2; shift ;;
        --root=*) ROOT=${1#--root=} ;;
        --uninstall) MODE=uninstall ;;
        --enable) ENABLE=yes ;;
        --python) [ $# -ge 2 ] || die "--python needs an interpreter"; PYTHON=$2; shift ;;
        --system-site-packages) SYSTEM_SITE=--system-site-packages ;;
        --pip-args) [ $# -ge 2 ] || die "--pip-args needs a value"; PIP_ARGS=$2; shift ;;
        --no-venv) VENV_MODE=none ;;
        --venv-from) [ $# -ge 2 ] || die "--venv-from needs a path"; VENV_MODE=from; VENV_FROM=$2; shift ;;
        --bedside-vid) [ $# -ge 2 ] || die "--bedside-vid needs a value"; BEDSIDE_VID=$2; shift ;;
        --bedside-pid) [ $# -ge 2 ] || die "--bedside-pid needs a value"; BEDSIDE_PID=$2; shift ;;
        --bedside-serial) [ $# -ge 2 ] || die "--bedside-serial needs a value"; BEDSIDE_SERIAL=$2; shift ;;
        -h|--help) usage; exit 0 ;;
        *) usage >&2; die "unknown option '$1'" ;;
    esac
    shift
done

# --- Checks -------------------------------------------------------------------------------------------------
if [ -n "$ROOT" ]; then
    case "$ROOT" in /*) ;; *) ROOT=$(pwd)/$ROOT ;; esac
    [ -d "$ROOT" ] || die "--root $ROOT: no such directory (create it first)"
    ROOT=$(cd "$ROOT" && pwd)
    [ "$ROOT" != / ] || ROOT=""
fi
LIVE=no
[ -z "$ROOT" ] && LIVE=yes
if [ "$LIVE" = yes ] && [ "$(id -u)" -ne 0 ]; then
    die "installing on this system needs root: run 'sudo $0 $*' (or use --root DIR for a test root)"
fi
# systemctl/udevadm only make sense on a live system whose init is systemd (not in a container build).
SYSTEMD_RUNNING=no
[ "$LIVE" = yes ] && [ -d /run/systemd/system ] && SYSTEMD_RUNNING=yes

hex4() { printf '%s' "$1" | grep -Eq '^[0-9a-fA-F]{4}$'; }
hex4 "$BEDSIDE_VID" || die "--bedside-vid '$BEDSIDE_VID': must be 4 hex digits, e.g. 10c4"
hex4 "$BEDSIDE_PID" || die "--bedside-pid '$BEDSIDE_PID': must be 4 hex digits, e.g. ea60"
BEDSIDE_VID=$(printf '%s' "$BEDSIDE_VID" | tr 'A-F' 'a-f')
BEDSIDE_PID=$(printf '%s' "$BEDSIDE_PID" | tr 'A-F' 'a-f')
if [ -n "$BEDSIDE_SERIAL" ] && ! printf '%s' "$BEDSIDE_SERIAL" | grep -Eq '^[A-Za-z0-9._-]{1,64}$'; then
    die "--bedside-serial '$BEDSIDE_SERIAL': allowed are 1-64 letters, digits, '.', '_', '-'"
fi

p() { printf '%s%s' "$ROOT" "$1"; }    # a path inside the target root

# Numeric id of a group in the target root's /etc/group (empty if there is none).
group_id() {
    [ -f "$(p /etc/group)" ] || return 0
    awk -F: -v g="$1" '$1 == g { print $3; exit }' "$(p /etc/group)"
}

install_file() {   # install_file MODE SRC DEST_REL
    mkdir -p "$(dirname "$(p "$3")")"
    cp "$2" "$(p "$3").tmp.$$"
    chmod "$1" "$(p "$3").tmp.$$"
    mv -f "$(p "$3").tmp.$$" "$(p "$3")"
}

# --- Uninstall ----------------------------------------------------------------------------------------------
if [ "$MODE" = uninstall ]; then
    if [ "$SYSTEMD_RUNNING" = yes ]; then
        systemctl disable --now nocturne.service 2>/dev/null || true
    elif [ -L "$(p /etc/systemd/system/multi-user.target.wants/nocturne.service)" ]; then
        rm -f "$(p /etc/systemd/system/multi-user.target.wants/nocturne.service)"
    fi
    rm -f "$(p "$UNIT_REL")" "$(p "$SYSUSERS_REL")" "$(p "$TMPFILES_REL")" "$(p "$UDEV_REL")"
    # Remove the command link only if it is ours (an admin may have put something else there).
    if [ -L "$(p "$BIN_LINK_REL")" ] && [ "$(readlink "$(p "$BIN_LINK_REL")")" = "$PREFIX_REL/venv/bin/nocturne" ]; then
        rm -f "$(p "$BIN_LINK_REL")"
    fi
    rm -rf "$(p "$PREFIX_REL")"
    if [ "$SYSTEMD_RUNNING" = yes ]; then
        systemctl daemon-reload
        command -v udevadm >/dev/null 2>&1 && udevadm control --reload || true
    fi
    say "removed $PREFIX_REL, nocturne.service, the udev rule and the sysusers/tmpfiles snippets."
    say "kept: $CONF_DIR_REL (configuration), /var/lib/nocturne (state and depth clips),"
    say "      /var/log/nocturne (event log) and the 'nocturne' user. Delete them by hand if you mean to."
    exit 0
fi

# --- Install: program ---------------------------------------------------------------------------------------
[ -f "$CHECKOUT/pyproject.toml" ] || die "$CHECKOUT/pyproject.toml missing: run install.sh from a Nocturne checkout"
for f in nocturne.service nocturne.sysusers nocturne.tmpfiles 70-nocturne-bedside.rules; do
    [ -f "$CHECKOUT/systemd/$f" ] || die "$CHECKOUT/systemd/$f missing: incomplete checkout"
done

mkdir -p "$(p "$PREFIX_REL")"
VENV=$(p "$PREFIX_REL/venv")
case "$VENV_MODE" in
    create)
        command -v "$PYTHON" >/dev/null 2>&1 || die "'$PYTHON' not found: install Python 3.11+ (apt install python3)"
        "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' \
            || die "$PYTHON is $("$PYTHON" -c 'import sys; print(sys.version.split()[0])'); Nocturne needs >= 3.11 (Debian 12 / Raspberry Pi OS bookworm)"
        if [ -L "$VENV" ]; then rm -f "$VENV"; fi
        # Reuse a working venv; a half-made one (no pip: python3-venv was missing last time) is made again.
        if ! { [ -x "$VENV/bin/python" ] && "$VENV/bin/python" -m pip --version >/dev/null 2>&1; }; then
            say "creating the venv $PREFIX_REL/venv"
            # shellcheck disable=SC2086  # SYSTEM_SITE is empty or one flag
            "$PYTHON" -m venv --clear $SYSTEM_SITE "$VENV" \
                || die "$PYTHON could not make a venv (on Debian / Raspberry Pi OS: apt install python3-venv)"
        fi
        # Build from a clean copy of the sources so pip's in-tree build leaves nothing in the checkout.
        STAGE=$(mktemp -d "${TMPDIR:-/tmp}/nocturne-build.XXXXXX")
        trap 'rm -rf "$STAGE"' EXIT
        (cd "$CHECKOUT" && tar --exclude=__pycache__ -cf - pyproject.toml appliance firmware_bridge \
            $( [ -f README.md ] && echo README.md ) $( [ -f LICENSE ] && echo LICENSE )) | tar -xf - -C "$STAGE"
        say "installing Nocturne from $CHECKOUT into the venv (pip; first install fetches numpy, onnxruntime, opencv ...)"
        "$VENV/bin/python" -m pip uninstall -y -q nocturne >/dev/null 2>&1 || true
        # shellcheck disable=SC2086  # PIP_ARGS is deliberately split into words
        "$VENV/bin/python" -m pip install -q --disable-pip-version-check $PIP_ARGS "$STAGE" \
            || die "pip install failed (see above); nothing else was changed"
        ;;
    from)
        [ -x "$VENV_FROM/bin/python" ] || die "--venv-from $VENV_FROM: not a venv (no bin/python)"
        if [ -e "$VENV" ] && [ ! -L "$VENV" ]; then
            die "$VENV exists and is not a link; uninstall first or drop --venv-from"
        fi
        ln -sfn "$VENV_FROM" "$VENV"
        ;;
    none) ;;
esac

mkdir -p "$(p "$PREFIX_REL/docs")"
[ -f "$CHECKOUT/docs/install.md" ] && install_file 0644 "$CHECKOUT/docs/install.md" "$PREFIX_REL/docs/install.md"
mkdir -p "$(p /usr/local/bin)"
ln -sfn "$PREFIX_REL/venv/bin/nocturne" "$(p "$BIN_LINK_REL")"

# --- Install: system integration ----------------------------------------------------------------------------
install_file 0644 "$CHECKOUT/systemd/nocturne.service" "$UNIT_REL"
install_file 0644 "$CHECKOUT/systemd/nocturne.sysusers" "$SYSUSERS_REL"
install_file 0644 "$CHECKOUT/systemd/nocturne.tmpfiles" "$TMPFILES_REL"

RULE_TMP=$(mktemp "${TMPDIR:-/tmp}/nocturne-rule.XXXXXX")
MATCH_SERIAL=""
[ -n "$BEDSIDE_SERIAL" ] && MATCH_SERIAL=" ATTRS{serial}==\"$BEDSIDE_SERIAL\","
sed -e "s/ATTRS{idVendor}==\"[0-9a-f]*\"/ATTRS{idVendor}==\"$BEDSIDE_VID\"/" \
    -e "s/ATTRS{idProduct}==\"[0-9a-f]*\",/ATTRS{idProduct}==\"$BEDSIDE_PID\",$MATCH_SERIAL/" \
    "$CHECKOUT/systemd/70-nocturne-bedside.rules" > "$RULE_TMP"
grep -q "ATTRS{idVendor}==\"$BEDSIDE_VID\", ATTRS{idProduct}==\"$BEDSIDE_PID\"," "$RULE_TMP" \
    || { rm -f "$RULE_TMP"; die "systemd/70-nocturne-bedside.rules: could not set the USB ids (rule line changed?)"; }
install_file 0644 "$RULE_TMP" "$UDEV_REL"
rm -f "$RULE_TMP"

# The user and the directories. systemd-sysusers and systemd-tmpfiles work on a --root as well (they were
# made for image builds), so a test root gets a real passwd entry and real directory owners.
if command -v systemd-sysusers >/dev/null 2>&1; then
    if [ -n "$ROOT" ]; then systemd-sysusers --root="$ROOT" "$(p "$SYSUSERS_REL")" >/dev/null
    else systemd-sysusers "$SYSUSERS_REL" >/dev/null; fi
else
    say "warning: systemd-sysusers not found: create the user yourself: useradd --system --groups video,dialout nocturne"
fi
if command -v systemd-tmpfiles >/dev/null 2>&1; then
    if [ -n "$ROOT" ]; then systemd-tmpfiles --root="$ROOT" --create "$(p "$TMPFILES_REL")"
    else systemd-tmpfiles --create "$TMPFILES_REL"; fi
else
    mkdir -p "$(p "$CONF_DIR_REL")"
fi
mkdir -p "$(p "$CONF_DIR_REL")"

# --- Install: configuration (never overwrite an edited one) -------------------------------------------------
CONF=$(p "$CONF_DIR_REL/nocturne.toml")
DIST=$(p "$CONF_DIR_REL/nocturne.toml.dist")
NEW_DEFAULT=$(mktemp "${TMPDIR:-/tmp}/nocturne-conf.XXXXXX")
if [ -f "$CHECKOUT/config/nocturne.toml" ]; then
    cp "$CHECKOUT/config/nocturne.toml" "$NEW_DEFAULT"
else
    # No shipped file in this checkout: the CLI prints the same documented defaults.
    GEN_PY=$PYTHON
    [ -x "$VENV/bin/python" ] && GEN_PY=$VENV/bin/python
    PYTHONPATH="$CHECKOUT${PYTHONPATH:+:$PYTHONPATH}" "$GEN_PY" -m appliance config default > "$NEW_DEFAULT" \
        || { rm -f "$NEW_DEFAULT"; die "config/nocturne.toml missing and '$GEN_PY -m appliance config default' failed"; }
fi
CONF_STATE=""
if [ ! -f "$CONF" ]; then
    cp "$NEW_DEFAULT" "$CONF"
    CONF_STATE="installed the default configuration $CONF_DIR_REL/nocturne.toml"
elif cmp -s "$CONF" "$NEW_DEFAULT"; then
    CONF_STATE="$CONF_DIR_REL/nocturne.toml is the current default; unchanged"
elif [ -f "$DIST" ] && cmp -s "$CONF" "$DIST"; then
    # Nobody edited it since the last install: take the new default.
    cp "$NEW_DEFAULT" "$CONF"
    CONF_STATE="updated the unedited $CONF_DIR_REL/nocturne.toml to this version's default"
else
    CONF_STATE="kept your edited $CONF_DIR_REL/nocturne.toml; this version's default is nocturne.toml.dist beside it (diff them)"
fi
# The .dist copy is always this version's default: it tells the next install whether the file was edited.
cp "$NEW_DEFAULT" "$DIST"
rm -f "$NEW_DEFAULT"
chmod 0640 "$CONF" "$DIST"
chmod 0750 "$(p "$CONF_DIR_REL")"
GID=$(group_id nocturne)
if [ -n "$GID" ] && [ "$(id -u)" -eq 0 ]; then
    # root writes the configuration; the daemon (group nocturne) reads it.
    chown "0:$GID" "$(p "$CONF_DIR_REL")" "$CONF" "$DIST"
fi

# --- Live system: tell systemd and udev ---------------------------------------------------------------------
if [ "$SYSTEMD_RUNNING" = yes ]; then
    systemctl daemon-reload
    if command -v udevadm >/dev/null 2>&1; then
        udevadm control --reload
        udevadm trigger --subsystem-match=tty --action=add || true
    fi
    if [ "$ENABLE" = yes ]; then
        systemctl enable --now nocturne.service
    fi
elif [ "$ENABLE" = yes ]; then
    # An image build or a chroot: enable offline (the wants/ link); it starts at the next boot.
    if [ -n "$ROOT" ]; then systemctl --root="$ROOT" enable nocturne.service
    else systemctl enable nocturne.service; fi
fi

say "$CONF_STATE"
say "installed into ${ROOT:-/}: $PREFIX_REL, $UNIT_REL, $UDEV_REL (bedside unit $BEDSIDE_VID:$BEDSIDE_PID${BEDSIDE_SERIAL:+ serial $BEDSIDE_SERIAL})"
cat <<EOF

Next steps (docs/install.md has the whole 10-minute path):
  1. sudo nocturne setup          pick the camera, calibrate the bed, choose the MQTT broker, find the bedside unit
                                  (or edit $CONF_DIR_REL/nocturne.toml, then: nocturne config check $CONF_DIR_REL/nocturne.toml)
  2. sudo nocturne doctor --config $CONF_DIR_REL/nocturne.toml
                                  every line must say PASS; fix each FAIL before you leave
  3. sudo systemctl enable --now nocturne
  4. sudo nocturne test-alarm     the MQTT phone alert and the bedside unit must both sound
EOF
