"""Exceptions that the command line turns into one line and an exit code.

Every user-facing error carries its exit code, so ``softnav X`` and stage X under
``softnav run`` exit alike: 2 bad input (the default), 1 a device fault or a partial result,
3 a refused tracker reading, 130 Ctrl-C.
"""

#: exit code of bad input (a config, file, argument or busy device)
EXIT_INPUT = 2
#: exit code of a stop on Ctrl-C (SIGINT), as a shell reports it
EXIT_INTERRUPTED = 130


class SoftnavError(Exception):
    """Base of the user-facing errors (bad input, refused operation).

    Attributes
    ----------
    exit_code : int
        The command line's exit code for this error (:data:`EXIT_INPUT` unless a subclass
        or instance says otherwise).
    """

    exit_code: int = EXIT_INPUT


class Interrupted(SoftnavError):
    """Ctrl-C stopped a stage: it vented and kept its partial log; nothing was cached."""

    exit_code = EXIT_INTERRUPTED


class StageIncomplete(SoftnavError):
    """A stage finished without completing all of its work (unconverged sweep points,
    unsettled probe points, a run stopped early): its output is kept but never cached."""

    exit_code = 1


class ConfigError(SoftnavError, ValueError):
    """A config file or value is malformed; the message names file, key and value."""


class InputError(SoftnavError, ValueError):
    """A missing or mismatched input file, or a refused argument."""


class SafetyError(SoftnavError):
    """A command would leave the safe range (non-finite, or outside ``[0, u_max]``); nothing was sent."""
