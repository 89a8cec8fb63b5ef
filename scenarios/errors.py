"""Scenario errors that name their file, line and field, and the TOML line locator.

``tomllib`` reports no positions for the values it returns, so :class:`Locator` scans the
text itself and maps each key path (``("robots", 2, "type")``) to the line where it is
written; errors then read
``scenario.toml:14: robots[2].type: unknown robot type 'xg-blu' (valid: xg, xg-black, go2)``.
"""

from __future__ import annotations

import re
import tomllib
from typing import Any, Iterable


KeyPath = tuple[Any, ...]  # a key path: str keys and int array indices


# --------------------------------------------------------------------------- errors


def format_field(path: Iterable[Any]) -> str:
    """``("robots", 2, "type")`` -> ``"robots[2].type"`` (indices count from 0)."""
    text = ""
    for part in path:
        if isinstance(part, int):
            text += f"[{part}]"
        else:
            text += ("." if text else "") + str(part)
    return text


class ScenarioError(ValueError):
    """A scenario that cannot be used: bad syntax, bad field, failed semantic check.

    ``source`` is the file (or family name), ``line`` the 1-based line in the file where
    known, ``path`` the key path of the offending field and ``reason`` the bare message.
    ``str(err)`` is ``source:line: field: reason``.
    """

    def __init__(
        self,
        reason: str,
        *,
        path: KeyPath = (),
        source: str | None = None,
        line: int | None = None,
    ) -> None:
        self.reason = reason
        self.path = tuple(path)
        self.source = source
        self.line = line
        super().__init__(self._render())

    @property
    def field(self) -> str:
        return format_field(self.path)

    def _render(self) -> str:
        head = ":".join(str(p) for p in (self.source, self.line) if p is not None)
        body = f"{self.field}: {self.reason}" if self.path else self.reason
        return f"{head}: {body}" if head else body

    def located(self, source: str | None, line: int | None, path: KeyPath | None = None) -> ScenarioError:
        """The same error with its file, line (and optionally a remapped path) filled in."""
        return ScenarioError(
            self.reason,
            path=self.path if path is None else path,
            source=source,
            line=line,
        )


# ----------------------------------------------------------------- line locator


class Locator:
    """Maps key paths of a (syntactically valid) TOML text to the line that writes them.

    Handles tables, arrays of tables, dotted and quoted keys, inline tables and
    (multi-line) arrays, whose elements get their own paths (``waypoints[3]``).
    """

    def __init__(self, text: str) -> None:
        self.text = text
        self.lines: dict[KeyPath, int] = {}
        self.i = 0
        self.line = 1
        self._aot_counts: dict[KeyPath, int] = {}
        self._scan()

    def line_of(self, path: KeyPath) -> int | None:
        """The line of ``path`` or of its longest written prefix (None if none)."""
        path = tuple(path)
        while path:
            if path in self.lines:
                return self.lines[path]
            path = path[:-1]
        return None

    # -- scanning primitives (the text is valid TOML: tomllib parsed it already)
    def _peek(self, k: int = 0) -> str:
        j = self.i + k
        return self.text[j] if j < len(self.text) else ""

    def _advance(self, k: int = 1) -> None:
        for _ in range(k):
            if self._peek() == "\n":
                self.line += 1
            self.i += 1

    def _skip_ws(self, newlines: bool) -> None:
        while self.i < len(self.text):
            ch = self._peek()
            if ch in " \t\r" or (newlines and ch == "\n"):
                self._advance()
            elif ch == "#":
                while self.i < len(self.text) and self._peek() != "\n":
                    self._advance()
            else:
                return

    def _string(self) -> str:
        quote = self._peek()
        if self.text.startswith(quote * 3, self.i):
            self._advance(3)
            while not self.text.startswith(quote * 3, self.i):
                if quote == '"' and self._peek() == "\\":
                    self._advance()
                self._advance()
            self._advance(3)
            while self._peek() == quote:  # up to two quotes may end the content
                self._advance()
            return ""
        self._advance()
        out = []
        while self._peek() != quote:
            if quote == '"' and self._peek() == "\\":
                self._advance()
            out.append(self._peek())
            self._advance()
        self._advance()
        return "".join(out)

    def _key(self) -> list[str]:
        parts = []
        while True:
            self._skip_ws(newlines=False)
            if self._peek() in "\"'":
                parts.append(self._string())
            else:
                start = self.i
                while self._peek() and (self._peek().isalnum() or self._peek() in "_-"):
                    self._advance()
                parts.append(self.text[start : self.i])
            self._skip_ws(newlines=False)
            if self._peek() == ".":
                self._advance()
                continue
            return parts

    def _record(self, path: KeyPath, line: int) -> None:
        self.lines.setdefault(path, line)

    def _value(self, path: KeyPath) -> None:
        ch = self._peek()
        if ch in "\"'":
            self._string()
        elif ch == "[":
            self._advance()
            index = 0
            while True:
                self._skip_ws(newlines=True)
                if self._peek() == "]":
                    self._advance()
                    return
                self._record(path + (index,), self.line)
                self._value(path + (index,))
                self._skip_ws(newlines=True)
                if self._peek() == ",":
                    self._advance()
                    index += 1
        elif ch == "{":
            self._advance()
            while True:
                self._skip_ws(newlines=True)
                if self._peek() == "}":
                    self._advance()
                    return
                line = self.line
                sub = path + tuple(self._key())
                self._record(sub, line)
                self._advance()  # '='
                self._skip_ws(newlines=False)
                self._value(sub)
                self._skip_ws(newlines=True)
                if self._peek() == ",":
                    self._advance()
        else:
            while self._peek() and self._peek() not in ",]}\n#":
                self._advance()

    def _header(self, names: list[str], array: bool, line: int) -> KeyPath:
        path: KeyPath = ()
        for k, name in enumerate(names):
            path = path + (name,)
            last = k == len(names) - 1
            if last and array:
                count = self._aot_counts.get(path, 0) + 1
                self._aot_counts[path] = count
                self._record(path, line)
                path = path + (count - 1,)
            elif path in self._aot_counts:
                path = path + (self._aot_counts[path] - 1,)
        self._record(path, line)
        return path

    def _scan(self) -> None:
        table: KeyPath = ()
        while True:
            self._skip_ws(newlines=True)
            if self.i >= len(self.text):
                return
            line = self.line
            if self._peek() == "[":
                array = self._peek(1) == "["
                self._advance(2 if array else 1)
                names = self._key()
                self._advance(2 if array else 1)
                table = self._header(names, array, line)
            else:
                path = table + tuple(self._key())
                self._record(path, line)
                self._advance()  # '='
                self._skip_ws(newlines=False)
                self._value(path)




def read_toml(text: str, source: str, error: type[ScenarioError] = ScenarioError) -> tuple[dict[str, Any], Locator]:
    """Parse TOML ``text`` and locate its keys; a syntax error raises ``error`` naming
    ``source`` and the line tomllib reports."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        match = re.search(r"\(at line (\d+), column \d+\)", str(err))
        line = int(match.group(1)) if match else None
        reason = re.sub(r"\s*\(at line \d+, column \d+\)", "", str(err)) or "invalid TOML"
        raise error(f"TOML syntax error: {reason}", source=source, line=line) from None
    return data, Locator(text)
