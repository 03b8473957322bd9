"""The one error type for bad input data, and the record of a rejected item."""

from __future__ import annotations

class InputError(ValueError):
    """Malformed input data: names the file, the 1-based line (or None) and the reason.

    ``str(err)`` is the one-line message users see: ``path:line: reason``.
    """

    def __init__(self, file: str, line: int | None, reason: str):
        self.file = str(file)
        self.line = line
        self.reason = reason
        where = self.file if line is None else f"{self.file}:{line}"
        super().__init__(f"{where}: {reason}")

    def __reduce__(self):  # crosses process boundaries (pool workers, Ray) intact
        return (type(self), (self.file, self.line, self.reason))

    def to_reject(self) -> dict:
        """The JSON-able line written to ``rejects.jsonl``."""
        return {"file": self.file, "line": self.line, "reason": self.reason}
