"""One error hierarchy; the CLI maps each class to an exit code."""

EXIT_OK = 0
EXIT_FAILURE = 1  # bad input or a failed check
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


class ArpctlError(Exception):
    """Bad input or a failed check: one line for the user, exit 1.

    The message should name the file, field or topic and what was expected.
    """

    exit_code = EXIT_FAILURE


class UsageError(ArpctlError):
    """Options that do not fit together: exit 2."""

    exit_code = EXIT_USAGE


class DataError(ArpctlError):
    """A dataset or recording that cannot be read as expected."""

