"""The one way to build a paho client for the configured broker: the MQTT output, `doctor` and `test-alarm`.

MQTT 5 for every client: a broker that refuses a publish (ACL) says so in the PUBACK; with 3.1.1 Mosquitto
acknowledges and silently drops it, and an alarm would vanish while it is reported delivered. Credentials
and TLS files come from `[mqtt]`; a bad file is an `OutputError` naming the key.
"""

from pathlib import Path

import paho.mqtt.client as mqtt

from ..errors import OutputError


def read_secret(path, key):
    """The text of a secret file without its line end; `OutputError` naming `key` when unreadable."""
    try:
        return Path(path).read_text(encoding="utf-8").strip("\r\n")
    except OSError as exc:
        raise OutputError(f"{key}: cannot read {path}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise OutputError(f"{key}: {path} is not UTF-8 text") from None


def make_client(settings, client_id):
    """An unconnected paho client (MQTT 5, callback API 2) for `settings` (`MqttSettings`) as `client_id`.

    Never reuse the daemon's client id for a second client: the broker would drop the daemon's session.
    """
    s = settings
    client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=client_id, protocol=mqtt.MQTTv5)
    if s.username:
        password = read_secret(s.password_file, "mqtt.password_file") if s.password_file else None
        client.username_pw_set(s.username, password)
    elif s.password_file:
        raise OutputError("mqtt.password_file: set but mqtt.username is empty; set both or neither")
    if s.tls_ca_file or s.tls_cert_file:
        for key in ("tls_ca_file", "tls_cert_file", "tls_key_file"):
            path = getattr(s, key)
            if path and not Path(path).is_file():
                raise OutputError(f"mqtt.{key}: {path} does not exist or is not a file")
        try:
            client.tls_set(ca_certs=s.tls_ca_file or None, certfile=s.tls_cert_file or None,
                           keyfile=s.tls_key_file or None)
        except (OSError, ValueError) as exc:
            raise OutputError(f"mqtt.tls_ca_file/tls_cert_file/tls_key_file: cannot load: {exc}") from None
    return client
