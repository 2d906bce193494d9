"""One exception type for bad user input: the CLI turns it into a one-line error and exit code 2."""
from __future__ import annotations


class UserError(Exception):
    """Bad input from the user (file, parameter, model); the message names the problem."""
