"""The exception every expected failure of the pipeline derives from.

The CLI prints a :class:`PipelineError` as one line and exits non-zero; any
other exception is a bug and is reported as such.
"""


class PipelineError(Exception):
    """An input or setting the user can fix; the message says what and how."""
