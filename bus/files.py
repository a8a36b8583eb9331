"""Reading a bounded text file (a scenario, a leader profile): one rule for size and encoding."""

from __future__ import annotations

from pathlib import Path

from bus.errors import ConfigError


def read_bounded_text(path: Path, limit: int, what: str, error: type[ConfigError] = ConfigError) -> str:
    """The UTF-8 text of ``path`` (``what`` names it in messages): ``error`` with one line if it
    cannot be read, is larger than ``limit`` bytes or is not UTF-8."""
    try:
        with path.open("rb") as f:
            raw = f.read(limit + 1)
    except (OSError, ValueError) as exc:  # ValueError: a NUL in the path
        why = getattr(exc, "strerror", None) or str(exc)
        raise error(f"{path}: cannot read {what} ({why})") from None
    if len(raw) > limit:
        raise error(f"{path}: {what} is larger than {limit} bytes")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"{path}: {what} is not UTF-8 text (byte {exc.start})") from None
