"""Error classes: one per module, each with the process exit code the CLI maps it to."""


class NocturneError(Exception):
    """Base of every error Nocturne raises on purpose; its message is shown to the user as is."""

    exit_code = 1


class ConfigError(NocturneError):
    """Invalid configuration file, table, key or value."""

    exit_code = 78  # EX_CONFIG


class RecordingError(NocturneError):
    """Malformed or unreadable depth recording."""

    exit_code = 65  # EX_DATAERR


class ModelError(NocturneError):
    """Missing, corrupt or mismatched depth model."""

    exit_code = 66  # EX_NOINPUT


class CaptureError(NocturneError):
    """Frame source failure (camera missing, stalled, garbage frames)."""

    exit_code = 74  # EX_IOERR


class OutputError(NocturneError):
    """An alarm output (MQTT, bedside unit, HTTP) failed in a way the caller must know about."""

    exit_code = 69  # EX_UNAVAILABLE


class SimulationError(NocturneError):
    """Bad simulator scenario or parameters."""

    exit_code = 64  # EX_USAGE


class UsageError(NocturneError):
    """Bad command-line usage that argparse could not catch."""

    exit_code = 64
