"""Bad user input: the CLI turns a :class:`UserError` into a one-line error and exit code 2.

A config class refuses a value with a :class:`FieldError`, which names the field, not a command-line
flag: a library user reads ``PluginConfig.samples must be >= 0, got -1``; the CLI knows which of its
options sets that field and words the same error as ``--samples must be >= 0, got -1``.
"""
from __future__ import annotations

from collections.abc import Callable


class UserError(Exception):
    """Bad input from the user (file, parameter, model); the message names the problem."""


class FieldError(UserError):
    """A config field holds a value its class refuses.

    ``owner`` is the config class name, ``field`` the refused field, ``problem`` the rest of the
    sentence (``"must be >= 0, got -1"``). ``also`` lists further fields of the same owner that the
    problem names as ``{name}`` placeholders; a ``{field}`` placeholder places the field itself,
    else the message starts with it. :meth:`message` words the error with any names for the fields
    (the CLI passes its flags); ``str()`` uses ``Owner.field``.
    """

    def __init__(self, owner: str, field: str, problem: str, also: tuple[str, ...] = ()) -> None:
        self.owner, self.field, self.problem, self.also = owner, field, problem, tuple(also)
        super().__init__(self.message())

    @property
    def fields(self) -> tuple[str, ...]:
        return (self.field, *self.also)

    def message(self, name: Callable[[str, str], str | None] | None = None) -> str:
        """The error with each field called ``name(owner, field)`` (``Owner.field`` where that is None)."""
        def call(f: str) -> str:
            return (name(self.owner, f) if name is not None else None) or f"{self.owner}.{f}"

        text = self.problem
        for f in self.also:
            text = text.replace("{" + f + "}", call(f))
        placeholder = "{" + self.field + "}"
        return text.replace(placeholder, call(self.field)) if placeholder in text else f"{call(self.field)} {text}"

    def __reduce__(self) -> tuple[type[FieldError], tuple[str, str, str, tuple[str, ...]]]:  # pickles (Ray)
        return (type(self), (self.owner, self.field, self.problem, self.also))
