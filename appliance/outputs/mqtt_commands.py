"""Command messages from MQTT (`<prefix>/cmd/<name>`): validated here before the daemon sees them.

MQTT carries no sender identity: the broker's ACL decides who may publish a command (docs/home-assistant.md);
this module decides what a command message may say (size, encoding, keys, value ranges, no retained ones).
"""

import json
import math
import re

from ..vocab import COMMANDS

MAX_COMMAND_BYTES = 512
MUTE_MAX_S = 86400.0          # hard ceiling; the pipeline clamps further to alarm.mute_max_s
_ID_RE = re.compile(r"^[A-Za-z0-9._:-]{1,64}$")
_BY_RE = re.compile(r"^[\w .@:-]{1,64}$")


class CommandRejected(ValueError):
    """A command message that is not applied; the message says why."""


def parse_command(name, payload, retained=False):
    """Validate one command message; return the command dict for `on_command` or raise `CommandRejected`.

    name: last topic level (`ack`, `mute`, `unmute`, `test`). payload: bytes, 1..MAX_COMMAND_BYTES (an
    empty message only deletes a retained one, it is never a command): `PRESS` (HA's default button
    payload), a bare number (mute: seconds), or a JSON object with only
    `id` (str, [A-Za-z0-9._:-]{1,64}: de-duplication key), `by` (who, shown in logs) and, for mute,
    `duration_s` (number, 0 < d <= 86400, required).
    """
    if name not in COMMANDS:
        raise CommandRejected(f"unknown command '{name[:32]}'; known: {', '.join(COMMANDS)}")
    if retained:
        # A retained command would be replayed on every reconnect: an old "mute" must never come back.
        raise CommandRejected("retained command refused (publish commands without the retain flag)")
    if not payload:
        raise CommandRejected("empty payload (an empty message only deletes a retained one); send {} or PRESS")
    if len(payload) > MAX_COMMAND_BYTES:
        raise CommandRejected(f"payload is {len(payload)} bytes; at most {MAX_COMMAND_BYTES} allowed")
    try:
        text = payload.decode("utf-8").strip()
    except UnicodeDecodeError as exc:
        raise CommandRejected(f"payload is not UTF-8 (byte {exc.start})") from None
    body = {}
    if text != "PRESS":
        try:
            body = json.loads(text)
        except json.JSONDecodeError as exc:
            raise CommandRejected(f"payload is not JSON: {exc.msg} at char {exc.pos}") from None
        if isinstance(body, (int, float)) and not isinstance(body, bool) and name == "mute":
            body = {"duration_s": body}
        if not isinstance(body, dict):
            raise CommandRejected(f"payload must be a JSON object, got {type(body).__name__}")
    allowed = {"id", "by"} | ({"duration_s"} if name == "mute" else set())
    unknown = sorted(set(body) - allowed)
    if unknown:
        raise CommandRejected(f"unknown key(s) {', '.join(k[:32] for k in unknown)}; "
                              f"allowed for {name}: {', '.join(sorted(allowed))}")
    cmd = {"cmd": name, "source": "mqtt"}
    if "id" in body:
        if not isinstance(body["id"], str) or not _ID_RE.match(body["id"]):
            raise CommandRejected("`id` must be 1-64 characters of A-Z a-z 0-9 . _ : -")
        cmd["id"] = body["id"]
    if "by" in body:
        if not isinstance(body["by"], str) or not _BY_RE.match(body["by"]):
            raise CommandRejected("`by` must be 1-64 letters, digits, spaces or . @ : - _")
        cmd["by"] = body["by"]
    if name == "mute":
        d = body.get("duration_s")
        if d is None:
            raise CommandRejected("mute needs `duration_s` (seconds)")
        if isinstance(d, bool) or not isinstance(d, (int, float)) or not math.isfinite(d) \
                or not 0 < d <= MUTE_MAX_S:
            raise CommandRejected(f"`duration_s` must be a number > 0 and <= {MUTE_MAX_S:g}, got {d!r}")
        cmd["duration_s"] = float(d)
    return cmd
